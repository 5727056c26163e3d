"""Why the world uses 150 solver iterations and a 2 mm contact-breaking threshold: how well the
pulling finger holds its 5.65 deg/s profile, how much the objects slip, and what a roll costs
(CPU seconds of this process), at several iteration counts and thresholds (PyBullet's default
0.02 m, and the world's 0.002 m). Target: slip <= 0.5 mm for every object
(``TARGET_MAX_SLIP_MM``); one JSON line per case, then one per setting with the CPU total
against PyBullet's default threshold at the same iterations.

    python benchmarks/solver_iterations.py [--iterations 50 100 150 200]
        [--contact-breaking 0.02 0.002] [--x0-mm 0 -6]
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from twin.procedure import TABLE_I
from twin.roll import RollConfig, run_roll
from twin.world import PhysicsParams

#: Target: largest slip of the object at either finger over a Table I roll, mm: the no-visible-
#: slip bound of tests/test_roll.py::test_cylinder_rolls_without_visible_slip, here asked of
#: every object (the iteration count is chosen as the cheapest that meets it for all three).
TARGET_MAX_SLIP_MM = 0.5


def measure(obj: str, iterations: int, breaking_m: float = 0.002, x0_m: float = 0.0) -> dict:
    cfg = RollConfig(obj, x0_m=x0_m, physics=PhysicsParams(
        solver_iterations=iterations, contact_breaking_threshold_m=breaking_m))
    t0 = time.process_time()
    r = run_roll(cfg)
    cost = time.process_time() - t0
    td = np.degrees(r.theta_dot_rad_s)
    rubber_pulls = np.isin(r.phase, [0, 1, 3])
    pull = np.abs(np.where(rubber_pulls, td[:, 1], td[:, 0]))[r.t_s > 1.5]
    slip = r.summary()["max_slip_mm"]
    return {"object": obj, "x0_mm": round(x0_m * 1e3, 1), "iterations": iterations,
            "contact_breaking_m": breaking_m, "roll_cpu_s": round(cost, 3),
            "pull_speed_p99_deg_s": round(float(np.percentile(pull, 99)), 2),
            "pull_speed_max_deg_s": round(float(pull.max()), 2),
            "profile_deg_s": round(math.degrees(TABLE_I.phases[1].speed_rad_s), 2),
            "max_slip_mm": slip, "duration_s": round(r.duration_s, 2),
            "target_max_slip_mm": TARGET_MAX_SLIP_MM,
            "target_met": bool(slip <= TARGET_MAX_SLIP_MM)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--iterations", type=int, nargs="+", default=[50, 100, 150, 200])
    ap.add_argument("--objects", nargs="+", default=["cylinder", "hexagon", "square"])
    ap.add_argument("--contact-breaking", type=float, nargs="+", default=[0.02, 0.002],
                    metavar="M", help="contact-breaking thresholds, m (PyBullet's default 0.02)")
    ap.add_argument("--x0-mm", type=float, nargs="+", default=[0.0, -6.0],
                    help="initial object positions on the array, mm from its midpoint")
    args = ap.parse_args()
    for it in args.iterations:
        cpu: dict[float, float] = {}
        for breaking in args.contact_breaking:
            rows = [measure(obj, it, breaking, x0 * 1e-3) for obj in args.objects
                    for x0 in args.x0_mm]
            for row in rows:
                print(json.dumps(row))
            cpu[breaking] = sum(r["roll_cpu_s"] for r in rows)
            line = {"iterations": it, "contact_breaking_m": breaking, "rolls": len(rows),
                    "cpu_s": round(cpu[breaking], 2),
                    "max_slip_mm": max(r["max_slip_mm"] for r in rows),
                    "target_max_slip_mm": TARGET_MAX_SLIP_MM,
                    "target_met": all(r["target_met"] for r in rows)}
            if 0.02 in cpu and breaking != 0.02:
                line["cpu_vs_pybullet_default"] = round(cpu[breaking] / cpu[0.02], 3)
            print(json.dumps(line))


if __name__ == "__main__":
    main()
