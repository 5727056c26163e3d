"""Engine-free controllers: the push-pull finger roles and the palm controllers (paper II-B).

They read a :class:`twin.gripper.GripperState` and return commands; nothing here knows whether
the hand is simulated or real.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Protocol

from twin.gripper import Finger, GripperState

#: Distance from a finger's base to its midpoint, m (paper eq. 5: "l_mid is measured to be 85mm").
L_MID_M = 0.085


def other(finger: Finger) -> Finger:
    return Finger.RUBBER if finger == Finger.SENSING else Finger.SENSING


def push_torque(pushing: Finger, magnitude_nm: float) -> float:
    """Signed joint torque (theta sense) with which ``pushing`` presses towards the other finger.

    The sensing finger sits at -x: pressing towards +x decreases its theta. The rubber finger at
    +x presses towards -x, increasing theta."""
    return -magnitude_nm if pushing == Finger.SENSING else magnitude_nm


def paper_angles(state: GripperState, pulling: Finger) -> tuple[float, float]:
    """(theta_pull, theta_push) in the convention of the paper's Figs. 7 and 8: each finger's
    angle to the palm measured from the palm direction that points from the pulling finger's
    base towards the pushing finger's. Perpendicular is pi/2 either way; a pulling finger that
    has rotated away from the pushing finger has theta_pull > pi/2, and the pushing finger's
    contact then lies beyond l_mid, at l = l_mid - (w/2) cos(theta_pull) (eq. 4,
    :func:`object_position_estimate`; the simulation confirms it within 2 mm at the end of the
    dynamic palm study, tests/test_roll.py::test_estimator_matches_simulated_contact: 0.3 mm
    off when measured)."""
    th = state.theta_rad
    pull, push = float(th[pulling]), float(th[other(pulling)])
    if pulling == Finger.RUBBER:  # right finger pulls: measure from -x
        return math.pi - pull, math.pi - push
    return pull, push


def angle_error(state: GripperState, pulling: Finger) -> float:
    """d_theta of eq. (1): the target pushing finger is parallel to the pulling one
    (theta_target = theta_pull) and the angle from the target to the pushing finger is
    -d_theta, so d_theta = theta_push - theta_pull (paper angles)."""
    th_pull, th_push = paper_angles(state, pulling)
    return th_push - th_pull


def object_position_estimate(state: GripperState, pulling: Finger, l_mid_m: float = 0.085) -> float:
    """The Object Position Estimator, eq. (4): distance along the pushing finger from its base
    to the contact, m."""
    th_pull, _ = paper_angles(state, pulling)
    return l_mid_m - 0.5 * state.palm_width_m * math.cos(th_pull)


class PalmController(Protocol):
    """Returns the palm width to command, m, given the state and which finger pulls."""

    keeps_parallel: bool  # whether the procedure may wait for the fingers to become parallel

    def __call__(self, state: GripperState, pulling: Finger) -> float: ...


@dataclass(frozen=True)
class FixedPalm:
    """A palm held at one width (the fixed-palm hand of Mohtasham et al.; paper Fig. 2)."""

    width_m: float = 0.0685  # paper Fig. 2: 68.5 mm
    keeps_parallel: ClassVar[bool] = False

    def __call__(self, state: GripperState, pulling: Finger) -> float:
        return self.width_m


@dataclass(frozen=True)
class ParallelPalmController:
    """The paper's prismatic palm controller (Fig. 6): Error Converter plus Object Position
    Estimator, combined as eq. (5),

        dw/dtheta = (w/2) cot(theta_pull) - l_mid csc(theta_pull),

    with the angle error dtheta = theta_target - theta_push = theta_pull - theta_push (eq. 1).
    Eq. (5) is computed here in closed form, not through :func:`object_position_estimate`
    (eq. 4 on its own); that it equals eq. (2) with eq. (4)'s l is checked in
    tests/test_controllers.py. The commanded width is the measured width plus ``gain`` times
    the width error."""

    l_mid_m: float = L_MID_M
    keeps_parallel: ClassVar[bool] = True
    gain: float = 1.0  # the Error Converter already gives the full width error; assumption

    def width_error(self, state: GripperState, pulling: Finger) -> float:
        th_pull, _ = paper_angles(state, pulling)
        w = state.palm_width_m
        dw_dtheta = 0.5 * w / math.tan(th_pull) - self.l_mid_m / math.sin(th_pull)  # eq. (5)
        return dw_dtheta * angle_error(state, pulling)

    def __call__(self, state: GripperState, pulling: Finger) -> float:
        return state.palm_width_m + self.gain * self.width_error(state, pulling)


#: |dw/dtheta| of eq. (5) where the palm study ends (theta_pull = 134 deg in the paper's
#: convention, w = 97.9 mm as the simulation once measured it), m/rad: 0.165. The palm study
#: now ends at w = 95.5 mm (0.164 m/rad); docs/results.md's gain sweep used 0.165.
_END_OF_ROLL_GAIN = 0.0979 / 2 * math.cos(math.radians(46)) / math.sin(math.radians(46)) \
    + L_MID_M / math.sin(math.radians(46))


@dataclass(frozen=True)
class ProportionalPalmController:
    """The plain controller the paper started from: a width correction proportional to the
    angle error, dw = -k d_theta, with one constant gain. Default gain: eq. (5)'s ratio where the
    palm study (Table I's first roll) ends, the pulling finger 44 deg past perpendicular, so it
    is right there; near perpendicular the true ratio is l_mid, about half of it, so the loop
    over-corrects there by ~2x: measured, twice eq. (5)'s palm-width jitter near perpendicular
    (93 against 40 um, docs/results.md, examples/palm_gain_sweep.py) but no oscillation. The
    oscillation the paper reports comes at a higher constant gain (0.4 m/rad:
    tests/test_roll.py::test_high_constant_gain_oscillates_where_eq5_does_not). Assumption: the
    paper gives no value for its gain."""

    gain_m_per_rad: float = _END_OF_ROLL_GAIN
    keeps_parallel: ClassVar[bool] = True

    def __call__(self, state: GripperState, pulling: Finger) -> float:
        return state.palm_width_m - self.gain_m_per_rad * angle_error(state, pulling)


PALM_CONTROLLERS = ("dynamic", "fixed", "proportional")


def make_palm_controller(kind: str, fixed_width_m: float = 0.0685) -> PalmController:
    if kind == "dynamic":
        return ParallelPalmController()
    if kind == "fixed":
        return FixedPalm(fixed_width_m)
    if kind == "proportional":
        return ProportionalPalmController()
    raise ValueError(f"unknown palm controller {kind!r}; choose from {', '.join(PALM_CONTROLLERS)}")
