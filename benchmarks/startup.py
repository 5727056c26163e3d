"""Whole-process cost of ``etroll roll --object cylinder --json`` against a minimal PyBullet
script doing the same physics, process against process (wall time of each subprocess, median
of ``--repeat`` runs, the two interleaved so that load on the machine hits both alike).

The minimal script imports nothing but pybullet: it loads ``urdf/etroll.urdf`` (fixed base,
``URDF_USE_INERTIA_FROM_FILE``) and the object's URDF (``URDF_USE_INERTIA_FROM_FILE |
URDF_USE_IMPLICIT_CYLINDER``) at the pose the roll starts from, sets the solver as
``twin.world`` does (240 Hz, 150 iterations: ``PhysicsParams``), holds the object as the roll
does at its start (palm at the start width, sensing finger perpendicular, pushing finger pressing
with the procedure's torque, so its contacts load the solver like the roll's) and steps the
roll's own simulated duration (read from the roll's JSON). It reports its own stepping time,
and this benchmark reports the roll's stepping (timed inside one roll, as
``benchmarks/roll_overhead.py``), so the two physics loads can be compared.

Also measured, to show where the roll process's extra time goes: the in-process imports the roll
needs (numpy + pybullet; the project's modules; the scipy modules it loads when it senses).

    python benchmarks/startup.py [--object cylinder] [--seed 0] [--repeat 5]

Target (issue "A lean start"): the roll process costs at most 1.5x the minimal script.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import time

import twin.roll
import urdf
from twin.procedure import TABLE_I
from twin.roll import RollConfig, initial_pose, run_roll
from twin.world import PhysicsParams, SimWorld
from urdf.spec import DEFAULT_GRIPPER

#: Target: roll process wall time / minimal script wall time (issue "A lean start").
TARGET_RATIO = 1.5

# Only pybullet: the cheapest process that does the roll's physics. argv[1] is a JSON dict.
_MINIMAL = """
import json, sys, time
import pybullet as pb
a = json.loads(sys.argv[1])
c = pb.connect(pb.DIRECT)
pb.setPhysicsEngineParameter(fixedTimeStep=1.0 / a["hz"], numSolverIterations=a["iterations"],
                             numSubSteps=0, deterministicOverlappingPairs=1, physicsClientId=c)
pb.setGravity(0, 0, -a["g"], physicsClientId=c)
hand = pb.loadURDF(a["hand"], useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE,
                   physicsClientId=c)
j = {pb.getJointInfo(hand, i, physicsClientId=c)[1].decode(): i
     for i in range(pb.getNumJoints(hand, physicsClientId=c))}
for name in ("palm_left", "palm_right"):
    pb.resetJointState(hand, j[name], a["half_width"], physicsClientId=c)
    pb.setJointMotorControl2(hand, j[name], pb.POSITION_CONTROL, targetPosition=a["half_width"],
                             force=a["palm_force"], physicsClientId=c)
# Table I's first phase: the rubber finger (right) holds perpendicular, the sensing finger
# (left) presses towards +x with the procedure's torque (current mode, as twin.world emulates it)
pb.setJointMotorControl2(hand, j["right_finger_joint"], pb.POSITION_CONTROL, targetPosition=0.0,
                         force=a["stall_torque"], physicsClientId=c)
pb.setJointMotorControl2(hand, j["left_finger_joint"], pb.VELOCITY_CONTROL,
                         targetVelocity=a["speed"], force=a["push_torque"], physicsClientId=c)
body = pb.loadURDF(a["object"], basePosition=a["pos"], baseOrientation=a["quat"],
                   flags=pb.URDF_USE_INERTIA_FROM_FILE | pb.URDF_USE_IMPLICIT_CYLINDER,
                   physicsClientId=c)
t0 = time.perf_counter()
for _ in range(a["steps"]):
    pb.stepSimulation(physicsClientId=c)
t1 = time.perf_counter()
print(json.dumps({"stepping_s": t1 - t0,
                  "contacts_at_end": len(pb.getContactPoints(body, physicsClientId=c)),
                  "object_z_m": pb.getBasePositionAndOrientation(body, physicsClientId=c)[0][2]}))
"""

# The imports of an `etroll roll --json` process, in the order it meets them, timed in-process.
_IMPORTS = """
import json, time
t0 = time.perf_counter()
import numpy, pybullet
t1 = time.perf_counter()
import etroll.cli, twin.commands, twin.roll, twin.taxels
t2 = time.perf_counter()
import scipy.integrate, scipy.signal, scipy.ndimage, scipy.spatial.transform
t3 = time.perf_counter()
print(json.dumps({"numpy_pybullet_s": t1 - t0, "project_s": t2 - t1,
                  "scipy_at_run_time_s": t3 - t2}))
