"""Table I rolls and the palm study against the paper's figures and rolling kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.controllers import ParallelPalmController, ProportionalPalmController
from twin.gripper import Finger
from twin.procedure import TABLE_I
from twin.roll import RollConfig, initial_pose, run_roll

OBJECTS = ["cylinder", "hexagon", "square"]


@pytest.mark.parametrize("name", OBJECTS)
def test_table_i_duration_and_samples_match_paper(roll_of, name):
    r = roll_of(name)
    # paper III-C: 32.6-33.8 s, 1500 +- 50 samples at 45 Hz
    assert 32.6 <= r.duration_s <= 33.8
    assert 1450 <= r.samples <= 1550
    assert np.allclose(np.diff(r.t_s), 1 / 45, atol=1 / 240)
    # each sample is the physics step nearest to k / 45 s (sensor stage 4)
    nearest = np.rint(np.arange(r.samples) * 240.0 / 45.0) / 240.0
    np.testing.assert_allclose(r.t_s, nearest, atol=1e-12)


@pytest.mark.parametrize("name", OBJECTS)
def test_each_phase_lasts_its_angle_over_the_profile_speed(roll_of, name):
    """Table I's angles (44, 88 and 44 deg) at the pulling finger's profile velocity give each
    rolling step's duration; the recorded pulling finger moves at that speed, and a step ends
    within its dwell plus a short settling after the angle is covered."""
    r = roll_of(name)
    for index, phase in enumerate(TABLE_I.phases):
        sel = np.flatnonzero(r.phase == index)
        span_s = r.t_s[sel[-1]] - r.t_s[sel[0]]
        if index == 0:  # the grasp: the fingers are already perpendicular
            assert span_s < 2 * phase.hold_s + 1.0
            continue
        start = TABLE_I.phases[index - 1].target_theta_rad
        angle = abs(phase.target_theta_rad - start)
        travel_s = angle / phase.speed_rad_s
        assert travel_s <= span_s <= travel_s + phase.hold_s + 1.0, (phase.name, span_s)
        theta = r.theta_rad[sel, phase.pulling]
        moving = np.abs(r.theta_dot_rad_s[sel, phase.pulling]) > 0.5 * phase.speed_rad_s
        rate = np.median(np.abs(r.theta_dot_rad_s[sel, phase.pulling][moving]))
        assert rate == pytest.approx(phase.speed_rad_s, rel=0.05)
        assert abs(theta[-1] - phase.target_theta_rad) < math.radians(1.0)


@pytest.mark.parametrize("name", OBJECTS)
def test_object_never_leaves_the_grasp(roll_of, name):
    r = roll_of(name)
    after_grasp = r.t_s > 0.5
    strip = r.strip_contacts[..., 2].sum(axis=1) > 0
    pad = r.pad_contacts[..., 2].sum(axis=1) > 0
    held = strip & pad
    assert held[after_grasp].mean() > 0.98
    # never out of contact with both fingers for more than 0.2 s
    gap = np.diff(np.flatnonzero(held[after_grasp]))
    assert gap.max() <= 0.2 * 45
    # stays in the plane of the fingers, between the fingers' tips and bases
    assert np.abs(r.object_pos_m[:, 1]).max() < 0.002
    assert r.object_pos_m[:, 2].min() > 0.02 and r.object_pos_m[:, 2].max() < 0.132


@pytest.mark.parametrize("name", OBJECTS)
def test_penetration_stays_small(roll_of, name):
    assert -roll_of(name).min_distance_m.min() < 1e-3


def test_cylinder_rolls_without_visible_slip(roll_of):
    r = roll_of("cylinder")
    assert np.abs(r.slip_m()).max() < 0.5e-3
    # no slip: the contact's travel along the strip equals the arc of the object that touched
    s = r.summary()
    assert s["contact_span_mm"] == pytest.approx(s["contact_arc_mm"], abs=0.5)


def test_roll_sweeps_the_middle_ten_taxels(roll_of):
    """Paper III-C: the procedure rolls the object over each of the middle ten sensors."""
    from urdf.spec import DEFAULT_GRIPPER

    r = roll_of("cylinder")
    s = r.strip_contacts
    f = s[..., 2].sum(axis=1)
    along = (s[..., 0] * s[..., 2]).sum(axis=1)[f > 0] / f[f > 0]
    c = DEFAULT_GRIPPER.taxels.centers_along_strip()
    # within 1 mm of taxels 2 and 11 (the rubber spreads a load over ~5 mm FWHM), and short
    # of the end taxels' centres
    assert along.min() < c[1] + 1e-3 and along.max() > c[10] - 1e-3
    assert along.min() > c[0] and along.max() < c[11]


def test_same_config_gives_same_arrays():
    cfg = RollConfig("hexagon", x0_m=0.004, angle0_rad=0.3, seed=3)
    a, b = run_roll(cfg), run_roll(cfg)
    for name in ("theta_rad", "palm_width_m", "object_pos_m", "strip_contacts"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_initial_pose_is_seeded_and_in_paper_range():
    poses = [initial_pose("hexagon", s) for s in range(200)]
    x = np.array([p[0] for p in poses])
    a = np.array([p[1] for p in poses])
    assert np.abs(x).max() <= 0.010 and x.std() > 0.004
    assert a.min() >= 0 and a.max() < 2 * math.pi / 6
    assert initial_pose("hexagon", 7) == initial_pose("hexagon", 7)


def test_palm_study_dynamic_beats_fixed(roll_of):
    fixed = roll_of("cylinder", "fixed", True).summary()
    dyn = roll_of("cylinder", "dynamic", True).summary()
    # paper Fig. 2: +62.9 % arc; require a clear gain of the same kind
    assert dyn["contact_arc_mm"] > 1.4 * fixed["contact_arc_mm"]
    # rolling without slip between parallel fingers (docs/sources.md):
    # W0 tan(theta) / (2 R) - theta for W0 = 68.5 mm, theta = 44 deg
    predicted = math.degrees(0.0685 * math.tan(math.radians(44)) / 0.030 - math.radians(44))
    assert dyn["rotation_deg"] == pytest.approx(predicted, rel=0.05)


def test_estimator_matches_simulated_contact(roll_of):
    """Eq. (4) against the simulated contact at the end of the dynamic palm study."""
    from twin.controllers import object_position_estimate
    from twin.gripper import GripperState

    r = roll_of("cylinder", "dynamic", True)
    k = r.samples - 1
    st = GripperState(r.t_s[k], r.theta_rad[k], r.theta_dot_rad_s[k], r.torque_nm[k],
                      float(r.palm_width_m[k]))
    s = r.strip_contacts[k]
    along = float((s[:, 0] * s[:, 2]).sum() / s[:, 2].sum())
    assert object_position_estimate(st, Finger.RUBBER) == pytest.approx(0.085 + along, abs=2e-3)


def _roughness(r) -> float:
    return float(np.sqrt(np.mean(np.diff(r.palm_width_m, 2) ** 2)))


def test_high_constant_gain_oscillates_where_eq5_does_not():
    """Paper II-B: a plain proportional palm controller oscillates; eq. (5) does not."""
    cfg = RollConfig("cylinder")
    smooth = run_roll(cfg, TABLE_I, palm=ParallelPalmController())
    shaky = run_roll(cfg, TABLE_I, palm=ProportionalPalmController(0.4))
    assert _roughness(shaky) > 10 * _roughness(smooth)


def test_palm_study_explanation_is_computed_from_the_run():
    from twin.studies import no_slip_rotation_deg, palm_study

    # the no-slip figure quoted for the paper's set-up: W0 = 68.5 mm, R = 15 mm, 44 deg
    assert no_slip_rotation_deg(0.0685, 0.015, 44.0) == pytest.approx(82.3, abs=0.05)
    res = palm_study()
    # docs/physics.md: the dynamic palm's rotation within 0.4 deg of the no-slip prediction
    assert res["dynamic"]["rotation_deg"] == pytest.approx(res["no_slip_rotation_deg"], abs=0.4)
    text = res["explanation"]
    assert f"{res['no_slip_rotation_deg']:.1f} deg" in text
    assert f"{res['fixed']['rotation_deg']:.1f} deg" in text
    assert "notes/" not in text
