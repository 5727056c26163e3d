"""The bus budget of a control tick (real.budget): the bytes the official SDK puts on the wire,
and the time they take at the servos' baud and Return Delay Time, against the e-Manual's packet
layout and the tick's period."""

from __future__ import annotations

import json
import math
import time

import pytest
from test_dynamixel import hand  # tests/ is on the path (pytest prepend mode)

from real import control_table as ct
from real.budget import (
    bulk_write_bytes,
    fast_sync_read_bytes,
    latency_advice,
    sync_read_bytes,
    sync_write_bytes,
    table_i_tick,
    usb_latency_timer_ms,
)
from real.bus import Goal

TICK_S = 1 / 45  # Table I: 45 Hz (the paper)


def test_packet_sizes_follow_the_e_manual():
    # e-Manual, Protocol 2.0: the Sync Read example (addresses 132, 4 bytes, IDs 1 and 2) is
    # FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CRC CRC: 16 bytes; each status FF FF FD 00 ID
    # 08 00 55 00 + 4 data + CRC: 15 bytes
    assert sync_read_bytes(2, 4) == (16, 2 * 15)
    # the Sync Write example (address 116, 4 bytes, IDs 1 and 2): 10 + 4 + 2 x 5 = 24 bytes
    assert sync_write_bytes(2, 4) == 24
    # the Bulk Write example (ID 1: 2 bytes at 32, ID 2: 1 byte at 31): LEN 0x10, 23 bytes
    assert bulk_write_bytes([2, 1]) == 7 + 0x10
    # Fast Sync Read: the SDK waits for (data + 4) x servos parameters in one status packet
    # (GroupSyncRead.fastSyncReadRxPacket) after the 8 bytes up to the instruction
    assert fast_sync_read_bytes(3, 10) == (17, 8 + 3 * 14)


def test_the_table_i_tick_does_not_fit_at_the_factory_baud():
    """At 57600 baud with the factory Return Delay Time (250 = 0.5 ms) the largest tick as
    first built (a Sync Read, a Sync Write per goal kind) is 145 bytes, 25.2 ms of wire and
    1.5 ms of return delays: more than the 22.2 ms tick. A Fast Sync Read and one Bulk Write
    make it 110 bytes and one delay, 19.6 ms: still more than half the tick."""
    before = table_i_tick(57600, 250 * ct.RETURN_DELAY_UNIT_S, TICK_S, fast_sync_read=False,
                          bulk_write=False)
    assert before.tx_bytes + before.rx_bytes == 17 + 3 * 21 + 24 + 17 + 24 == 145
    assert before.bus_s == pytest.approx(145 * 10 / 57600 + 3 * 0.5e-3)
    assert before.bus_s > TICK_S and not before.fits
    slow = table_i_tick(57600, 250 * ct.RETURN_DELAY_UNIT_S, TICK_S)
    assert (slow.tx_bytes, slow.rx_bytes, slow.statuses) == (17 + 43, 50, 1)
    assert slow.bus_s == pytest.approx(110 * 10 / 57600 + 0.5e-3) and not slow.fits
    advice = slow.advice()
    assert "does not fit" in advice and "--baud 1000000" in advice and "etroll hw setup" in advice
    fast = table_i_tick(1_000_000, 0.0, TICK_S)
    assert fast.bus_s == pytest.approx(1.10e-3) and fast.fits
    assert "does not fit" not in fast.advice()
    with pytest.raises(ValueError):
        table_i_tick(0, 0.0, TICK_S)


GOALS = {1: Goal(position_rad=0.1, profile_velocity_rad_s=1.0), 2: Goal(current_a=0.1),
         3: Goal(position_rad=0.0, profile_velocity_rad_s=1.0)}


@pytest.mark.parametrize("compact", [True, False])
def test_a_tick_puts_on_the_wire_the_bytes_the_budget_counts(compact):
    """A second count: the packets the official SDK sent for the largest tick and the bytes the
    servos answered, as the emulated bus saw them, with the compact tick (a Fast Sync Read, one
    Bulk Write) and as first built (a Sync Read, three Sync Writes)."""
    with hand(fast_sync_read=compact, bulk_write=compact) as (bus, sb):
        assert sb.probe_fast_sync_read() is compact
        sb.read_states()
        time.sleep(0.05)
        bus.history.clear()
        answered = bus.bytes_sent
        sb.read_states()
        answered = bus.bytes_sent - answered
        sb.write_goals(GOALS)
        n = 2 if compact else 4
        deadline = time.monotonic() + 2.0
        while len(bus.history) < n and time.monotonic() < deadline:
            time.sleep(0.01)
        sent = [len(pkt) for pkt in bus.history]
        goals = {(i, name): bus.servo(i).get(name) for i, name in (
            (1, "goal_position"), (1, "profile_velocity"), (2, "goal_current"))}
    budget = table_i_tick(1_000_000, 0.0, TICK_S, fast_sync_read=compact, bulk_write=compact)
    assert len(sent) == n and sum(sent) == budget.tx_bytes
    assert answered == budget.rx_bytes
    assert goals[(1, "goal_position")] == round(0.1 * 4096 / (2 * math.pi))  # zero at raw 0
    assert goals[(1, "profile_velocity")] == ct.rad_s_to_profile_velocity(1.0)
    assert goals[(2, "goal_current")] == round(0.1 / ct.BY_NAME["goal_current"].scale)


