"""Cost of the taxel model on the path every roll takes: sensing one whole Table I roll
(``twin.taxels.sense_roll``: stage 0 from the recorded poses, then stages 1-7 for all samples),
per roll and per 45 Hz sample, against that same roll's physics (the ``run_roll`` call that
produced it), in one run. Secondary figure: one ``BarometerArray.read`` of a few point loads (a
path no roll takes: the API for point contacts), against the same model as a per-taxel Python
loop and against one physics step.

    python benchmarks/sensor_read.py [--object cylinder] [--seed 0] [--repeat 3]
                                     [--points 4] [--read-repeat 20000]

Target (chosen for this project, issue "Benchmarks that measure what runs"): sensing a roll costs
under 10 % of its physics, so that the taxel model moves the rolls-per-hour figure of
``benchmarks/augment_throughput.py`` by less than a tenth. The read's own target, under 20 us a
read, is issue 3's.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
import timeit

import numpy as np

from twin.roll import RollConfig, initial_pose, run_roll
from twin.sensor import BarometerArray
from twin.taxels import sense_roll
from twin.world import SimWorld, pb

#: Target: sensing one roll / its run_roll time (dimensionless; this benchmark's docstring).
TARGET_SENSE_PER_PHYSICS = 0.10
#: Target for one read of a few point loads, s (issue 3).
TARGET_READ_S = 20e-6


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


def sense_vs_physics(obj: str, seed: int, repeat: int) -> dict:
    """Median over ``repeat`` rolls of the run_roll time and of sense_roll on that roll."""
    x0, a0 = initial_pose(obj, seed)  # the pose `etroll roll --object OBJ --seed SEED` rolls
    cfg = RollConfig(obj, x0_m=x0, angle0_rad=a0, seed=seed)
    sense_roll(run_roll(cfg))  # warm-up: lazy imports, the unit's calibration (cached), client
    physics, sensing, ratios = [], [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        roll = run_roll(cfg)
        t1 = time.perf_counter()
        traces = sense_roll(roll)
        t2 = time.perf_counter()
        physics.append(t1 - t0)
        sensing.append(t2 - t1)
        ratios.append((t2 - t1) / (t1 - t0))
    assert traces.raw_pa.shape[0] == roll.samples
    sense_s = statistics.median(sensing)
    ratio = statistics.median(ratios)
    return {"object": obj, "samples": roll.samples, "taxels": traces.raw_pa.shape[1],
            "run_roll_s": round(statistics.median(physics), 4),
            "sense_roll_s": round(sense_s, 4),
            "sense_us_per_sample": round(sense_s / roll.samples * 1e6, 2),
            "sense_per_physics": round(ratio, 4),
            "target_sense_per_physics": TARGET_SENSE_PER_PHYSICS,
            "target_met": bool(ratio < TARGET_SENSE_PER_PHYSICS)}


def read_figures(points: int, n: int) -> dict:
    rng = np.random.default_rng(0)
    array = BarometerArray.default()
    pos = np.column_stack([rng.uniform(-0.03, 0.03, points), rng.uniform(-0.008, 0.008, points)])
    f = rng.uniform(0.1, 0.5, points)
    assert np.allclose(array.read(pos, f), loop_read(array, pos, f))  # same model
    t_read = min(timeit.repeat(lambda: array.read(pos, f), number=n, repeat=3)) / n
    m = max(n // 10, 1)
    t_loop = min(timeit.repeat(lambda: loop_read(array, pos, f), number=m, repeat=3)) / m
    with SimWorld("hexagon") as w:
        w.advance(0.5)
        cid = w.client
        k = max(min(n // 10, 2000), 50)
        t_step = min(timeit.repeat(lambda: pb.stepSimulation(physicsClientId=cid), number=k,
                                   repeat=3)) / k
    return {"points": points, "read_us": round(t_read * 1e6, 2),
            "python_loop_us": round(t_loop * 1e6, 2),
            "speedup_vs_loop": round(t_loop / t_read, 1),
            "physics_step_us": round(t_step * 1e6, 2),
            "read_per_step": round(t_read / t_step, 3), "target_us": TARGET_READ_S * 1e6,
            "target_met": bool(t_read < TARGET_READ_S)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--object", default="cylinder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3, help="timed rolls (after one warm-up)")
    ap.add_argument("--points", type=int, default=4, help="point loads per read (secondary)")
    ap.add_argument("--read-repeat", type=int, default=20000, help="reads per timing")
    args = ap.parse_args()
    out = sense_vs_physics(args.object, args.seed, args.repeat)
    out["read"] = read_figures(args.points, args.read_repeat)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