"""


def wall(cmd: list[str]) -> tuple[float, str]:
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0, res.stdout


def roll_stepping_s(cfg: RollConfig) -> tuple[float, float]:
    """(run_roll s, its stepSimulation s) of one warm roll in this process."""
    spent = [0.0]

    class TimedWorld(SimWorld):
        def advance(self, until_s: float) -> None:
            t0 = time.perf_counter()
            super().advance(until_s)
            spent[0] += time.perf_counter() - t0

    original = twin.roll.SimWorld
    twin.roll.SimWorld = TimedWorld  # the roll builds its world through this name
    try:
        run_roll(cfg)  # warm-up (client, caches)
        spent[0] = 0.0
        t0 = time.perf_counter()
        run_roll(cfg)
        return time.perf_counter() - t0, spent[0]
    finally:
        twin.roll.SimWorld = original


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--object", default="cylinder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    roll_cmd = [sys.executable, "-m", "etroll", "roll", "--object", args.object,
                "--seed", str(args.seed), "--json"]
    _, out = wall(roll_cmd)  # warm-up (file cache); its JSON gives the roll's duration
    duration_s = json.loads(out)["duration_s"]
    physics = PhysicsParams()
    x0, a0 = initial_pose(args.object, args.seed)
    cfg = RollConfig(args.object, x0_m=x0, angle0_rad=a0, seed=args.seed)
    with SimWorld(args.object, x0_m=x0, angle0_rad=a0) as w:  # the roll's start, as built
        half_width = w.state().palm_width_m / 2
        pos, quat = w.object_pose()
    g = DEFAULT_GRIPPER
    steps = int(round(duration_s * physics.physics_hz))
    spec = {"hand": str(urdf.path("etroll.urdf")),
            "object": str(urdf.object_urdf_path(cfg.prism)),
            "hz": physics.physics_hz, "iterations": physics.solver_iterations,
            "g": physics.gravity_m_s2, "steps": steps, "half_width": half_width,
            "pos": [float(v) for v in pos], "quat": [float(v) for v in quat],
            "palm_force": g.palm_force_limit_n, "stall_torque": g.servo.stall_torque_nm,
            "speed": g.servo.no_load_speed_rad_s, "push_torque": TABLE_I.push_torque_nm}
    minimal_cmd = [sys.executable, "-c", _MINIMAL, json.dumps(spec)]
    wall(minimal_cmd)  # warm-up
    rolls, minimals, stepping, ratios = [], [], [], []
    for _ in range(args.repeat):
        t_roll, _ = wall(roll_cmd)
        t_min, out = wall(minimal_cmd)
        rolls.append(t_roll)
        minimals.append(t_min)
        ratios.append(t_roll / t_min)
        stepping.append(json.loads(out)["stepping_s"])
    minimal_end = json.loads(out)
    imports = [json.loads(wall([sys.executable, "-c", _IMPORTS])[1])
               for _ in range(max(1, min(args.repeat, 3)))]
    t_python = statistics.median(wall([sys.executable, "-c", "pass"])[0]
                                 for _ in range(max(1, min(args.repeat, 3))))
    run_roll_s, roll_step_s = roll_stepping_s(cfg)
    ratio = statistics.median(rolls) / statistics.median(minimals)
    print(json.dumps({
        "object": args.object, "seed": args.seed, "repeat": args.repeat,
        "simulated_s": duration_s, "physics_steps": steps,
        "roll_process_s": round(statistics.median(rolls), 3),
        "minimal_process_s": round(statistics.median(minimals), 3),
        "ratio": round(ratio, 3),
        "ratio_median_of_pairs": round(statistics.median(ratios), 3),
        "target_ratio": TARGET_RATIO, "target_met": bool(ratio <= TARGET_RATIO),
        # the same ratio had the minimal script's stepping cost what the roll's own does
        "ratio_same_stepping": round(statistics.median(rolls) / (
            statistics.median(minimals) - statistics.median(stepping) + roll_step_s), 3),
        "minimal_stepping_s": round(statistics.median(stepping), 3),
        "minimal_contacts_at_end": minimal_end["contacts_at_end"],
        "roll_stepping_s": round(roll_step_s, 3), "run_roll_in_process_s": round(run_roll_s, 3),
        "python_start_s": round(t_python, 3),
        **{f"import_{k}": round(statistics.median(d[k] for d in imports), 3)
           for k in imports[0]},
        "command": " ".join(["python", "-m", "etroll", *roll_cmd[3:]]),
    }))
    assert math.isfinite(ratio)


if __name__ == "__main__":
    main()
