"""Cost of a whole Table I roll (set-up, control, recording, post-processing) against the bare
``stepSimulation`` calls of that same roll, measured side by side in one run.

The stepping is timed inside the roll itself (the world's ``advance`` wrapped in a timer), so
the baseline is the same scene doing exactly the same motion. Target (issue 2): ratio <= 1.2.

    python benchmarks/roll_overhead.py [--object cylinder] [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import twin.roll
from twin.roll import RollConfig, run_roll
from twin.world import SimWorld

#: Target: whole roll / its bare stepSimulation calls, dimensionless (issue 2).
TARGET_RATIO = 1.2


class TimedWorld(SimWorld):
    stepping_s = 0.0

    def advance(self, until_s: float) -> None:
        t0 = time.perf_counter()
        super().advance(until_s)
        TimedWorld.stepping_s += time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--object", default="cylinder")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    twin.roll.SimWorld = TimedWorld  # the roll builds its world through this name
    cfg = RollConfig(args.object)
    run_roll(cfg)  # warm-up
    ratios, totals, bare = [], [], []
    for _ in range(args.repeat):
        TimedWorld.stepping_s = 0.0
        t0 = time.perf_counter()
        roll = run_roll(cfg)
        total = time.perf_counter() - t0
        totals.append(total)
        bare.append(TimedWorld.stepping_s)
        ratios.append(total / TimedWorld.stepping_s)
    steps = int(round(roll.t_s[-1] * cfg.physics.physics_hz))
    print(json.dumps({
        "object": args.object, "physics_steps": steps, "samples": roll.samples,
        "roll_s": round(statistics.median(totals), 3),
        "bare_stepping_s": round(statistics.median(bare), 3),
        "us_per_step": round(statistics.median(bare) / steps * 1e6, 1),
        "ratio": round(statistics.median(ratios), 3), "target_ratio": TARGET_RATIO,
        "target_met": bool(statistics.median(ratios) <= TARGET_RATIO),
    }))


if __name__ == "__main__":
    main()
