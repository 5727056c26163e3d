"""A projection, not a measurement: how long 10^6 rolls would take on a Ray cluster of 1, 8
and 64 nodes like this machine (issue 12: datasets at scale), and which resource binds: a model
(below) fed with one set of inputs, some measured elsewhere, some measured by this script.

    python benchmarks/scale_projection.py [--rate R] [--scaling E] [--rolls 3] [--tasks 200]
                                          [--write-rolls 32] [--nodes 1 8 64]

Inputs measured elsewhere, given by ``--rate`` and ``--scaling`` (their defaults are the
figures measured by ``python benchmarks/augment_throughput.py --per-class 100``, recorded in
docs/performance.md; rerun it and pass its figures for this machine as it is now):

* ``--rate``, rolls/s a core (default 1.606): the generator's rate with one local worker,
  augment_throughput.py's ``rolls_per_hour_1_workers`` / 3600 (5,780 / 3600);
* ``--scaling``, 0-1 (default 0.868): its 1 -> 2 worker scaling,
  ``scaling_efficiency_1_to_2``.

Measured by this script, on this machine now (``load_average_1min``: other jobs slow them):

* Ray's per-task cost, on a local Ray instance on loopback (the generator's own session): its
  start, the round trip of a trivial task, the driver's cost per task in a batch of
  ``--tasks``, and the time for the driver to get a shard's arrays from the object store (same
  node): ``ray``;
* the driver's shard-write rate: ``write_shard`` (gzip, fsync, rename: what the driver does for
  every shard) on ``--rolls`` simulated Table I rolls tiled to a shard of ``--write-rolls``
  (``--rolls 0``: synthetic arrays), and the bytes it writes and receives per roll:
  ``driver.write_rolls_per_s``, ``driver.kb_written_per_roll``, ``driver.kb_received_per_roll``.

Assumed: the driver's network link, ``--link-gbps`` (not measured), and the list printed in
``assumptions``. Projected (the model's outputs): ``projection``, ``driver_binds_from_nodes``,
and the driver's ``seconds_per_shard``, ``max_rolls_per_s`` (sums of the measured costs).

The model: every node has ``--cores-per-node`` cores each running one task at a time at
rate x scaling; the generator's shard size for 10^6 rolls (``auto_shard_size``: 256 rolls) makes
the work come in waves of one task per core; the one driver gets and writes every shard in
turn, on one core of the head node (taken from the workers); the driver's network link
(``--link-gbps``) carries every shard's arrays uncompressed. The wall time is the slowest of
the three (compute, driver, link) plus the start; ``driver_binds_from_nodes`` is the cluster
size from which the driver, not the rolls, sets the pace. Target (this benchmark's own, not the
issue's): 10^6 rolls projected within a day on 64 nodes.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

#: The projected request, and the target: its projected wall time on the largest cluster, h.
ROLLS = 10**6
TARGET_HOURS_64_NODES = 24.0
#: The inputs measured elsewhere (``--rate``, ``--scaling``): what
#: ``python benchmarks/augment_throughput.py --per-class 100`` measured (docs/performance.md):
#: ``rolls_per_hour_1_workers`` / 3600 (5,780 / 3600) rolls/s a core, and
#: ``scaling_efficiency_1_to_2``.
RATE_ROLLS_PER_S_PER_CORE = 1.606
SCALING_2_CORES = 0.868
MEASURED_BY = "python benchmarks/augment_throughput.py --per-class 100"
KIND = "projection (a model from measured inputs, not a measurement)"

def simulated_rolls(k: int) -> list[dict[str, np.ndarray]]:
    """k Table I rolls of the generator (``simulate_roll``), for the write test's arrays."""
    from augment.config import build_config
    from augment.layout import max_samples
    from augment.simulate import simulate_roll

    cfg = build_config(per_class=k, seed=5)
    samples = max_samples()
    return [simulate_roll(cfg, i, samples) for i in range(k)]


def synthetic_roll() -> dict[str, np.ndarray]:
    """A roll's arrays with plausible content (a random walk of counts about an atmosphere, slow
    angles and poses), for the write test when no roll is simulated (``--rolls 0``)."""
    from augment.layout import max_samples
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
    ap.add_argument("--rate", type=float, default=RATE_ROLLS_PER_S_PER_CORE,
                    help="rolls/s a core: rolls_per_hour_1_workers / 3600 of "
                    f"'{MEASURED_BY}' (default: {RATE_ROLLS_PER_S_PER_CORE}, its recorded figure)")
    ap.add_argument("--scaling", type=float, default=SCALING_2_CORES,
                    help=f"1 -> 2 worker scaling (0-1): scaling_efficiency_1_to_2 of "
                    f"'{MEASURED_BY}' (default: {SCALING_2_CORES}, its recorded figure)")
    ap.add_argument("--rolls", type=int, default=3,
                    help="Table I rolls simulated for the write test's arrays (0: synthetic)")
    ap.add_argument("--tasks", type=int, default=200, help="trivial Ray tasks in the batch")
    ap.add_argument("--write-rolls", type=int, default=32, help="rolls in the test shard")
    ap.add_argument("--nodes", type=int, nargs="+", default=[1, 8, 64])
    ap.add_argument("--cores-per-node", type=int, default=2)
    ap.add_argument("--link-gbps", type=float, default=1.0,
                    help="the driver's network link, Gbit/s (assumed, not measured)")
    args = ap.parse_args(argv)
    if not (args.rate > 0 and 0 < args.scaling <= 1) or args.rolls < 0 or args.write_rolls < 1:
        ap.error("--rate must be > 0, --scaling in (0, 1], --rolls >= 0, --write-rolls >= 1")
    from augment.generate import auto_shard_size

    rate, scaling = args.rate, args.scaling
    given = "default: the figure recorded from" if (
        rate, scaling) == (RATE_ROLLS_PER_S_PER_CORE, SCALING_2_CORES) else "given, as from"
    rate_source = f"input ({given} '{MEASURED_BY}': rolls_per_hour_1_workers / 3600)"
    scaling_source = f"input ({given} '{MEASURED_BY}': scaling_efficiency_1_to_2)"
    if args.rolls:
        rolls, arrays_source = simulated_rolls(args.rolls), f"{args.rolls} simulated rolls"
    else:
        rolls, arrays_source = [synthetic_roll()], "synthetic"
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
        "kind": KIND,
        "figures": {
            "inputs_measured_elsewhere": ["rate_rolls_per_s_per_core", "scaling_2_cores"],
            "measured_here": ["ray", "driver.write_rolls_per_s", "driver.kb_written_per_roll",
                              "driver.kb_received_per_roll", "driver.shard_result_mb"],
            "assumed": ["link_gbps", "assumptions"],
            "projected": ["projection", "driver_binds_from_nodes", "driver.seconds_per_shard",
                          "driver.max_rolls_per_s", "target_met"],
        },
        "what": f"a projection of {ROLLS} rolls onto Ray clusters of {args.nodes} nodes like "
        "this one, from the inputs (rate, scaling), Ray's and the driver's costs measured "
        "here and the assumptions listed: a model, not a measurement of a cluster",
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
        "link_gbps": args.link_gbps,
        "load_average_1min": round(os.getloadavg()[0], 2), "cpu_count": os.cpu_count(),
        "assumptions": [
            f"every node like this one: {args.cores_per_node} cores, each at the per-core rate "
            "x the 2-core scaling (the inputs, as augment_throughput.py measured them); nodes "
            "share nothing but the driver",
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
        "target_projected_with_nodes": last["nodes"],
        "target_met": bool(last["wall_h"] <= TARGET_HOURS_64_NODES),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
