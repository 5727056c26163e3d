"""How long 10^6 rolls would take on a Ray cluster of 1, 8 and 64 nodes like this machine (issue
12: datasets at scale), projected from figures measured here, and which resource binds.

    python benchmarks/scale_projection.py [--rolls 3] [--scaling-rolls 2] [--tasks 200]
                                          [--rate R] [--scaling E] [--nodes 1 8 64]

Measured (each can be given instead, from an earlier run):

* the per-core roll rate: ``simulate_roll`` in this process, ``--rolls`` Table I rolls after one
  warm-up roll (``--rate``, rolls/s);
* the scaling of 2 cores: the same rolls in two independent processes at once against one alone
  (the machine's ceiling, as ``augment_throughput.py`` measures it; ``--scaling``);
* Ray's per-task cost, on a local Ray instance on loopback (the generator's own session): the
  round trip of a trivial task, the driver's cost per task in a batch of ``--tasks``, and the
  time for the driver to get a shard's arrays from the object store (same node);
* the driver's shard-write rate: ``write_shard`` (gzip, fsync, rename: what the driver does for
  every shard) on the simulated rolls tiled to a shard (synthetic arrays with ``--rate``), and
  the bytes it writes and receives per roll.

The model: every node has ``--cores-per-node`` cores each running one task at a time at
rate x scaling; the generator's shard size for 10^6 rolls (``auto_shard_size``: 256 rolls) makes
the work come in waves of one task per core; the one driver gets and writes every shard in
turn, on one core of the head node (taken from the workers); the driver's network link
(``--link-gbps``) carries every shard's arrays uncompressed. The wall time is the slowest of
the three (compute, driver, link) plus the start; ``driver_binds_from_nodes`` is the cluster
size from which the driver, not the rolls, sets the pace. The rate and scaling are this
machine's at the time (``load_average_1min``: other jobs lower both). Target (this
benchmark's own, not the issue's): 10^6 rolls within a day on 64 nodes.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: The projected request, and the target: its wall time on the largest cluster, hours.
ROLLS = 10**6
TARGET_HOURS_64_NODES = 24.0

_PLAIN = """
import sys, time
from augment.config import build_config
from augment.dataset import max_samples
from augment.simulate import simulate_roll
cfg = build_config(per_class=int(sys.argv[3]) + 1, seed=5)
s = max_samples()
simulate_roll(cfg, 0, s)
t0 = time.perf_counter()
for i in range(int(sys.argv[1]), int(sys.argv[2])):
    simulate_roll(cfg, i, s)
