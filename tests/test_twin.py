"""Twin mode end to end against the emulated E-TRoll: a live session, its replay, passive
listening that writes nothing to the bus, and faults that leave a valid session."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from real.hardware import HardwareConfig
from real.plant import EmulatedETroll
from real.plant_params import PlantParams
from twin.gripper import Finger
from twin.taxels import unit
from twinmode.session import SessionWriter, read_session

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
    from twin.controllers import make_palm_controller
    from twin.procedure import PALM_STUDY
    from twinmode.live import run_twin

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
    # every tick's own compute time is recorded; how small it stays beside the period is a
    # benchmark's figure (python benchmarks/twin_loop.py: the twin's compute per tick, with
    # its target), not this test's: here the in-process plant shares the interpreter
    assert np.isfinite(s["tick_s"]).all() and (s["tick_s"] > 0).all()


def test_a_replay_reproduces_the_live_predictions(live_session, tmp_path):
    out = tmp_path / "replay.h5"
    res = subprocess.run([*ETROLL, "twin", "--replay", str(live_session), "--out", str(out),
                          "--json", "--no-object-check"], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["ticks"] == read_session(live_session)["ticks"]
    np.testing.assert_array_equal(read_session(out)["predicted_raw"],
                                  read_session(live_session)["predicted_raw"])
    # the live twin kept the hardware's drive log (the grasp's switch into current mode) and
    # the replay mirrored it and kept it too
    live_events = read_session(live_session)["drive_events"]
    assert [e.drive for e in live_events].count("current") == 1
    assert [repr(e) for e in read_session(out)["drive_events"]] == [repr(e) for e in
                                                                   live_events]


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


# ------------------------------------------------------------------------------ drive log
SWAP_RUN = Path(__file__).resolve().parent / "data" / "swap_run.h5"


def _worst_in_plane_mm(record: dict, device_s, t_truth, p_truth) -> float:
    """The largest distance in the hand's plane (x, z) between the replayed mirror's object
    and the plant's own, at each tick's taxel sample (the plant's clock), mm. The observer is
    off: these tests measure what the drive log does for the twin's own physics."""
    from twinmode.mirror import replay

    ok = np.isfinite(device_s)
    at = np.clip(np.searchsorted(t_truth, device_s[ok] - 1e-7), 0, len(t_truth) - 1)
    pos = replay(record, observe=False)["object_pos"][ok]
    return float(np.abs(pos - p_truth[at])[:, [0, 2]].max() * 1e3)


def test_the_mirror_keeps_the_squeeze_through_a_role_swap():
    """A recorded run with a role swap (tests/data/record_swap_run.py made it on the emulated
    plant, with the twin's friction and pose, and kept the plant's ground truth). A swap turns
    each finger's torque off for ~15 ms while its mode changes; with the run's drive log the
    mirror holds those joints as the gearbox does and its object stays within 0.7 mm of the
    plant's (docs/twin_mode.md: 0.63 mm; the replay is deterministic, the margin is the physics
    engine's floating point across machines).
    Without the log (the old mirror: the pushing finger's measured current, read just after
    the switch, applied over the whole interval) the squeeze goes and the object slides
    ~10 mm."""
    from twin.io import read_roll_file

    record = read_roll_file(SWAP_RUN)
    with h5py.File(SWAP_RUN) as f:
        device_s = f["hw/taxel_device_s"][()]
        t_truth, p_truth = f["plant_truth/t"][()], f["plant_truth/object_pos"][()]
    assert [e.drive for e in record["drive_events"]].count("off") == 3  # grasp + the swap's 2
    with_log = _worst_in_plane_mm(record, device_s, t_truth, p_truth)
    without = _worst_in_plane_mm({k: v for k, v in record.items() if k != "drive_events"},
                                 device_s, t_truth, p_truth)
    assert with_log < 0.7, with_log
    assert without > 5.0, without


def test_a_live_swap_run_logs_its_drives_as_the_recorded_one_does(tmp_path):
    """The same roll live on the in-process emulator: the hardware path logs each torque-off of
    the swap (two on the sensing finger: the grasp and the swap; one on the rubber finger), in
    the run file, as the recorded run has them. How closely the mirror follows the plant with
    that log is the recorded run's test above (deterministic): the in-process plant shares this
    interpreter and lags real time under load (3.4 mm against a 3 mm bound on a busy 2-core
    machine), which a real robot does not, so a live run cannot measure it."""
    import importlib.util

    from real.record import run_hardware, save_hardware_record
    from twin.controllers import make_palm_controller
    from twin.io import read_roll_file

    spec = importlib.util.spec_from_file_location("record_swap_run",
                                                  SWAP_RUN.parent / "record_swap_run.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    plant = PlantParams(strip_friction=1.2, rubber_friction=1.5, x0_m=0.0)
    with EmulatedETroll(plant, HardwareConfig(), seed=3) as emu:
        rec, error = run_hardware(emu.host_config(), emu.taxel_port, "cylinder",
                                  mod.swap_procedure(), make_palm_controller("dynamic"),
                                  procedure_name="swap")
    assert error is None, error
    path = save_hardware_record(rec, tmp_path / "run.h5", {})
    record = read_roll_file(path)
    kinds = [(e.finger, e.drive) for e in record["drive_events"]]
    recorded = [(e.finger, e.drive) for e in read_roll_file(SWAP_RUN)["drive_events"]]
    assert kinds.count((Finger.SENSING, "off")) == 2 and kinds.count((Finger.RUBBER, "off")) == 1
    assert sorted(kinds) == sorted(recorded)
    # every off is followed by an on of the same finger (the swap ends powered)
    for finger in (Finger.SENSING, Finger.RUBBER):
        drives = [d for f, d in kinds if f == finger]
        assert drives[-1] != "off"


def test_twin_params_set_the_strip_and_the_mirrors_friction(tmp_path):
    """``etroll twin --replay RUN --params P``: the prediction uses the fitted strip (equal to
    the fit's own prediction on the same replay) and the mirror's physics the file's [contact]
    frictions, which the session records."""
    from twin.io import read_roll_file
    from twin.world import PhysicsParams
    from twinmode.calibrate import fit_sensor
    from twinmode.mirror import replay

    record = read_roll_file(SWAP_RUN)
    fit = fit_sensor([replay(record)])
    params = fit.save_params(tmp_path / "p.toml")
    with params.open("a") as f:
        f.write("\n[contact]\nstrip_friction = 0.8\nrubber_friction = 1.0\n")
    out = tmp_path / "s.h5"
    res = subprocess.run([*ETROLL, "twin", "--replay", str(SWAP_RUN), "--params", str(params),
                          "--out", str(out), "--json", "--no-object-check"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    s = read_session(out)
    physics = s["config"]["physics"]
    assert physics["strip_friction"] == 0.8 and physics["rubber_friction"] == 1.0
    # the same mirror: the file's frictions, and the fitted strip (whose predictions the
    # observer compares with the real readings)
    from twin.params import apply_params_to_unit
    from twin.taxels import StreamingSensor

    sensor = StreamingSensor("cylinder", *apply_params_to_unit(params), None, with_drift=False,
                             rate_hz=float(record["rate_hz"]))
    mirrored = replay(record, params=PhysicsParams(strip_friction=0.8, rubber_friction=1.0),
                      sensor=sensor)
    np.testing.assert_allclose(s["sensor_inputs/object_pos"], mirrored["object_pos"])
    mirrored["name"] = "again"
    np.testing.assert_allclose(s["predicted_raw"], fit.predict(mirrored), rtol=0, atol=1.0)


def test_the_first_tick_places_the_object_only_with_the_strips_own_baselines():
    """A strip at rest whose baselines sit 120 Pa above the unit's (a barometer reads absolute
    pressure: off by hundreds of Pa per chip and with the weather) is no contact: x0 stays at
    the midpoint. With the strip's baselines known (a params file), a taxel 400 Pa above its
    own baseline at the first tick places the object at that taxel."""
    from twinmode.mirror import estimate_initial_x0

    array, _ = unit()
    at_rest = array.baselines_pa + 120.0
    assert estimate_initial_x0(at_rest, array) == 0.0
    assert estimate_initial_x0(at_rest, array, baselines_known=True) != 0.0  # the old rule
    pressed = array.baselines_pa.copy()
    pressed[3] += 400.0
    assert estimate_initial_x0(pressed, array, baselines_known=True) == array.centers_m[3]
    assert estimate_initial_x0(pressed, array) == 0.0
