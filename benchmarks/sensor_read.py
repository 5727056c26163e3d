"""Cost of one read of the taxel array for a typical contact set, against a per-taxel Python
loop doing the same arithmetic (baseline) and against one physics step, in the same run.
Target (issue 3): under 20 us a read.

    python benchmarks/sensor_read.py [--points 4] [--repeat 20000]
"""

from __future__ import annotations

import argparse
import json
import math
import timeit

import numpy as np

from twin.sensor import BarometerArray
from twin.world import SimWorld, pb


def loop_read(array: BarometerArray, pos: np.ndarray, f: np.ndarray) -> list[float]:
    """The same model, one taxel and one load at a time (what vectorising replaces)."""
    p = array.params
    s = p.fwhm_along_m / (2 * math.sqrt(2 * math.log(2)))
    t = p.fwhm_across_m / (2 * math.sqrt(2 * math.log(2)))
    r2 = p.dip_width_ratio ** 2
    out = []
    for i, h in enumerate(array.holes_m):
        acc = 0.0
        for (x, y), fk in zip(pos, f, strict=True):
            q = (x - h) ** 2 / (2 * s * s) + y * y / (2 * t * t)
            acc += fk * ((1 + p.dip_fraction) * math.exp(-q) - p.dip_fraction * math.exp(-q / r2))
        v = array.baselines_pa[i] + p.gain_pa_per_n * array.gains[i] * acc
        v = min(max(v, p.floor_pa), p.ceiling_pa)
        out.append(round(v / p.quantum_pa) * p.quantum_pa)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--points", type=int, default=4, help="contact points per read")
    ap.add_argument("--repeat", type=int, default=20000)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    array = BarometerArray.default()
    pos = np.column_stack([rng.uniform(-0.03, 0.03, args.points),
                           rng.uniform(-0.008, 0.008, args.points)])
    f = rng.uniform(0.1, 0.5, args.points)
    assert np.allclose(array.read(pos, f), loop_read(array, pos, f))  # same model
    n = args.repeat
    t_read = min(timeit.repeat(lambda: array.read(pos, f), number=n, repeat=3)) / n
    m = max(n // 10, 1)
    t_loop = min(timeit.repeat(lambda: loop_read(array, pos, f), number=m, repeat=3)) / m
    with SimWorld("hexagon") as w:
        w.advance(0.5)
        cid = w.client
        t_step = min(timeit.repeat(lambda: pb.stepSimulation(physicsClientId=cid), number=2000,
                                   repeat=3)) / 2000
    print(json.dumps({"points": args.points, "read_us": round(t_read * 1e6, 2),
                      "python_loop_us": round(t_loop * 1e6, 2),
                      "speedup_vs_loop": round(t_loop / t_read, 1),
                      "physics_step_us": round(t_step * 1e6, 2),
                      "read_per_step": round(t_read / t_step, 3), "target_us": 20.0}))


if __name__ == "__main__":
    main()