print(time.perf_counter() - t0)
"""


def roll_rate(k: int) -> tuple[float, list[dict[str, np.ndarray]]]:
    """Rolls per second of simulate_roll on one core (after a warm-up roll), and the rolls."""
    from augment.config import build_config
    from augment.dataset import max_samples
    from augment.simulate import simulate_roll

    cfg = build_config(per_class=k + 1, seed=5)
    samples = max_samples()
    rolls = [simulate_roll(cfg, 0, samples)]  # warm-up: imports, the unit's calibration
    t0 = time.perf_counter()
    rolls += [simulate_roll(cfg, i, samples) for i in range(1, k + 1)]
    return k / (time.perf_counter() - t0), rolls


def two_core_scaling(k: int) -> float:
    """Wall time of k rolls in one plain process over that of k rolls in each of two at once."""
    def wall(parallel: int) -> float:
        procs = [subprocess.Popen([sys.executable, "-c", _PLAIN, str(1 + j * k),
                                   str(1 + (j + 1) * k), str(2 * k)], stdout=subprocess.PIPE,
                                  stderr=subprocess.DEVNULL, text=True)
                 for j in range(parallel)]
        return max(float(p.communicate()[0].strip().splitlines()[-1]) for p in procs)

    alone = wall(1)
    return alone / wall(2)


def synthetic_roll() -> dict[str, np.ndarray]:
    """A roll's arrays with plausible content (a random walk of counts about an atmosphere, slow
    angles and poses), for the write test when no roll is simulated (``--rate``)."""
    from augment.dataset import max_samples
    from augment.simulate import empty_roll

    rng = np.random.default_rng(0)
    s = max_samples()
    r = empty_roll(s, 12)
    n = s - 450
    r["length"], r["status"] = np.int32(n), np.int8(0)
    r["raw_counts"][:n] = (625_000 + np.cumsum(rng.integers(-40, 41, (n, 12)), axis=0))
    r["phase"][:n] = np.repeat(np.arange(9), -(-n // 9))[:n]
    t = np.linspace(0.0, 1.0, n)[:, None]
    r["theta"][:n] = 1.57 + 0.3 * np.sin(6 * t) + rng.normal(0, 1e-4, (n, 2))
    r["palm_width"][:n] = 0.08 + 0.01 * t[:, 0]
    r["object_pos"][:n] = 0.01 * np.sin(3 * t + np.arange(3))
    q = np.hstack([np.zeros((n, 1)), np.sin(t), np.zeros((n, 1)), np.cos(t)])
    r["object_quat"][:n] = q
    return r


def shard_of(rolls: list[dict[str, np.ndarray]], n: int) -> dict[str, np.ndarray]:
    return {k: np.stack([rolls[j % len(rolls)][k] for j in range(n)]) for k in rolls[0]}


def write_rate(arrays: dict[str, np.ndarray], n: int, repeat: int = 3) -> tuple[float, float]:
    """Rolls per second the driver writes as shards (best of ``repeat``), KB on disk a roll."""
    from augment.simulate import write_shard

    best, size = math.inf, 0
    with tempfile.TemporaryDirectory() as d:
        for j in range(repeat):
            path = Path(d) / f"shard-{j}.h5"
            t0 = time.perf_counter()
            write_shard(path, arrays, "0" * 16, 0, n)
            best = min(best, time.perf_counter() - t0)
            size = path.stat().st_size
    return n / best, size / n / 1024


def _noop(x: int) -> int:
    return x


def _copy(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: v.copy() for k, v in arrays.items()}


def ray_costs(tasks: int, arrays: dict[str, np.ndarray], n: int) -> dict:
    """On a local 2-CPU Ray instance on loopback (the generator's own session): the start, a
    trivial task's round trip, the driver's time per task in a batch, and the time to get a
    shard's arrays (a task's result) into the driver."""
    from augment.ray_backend import ray_session

    t0 = time.perf_counter()
    with ray_session(None, 2) as ray:
        start_s = time.perf_counter() - t0
        noop = ray.remote(num_cpus=1)(_noop)
        copy = ray.remote(num_cpus=1)(_copy)
        ray.get([noop.remote(i) for i in range(4)])  # workers up
        t0 = time.perf_counter()
        for i in range(20):
            ray.get(noop.remote(i))
        round_trip = (time.perf_counter() - t0) / 20
        t0 = time.perf_counter()
        ray.get([noop.remote(i) for i in range(tasks)])
        per_task = (time.perf_counter() - t0) / tasks
        ref = ray.put(arrays)
        fetch = math.inf
        for _ in range(3):
            out = copy.remote(ref)
            ray.wait([out], fetch_local=False)
            t0 = time.perf_counter()
            got = ray.get(out)
            fetch = min(fetch, time.perf_counter() - t0)
            del got, out
    return {"start_s": round(start_s, 2), "task_round_trip_ms": round(round_trip * 1e3, 2),
            "task_driver_ms_in_batch": round(per_task * 1e3, 3),
            "shard_get_ms_per_roll_same_node": round(fetch / n * 1e3, 3)}


def project(nodes: int, cores_per_node: int, rate: float, scaling: float, shard: int,
            driver_s_per_shard: float, link_bytes_per_s: float, bytes_per_roll: float,
            start_s: float, task_s: float) -> dict:
    shards = math.ceil(ROLLS / shard)
    per_core = rate * scaling
    # the driver's core is on the head node; what it leaves of that core runs rolls
    driver_busy = min(1.0, driver_s_per_shard * nodes * cores_per_node * per_core / shard)
    cores = nodes * cores_per_node
    one_task = shard / per_core + task_s
    # in waves of one task per core (the last may leave cores idle), and never faster than
    # the cores the driver leaves
    compute = max(math.ceil(shards / cores) * one_task, shards * one_task / (cores - driver_busy))
    driver = shards * driver_s_per_shard
    link = ROLLS * bytes_per_roll / link_bytes_per_s
    bound = {"compute": compute, "driver": driver, "driver_link": link}
    binding = max(bound, key=bound.get)
    wall = start_s + bound[binding] + driver_s_per_shard  # the last shard is written after
    return {"nodes": nodes, "cores": nodes * cores_per_node,
            "compute_bound_h": round(compute / 3600, 2), "driver_bound_h": round(driver / 3600, 2),
            "link_bound_h": round(link / 3600, 2), "wall_h": round(wall / 3600, 2),
            "binding": binding, "driver_busy_fraction": round(driver_busy, 3),
            "rolls_per_s": round(ROLLS / wall, 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rolls", type=int, default=3, help="rolls timed for the per-core rate")
    ap.add_argument("--scaling-rolls", type=int, default=2,
                    help="rolls per process for the 2-core scaling")
    ap.add_argument("--rate", type=float, default=None,
                    help="per-core rolls/s from an earlier run (no roll simulated)")
    ap.add_argument("--scaling", type=float, default=None,
                    help="2-core scaling efficiency from an earlier run (0-1)")
    ap.add_argument("--tasks", type=int, default=200, help="trivial Ray tasks in the batch")
    ap.add_argument("--write-rolls", type=int, default=32, help="rolls in the test shard")
    ap.add_argument("--nodes", type=int, nargs="+", default=[1, 8, 64])
    ap.add_argument("--cores-per-node", type=int, default=2)
    ap.add_argument("--link-gbps", type=float, default=1.0,
                    help="the driver's network link, Gbit/s (assumed, not measured)")
    args = ap.parse_args(argv)
    from augment.generate import auto_shard_size

    if args.rate is None:
        rate, rolls = roll_rate(args.rolls)
        rate_source, arrays_source = f"measured ({args.rolls} rolls, 1 process)", "simulated"
    else:
        rate, rolls = args.rate, [synthetic_roll()]
        rate_source, arrays_source = "given (--rate)", "synthetic"
    if args.scaling is None:
        scaling = two_core_scaling(args.scaling_rolls)
        scaling_source = f"measured (2 processes x {args.scaling_rolls} rolls against 1)"
    else:
        scaling, scaling_source = args.scaling, "given (--scaling)"
    scaling = min(scaling, 1.0)
    n = args.write_rolls
    arrays = shard_of(rolls, n)
    bytes_per_roll = sum(v.nbytes for v in arrays.values()) / n
    writes, kb_written = write_rate(arrays, n)
    ray = ray_costs(args.tasks, arrays, n)
    shard = auto_shard_size(ROLLS)
    # per shard, the driver: hands out the task, gets the arrays, writes the shard
    driver_s_per_shard = (ray["task_driver_ms_in_batch"] * 1e-3
                          + shard * ray["shard_get_ms_per_roll_same_node"] * 1e-3
                          + shard / writes) * 1.05  # + the master's rewrites (<= 5 %)
    task_s = ray["task_round_trip_ms"] * 1e-3
    link = args.link_gbps * 1e9 / 8
    projection = [project(k, args.cores_per_node, rate, scaling, shard, driver_s_per_shard,
                          link, bytes_per_roll, ray["start_s"], task_s) for k in args.nodes]
    last = max(projection, key=lambda p: p["nodes"])
    # the cluster size from which the one driver, not the rolls, sets the pace
    crossover = shard / driver_s_per_shard / (args.cores_per_node * rate * scaling)
    result = {
        "rolls": ROLLS, "shard_size": shard,
        "rate_rolls_per_s_per_core": round(rate, 3), "rate_source": rate_source,
        "scaling_2_cores": round(scaling, 3), "scaling_source": scaling_source,
        "ray": ray,
        "driver": {"write_rolls_per_s": round(writes, 1),
                   "kb_written_per_roll": round(kb_written, 1),
                   "kb_received_per_roll": round(bytes_per_roll / 1024, 1),
                   "seconds_per_shard": round(driver_s_per_shard, 3),
                   "max_rolls_per_s": round(shard / driver_s_per_shard, 1),
                   "shard_result_mb": round(shard * bytes_per_roll / 2**20, 1),
                   "write_arrays": arrays_source},
        "projection": projection,
        "driver_binds_from_nodes": round(crossover, 1),
        "load_average_1min": round(os.getloadavg()[0], 2), "cpu_count": os.cpu_count(),
        "assumptions": [
            f"every node like this one: {args.cores_per_node} cores, each at the per-core rate "
            "x the 2-core scaling; nodes share nothing but the driver",
            f"shards of {shard} rolls (the generator's own choice for {ROLLS} rolls), one task "
            "per core at a time, in waves; the last wave may leave cores idle",
            "one driver gets and writes every shard in turn on one core of the head node "
            "(driver_busy_fraction of it, taken from the rolls); the write rate measured here "
            "(gzip 4, fsync, rename) on this machine's disk",
            "a shard's result fetched as from the same node's object store; from another node it "
            f"crosses the driver's link, assumed {args.link_gbps:g} Gbit/s and fully available",
            "Ray's per-task costs from a local 2-CPU instance; a task's own start is its round "
            "trip; the cluster's start as the local instance's",
            "no node lost (a lost task reruns its shard: up to one task time more)",
        ],
        "target_hours_64_nodes": TARGET_HOURS_64_NODES,
        "target_measured_with_nodes": last["nodes"],
        "target_met": bool(last["wall_h"] <= TARGET_HOURS_64_NODES),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
