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


def mirrored_angles(state: GripperState, pulling: Finger) -> tuple[float, float]:
    """(theta_pull, theta_push) in the frame of the paper's Fig. 7, where the pulling finger is
    the right one. When the left (sensing) finger pulls, the picture is mirrored: pi - theta."""
    th = state.theta_rad
    pull, push = th[pulling], th[other(pulling)]
    if pulling == Finger.SENSING:
        return math.pi - pull, math.pi - push
    return float(pull), float(push)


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
    The commanded width is the measured width plus ``gain`` times the width error."""

    l_mid_m: float = L_MID_M
    keeps_parallel: ClassVar[bool] = True
    gain: float = 1.0  # the Error Converter already gives the full width error; assumption

    def width_error(self, state: GripperState, pulling: Finger) -> float:
        th_pull, th_push = mirrored_angles(state, pulling)
        w = state.palm_width_m
        dw_dtheta = 0.5 * w / math.tan(th_pull) - self.l_mid_m / math.sin(th_pull)  # eq. (5)
        return dw_dtheta * (th_pull - th_push)

    def __call__(self, state: GripperState, pulling: Finger) -> float:
        return state.palm_width_m + self.gain * self.width_error(state, pulling)


@dataclass(frozen=True)
class ProportionalPalmController:
    """The plain controller the paper started from: a width correction proportional to the
    angle error, dw = -k (theta_pull - theta_push), with one constant gain. Near perpendicular
    the true ratio dw/dtheta differs from the gain's (eq. 2 with the object's position), which the
    paper reports as oscillation. Default gain: l_mid / sin(46 deg) x 2, i.e. tuned to correct the
    error quickly at the end of the first roll (assumption; the paper gives no value)."""

    gain_m_per_rad: float = 2.0 * L_MID_M / math.sin(math.radians(46.0))
    keeps_parallel: ClassVar[bool] = True

    def __call__(self, state: GripperState, pulling: Finger) -> float:
        th_pull, th_push = mirrored_angles(state, pulling)
        return state.palm_width_m - self.gain_m_per_rad * (th_pull - th_push)


PALM_CONTROLLERS = ("dynamic", "fixed", "proportional")


def make_palm_controller(kind: str, fixed_width_m: float = 0.0685) -> PalmController:
    if kind == "dynamic":
        return ParallelPalmController()
    if kind == "fixed":
        return FixedPalm(fixed_width_m)
    if kind == "proportional":
        return ProportionalPalmController()
    raise ValueError(f"unknown palm controller {kind!r}; choose from {', '.join(PALM_CONTROLLERS)}")
