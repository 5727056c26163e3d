"""Augmentation throughput on this machine: the cost of one roll (in-process), rolls per hour
with 1 and 2 local workers, and the scaling efficiency between them, in one run.

    python benchmarks/augment_throughput.py [--per-class 24] [--workers 1 2]

Targets: >= 10,000 Table I rolls per hour on 2 cores (issue "datasets at scale"; issue 4 asked
5,000); scaling 1 -> 2 workers >= 90 %. A short run pays the pool's start-up (two worker
processes importing numpy, scipy and pybullet, ~2 s) on few rolls: use ``--per-class 100`` or
more for the rate a large dataset sees.
The machine's own ceiling is measured too: the same rolls in two independent plain processes at
once against one alone (no pool, no files), so the generator's scaling can be read against it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from augment.config import build_config
from augment.generate import generate
from augment.layout import max_samples
from augment.simulate import simulate_roll

#: Targets: Table I rolls per hour on this 2-core machine (issue "datasets at scale"), and the
#: scaling efficiency rolls/hour(2 workers) / (2 x rolls/hour(1 worker)), dimensionless.
TARGET_ROLLS_PER_HOUR = 10000
TARGET_SCALING = 0.90

_PLAIN = """
import sys, time
from augment.config import build_config
from augment.layout import max_samples
from augment.simulate import simulate_roll
cfg = build_config(per_class=int(sys.argv[1]), seed=123)
s = max_samples()
simulate_roll(cfg, 0, s)
t0 = time.perf_counter()
for i in range(int(sys.argv[2]), int(sys.argv[3])):
    simulate_roll(cfg, i, s)
print(time.perf_counter() - t0)
"""


def plain_processes(per_class: int, k: int, parallel: int) -> float:
    """Wall time of ``parallel`` independent processes each simulating k rolls (slowest one)."""
    procs = [subprocess.Popen([sys.executable, "-c", _PLAIN, str(per_class), str(j * k),
                               str((j + 1) * k)], stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True) for j in range(parallel)]
    return max(float(p.communicate()[0].strip().splitlines()[-1]) for p in procs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--per-class", type=int, default=24)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--shard-size", type=int, default=None,
                    help="rolls per shard (default: the generator's own choice for the count)")
    args = ap.parse_args()
    cfg = build_config(per_class=args.per_class, seed=123)
    samples = max_samples()
    simulate_roll(cfg, 0, samples)  # warm-up (imports, calibration cache)
    t0 = time.perf_counter()
    k = min(6, cfg.n_rolls)
    for i in range(k):
        simulate_roll(cfg, i, samples)
    one = (time.perf_counter() - t0) / k
    result = {"rolls": cfg.n_rolls, "one_roll_s": round(one, 3),
              "one_core_ideal_rolls_per_hour": round(3600 / one)}
    rates = {}
    with tempfile.TemporaryDirectory() as d:
        for w in args.workers:
            out = Path(d) / f"w{w}.h5"
            s = generate(cfg, out, workers=w, progress=False, shard_size=args.shard_size)
            rates[w] = s["rolls_per_hour"]
            result[f"rolls_per_hour_{w}_workers"] = s["rolls_per_hour"]
            result[f"seconds_{w}_workers"] = s["seconds"]
    if 1 in rates and 2 in rates:
        result["scaling_efficiency_1_to_2"] = round(rates[2] / (2 * rates[1]), 3)
        k = max(1, min(8, cfg.n_rolls // 2))
        alone = plain_processes(args.per_class, k, 1)
        both = plain_processes(args.per_class, k, 2)
        result["machine_ceiling_1_to_2"] = round(alone / both, 3)
    best = max(args.workers)  # the target is for all of this machine's cores (2)
    result["target_rolls_per_hour"] = TARGET_ROLLS_PER_HOUR
    result["target_met"] = bool(rates[best] >= TARGET_ROLLS_PER_HOUR)
    result["target_measured_with_workers"] = best
    if "scaling_efficiency_1_to_2" in result:
        result["target_scaling_1_to_2"] = TARGET_SCALING
        result["scaling_target_met"] = bool(result["scaling_efficiency_1_to_2"] >= TARGET_SCALING)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
