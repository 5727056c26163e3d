"""Twin mode end to end against the emulated E-TRoll: a live session, its replay, passive
listening that writes nothing to the bus, and faults that leave a valid session."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from real.hardware import HardwareConfig
from real.plant import EmulatedETroll, PlantParams
from twin.session import SessionWriter, read_session
from twin.taxels import unit

ETROLL = [sys.executable, "-m", "etroll"]


def _writer(path, mode, phase_names):
    array, calibration = unit()

    def make(x0: float) -> SessionWriter:
        return SessionWriter(path, n_taxels=12, rate_hz=45.0, object_name="cylinder",
                             mode=mode, config={}, phase_names=phase_names,
                             calibration=calibration, used_channels=array.params.used_channels,
                             x0_m=x0)
    return make


def _run(mode: str, tmp_path, faults: str | None = None, duration_s: float | None = None):
    from real.twinmode import run_twin
    from twin.controllers import make_palm_controller
    from twin.procedure import PALM_STUDY

    path = tmp_path / f"{mode}.h5"
    emu = EmulatedETroll(PlantParams(), HardwareConfig(), faults=faults)
    try:
        servo_port, taxel_port = emu.start()
        names = [p.name for p in PALM_STUDY.phases] if mode == "active" else ["passive"]
        out, error = run_twin(emu.host_config(), taxel_port, "cylinder",
                              _writer(path, f"live-{mode}", names), mode=mode,
                              procedure=PALM_STUDY if mode == "active" else None,
                              palm=make_palm_controller("dynamic"), duration_s=duration_s)
        writes = emu.bus.writes_received
        torque = {i: emu.bus.servo(i).get("torque_enable") for i in emu.hardware.ids}
    finally:
        emu.stop()
    return path, error, writes, torque


@pytest.fixture(scope="module")
def live_session(tmp_path_factory):
    path, error, writes, torque = _run("active", tmp_path_factory.mktemp("live"))
    assert error is None
    assert writes > 0 and set(torque.values()) == {0}  # it drove the robot, then torque off
    return path


def test_live_session_predicts_the_real_taxels(live_session):
    s = read_session(live_session)
    assert s["ended"] == "complete" and s["ticks"] > 400 and s["mode"] == "live-active"
    cal = s["taxels"]
    real = (s["real_raw"] - cal["calibration_intercept"]) / cal["calibration_slope"]
    pred = (s["predicted_raw"] - cal["calibration_intercept"]) / cal["calibration_slope"]
    used = list(cal["used_channels"])
    ok = np.isfinite(real).all(axis=1)
    loaded = [c for c in used if real[ok, c].max() > 0.1]
    assert loaded, "the cylinder should load some taxels"
    # the twin (default parameters) follows the plant (its own gains and hole offset)
    r = [np.corrcoef(real[ok, c], pred[ok, c])[0, 1] for c in loaded]
    assert np.median(r) > 0.7
    # and the tick's own work stays small beside the 22 ms period
    assert np.percentile(s["tick_s"], 50) < 0.01


def test_a_replay_reproduces_the_live_predictions(live_session, tmp_path):
    out = tmp_path / "replay.h5"
    res = subprocess.run([*ETROLL, "twin", "--replay", str(live_session), "--out", str(out),
                          "--json"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["ticks"] == read_session(live_session)["ticks"]
    np.testing.assert_array_equal(read_session(out)["predicted_raw"],
                                  read_session(live_session)["predicted_raw"])


def test_passive_mode_sends_no_write_instruction(tmp_path):
    path, error, writes, torque = _run("passive", tmp_path, duration_s=2.0)
    assert error is None and writes == 0
    s = read_session(path)
    assert 80 <= s["ticks"] <= 95 and s["mode"] == "live-passive"


def test_a_fault_mid_session_leaves_a_valid_session_and_torque_off(tmp_path):
    from real.errors import HardwareFaultError

    path, error, _, torque = _run("active", tmp_path, faults="hw_error=2:5@4.0")
    assert isinstance(error, HardwareFaultError)
    assert set(torque.values()) == {0}
    s = read_session(path)
    assert s["ended"].startswith("fault: HardwareFaultError") and s["ticks"] > 60
    assert s["real_raw"].shape == s["predicted_raw"].shape == (s["ticks"], 12)


def test_bad_twin_arguments_are_one_line(tmp_path):
    for args in (["--out", str(tmp_path / "s.h5")],
                 ["--replay", "/nonexistent.h5", "--out", str(tmp_path / "s.h5")],
                 ["--replay", str(tmp_path), "--out", str(tmp_path / "s.h5")],
                 ["--port", "/dev/null", "--out", str(tmp_path / "s.h5")]):
        res = subprocess.run([*ETROLL, "twin", *args], capture_output=True, text=True,
                             timeout=60)
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not (tmp_path / "s.h5").exists()