def test_no_usb_latency_timer_on_a_pseudo_terminal(tmp_path):
    import os

    master, slave = os.openpty()
    try:
        assert usb_latency_timer_ms(os.ttyname(slave)) is None
    finally:
        os.close(master)
        os.close(slave)
    line = latency_advice("/dev/ttyUSB0", 16)
    assert "16 ms" in line and "/sys/bus/usb-serial/devices/ttyUSB0/latency_timer" in line


FACTORY_PLANT = "[plant]\nreturn_delay_us = 500\n[hardware]\nbaud = 57600\n"


def test_hw_ping_says_the_budget(tmp_path):
    """`hw ping` at the factory 57600 baud says the tick does not fit, and what to change;
    `hw run` refuses it before it moves anything; at 1 Mbaud the tick fits."""
    from test_hardware import Emulator, run

    plant = tmp_path / "factory.toml"
    plant.write_text(FACTORY_PLANT)
    emu = Emulator("--plant", str(plant))
    try:
        res = run("hw", "ping", "--port", emu.servo_port, "--baud", "57600")
        assert res.returncode == 0, res.stderr
        line = next(x for x in res.stdout.splitlines() if x.startswith("bus: "))
        assert "110 bytes" in line and "does not fit" in line, line
        out = json.loads(run("hw", "ping", "--port", emu.servo_port, "--baud", "57600",
                             "--json").stdout)
        assert out["bus_budget"]["tick_bytes"] == 110 and not out["bus_budget"]["fits"]
        assert out["bus_budget"]["fast_sync_read"]
        assert out["bus_budget"]["return_delay_s"] == pytest.approx(0.5e-3)
        assert out["usb_latency_timer_ms"] is None
        before = {s["id"]: s["position_deg"] for s in out["servos"]}
        res = run("hw", "run", "--port", emu.servo_port, "--baud", "57600", "--taxel-port",
                  emu.taxel_port, "--object", "cylinder", "--out", str(tmp_path / "r.h5"),
                  "--no-progress")
        assert res.returncode == 2 and "too slow for the tick" in res.stderr, res.stderr
        assert "--baud 1000000" in res.stderr and "--slow-bus" in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "r.h5").exists()
        out = json.loads(run("hw", "ping", "--port", emu.servo_port, "--baud", "57600",
                             "--json").stdout)
        assert not any(s["torque"] for s in out["servos"])  # nothing moved
        assert {s["id"]: s["position_deg"] for s in out["servos"]} == pytest.approx(before,
                                                                                   abs=0.1)
    finally:
        emu.stop()
    emu = Emulator()  # the emulated E-TRoll as hw setup leaves it: 1 Mbaud, no return delay
    try:
        out = json.loads(run("hw", "ping", "--port", emu.servo_port, "--json").stdout)
        assert out["bus_budget"]["fits"] and out["bus_budget"]["return_delay_s"] == 0.0
    finally:
        emu.stop()


@pytest.mark.parametrize(("firmware", "fast"), [(44, False), (45, True)])
def test_fast_sync_read_is_used_only_on_firmware_that_has_it(firmware, fast):
    """The e-Manual (Protocol 2.0, "Fast Sync Read (0x8A)"): X430 servos answer it from firmware
    v45. Older servos do not know the instruction (a broadcast: no status), so the host's probe
    finds out and its tick reads the same states with a Sync Read."""
    from test_dynamixel import configured

    servos = {i: configured(firmware_version=firmware) for i in (1, 2, 3)}
    with hand(servos, fast_sync_read=True, bulk_write=True) as (bus, sb):
        assert sb.probe_fast_sync_read() is fast
        states = sb.read_states()
        counts = bus.counts
    assert sorted(states) == [1, 2, 3]
    assert counts.get("sync_read", 0) == (0 if fast else 1)
