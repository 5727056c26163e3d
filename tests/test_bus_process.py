"""The emulated servo bus in its own process (real.emulator.bus_process), through the official SDK.

Independent expectations: a real XM430 answers from its own microcontroller, so the robot's
load (here: the plant's interpreter held by a C call, as a physics step holds it) does not delay
its statuses; the servos' semantics are the in-process emulator's (the same EmulatedServo), so
the goals the host writes reach the plant and the plant's state reaches the host's reads in the
servo's frame; and the process is stopped by its handle, or goes when its parent does."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import termios
import threading
import time

import dynamixel_sdk as sdk
import numpy as np
import pytest

from real import control_table as ct
from real.emulator import EmulatedBus, EmulatedServo
from real.emulator.bus_process import BusProcess

PH = sdk.PacketHandler(2.0)
ADDR = {name: ct.BY_NAME[name].address for name in
        ("goal_position", "torque_enable", "present_position", "present_current", "id",
         "homing_offset")}


def registers(n: int = 3) -> list[dict[str, int]]:
    # 1 Mbaud (index 3) and Return Delay Time 0, as etroll hw setup leaves the E-TRoll's servos
    return [{"id": i, "baud_rate": 3, "return_delay_time": 0} for i in range(1, n + 1)]


def open_port(path: str) -> sdk.PortHandler:
    port = sdk.PortHandler(path)
    assert port.openPort() and port.setBaudRate(1_000_000)
    return port


def test_goals_reach_the_plant_and_present_state_the_host():
    bus = BusProcess(registers())
    path = bus.start([(1000.0, 0, 0), (2000.0, 0, 0), (3000.0, 0, 0)], time.monotonic())
    port = open_port(path)
    try:
        link = bus.link
        # powered on where the plant put them: Goal Position = Present Position
        assert [g.goal_position for g in link.goals()] == [1000, 2000, 3000]
        pos, result, err = PH.read4ByteTxRx(port, 2, ADDR["present_position"])
        assert (pos, result, err) == (2000, sdk.COMM_SUCCESS, 0)
        # the host's write reaches the plant as the servo's goals
        assert PH.write1ByteTxRx(port, 2, ADDR["torque_enable"], 1)[0] == sdk.COMM_SUCCESS
        assert PH.write4ByteTxRx(port, 2, ADDR["goal_position"], 2100)[0] == sdk.COMM_SUCCESS
        deadline = time.monotonic() + 2.0
        while link.goals()[1].goal_position != 2100 and time.monotonic() < deadline:
            time.sleep(0.002)
        g = link.goals()[1]
        assert (g.goal_position, g.torque_enabled) == (2100, True)
        # the plant's state reaches the host's read, through the servo's own rules (Present
        # Position = actual + Homing Offset, e-Manual; current as sent)
        assert PH.write1ByteTxRx(port, 3, ADDR["torque_enable"], 0)[0] == sdk.COMM_SUCCESS
        assert PH.write4ByteTxRx(port, 3, ADDR["homing_offset"], 100)[0] == sdk.COMM_SUCCESS
        link.publish(time.monotonic(), [(1000.0, 0, 0), (2050.0, 3, 40), (3000.0, 0, 0)])
        time.sleep(0.02)
        assert PH.read4ByteTxRx(port, 2, ADDR["present_position"])[0] == 2050
        assert PH.read2ByteTxRx(port, 2, ADDR["present_current"])[0] == 40
        assert PH.read4ByteTxRx(port, 3, ADDR["present_position"])[0] == 3100
        # a new ID renames the servo on the bus; it still drives its joint (slot 2)
        # (its status comes from its new ID, which the SDK's read does not take: sent only)
        assert PH.write1ByteTxOnly(port, 3, ADDR["id"], 10) == sdk.COMM_SUCCESS
        time.sleep(0.01)
        assert PH.ping(port, 10)[1] == sdk.COMM_SUCCESS
        assert PH.ping(port, 3)[1] != sdk.COMM_SUCCESS
        assert bus.error() is None
    finally:
        port.closePort()
        report = bus.stop()
    assert report is not None and report.error is None
    assert report.counts["write"] == 5 and report.counts["ping"] == 2
    assert not bus.running and bus.stop() is report  # idempotent


def test_a_bad_configuration_is_one_line_and_no_process_is_left():
    bus = BusProcess([{"id": 1, "no_such_register": 3}])
    with pytest.raises(RuntimeError, match="failed to start: ValueError: .*no_such_register"):
        bus.start([(0.0, 0, 0)], time.monotonic())
    assert not bus.running


def test_the_bus_goes_when_its_parent_does():
    code = ("import sys, time; from real.emulator.bus_process import BusProcess;"
            "b = BusProcess([{'id': 1}]); b.start([(0.0, 0, 0)], time.monotonic());"
            "print(b.pid, flush=True); time.sleep(60)")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        assert os.path.exists(f"/proc/{child}")
    finally:
        parent.kill()
        parent.wait(10)
        parent.stdout.close()
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        try:  # gone, or a zombie the init process reaps
            with open(f"/proc/{child}/stat") as f:
                if f.read().split(") ", 1)[1].startswith("Z"):
                    break
        except FileNotFoundError:
            break
        time.sleep(0.05)
    else:
        pytest.fail(f"bus process {child} outlived its parent")


#: A host in its own process (as ``etroll hw run`` is): ping servo 1 ``n`` times at 1 Mbaud and
#: print each round trip, s.
HOST = """
import json, sys, time
import dynamixel_sdk as sdk
port = sdk.PortHandler(sys.argv[1]); assert port.openPort() and port.setBaudRate(1000000)
ph, rtt = sdk.PacketHandler(2.0), []
for _ in range(int(sys.argv[2])):
    t = time.perf_counter(); ok = ph.ping(port, 1)[1] == sdk.COMM_SUCCESS
    rtt.append(time.perf_counter() - t if ok else None); time.sleep(0.005)
