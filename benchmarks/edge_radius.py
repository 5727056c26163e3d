"""The twin's object against a plant whose prism has rounded edges, with the observer told the
edge radius and without (``etroll twin --object-edge-mm``).

A worn or coarsely printed prism is narrower across its corners than the twin's sharp one (by
2 r (1 / cos(pi / n) - 1): 0.46 mm for a hexagon at r = 1.5 mm, 1.24 mm for a square). The
observer weighs each candidate angle by the width the fingers measure; taking the real object
for the sharp prism, it reads the narrower corners as another angle. Each session: the emulated
robot stepped in lockstep (real.plant.lockstep_run) on the twin_accuracy default plant with the
prism's edges rounded, replayed by the twin (twinmode.mirror.replay, the observer on), scored
against the plant's ground truth as benchmarks/twin_accuracy.py scores it.

    python benchmarks/edge_radius.py [--objects hexagon,square] [--edge-mm 1.5]
        [--seeds 301,302,303]

One JSON line per session and observer: position error p50/p95 (mm) and angle error p50/p95
(deg). Targets (issue 18, for every object and plant): p95 position 1 mm, angle 3 deg.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np
from twin_accuracy import errors, plant_params

from real.plant import lockstep_run
from twinmode.mirror import replay
from twinmode.observer import ObserverParams

TARGET_POS_P95_MM = 1.0
TARGET_ANGLE_P95_DEG = 3.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default="hexagon,square")
    ap.add_argument("--edge-mm", type=float, default=1.5)
    ap.add_argument("--seeds", default="301,302,303")
    args = ap.parse_args(argv)
    if not 0.0 < args.edge_mm <= 5.0:
        print("edge_radius.py: --edge-mm must be in (0, 5]", file=sys.stderr)
        return 2
    objects = args.objects.split(",")
    if not objects or any(o not in ("hexagon", "square") for o in objects):
        print(f"edge_radius.py: --objects {args.objects!r}: prisms only, hexagon and/or square",
              file=sys.stderr)
        return 2
    try:
        seeds = [int(x) for x in args.seeds.split(",")]
    except ValueError:
        print(f"edge_radius.py: --seeds {args.seeds!r}: whole numbers, comma-separated",
              file=sys.stderr)
        return 2
    r = args.edge_mm * 1e-3
    for obj in objects:
        for seed in seeds:
            params = dataclasses.replace(plant_params(obj, "default", seed, 300),
                                         edge_radius_m=r)
            rec = lockstep_run(params, seed=seed)
            for told in (0.0, r):
                t0 = time.perf_counter()
                out = replay(rec, observer=ObserverParams(edge_radius_m=told))
                pos, ang = errors(out, rec["truth"], obj)
                p95, a95 = float(np.percentile(pos, 95)), float(np.percentile(ang, 95))
                print(json.dumps({
                    "object": obj, "seed": seed, "plant_edge_mm": args.edge_mm,
                    "observer_edge_mm": told * 1e3,
                    "pos_p50_mm": round(float(np.median(pos)), 3), "pos_p95_mm": round(p95, 3),
                    "angle_p50_deg": round(float(np.median(ang)), 2),
                    "angle_p95_deg": round(a95, 2),
                    "target_pos_p95_mm": TARGET_POS_P95_MM,
                    "target_angle_p95_deg": TARGET_ANGLE_P95_DEG,
                    "target_met": p95 <= TARGET_POS_P95_MM and a95 <= TARGET_ANGLE_P95_DEG,
                    "replay_s": round(time.perf_counter() - t0, 2)}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
