"""Why the world uses 150 solver iterations: how well the pulling finger holds its 5.65 deg/s
profile, how much the objects slip, and what a roll costs, at several iteration counts.
Target: slip <= 0.5 mm for every object (``TARGET_MAX_SLIP_MM``), one JSON line per case.

    python benchmarks/solver_iterations.py [--iterations 50 100 150 200]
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


def measure(obj: str, iterations: int) -> dict:
    cfg = RollConfig(obj, physics=PhysicsParams(solver_iterations=iterations))
    t0 = time.perf_counter()
    r = run_roll(cfg)
    cost = time.perf_counter() - t0
    td = np.degrees(r.theta_dot_rad_s)
    rubber_pulls = np.isin(r.phase, [0, 1, 3])
    pull = np.abs(np.where(rubber_pulls, td[:, 1], td[:, 0]))[r.t_s > 1.5]
    slip = r.summary()["max_slip_mm"]
    return {"object": obj, "iterations": iterations, "roll_s": round(cost, 3),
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
    args = ap.parse_args()
    for it in args.iterations:
        for obj in args.objects:
            print(json.dumps(measure(obj, it)))


if __name__ == "__main__":
    main()
