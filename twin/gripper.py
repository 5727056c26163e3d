"""The engine-free gripper interface that the procedure and controllers drive.

A :class:`Gripper` reports joint states and takes commands in the paper's terms (finger angle to
the palm, palm width) and SI units. The simulated gripper (:class:`twin.world.SimWorld`) and the
hardware gripper (``real/``) both implement it, so one procedure drives either.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Protocol, runtime_checkable

import numpy as np


class Finger(IntEnum):
    """Finger indices. The left finger carries the taxel array (paper: the sensing finger)."""

    SENSING = 0  # left, at -x
    RUBBER = 1  # right, at +x, the high-friction finger


@dataclass(frozen=True)
class GripperState:
    """One snapshot of the hand.

    ``theta_rad``: finger angles to the palm (pi/2 perpendicular), index by :class:`Finger`.
    ``theta_dot_rad_s``: their rates. ``torque_nm``: joint torques in the theta sense (positive
    increases theta). ``palm_width_m``: distance between the finger joint axes.
    """

    time_s: float
    theta_rad: np.ndarray
    theta_dot_rad_s: np.ndarray
    torque_nm: np.ndarray
    palm_width_m: float
    palm_width_rate_m_s: float = 0.0


#: What drives a finger joint (a servo's torque and operating mode): held by its gearbox with the
#: torque off, tracking a goal position, or holding a goal current (torque).
DRIVES = ("off", "position", "current")


@dataclass(frozen=True)
class DriveEvent:
    """A finger's drive changed at ``time_s`` (the gripper's clock, s): to ``drive`` (one of
    :data:`DRIVES`), with ``torque_nm`` the goal torque (theta sense) when it is ``current``
    (nan otherwise). The hardware logs one at each torque-off and torque-on of a mode switch,
    so that a mirror knows what held each joint between two state reads."""

    time_s: float
    finger: Finger
    drive: str
    torque_nm: float = float("nan")

    def __post_init__(self) -> None:
        if self.drive not in DRIVES:
            raise ValueError(f"drive must be one of {DRIVES}, got {self.drive!r}")


@runtime_checkable
class Gripper(Protocol):
    """What the procedure needs of a hand, simulated or real."""

    def state(self) -> GripperState: ...

    def command_finger_position(self, finger: Finger, theta_rad: float,
                                profile_velocity_rad_s: float) -> None:
        """Position mode: move to ``theta_rad`` at no more than the profile velocity."""

    def command_finger_torque(self, finger: Finger, torque_nm: float) -> None:
        """Current mode: hold a joint torque (theta sense), as the servo does with Goal Current."""

    def command_palm_width(self, width_m: float) -> None:
        """Position the palm (both racks move symmetrically)."""

    def advance(self, until_s: float) -> None:
        """Let time pass until ``until_s`` (simulation: step physics; hardware: wait)."""
