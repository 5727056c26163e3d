"""Twin mode's observer (twinmode/observer.py) against the plant's ground truth.

The sessions are the emulated robot stepped in lockstep (real.plant.lockstep_run): the same
physics and timing on every machine, so the bounds need no margin for a busy host. The bounds
are docs/twin.md's claims, measured over more sessions by benchmarks/twin_accuracy.py."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import h5py
import numpy as np
import pytest

from real.plant import lockstep_run
from real.plant_params import PlantParams
from twin.gripper import GripperState
from twin.taxels import unit
from twinmode.mirror import replay
from twinmode.observer import (
    ObserverParams,
    RestBaseline,
    session_problems,
    strip_gap_m,
)
from urdf.spec import DEFAULT_GRIPPER, resolve_object, rounded_prism

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1] / "benchmarks"))
from twin_accuracy import errors  # noqa: E402

ETROLL = [sys.executable, "-m", "etroll"]


@pytest.fixture(scope="module", params=["cylinder", "hexagon", "square"])
def tracked(request):
    """A Table I session of the emulator's default plant (its own friction, gains, hole offset
    and noise; the object placed by the paper's rule, seed 201: one the observer was not tuned
    on), mirrored with and without the observer: (object, record, errors with, errors
    without)."""
    obj = request.param
    rec = lockstep_run(dataclasses.replace(PlantParams(), object=obj), seed=201)
    out = replay(rec)
    with_obs = errors(out, rec["truth"], obj)
    without = errors(replay(rec, observe=False), rec["truth"], obj)
    return obj, {**rec, "twin_angle0_rad": out["angle0_rad"]}, with_obs, without


def test_the_observer_keeps_the_twins_object_on_the_real_one(tracked):
    """docs/twin.md: with the observer the twin's object is within 1 mm of the real one on
    half the ticks or more (p50), on every object, where the twin's own physics leaves it at
    least as far off as the placement the joints cannot see (up to 10 mm). (The issue's
    targets, p95 within 1 mm and 3 deg, are met on most sessions of the prisms, not on all:
    tests/test_observer_sessions.py holds the median session to them.)"""
    obj, rec, (pos, ang), (pos0, ang0) = tracked
    x0_mm = abs(rec["config"]["x0_m"]) * 1e3
    assert np.percentile(pos, 50) <= 1.0, (obj, np.percentile(pos, 50))
    assert np.percentile(pos0, 50) >= 0.9 * x0_mm
    assert np.percentile(pos0, 50) > np.percentile(pos, 50)


def test_the_calibrated_twin_follows_the_cylinder_within_the_target():
    """The loop docs/twin.md gives: calibrate on a cylinder session placed by a jig (x0 = 0;
    here a palm study) and mirrored from there without the observer, then mirror a Table I
    session placed by the paper's
    rule with the calibrated strip and the observer. The issue's targets for a plant whose
    differences the twin can represent (the default plant: gains, a hole inside its package):
    hole offset within 0.2 mm of the plant's, the twin's object within 1 mm (p95) and 3 deg of
    the plant's, and a prediction no worse than the default twin's."""
    from pathlib import Path
    from tempfile import TemporaryDirectory

    from twin_accuracy import compared, plant_params

    from twin.procedure import PALM_STUDY
    from twin.sensor import calibrate
    from twin.taxels import UNIT_SEED, StreamingSensor
    from twinmode.calibrate import fit_sensor

    jig = lockstep_run(plant_params("cylinder", "default", 400, 300), PALM_STUDY, seed=400,
                       x0_m=0.0, angle0_rad=0.0)
    fit = fit_sensor([replay(jig, observe=False, x0_m=0.0)])
    truth = plant_params("cylinder", "default", 400, 300)
    assert abs(fit.hole_offset_m - truth.hole_offset_m) <= 0.2e-3
    array = fit.array()
    cal = calibrate(array, np.random.default_rng([UNIT_SEED, 1]))
    rec = lockstep_run(plant_params("cylinder", "default", 301, 300), seed=301)
    sensor = StreamingSensor("cylinder", array, cal, None, with_drift=False,
                             rate_hz=float(rec["rate_hz"]))
    calibrated, default = replay(rec, sensor=sensor), replay(rec)
    pos, ang = errors(calibrated, rec["truth"], "cylinder")
    assert np.percentile(pos, 95) <= 1.0 and np.percentile(ang, 95) <= 3.0
    with TemporaryDirectory() as tmp:
        nrmse = [compared(out, Path(tmp) / f"{i}.h5")["nrmse"]
                 for i, out in enumerate((calibrated, default))]
    assert nrmse[0] <= nrmse[1], nrmse


def test_the_twins_prism_starts_at_the_angle_the_first_width_says(tracked):
    """Table I step 1: both fingers perpendicular, the object between them at a random angle,
    the palm closed on it. The first measured palm width is the prism's extent across the
    fingers, so the twin's prism starts at the real one's angle or its mirror image (the same
    width; the taxels tell them apart), not at 0 (which left a square 20-35 deg off for the
    first seconds, then its angle turned at the 0.1 mm a tick the squeeze allows)."""
    obj, rec, _, _ = tracked
    if obj == "cylinder":
        pytest.skip("a cylinder's angle is not measured")
    sym = 2 * math.pi / resolve_object(obj).sides
    real = rec["config"]["angle0_rad"] % sym
    start = rec["twin_angle0_rad"]
    err = min(abs(start - real), abs(start - (sym - real)))  # the angle or its mirror image
    assert math.degrees(err) <= 0.5, (obj, math.degrees(start), math.degrees(real))


@pytest.mark.parametrize("seed", [213, 214])
def test_the_twin_keeps_the_mirror_image_the_taxels_fit(seed):
    """A square held on its corners at theta and at 90 deg - theta is as wide between the
    fingers: the width says theta (0-45 deg), and the twin of the mirror image, mirrored beside
    it, is kept when its taxels fit better. Seed 213's plant holds the square at 79.6 deg (the
    mirror image of the width's 10.4), seed 214's at 4.4 deg (the width's own): the twin keeps
    the one the plant holds, and its angle is within the 3 deg target from 0.2 s to 2 s (the
    grasp, and the roll's first second)."""
    rec = lockstep_run(dataclasses.replace(PlantParams(), object="square"), seed=seed)
    real = math.degrees(rec["config"]["angle0_rad"]) % 90.0
    out = replay(rec)
    assert out["mirror_chosen"] is (real > 45.0), (real, math.degrees(out["angle0_rad"]))
    t = out["t"] - out["t"][0]
    _, ang = errors(out, rec["truth"], "square")
    window = (t >= 0.2) & (t <= 2.0)
    assert ang[window].max() <= 3.0, ang[window].max()


def test_a_squeezed_square_the_twin_tipped_back_is_turned_after_the_real_one():
    """Seed 219 (the benchmark's strip, seed 300): at 9.9 s the twin's physics tipped the
    square back onto the face it came from while the plant's rolled over its corner. The
    observer may turn a squeezed prism only by so much width a tick (ObserverParams.
    max_width_step_m); at 0.1 mm a tick (0.2 deg near a face) the twin's square was more than
    3 deg off for 225 ticks (angle p95 19 deg). The expectation is the issue's target: the
    angle within 3 deg (p95), and the object within the 1-3 mm a face landing at another tick
    leaves (docs/twin.md, "What the observer cannot separate")."""
    from twin_accuracy import plant_params

    rec = lockstep_run(plant_params("square", "default", 219, 300), seed=219)
    pos, ang = errors(replay(rec), rec["truth"], "square")
    assert np.percentile(ang, 95) <= 3.0, np.percentile(ang, 95)
    assert np.percentile(pos, 95) <= 3.0, np.percentile(pos, 95)


def test_neither_twin_is_turned_until_the_mirror_image_is_chosen(monkeypatch):
    """While the twin of the prism's mirror image runs beside the twin, each stays its own
    hypothesis: neither observer turns its twin (ObjectObserver.hold_angle), or the first
    twin, turned towards the mirror image's angle, comes to fit as well and the choice waits
    (seed 213: 11.7 deg off at 0.2 s). Once chosen, the kept twin's observer turns it again."""
    from twinmode.observer import ObjectObserver

    calls: list[tuple[bool, float]] = []
    update = ObjectObserver.update

    def recorded(self, *a, **kw):
        c = update(self, *a, **kw)
        calls.append((self.hold_angle, c.angle_rad))
        return c

    monkeypatch.setattr(ObjectObserver, "update", recorded)
    rec = lockstep_run(dataclasses.replace(PlantParams(), object="square"), seed=213)
    out = replay(rec)
    assert out["mirror_chosen"] is True
    held = [a for h, a in calls if h]
    free = [a for h, a in calls if not h]
    assert held and all(a == 0.0 for a in held)  # both twins, until the choice
    assert any(a != 0.0 for a in free)  # the kept twin's observer turns it after
    assert not calls[-1][0]


def test_the_first_width_gives_the_square_its_angle():
    """A 30 mm square turned by theta (0-45 deg) is a (cos theta + sin theta) across parallel
    fingers (a = 30 mm); the hexagon's extent runs from its 30 mm across the faces to
    30 / cos 30 deg = 34.6 mm across the corners (paper: 30 mm objects)."""
    from twin.world import PhysicsParams
    from twinmode.mirror import initial_angle_from_width

    gap = 2 * DEFAULT_GRIPPER.surface_offset_m + 2 * PhysicsParams().contact_gap_m

    def state(width: float, theta=(math.pi / 2, math.pi / 2)) -> GripperState:
        return GripperState(time_s=0.0, theta_rad=np.array(theta), theta_dot_rad_s=np.zeros(2),
                            torque_nm=np.zeros(2), palm_width_m=width, palm_width_rate_m_s=0.0)

    a = 0.030
    for deg in (0.0, 10.0, 27.5, 44.0):
        th = math.radians(deg)
        got = initial_angle_from_width("square", state(gap + a * (math.cos(th) + math.sin(th))))
        assert math.degrees(got) == pytest.approx(deg, abs=0.25)
    assert math.degrees(initial_angle_from_width("hexagon", state(gap + a / math.cos(
        math.pi / 6)))) == pytest.approx(30.0, abs=0.25)
    assert initial_angle_from_width("hexagon", state(gap + a)) == pytest.approx(0.0, abs=1e-9)
    # a rounded square is narrower across its corners: told the radius, the same width is a
    # larger angle
    r = 1.5e-3
    w45 = (1 - r / (a / 2)) * a * math.sqrt(2) + 2 * r
    assert math.degrees(initial_angle_from_width(rounded_prism("square", r), state(gap + w45))) \
        == pytest.approx(45.0, abs=0.25)
    # nothing to say: a cylinder, fingers not perpendicular, a palm not closed on the prism
    assert initial_angle_from_width("cylinder", state(gap + a)) is None
    assert initial_angle_from_width("square", state(gap + a, (math.radians(80),) * 2)) is None
    assert initial_angle_from_width("square", state(gap + 0.050)) is None


def test_a_lockstep_run_is_deterministic_and_quantised_like_the_servos():
    a = lockstep_run(PlantParams(object="hexagon"), seed=5)
    b = lockstep_run(PlantParams(object="hexagon"), seed=5)
    for key in ("t", "theta", "torque", "palm_width"):
        np.testing.assert_array_equal(a[key], b[key])
    np.testing.assert_array_equal(a["taxels"]["raw"], b["taxels"]["raw"])
    step = 2 * math.pi / 4096  # XM430 encoder
    q = (a["theta"] - math.pi / 2) / step
    np.testing.assert_allclose(q, np.round(q), atol=1e-6)
    # the placement follows the paper's rule: within 10 mm of the midpoint
    assert abs(a["config"]["x0_m"]) <= 0.010


def test_the_gap_between_perpendicular_fingers_is_the_palm_less_both_surfaces():
    w = 0.08
    st = GripperState(time_s=0.0, theta_rad=np.array([math.pi / 2, math.pi / 2]),
                      theta_dot_rad_s=np.zeros(2), torque_nm=np.zeros(2), palm_width_m=w,
                      palm_width_rate_m_s=0.0)
    assert strip_gap_m(st) == pytest.approx(w - 2 * DEFAULT_GRIPPER.surface_offset_m, abs=1e-9)
    # parallel fingers (equal angles to the palm, paper II-B) tilted by 30 deg: the gap is the
    # palm's projection on their normal, wherever along them it is measured
    tilt = GripperState(time_s=0.0, theta_rad=np.array([math.radians(60), math.radians(60)]),
                        theta_dot_rad_s=np.zeros(2), torque_nm=np.zeros(2), palm_width_m=w,
                        palm_width_rate_m_s=0.0)
    expected = w * math.sin(math.radians(60)) - 2 * DEFAULT_GRIPPER.surface_offset_m
    assert strip_gap_m(tilt, 0.01) == pytest.approx(expected, abs=1e-9)
    assert strip_gap_m(tilt, -0.02) == pytest.approx(expected, abs=1e-9)


def test_the_rest_baseline_is_the_mean_before_the_first_contact():
    b = RestBaseline(contact_pa=50.0)
    rest = np.array([100.0, 200.0])
    b.update(rest)
    b.update(rest + [2.0, -2.0])
    assert np.allclose(b.value, rest + [1.0, -1.0])
    b.update(rest + [400.0, 0.0])  # the object lands: the baseline stays
    b.update(rest + [3.0, 3.0])
    assert b.settled and np.allclose(b.value, rest + [1.0, -1.0])


def test_a_twin_object_off_the_loaded_strip_is_said_with_its_times():
    array, cal = unit()
    t = np.arange(0, 4.0, 1 / 45)
    raw = np.tile(array.baselines_pa, (len(t), 1))
    loaded = (t > 1.0)
    raw[loaded, 5] += 0.5 * cal.slope_pa_per_n[5]  # 0.5 N on taxel 5 from 1 s on
    force = np.where(loaded, 1.0, 0.0)
    assert session_problems(t, raw, force, cal, array.params.used_channels) == []
    force[(t >= 2.0) & (t < 3.0)] = 0.0  # the twin's object off the strip for 1 s
    (msg,) = session_problems(t, raw, force, cal, array.params.used_channels)
    assert "left the strip from 2.0 s to 3.0 s" in msg
    force[(t >= 2.0) & (t < 2.3)] = 1.0  # shorter than LOST_CONTACT_S: a swap, not a loss
    force[(t >= 2.3) & (t < 2.6)] = 0.0
    force[t >= 2.6] = 1.0
    assert session_problems(t, raw, force, cal, array.params.used_channels) == []


def test_a_start_far_from_the_midpoint_is_said():
    array, cal = unit()
    t = np.arange(0, 3.0, 1 / 45)
    raw = np.tile(array.baselines_pa, (len(t), 1))
    corr = np.zeros((len(t), 6))
    corr[10:30, 0] = 0.0006  # 12 mm in its first second of contact
    corr[10:, 4] = 2
    (msg,) = session_problems(t, raw, np.ones(len(t)), cal, array.params.used_channels, corr)
    assert "12.0 mm from the array midpoint" in msg
    corr[10:30, 0] = 0.0003  # 6 mm: within the procedure's 10 mm
    assert session_problems(t, raw, np.ones(len(t)), cal, array.params.used_channels,
                            corr) == []


@pytest.mark.parametrize("bad", [{"gap_sd_m": 0.0}, {"taxel_candidates": 0},
                                 {"prior_along_sd_m": math.nan}, {"lost_ticks": 0},
                                 {"taxel_sd_rel": -1.0}, {"contact_n": 0.0},
                                 {"edge_radius_m": -1e-3}, {"edge_radius_m": 0.01},
                                 {"edge_radius_m": math.nan}])
def test_observer_params_are_checked(bad):
    with pytest.raises(ValueError):
        ObserverParams(**bad)


def test_etroll_twin_replay_records_the_observer(tmp_path):
    """``etroll twin --replay`` of a lockstep run: the session holds the observer's rows; with
    ``--no-observer`` it says it was off and applied nothing."""
    from twin.procedure import PALM_STUDY
    from twinmode.session import read_session

    rec = lockstep_run(PlantParams(object="cylinder"), PALM_STUDY, seed=7)
    run = tmp_path / "run.h5"
    _write_record(rec, run)
    for flag, enabled in (([], True), (["--no-observer"], False)):
        out = tmp_path / f"s{len(flag)}.h5"
        res = subprocess.run([*ETROLL, "twin", "--replay", str(run), "--out", str(out),
                              "--json", "--no-object-check", *flag], capture_output=True,
                             text=True, timeout=180)
        assert res.returncode == 0, res.stderr
        summary = json.loads(res.stdout)
        assert summary["observer"] is enabled and summary["ended"] == "complete"
        s = read_session(out)
        assert s["observer_info"]["enabled"] == enabled
        # a cylinder in the default plant's palm study never leaves the twin's grasp
        assert np.asarray(s["observer_info"]["regrasps"]).shape == (0,)
        corr = s["observer/correction"]
        assert corr.shape == (len(rec["t"]), 6)
        moved = np.abs(corr[:, 0]).sum()
        assert (moved > 1e-3) if enabled else (moved == 0.0)
        with h5py.File(out) as f:
            assert json.loads(f["observer"].attrs["fields"])[0] == "along_m"


def _write_record(rec: dict, path) -> None:
    """A lockstep record as a roll file that ``etroll twin --replay`` reads."""
    from twin.io import OBJECT_POSE_FRAME, ROLL_FORMAT, ROLL_FORMAT_VERSION

    with h5py.File(path, "w") as f:
        f.attrs["format"] = ROLL_FORMAT
        f.attrs["version"] = ROLL_FORMAT_VERSION
        f.attrs["config"] = json.dumps(rec["config"])
        f.attrs["summary"] = json.dumps({})
        f.attrs["rate_hz"] = rec["rate_hz"]
        f.attrs["object_pose_frame"] = OBJECT_POSE_FRAME
        f.attrs["phase_names"] = rec["phase_names"]
        for k in ("t", "phase", "theta", "theta_dot", "torque", "palm_width"):
            f[k] = rec[k]
        f["palm_width_rate"] = rec["palm_width_rate"]
        f["object_pos"] = rec["truth"]["object_pos"]
        f["object_quat"] = rec["truth"]["object_quat"]
        f.create_group("taxels")["raw"] = rec["taxels"]["raw"]


@pytest.mark.parametrize("obj", ["hexagon", "square"])
def test_the_observers_candidate_loads_are_stage_0s(obj):
    """The observer puts every candidate in the strip frame with one rotation a tick; the
    second implementation is twin.taxels.boundary_from_pose, per candidate quaternion."""
    from scipy.spatial.transform import Rotation

    from twin.geometry import surface_frames
    from twin.gripper import Finger
    from twinmode.observer import ObjectObserver, _quat_mul, _rot_y

    array, calibration = unit()
    obs = ObjectObserver(obj, array, calibration)
    rng = np.random.default_rng(4)
    theta = np.array([1.62, 1.52])
    twin = GripperState(time_s=0.0, theta_rad=theta, theta_dot_rad_s=np.zeros(2),
                        torque_nm=np.zeros(2), palm_width_m=0.085, palm_width_rate_m_s=0.0)
    quat = Rotation.from_euler("y", 0.3).as_quat()
    pos = np.array([0.0, 0.025, 0.07])
    ii = rng.integers(0, len(obs.alongs), 40)
    jj = rng.integers(0, len(obs.angles), 40)
    quats_a = _quat_mul(_rot_y(obs.angles), quat[None, :])
    origin, rot = surface_frames(theta[[Finger.SENSING]], np.array([0.085]), Finger.SENSING)
    mats_a = obs._turns @ Rotation.from_quat(quat).as_matrix()
    slow = obs._candidate_loads(ii, jj, pos, quats_a, twin, 1.0, 0.02)
    fast = obs._candidate_loads(ii, jj, pos, None, twin, 1.0, 0.02, frame=(origin[0], rot[0]),
                                mats_a=mats_a)
    assert slow.max() > 0  # the candidates press on the strip
    np.testing.assert_allclose(fast, slow, rtol=1e-9, atol=1e-9 * slow.max())


def test_a_rounded_prism_is_followed_once_the_observer_knows_its_edge():
    """A plant whose hexagon has 1.5 mm rounded edges (a worn or coarsely printed prism): the
    observer that takes it for the twin's sharp prism reads the narrower corners as another
    angle and loses it; told the radius, it keeps the angle within the 3 deg target."""
    from twin_accuracy import plant_params

    p = dataclasses.replace(plant_params("hexagon", "default", 301, 300), edge_radius_m=1.5e-3)
    rec = lockstep_run(p, seed=301)
    # the control, on the session's first 600 ticks (13 s: the sharp observer has lost the
    # angle by then; the whole session costs as much again)
    n = 600
    first = {**rec, **{k: rec[k][:n] for k in ("phase", "t", "theta", "theta_dot", "torque",
                                                  "palm_width", "palm_width_rate")},
             "taxels": {"raw": rec["taxels"]["raw"][:n]},
             "truth": {k: v[:n] for k, v in rec["truth"].items()}}
    pos, ang = {}, {}
    for r, run in ((0.0, first), (1.5e-3, rec)):  # the told observer: over the whole session
        out = replay(run, observer=ObserverParams(edge_radius_m=r))
        pos[r], ang[r] = (np.percentile(x, 95) for x in errors(out, run["truth"], "hexagon"))
        assert out["edge_radius_m"] == r
    assert ang[0.0] > 3.0  # the control: the rounding matters
    assert ang[1.5e-3] <= 3.0
    assert pos[1.5e-3] < pos[0.0]


def test_a_twin_told_the_edge_radius_mirrors_the_rounded_prism():
    """Told the real prism's edge radius, the twin's object is the plant's own rounded prism
    (one function makes both): its physics, the taxels it senses and the observer's widths;
    the session keeps the object's name and says the radius, and a calibration on it
    computes the strip's loads with the rounded prism, not the sharp one."""
    from twinmode.calibrate.sessions import prepare
    from twinmode.mirror import Mirror

    r = 1.5e-3
    plant = dataclasses.replace(PlantParams(object="square"), edge_radius_m=r).prism()
    rec = lockstep_run(dataclasses.replace(PlantParams(), object="square", edge_radius_m=r),
                       seed=3)
    first = GripperState(time_s=0.0, theta_rad=np.asarray(rec["theta"][0]),
                         theta_dot_rad_s=np.zeros(2), torque_nm=np.zeros(2),
                         palm_width_m=float(rec["palm_width"][0]), palm_width_rate_m_s=0.0)
    with Mirror("square", first, observer=ObserverParams(edge_radius_m=r)) as m:
        assert m.obj == plant and m.sensor.obj == plant and m.observer.obj == plant
    with Mirror("square", first) as m:
        assert m.obj.edge_radius_m == 0.0 and m.obj.sides == 4
    n = 120
    short = {**rec, **{k: rec[k][:n] for k in ("phase", "t", "theta", "theta_dot", "torque",
                                                  "palm_width", "palm_width_rate")},
             "taxels": {"raw": rec["taxels"]["raw"][:n]}}
    out = replay(short, observer=ObserverParams(edge_radius_m=r))
    assert out["object"] == "square" and out["edge_radius_m"] == r
    array, _ = unit()
    rounded, sharp = prepare(out, array, 0), prepare({**out, "edge_radius_m": 0.0}, array, 0)
    loaded = rounded.load.max(axis=1) > 0
    assert loaded.any() and not np.allclose(rounded.load[loaded], sharp.load[loaded])


def test_etroll_twin_takes_the_objects_edge_radius(tmp_path):
    from twin.procedure import PALM_STUDY
    from twinmode.session import read_session

    rec = lockstep_run(PlantParams(object="hexagon"), PALM_STUDY, seed=7)
    run = tmp_path / "run.h5"
    _write_record(rec, run)
    out = tmp_path / "s.h5"
    bad = subprocess.run([*ETROLL, "twin", "--replay", str(run), "--out", str(out),
                          "--object-edge-mm", "9", "--no-object-check"], capture_output=True,
                         text=True, timeout=180)
    assert bad.returncode != 0 and "--object-edge-mm 9 must be 0-5 mm" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not out.exists()
    res = subprocess.run([*ETROLL, "twin", "--replay", str(run), "--out", str(out),
                          "--object-edge-mm", "1.5", "--no-object-check"],
                         capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr
    assert read_session(out)["observer_info"]["edge_radius_m"] == pytest.approx(1.5e-3)


def test_a_twin_object_that_drops_out_of_a_grasp_the_real_hand_holds_is_put_back():
    """The soft plant's square (examples/soft_plant.toml: rubber 30x softer than the twin's
    rigid surfaces, a heavier, less grippy object) rolls deep towards the finger bases; at the
    role swap after the 88 deg roll (25.3 s) the twin's rigid square dropped out of the hand
    while the plant's stayed (seed 302). The real fingers stay where the real object stops
    them, so a twin finger that swings far from its measured angle says the twin's object has
    gone: the mirror puts it back where it was just before, and the session says so. The
    expectation is the plant's: its object is between the fingers on every tick, so the twin's
    must be (between the two finger surfaces, and along the fingers' 132 mm)."""
    from twin_accuracy import observer_params, plant_params

    from twin.geometry import surface_frames
    from twin.gripper import Finger

    rec = lockstep_run(plant_params("square", "soft", 302, 300), seed=302)
    n = 1240  # 27.5 s: the swap and a second after it
    part = {**rec, **{k: rec[k][:n] for k in ("phase", "t", "theta", "theta_dot", "torque",
                                                 "palm_width", "palm_width_rate")},
            "taxels": {"raw": rec["taxels"]["raw"][:n]},
            "truth": {k: v[:n] for k, v in rec["truth"].items()}}
    out = replay(part, observer=observer_params("soft"))
    g = DEFAULT_GRIPPER

    def inside(pos: np.ndarray) -> np.ndarray:
        theta, width = np.asarray(part["theta"]), np.asarray(part["palm_width"])
        o, rot = surface_frames(theta[:, Finger.SENSING], width, Finger.SENSING)
        along = np.einsum("ki,ki->k", pos - o, rot[:, :, 2])
        normal = np.einsum("ki,ki->k", pos - o, rot[:, :, 0])
        gap = np.array([strip_gap_m(GripperState(0.0, th, np.zeros(2), np.zeros(2), w, 0.0), a)
                        for th, w, a in zip(theta, width, along, strict=True)])
        base = along + g.taxels.midpoint_along_finger_m
        return (normal > 0) & (normal < gap) & (base > 0) & (base < g.finger_length_m)

    assert inside(np.asarray(part["truth"]["object_pos"])).all()  # the plant's holds it
    held = inside(np.asarray(out["object_pos"]))
    assert held.all(), f"the twin's object out of the hand from {part['t'][~held][0]:.2f} s"
    drops = np.asarray(out["regrasps"])
    assert drops.size >= 1 and np.all((drops > 25.0) & (drops < 26.0)), drops
    (msg,) = [m for m in session_problems(out["t"], out["real_raw"],
                                          out["inputs"].strip_force_n, out["calibration"],
                                          out["used_channels"], regrasps=drops)
              if "dropped" in m]
    assert f"at {drops[0]:.1f} s" in msg
