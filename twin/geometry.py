"""Engine-free kinematics of the hand: where each finger surface frame is, from the finger
angles and the palm width (the same geometry the URDF is generated from)."""

from __future__ import annotations

import numpy as np

from twin.gripper import Finger
from urdf.spec import DEFAULT_GRIPPER, GripperSpec


def surface_frames(theta_rad: np.ndarray, palm_width_m: np.ndarray, finger: Finger,
                   spec: GripperSpec = DEFAULT_GRIPPER) -> tuple[np.ndarray, np.ndarray]:
    """Origins (T, 3) and rotations (T, 3, 3) of a finger's surface frame in the base frame.

    Columns of each rotation: x = surface normal into the gap for the sensing finger (out of the
    gap for the rubber finger, as in the URDF), y = across (+y), z = along (base to tip)."""
    theta = np.asarray(theta_rad, dtype=float)
    w = np.asarray(palm_width_m, dtype=float)
    q = np.pi / 2 - theta  # URDF joint angle, rotation about +y
    c, s = np.cos(q), np.sin(q)
    sign = -1.0 if finger == Finger.SENSING else 1.0
    rot = np.zeros((theta.size, 3, 3))
    rot[:, 0, 0], rot[:, 0, 2] = c, s
    rot[:, 1, 1] = 1.0
    rot[:, 2, 0], rot[:, 2, 2] = -s, c
    local = np.array([-sign * spec.surface_offset_m, 0.0, spec.taxels.midpoint_along_finger_m])
    joint = np.zeros((theta.size, 3))
    joint[:, 0] = sign * w / 2
    joint[:, 2] = spec.palm_height_m
    return joint + rot @ local, rot
