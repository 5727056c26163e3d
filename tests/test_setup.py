"""`etroll hw setup` brings factory XM430-W350-Rs to the configuration `hw run` expects.

Independent expectations: the factory state is the e-Manual's (ID 1, Baud Rate 1 = 57600, Return
Delay Time 250); the E-TRoll's is 1 Mbaud (Baud Rate 3), Return Delay Time 0, Drive Mode 0,
position mode, and position limits 5 deg beyond each joint's travel: the fingers' 0-180 deg
about the 180 deg motor zero (2048 -+ 1024 raw), the palm's 50-150 mm through a 12 mm pinion
(100 mm at the zero: +-50 mm / 24 mm = +-2.083 rad)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from test_hardware import run

from real.emulator import EmulatedBus, EmulatedServo

MARGIN = 4096 * 5 / 360  # raw units in 5 deg
PALM_HALF = 0.050 / 0.024 * 4096 / (2 * math.pi)
EXPECTED = {  # role: (ID, min limit, max limit)
    "sensing": (1, round(1024 - MARGIN), round(3072 + MARGIN)),
    "rubber": (2, round(1024 - MARGIN), round(3072 + MARGIN)),
    "palm": (3, round(2048 - PALM_HALF - MARGIN), round(2048 + PALM_HALF + MARGIN)),
}


def registers(servo: EmulatedServo) -> dict[str, int]:
    return {name: servo.get(name) for name in (
        "id", "baud_rate", "return_delay_time", "drive_mode", "operating_mode",
        "min_position_limit", "max_position_limit", "torque_enable")}


def etroll_registers(role: str) -> dict[str, int]:
    dxl_id, lo, hi = EXPECTED[role]
    return {"id": dxl_id, "baud_rate": 3, "return_delay_time": 0, "drive_mode": 0,
            "operating_mode": 3, "min_position_limit": lo, "max_position_limit": hi,
            "torque_enable": 0}


def test_three_new_servos_set_up_one_at_a_time_make_a_bus_hw_run_accepts():
    servos = {}
    for role in ("sensing", "rubber", "palm"):
        servo = EmulatedServo()  # straight from the factory: ID 1, 57600 baud
        assert (servo.get("id"), servo.get("baud_rate"), servo.get("return_delay_time")) \
            == (1, 1, 250)
        if role == "rubber":
            servo.set_raw("torque_enable", 1)  # left on by someone: turned off first
        with EmulatedBus({1: servo}, rng=np.random.default_rng(0)) as bus:
            if role == "sensing":
                dry = run("hw", "setup", "--port", bus.port, "--role", role, "--dry-run")
                assert dry.returncode == 0, dry.stderr
                assert "dry run: nothing written" in dry.stdout and bus.writes_received == 0
                assert "Baud Rate (8) 57600 -> 1000000" in dry.stdout, dry.stdout
            res = run("hw", "setup", "--port", bus.port, "--role", role)
            assert res.returncode == 0, res.stderr
            assert f"{role}: ID {EXPECTED[role][0]} at 1000000 baud, checked" in res.stdout
            if role == "palm":  # idempotent: found at 1 Mbaud, nothing to write
                again = run("hw", "setup", "--port", bus.port, "--role", role)
                assert again.returncode == 0 and "already set up" in again.stdout, again.stderr
        assert bus.error is None
        assert registers(servo) == etroll_registers(role)
        servos[EXPECTED[role][0]] = servo
    with EmulatedBus(servos, rng=np.random.default_rng(0)) as bus:
        out = json.loads(run("hw", "ping", "--port", bus.port, "--json").stdout)
    assert [s["id"] for s in out["servos"]] == [1, 2, 3] and out["missing"] == []
    assert out["baud"] == 1_000_000 and out["bus_budget"]["fits"]
    assert out["bus_budget"]["return_delay_s"] == 0.0


def test_servos_that_have_their_ids_are_set_up_together():
    servos = {i: EmulatedServo() for i in (1, 2, 3)}  # 57600, but already numbered
    with EmulatedBus(servos, rng=np.random.default_rng(0)) as bus:
        res = run("hw", "setup", "--port", bus.port, "--from-baud", "57600")
        assert res.returncode == 0, res.stderr
        assert "--ids 1 2 3" in res.stdout
    assert bus.error is None
    for role, dxl_id in (("sensing", 1), ("rubber", 2), ("palm", 3)):
        assert registers(servos[dxl_id]) == etroll_registers(role)


@pytest.mark.parametrize(("servos", "args", "said"), [
    ({1: 0, 4: 0}, ["--from-baud", "57600", "--role", "palm"], "connect only the servo to set up"),
    ({1: 0, 4: 0}, ["--from-baud", "57600"], "no single servo with the rubber ID 2"),
    ({1: 1060}, ["--from-baud", "57600", "--role", "palm"], "model 1060, not an XM430-W350-R"),
    ({1: 0}, ["--from-baud", "12345"], "--from-baud 12345 is not an XM430 rate"),
    ({}, ["--from-baud", "57600"], "no servo answers"),  # the one servo is at 4.5 Mbaud
])
def test_a_bus_that_cannot_be_set_up_is_one_line_and_nothing_is_written(servos, args, said):
    emulated = {i: EmulatedServo(**({"model_number": m} if m else {})) for i, m in servos.items()}
    if not emulated:
        emulated = {9: EmulatedServo()}
        emulated[9].set_raw("baud_rate", 7)
    with EmulatedBus(emulated, rng=np.random.default_rng(0)) as bus:
        res = run("hw", "setup", "--port", bus.port, *args)
        assert res.returncode == 2 and said in res.stderr, res.stderr
        lines = [x for x in res.stderr.splitlines() if not x.startswith("scanning")]
        assert len(lines) == 1 and "Traceback" not in res.stderr
        assert bus.writes_received == 0
