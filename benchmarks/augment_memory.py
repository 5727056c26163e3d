"""Peak memory of the generator against the number of rolls: the largest resident set of any
process of `etroll augment` (driver and workers), for a small and a large dataset, in one run.

    python benchmarks/augment_memory.py [--small 200] [--large 2000] [--workers 2]

Target (issue 4): peak RSS for 2,000 rolls no more than 10 % above that for 200 rolls.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: Target: peak RSS for the large dataset / for the small one, dimensionless (issue 4).
TARGET_RATIO = 1.10


def peak_rss_mb(n_rolls: int, workers: int, out: Path) -> tuple[float, float]:
    per_class = math.ceil(n_rolls / 3)
    t0 = time.perf_counter()
    # a fresh process per size: RUSAGE_CHILDREN is a running maximum over waited-for children
    code = ("import resource, subprocess, sys; "
            "subprocess.run(sys.argv[1:], check=True); "
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
    res = subprocess.run([sys.executable, "-c", code, sys.executable, "-m", "etroll",
                          "augment", "--per-class", str(per_class), "--workers", str(workers),
                          "--out", str(out), "--no-progress"], capture_output=True, text=True,
                         check=True)
    return int(res.stdout.strip().splitlines()[-1]) / 1024.0, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--small", type=int, default=200)
    ap.add_argument("--large", type=int, default=2000)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    out = {}
    with tempfile.TemporaryDirectory() as d:
        for n in (args.small, args.large):
            mb, secs = peak_rss_mb(n, args.workers, Path(d) / f"m{n}.h5")
            out[f"peak_rss_mb_{n}"] = round(mb, 1)
            out[f"seconds_{n}"] = round(secs, 1)
    out["ratio_large_to_small"] = round(out[f"peak_rss_mb_{args.large}"] /
                                        out[f"peak_rss_mb_{args.small}"], 3)
    out["target_ratio"] = TARGET_RATIO
    out["target_met"] = bool(out["ratio_large_to_small"] <= TARGET_RATIO)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
