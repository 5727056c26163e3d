"""The emulated line keeps a real bus's time (real.emulator.wire), through the official SDK.

Independent expectations: 10 bits a byte at the baud rate (8N1), each status after its servo's
Return Delay Time (2 us a unit), a Sync Read's servos one after another, and a servo that hears
only its own Baud Rate (ROBOTIS e-Manual, Protocol 2.0 and the XM430-W350-R control table)."""

from __future__ import annotations

import contextlib
import time

import dynamixel_sdk as sdk
import numpy as np
import pytest

from real import control_table as ct
from real.budget import STATUS_OVERHEAD, sync_read_bytes
from real.bus import ServoBus
from real.emulator import EmulatedBus, EmulatedServo, Pty
from real.emulator.wire import Wire, hears
from real.errors import NoReplyError

PH = sdk.PacketHandler(2.0)
PING_BYTES = (10, STATUS_OVERHEAD + 3)  # instruction, status (model number 2, firmware 1)


@contextlib.contextmanager
def line(baud_index: int, return_delay_time: int, host_baud: int, n: int = 3):
    servos = {}
    for i in range(1, n + 1):
        s = EmulatedServo()
        s.set_raw("baud_rate", baud_index)
        s.set_raw("return_delay_time", return_delay_time)
        servos[i] = s
    bus = EmulatedBus(servos, rng=np.random.default_rng(0))
    bus.start()
    port = sdk.PortHandler(bus.port)
    try:
        assert port.openPort() and port.setBaudRate(host_baud)
        yield bus, port
    finally:
        port.closePort()
        bus.stop()
    assert bus.error is None, bus.error


def wire_s(n_bytes: int, baud: int) -> float:
    return n_bytes * 10 / baud


@pytest.mark.parametrize(("index", "baud", "rdt"), [(1, 57600, 250), (3, 1_000_000, 0)])
def test_ping_and_sync_read_take_at_least_the_wires_time(index, baud, rdt):
    delay = rdt * 2e-6
    with line(index, rdt, baud) as (_, port):
        pings = []
        for _ in range(15):
            t0 = time.perf_counter()
            model, result, _ = PH.ping(port, 2)
            pings.append(time.perf_counter() - t0)
            assert (model, result) == (ct.MODEL_NUMBER, sdk.COMM_SUCCESS)
        group = sdk.GroupSyncRead(port, PH, 132, 4)
        for i in (1, 2, 3):
            group.addParam(i)
        reads = []
        for _ in range(15):
            t0 = time.perf_counter()
            assert group.txRxPacket() == sdk.COMM_SUCCESS
            reads.append(time.perf_counter() - t0)
    assert min(pings) >= wire_s(sum(PING_BYTES), baud) + delay
    tx, rx = sync_read_bytes(3, 4)
    assert min(reads) >= wire_s(tx + rx, baud) + 3 * delay
    if baud == 57600:  # the factory line: a ping alone is over 4 ms, a 3-servo read over 12 ms
        assert min(pings) > 4.6e-3 and min(reads) > 12.2e-3


def test_a_servo_answers_only_at_the_baud_its_register_holds():
    with line(3, 0, 57600, n=1) as (bus, port):
        _, result, _ = PH.ping(port, 1)
        assert result == sdk.COMM_RX_TIMEOUT  # the packet is on the line; the servo cannot read it
        assert port.setBaudRate(1_000_000)
        assert PH.ping(port, 1)[1] == sdk.COMM_SUCCESS
        # within 3 % decodes (e-Manual: "less than 3 % of the baud rate error margin")
        assert hears(1_020_000, 1_000_000) and not hears(1_040_000, 1_000_000)


def test_a_new_baud_rate_answers_at_the_old_one_then_listens_at_the_new():
    with line(1, 0, 57600, n=1) as (bus, port):
        assert PH.write1ByteTxRx(port, 1, 8, 3) == (sdk.COMM_SUCCESS, 0)  # its status: old rate
        assert bus.servo(1).get("baud_rate") == 3
        assert PH.ping(port, 1)[1] == sdk.COMM_RX_TIMEOUT
        assert port.setBaudRate(1_000_000)
        assert PH.ping(port, 1)[1] == sdk.COMM_SUCCESS


def test_servo_bus_at_the_wrong_baud_finds_nothing():
    servos = {i: EmulatedServo() for i in (1, 2, 3)}  # factory: 57600
    with EmulatedBus(servos) as bus, ServoBus(bus.port, ids=(1, 2, 3)) as sb:  # 1 Mbaud
        assert sb.scan([1, 2, 3]) == {}
        with pytest.raises(NoReplyError):
            sb.ping(1)
    assert bus.error is None


def test_wire_chains_statuses_after_their_delays():
    w = Wire()
    end_rx = w.receive(17, 1.0, 1_000_000)
    assert end_rx == pytest.approx(1.0 + 170e-6)
    first = w.transmit(15, end_rx, 0.5e-3, 1_000_000)
    second = w.transmit(15, end_rx, 0.5e-3, 1_000_000)
    assert first == pytest.approx(end_rx + 0.5e-3 + 150e-6)
    assert second == pytest.approx(first + 0.5e-3 + 150e-6)  # after the first, not alongside
    # an instruction seen while the line is still busy waits for it
    assert w.receive(10, 1.0, 1_000_000) == pytest.approx(second + 100e-6)


def test_pty_reads_the_hosts_line_speed():
    import serial

    pty = Pty()
    try:
        for baud in (57600, 1_000_000, 4_500_000):  # 4.5 M is not a termios constant: BOTHER
            with serial.Serial(pty.path, baud):
                assert pty.speed() == baud
    finally:
        pty.close()
    assert pty.speed() is None


@pytest.mark.parametrize("compact", [False, True])
def test_a_read_right_after_goal_writes_waits_for_them_on_the_wire(compact):
    """Goal writes get no status, so the host's write returns before their bytes are on the
    wire; a read sent at once waits behind them in the adapter (at 57600 baud, three Sync Writes
    take 6-8 ms). The host counts them into the read's window: one read, no retry.

    The servos answer from a process of their own (real.emulator.bus_process.BusProcess, at
    real-time priority where the system grants it), as a servo's microcontroller answers
    whatever the host runs: the SDK's window leaves 4 ms of margin, which an emulator thread
    in a loaded test process can overrun (seen once in a full run on 2 cores)."""
    from real.bus import Goal
    from real.emulator.bus_process import BusProcess

    # factory 57600 baud, Return Delay Time 0
    bus = BusProcess([{"id": i, "return_delay_time": 0} for i in (1, 2, 3)])
    path = bus.start([(2048.0, 0, 0)] * 3, time.monotonic())
    try:
        with ServoBus(path, ids=(1, 2, 3), baud=57600, retries=0, fast_sync_read=compact,
                      bulk_write=compact) as sb:
            sb.probe_fast_sync_read()
            goals = {1: Goal(position_rad=0.1, profile_velocity_rad_s=1.0),
                     2: Goal(current_a=0.1), 3: Goal(position_rad=0.0,
                                                     profile_velocity_rad_s=1.0)}
            for _ in range(10):
                sb.write_goals(goals)
                states = sb.read_states()  # retries=0: a window too short is a NoReplyError
                assert sorted(states) == [1, 2, 3]
                time.sleep(0.03)
    finally:
        report = bus.stop()
    assert report is not None and report.error is None
    counts = report.counts
    assert counts.get("sync_read", 0) + counts.get("fast_sync_read", 0) == 10 + compact  # probe
