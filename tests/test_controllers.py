"""The palm controllers against the paper's geometry (eqs. 1-5), engine-free."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.controllers import (
    FixedPalm,
    ParallelPalmController,
    ProportionalPalmController,
    angle_error,
    object_position_estimate,
    paper_angles,
    push_torque,
)
from twin.gripper import Finger, GripperState


def state(theta_sensing_deg: float, theta_rubber_deg: float, width_m: float) -> GripperState:
    th = np.radians([theta_sensing_deg, theta_rubber_deg])
    return GripperState(0.0, th, np.zeros(2), np.zeros(2), width_m)


def test_perpendicular_fingers_have_no_error_and_ratio_is_l_mid():
    s = state(90, 90, 0.0685)
    c = ParallelPalmController()
    assert angle_error(s, Finger.RUBBER) == pytest.approx(0.0)
    assert c(s, Finger.RUBBER) == pytest.approx(0.0685)
    # eq. (5) at theta_pull = 90 deg: dw/dtheta = -l_mid
    s2 = state(91, 90, 0.0685)
    expected = -0.085 * angle_error(s2, Finger.RUBBER)
    assert c.width_error(s2, Finger.RUBBER) == pytest.approx(expected)


def test_eq5_equals_sine_rule_with_estimated_position():
    """Eq. (5) is eq. (2) with l from eq. (4): check the algebra numerically."""
    s = state(60, 47, 0.095)
    th_pull, _ = paper_angles(s, Finger.RUBBER)
    dist = object_position_estimate(s, Finger.RUBBER)
    expected = -dist / math.sin(th_pull) * angle_error(s, Finger.RUBBER)
    assert ParallelPalmController().width_error(s, Finger.RUBBER) == pytest.approx(expected)


def test_lagging_pushing_finger_widens_palm():
    """Rubber finger pulled to 46 deg (leaning away); the sensing finger lags more upright.
    Widening the palm lets the pushing finger lean further, towards parallel."""
    s = state(57, 46, 0.0685)
    assert ParallelPalmController()(s, Finger.RUBBER) > 0.0685
    assert ProportionalPalmController()(s, Finger.RUBBER) > 0.0685


def test_mirror_symmetry_of_roles():
    """The picture mirrored (sensing finger pulling at 180-46 deg) asks for the same width."""
    a = state(57, 46, 0.09)
    b = state(180 - 46, 180 - 57, 0.09)
    c = ParallelPalmController()
    assert c(a, Finger.RUBBER) == pytest.approx(c(b, Finger.SENSING))


def test_estimator_puts_contact_beyond_midpoint_when_pulling_away():
    """Fig. 8: the pushing finger's contact moves by (w/2) cos(theta) from l_mid; a pulling
    finger rotated 44 deg away moves it towards the pushing finger's tip."""
    s = state(46, 46, 0.0952)
    dist = object_position_estimate(s, Finger.RUBBER)
    assert dist == pytest.approx(0.085 + 0.0952 / 2 * math.cos(math.radians(46)))


def test_push_torque_points_towards_other_finger():
    assert push_torque(Finger.SENSING, 0.1) < 0  # sensing finger at -x closes by decreasing theta
    assert push_torque(Finger.RUBBER, 0.1) > 0


def test_fixed_palm_ignores_state():
    assert FixedPalm(0.07)(state(50, 80, 0.1), Finger.RUBBER) == 0.07
