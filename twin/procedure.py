"""The predefined rolling procedure of the paper's Table I, as data, and the engine-free loop
that runs it on any :class:`twin.gripper.Gripper`.

Step 1: both fingers perpendicular, object between taxels 6 and 7, sensing finger pushing.
Step 2: the pulling (rubber) finger rotates clockwise by 44 deg.
Step 3: roles swap; the new pulling (sensing) finger rotates counter-clockwise by 88 deg.
Step 4: roles swap again; the pulling (rubber) finger rotates back to perpendicular.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from twin.controllers import PalmController, other, push_torque
from twin.gripper import Finger, Gripper, GripperState
from urdf.spec import DEFAULT_GRIPPER

#: Recording and control rate, Hz: the taxels' sampling rate (paper III-C, urdf.spec).
SAMPLE_RATE_HZ = DEFAULT_GRIPPER.taxels.sample_rate_hz


@dataclass(frozen=True)
class Phase:
    """One step of the procedure: ``pulling`` moves in position mode to ``target_theta_rad`` at
    ``speed_rad_s``; the other finger pushes in current mode. The phase ends ``hold_s`` after the
    pulling finger is within tolerance of its target (and, with ``wait_parallel``, after the
    fingers are parallel within tolerance too)."""

    name: str
    pulling: Finger
    target_theta_rad: float
    speed_rad_s: float
    hold_s: float = 0.0
    wait_parallel: bool = True


@dataclass(frozen=True)
class Procedure:
    phases: tuple[Phase, ...]
    push_torque_nm: float = 0.10  # assumption: ~56 mA Goal Current; docs/sources.md prototype
    rate_hz: float = SAMPLE_RATE_HZ
    target_tolerance_rad: float = math.radians(0.5)  # assumption
    parallel_tolerance_rad: float = math.radians(1.0)  # assumption
    timeout_s: float = 30.0  # per phase beyond its nominal duration

    def nominal_duration_s(self, start_theta_rad: float = math.pi / 2) -> float:
        th = {Finger.SENSING: start_theta_rad, Finger.RUBBER: start_theta_rad}
        total = 0.0
        for ph in self.phases:
            total += abs(ph.target_theta_rad - th[ph.pulling]) / ph.speed_rad_s + ph.hold_s
            th = {Finger.SENSING: ph.target_theta_rad, Finger.RUBBER: ph.target_theta_rad}
        return total


_DEG = math.pi / 180.0
#: Pulling speed, rad/s. Assumption: the paper gives the duration (32.6-33.8 s, III-C), not the
#: speed; 5.65 deg/s makes the 176 deg of Table I plus the dwell phases last about 33.4 s.
ROLL_SPEED_RAD_S = 5.65 * _DEG
GRASP_S = 1.0  # step 1: the pushing finger closes and settles, assumption
SWAP_HOLD_S = 0.5  # dwell at each role swap, assumption

TABLE_I = Procedure(phases=(
    Phase("grasp", Finger.RUBBER, 90 * _DEG, ROLL_SPEED_RAD_S, hold_s=GRASP_S, wait_parallel=False),
    Phase("roll_cw_44", Finger.RUBBER, (90 - 44) * _DEG, ROLL_SPEED_RAD_S, hold_s=SWAP_HOLD_S),
    Phase("roll_ccw_88", Finger.SENSING, (90 + 44) * _DEG, ROLL_SPEED_RAD_S, hold_s=SWAP_HOLD_S),
    Phase("roll_cw_back", Finger.RUBBER, 90 * _DEG, ROLL_SPEED_RAD_S, hold_s=SWAP_HOLD_S),
))

#: The palm study of paper Fig. 2: the right finger from perpendicular to 44 deg, once.
PALM_STUDY = Procedure(phases=TABLE_I.phases[:2])


#: Paper III-C: objects placed "randomly within a range of 20 millimeters centered at the sensor
#: array's midpoint, and at a random angle".
INITIAL_RANGE_M = 0.020


def draw_initial_pose(obj, rng, range_m: float = INITIAL_RANGE_M, random_angle: bool = True
                      ) -> tuple[float, float]:
    """Table I step 1 as the paper varied it (III-C): (x0_m, angle0_rad) for a
    :class:`urdf.spec.PrismSpec`, x0 uniform in +-range/2 about the array midpoint, the angle
    uniform over the prism's symmetry period. Always two draws from ``rng``, so the draws after
    them do not depend on ``random_angle``."""
    period = 2 * math.pi if obj.is_cylinder else 2 * math.pi / obj.sides
    x_u, angle_u = rng.random(), rng.random()
    return float((x_u - 0.5) * range_m), float(angle_u * period) if random_angle else 0.0


class ProcedureError(RuntimeError):
    """The procedure could not finish (a phase timed out: the object jammed or was lost)."""


SampleHook = Callable[[int, GripperState, int], None]


def run_procedure(gripper: Gripper, procedure: Procedure, palm: PalmController,
                  on_sample: SampleHook | None = None, start_time_s: float = 0.0) -> int:
    """Run ``procedure`` at ``procedure.rate_hz``; call ``on_sample(k, state, phase_index)`` at
    every tick before the commands of that tick. Returns the number of samples taken.

    One tick: read the state, record it, command the palm and both fingers, let time pass."""
    k = 0
    dt = 1.0 / procedure.rate_hz
    tol, par_tol = procedure.target_tolerance_rad, procedure.parallel_tolerance_rad
    for index, phase in enumerate(procedure.phases):
        pulling, pushing = phase.pulling, other(phase.pulling)
        gripper.command_finger_position(pulling, phase.target_theta_rad, phase.speed_rad_s)
        gripper.command_finger_torque(pushing, push_torque(pushing, procedure.push_torque_nm))
        phase_start = k * dt
        deadline = procedure.timeout_s + math.pi / phase.speed_rad_s
        wait_parallel = phase.wait_parallel and palm.keeps_parallel
        done_at: float | None = None
        while True:
            t = k * dt
            state = gripper.state()
            if on_sample is not None:
                on_sample(k, state, index)
            gripper.command_palm_width(palm(state, pulling))
            th = state.theta_rad
            reached = abs(th[pulling] - phase.target_theta_rad) <= tol
            if wait_parallel:
                reached = reached and abs(th[pulling] - th[pushing]) <= par_tol
            if reached and done_at is None:
                done_at = t
            k += 1
            gripper.advance(start_time_s + k * dt)
            if done_at is not None and t - done_at >= phase.hold_s - 1e-9:
                break
            if t - phase_start > deadline:
                raise ProcedureError(f"phase {phase.name!r} did not finish within "
                                     f"{deadline:.0f} s (object jammed or lost)")
    return k