print(json.dumps(rtt))
"""


def pings_under_load(path: str, n: int = 60) -> list[float | None]:
    res = subprocess.run([sys.executable, "-c", HOST, path, str(n)], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def test_a_plant_holding_its_interpreter_does_not_delay_the_servos():
    """A thread that holds this interpreter in C calls (a list sort: no GIL release, as a
    physics step) delays an in-thread bus's answers by about a call's length; the servos of a
    bus process answer as fast as when idle."""
    data = list(np.random.default_rng(0).permutation(600_000))
    t0 = time.perf_counter()
    sorted(data)
    hold_s = time.perf_counter() - t0
    assert hold_s > 0.02, "the machine sorts too fast for this test's load"
    stop = threading.Event()

    def hog() -> None:
        while not stop.is_set():
            sorted(data)
            time.sleep(0.001)  # let the other threads in, as the plant does between steps

    servo = EmulatedServo(1)
    servo.set_raw("baud_rate", 3)
    servo.set_raw("return_delay_time", 0)
    in_thread = EmulatedBus({1: servo}, rng=np.random.default_rng(0), switch_interval_s=None)
    in_thread.start()
    bus = BusProcess(registers(1))
    path = bus.start([(0.0, 0, 0)], time.monotonic())
    thread = threading.Thread(target=hog, daemon=True)
    thread.start()
    try:
        slow = pings_under_load(in_thread.port)
        fast = pings_under_load(path)
    finally:
        stop.set()
        thread.join(10)
        in_thread.stop()
        bus.stop()
    answered = [r for r in fast if r is not None]
    assert len(answered) == len(fast), "the bus process missed pings"
    # the control: the in-thread bus waits for the interpreter (pings lost or late by a hold)
    late = [r for r in slow if r is None or r > hold_s / 2]
    assert late, f"the in-thread bus was never held up (hold {hold_s * 1e3:.0f} ms)"
    # the bus process answers every ping well inside one hold of the plant's interpreter
    assert max(answered) < hold_s / 2, (max(answered), hold_s)


def test_the_emulated_etroll_says_when_its_bus_process_dies():
    from real.hardware import HardwareConfig
    from real.plant import EmulatedETroll
    from real.plant_params import PlantParams

    with EmulatedETroll(PlantParams(), HardwareConfig(), bus_process=True) as emu:
        port = open_port(emu.servo_port)
        try:  # the plant's joints, as the host reads them: the palm's pinion at its width
            pos, result, _ = PH.read4ByteTxRx(port, 3, ADDR["present_position"])
            assert result == sdk.COMM_SUCCESS
            expected = round((emu.hardware.palm.zero_rad + emu.hardware.palm.sign
                              * emu.hardware.pinion_from_width(emu.world.state().palm_width_m))
                             / ct.BY_NAME["present_position"].scale)
            assert abs(pos - expected) <= 1
        finally:
            port.closePort()
        with pytest.raises(RuntimeError, match="in the bus process"):
            emu.servo("palm")  # its memory is in the other process
        os.kill(emu._bus_proc.pid, 9)
        deadline = time.monotonic() + 5.0
        while emu.error is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert emu.error is not None and "servo bus" in str(emu.error)


def test_faults_act_in_the_bus_process_and_a_vanished_port_stays_gone():
    from real.emulator import FaultSpec

    bus = BusProcess(registers(1), faults=FaultSpec.parse("vanish@0.3"), seed=1)
    path = bus.start([(0.0, 0, 0)], time.monotonic())
    port = open_port(path)
    try:
        assert PH.ping(port, 1)[1] == sdk.COMM_SUCCESS
        time.sleep(0.6)
        try:  # the pty's end: the SDK's read fails, or pyserial raises on the closed line
            assert PH.ping(port, 1)[1] != sdk.COMM_SUCCESS
        except (OSError, termios.error):
            pass
        assert bus.running and bus.error() is None  # unplugged, not crashed
    finally:
        port.closePort()
        report = bus.stop()
    assert report is not None and report.error is None and report.counts["ping"] == 1


def test_a_bus_process_that_cannot_start_is_one_line(monkeypatch, tmp_path):
    """An interpreter that cannot run the bus (here: one that fails as a Python without this
    package does) is said with the child's own last line, and nothing is left running."""
    import real.emulator.bus_process as bp

    fake = tmp_path / "python"
    fake.write_text("#!/bin/sh\necho 'Traceback (most recent call last):' >&2\n"
                    "echo \"ModuleNotFoundError: No module named 'real'\" >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setattr(bp.sys, "executable", str(fake))
    bus = BusProcess(registers(1))
    with pytest.raises(RuntimeError, match="stopped while starting: ModuleNotFoundError: No "
                                           "module named 'real'"):
        bus.start([(0.0, 0, 0)], time.monotonic())
    assert not bus.running
