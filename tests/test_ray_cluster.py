"""The Ray backend on a real multi-node Ray cluster, started on this machine on loopback only.

A head node and a second node (one CPU each, separate raylets, object stores and worker pools:
what ``ray start --head`` and ``ray start --address`` make on two machines) are started once for
the module with ``ray.cluster_utils.Cluster`` and stopped by their handle. Against it,
``etroll augment --backend ray --ray-address ADDR`` (a subprocess: the driver is a process of
its own, as on a real cluster):

* gives the data of a local run, every stored dataset of every roll bit for bit, with tasks run
  on both nodes (each task's worker process is seen, by its ``ray::compute_shard`` title, under
  one node's raylet);
* completes to the same data when a worker process is SIGKILLed in the middle of a task (Ray
  runs the task again);
* stops with one line (exit 2) when a task's every attempt is killed, and the same command
  then resumes to the same data.

Everything listens on 127.0.0.1 (asserted on the listening sockets of every process started
here), and no process started here survives the cluster's shutdown (asserted). No process is
ever found or killed by name: only the workers of this cluster's own raylets.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="the cluster test needs ray (pip install -e '.[cluster]')")

from augment.config import build_config  # noqa: E402
from augment.dataset import check  # noqa: E402
from augment.generate import generate  # noqa: E402
from augment.layout import shard_dir  # noqa: E402

OBJECTS = ("cylinder", "hexagon")
CONFIG = {"objects": list(OBJECTS), "per_class": 3, "seed": 7}
CLI_CONFIG = ["--objects", *OBJECTS, "--per-class", "3", "--seed", "7"]
LOOPBACK = "127.0.0.1"
TASK = "ray::compute_shard"
RUN_TIMEOUT_S = 240.0


# ------------------------------------------------------------------ processes, from /proc
def _stat(pid: int) -> tuple[int, int] | None:
    """(parent pid, start time in clock ticks) of a live process, None if it is gone (a zombie
    counts as gone: it runs nothing and holds no socket)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rest = text.rsplit(")", 1)[1].split()
    if rest[0] == "Z":
        return None
    return int(rest[1]), int(rest[19])


def _title(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
    except OSError:
        return ""


def _processes() -> dict[int, tuple[int, int]]:
    out = {}
    for name in os.listdir("/proc"):
        if name.isdigit() and (st := _stat(int(name))) is not None:
            out[int(name)] = st
    return out


def _descendants(root: int) -> dict[int, int]:
    """Every live process below ``root``: pid -> start time (a pid with another start time is
    another process)."""
    procs = _processes()
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in procs.items():
        children.setdefault(ppid, []).append(pid)
    out, stack = {}, [root]
    while stack:
        for c in children.get(stack.pop(), []):
            out[c] = procs[c][1]
            stack.append(c)
    return out


def _alive(procs: dict[int, int]) -> dict[int, str]:
    return {pid: _title(pid) for pid, t0 in procs.items()
            if (st := _stat(pid)) is not None and st[1] == t0}


def _listening(pids: Iterator[int]) -> dict[str, list[int]]:
    """Local address of every listening TCP socket of ``pids``: "host:port" -> pids."""
    inodes: dict[str, int] = {}
    for pid in pids:
        with _ignore_gone():
            for fd in os.listdir(f"/proc/{pid}/fd"):
                with _ignore_gone():
                    link = os.readlink(f"/proc/{pid}/fd/{fd}")
                    if link.startswith("socket:["):
                        inodes[link[8:-1]] = pid
    out: dict[str, list[int]] = {}
    for table, family in (("tcp", socket.AF_INET), ("tcp6", socket.AF_INET6)):
        with _ignore_gone():
            for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
                cols = line.split()
                if cols[3] != "0A" or cols[9] not in inodes:  # 0A: LISTEN
                    continue
                hexhost, hexport = cols[1].split(":")
                raw = bytes.fromhex(hexhost)
                # /proc/net/tcp{,6} prints the address as 32-bit words in host (little) order
                raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
                host = socket.inet_ntop(family, raw)
                out.setdefault(f"{host}:{int(hexport, 16)}", []).append(inodes[cols[9]])
    return out


class _ignore_gone:
    """Processes and descriptors come and go while they are read."""

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind, value, tb) -> bool:
        return kind is not None and issubclass(kind, OSError)


def _is_loopback(hostport: str) -> bool:
    host = hostport.rsplit(":", 1)[0]
    return host.startswith("127.") or host in ("::1", "::ffff:127.0.0.1")


# ------------------------------------------------------------------ the cluster
@dataclass
class LoopbackCluster:
    """A two-node Ray cluster of this test module, and every process it started."""

    cluster: object
    temp_dir: str
    start_s: float
    before: dict[int, int] = field(default_factory=dict)  # this process's children already
    started: dict[int, int] = field(default_factory=dict)  # pid -> start time, all seen since
    stopped: bool = False

    @property
    def address(self) -> str:
        return self.cluster.address

    @property
    def nodes(self) -> list:
        return [self.cluster.head_node, *self.cluster.worker_nodes]

    @property
    def raylets(self) -> dict[int, str]:
        """Raylet pid -> node id: a task's worker process is a child of its node's raylet."""
        return {n.all_processes["raylet"][0].process.pid: n.node_id for n in self.nodes}

    def note_processes(self) -> dict[int, int]:
        now = {pid: t for pid, t in _descendants(os.getpid()).items()
               if self.before.get(pid) != t}
        self.started.update(now)
        return now

    def stop(self) -> dict[int, str]:
        """Shut the cluster down by its handle; the processes started here still alive 20 s
        later (none, when all is well)."""
        if self.stopped:
            return {}
        self.note_processes()
        self.stopped = True
        self.cluster.shutdown()
        deadline = time.monotonic() + 20.0
        while (left := _alive(self.started)) and time.monotonic() < deadline:
            time.sleep(0.2)
        shutil.rmtree(self.temp_dir, ignore_errors=True)
        return left


@pytest.fixture(scope="module")
def cluster() -> Iterator[LoopbackCluster]:
    from ray._private import ray_constants
    from ray.cluster_utils import Cluster

    # Ray binds a node to the machine's network address; with this setting (read by ray at
    # import, hence the constant too) and the node address given, everything stays on loopback
    saved_env = os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")
    saved_flag = ray_constants.ENABLE_RAY_CLUSTER
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    ray_constants.ENABLE_RAY_CLUSTER = False
    before = _descendants(os.getpid())  # e.g. another test's process pool: not ours
    temp_dir = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # short: Unix socket paths
    node = {"num_cpus": 1, "node_ip_address": LOOPBACK, "temp_dir": temp_dir}
    t0 = time.perf_counter()
    # a lost node is declared dead after ~3 s instead of Ray's ~15 s (the node-loss test)
    fast = {"health_check_period_ms": 1000, "health_check_timeout_ms": 1000,
            "health_check_failure_threshold": 3}
    c = Cluster(initialize_head=True, head_node_args={**node, "include_dashboard": False,
                                                      "_system_config": fast})
    handle = LoopbackCluster(c, temp_dir, 0.0, before)
    try:
        c.add_node(**node)
        c.wait_for_nodes()
        handle.start_s = time.perf_counter() - t0
        handle.note_processes()
        yield handle
    finally:
        left = handle.stop()
        if saved_env is None:
            os.environ.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)
        else:
            os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = saved_env
        ray_constants.ENABLE_RAY_CLUSTER = saved_flag
    assert not left, f"processes of the cluster left running: {left}"


# ------------------------------------------------------------------ datasets
def dataset(out: Path) -> dict:
    """Every stored dataset of every roll, as the shards hold it (packed integers, fill
    values), rolls concatenated in index order (so any shard size compares), and the shards'
    digest."""
    shards = []
    for p in shard_dir(out).glob("shard-*.h5"):
        with h5py.File(p, "r") as f:
            assert f.attrs["complete"]
            shards.append((int(f.attrs["start"]), int(f.attrs["stop"]), str(f.attrs["digest"]),
                           {name: f[name][()] for name in f}))
    shards.sort(key=lambda s: s[0])
    assert [s[0] for s in shards[1:]] == [s[1] for s in shards[:-1]]  # contiguous, whole
    names = sorted(shards[0][3])
    assert all(sorted(s[3]) == names for s in shards)
    return {"digest": {s[2] for s in shards}, "rolls": (shards[0][0], shards[-1][1]),
            "arrays": {n: np.concatenate([s[3][n] for s in shards]) for n in names}}


def assert_bit_for_bit(a: dict, b: dict) -> None:
    assert a["digest"] == b["digest"] and a["rolls"] == b["rolls"]
    assert sorted(a["arrays"]) == sorted(b["arrays"])
    for name, x in a["arrays"].items():
        y = b["arrays"][name]
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name  # NaN payloads and signed zeros included


@pytest.fixture(scope="module")
def local(tmp_path_factory) -> dict:
    """The reference: the same dataset generated in this process, one worker, no Ray."""
    out = tmp_path_factory.mktemp("local") / "d.h5"
    generate(build_config(**CONFIG), out, workers=1, progress=False, shard_size=2)
    return dataset(out)


# ------------------------------------------------------------------ the generator's driver
@dataclass
class Run:
    returncode: int
    stdout: str
    stderr: str
    seconds: float
    tasks: dict[int, int]  # worker pid that ran a compute_shard task -> its raylet's pid


def run_generator(c: LoopbackCluster, out: Path, shard_size: int,
                  on_task: Callable[[int, int, float], None] | None = None,
                  sigterm_after: int | None = None) -> Run:
    """``etroll augment --backend ray --ray-address`` against the cluster, in a subprocess.
    Every 20 ms the children of the cluster's raylets are looked at; ``on_task(pid, raylet,
    running_s)`` is called for each worker process running a task. With ``sigterm_after``,
    the driver gets SIGTERM once that many shards are finished."""
    raylets = c.raylets
    cmd = [sys.executable, "-m", "etroll", "augment", *CLI_CONFIG, "--shard-size",
           str(shard_size), "--backend", "ray", "--ray-address", c.address, "--out", str(out),
           "--no-progress"]
    tasks: dict[int, int] = {}
    first_seen: dict[int, float] = {}
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        while proc.poll() is None:
            assert time.monotonic() - t0 < RUN_TIMEOUT_S, "the generator did not finish"
            if sigterm_after and len(list(shard_dir(out).glob("shard-*.h5"))) >= sigterm_after:
                proc.send_signal(signal.SIGTERM)
                sigterm_after = None
            for pid, (ppid, _) in _processes().items():
                if ppid in raylets and _title(pid).startswith(TASK):
                    tasks.setdefault(pid, ppid)
                    first_seen.setdefault(pid, time.monotonic())
                    if on_task is not None:
                        on_task(pid, ppid, time.monotonic() - first_seen[pid])
            c.note_processes()
            time.sleep(0.02)
        std, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    return Run(proc.returncode, std, err, time.monotonic() - t0, tasks)


def killer(when: Callable[[int, float], bool], killed: list[int]):
    """An ``on_task`` that SIGKILLs a task's worker process (a child of one of this cluster's
    raylets, by its pid) when ``when(pid, running_s)``, each at most once."""
    def on_task(pid: int, raylet: int, running_s: float) -> None:
        if pid not in killed and when(pid, running_s):
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    return on_task


# ------------------------------------------------------------------ tests
def test_two_nodes_on_loopback_only(cluster):
    host, port = cluster.address.rsplit(":", 1)
    assert host == LOOPBACK and port.isdigit()
    assert [n.node_ip_address for n in cluster.nodes] == [LOOPBACK, LOOPBACK]
    nodes = [n for n in cluster.cluster.global_state.node_table() if n["Alive"]]
    assert len(nodes) == 2 and {n["NodeManagerAddress"] for n in nodes} == {LOOPBACK}
    assert sum(n["Resources"]["CPU"] for n in nodes) == 2
    assert len(set(cluster.raylets.values())) == 2  # two raylets, two node ids
    listening = _listening(cluster.note_processes())
    assert listening, "no listening socket found for the cluster's processes"
    assert all(_is_loopback(a) for a in listening), listening
    print(f"cluster up in {cluster.start_s:.1f} s; listening on {sorted(listening)}")


def test_generator_on_the_cluster_equals_a_local_run_on_both_nodes(cluster, local, tmp_path):
    out = tmp_path / "ray.h5"
    run = run_generator(cluster, out, shard_size=1)
    assert run.returncode == 0, run.stderr
    assert check(out) == []
    assert_bit_for_bit(dataset(out), local)
    assert set(run.tasks.values()) == set(cluster.raylets), run.tasks  # both nodes ran tasks
    print(f"6 rolls on the cluster in {run.seconds:.1f} s, tasks by node "
          f"{sorted(run.tasks.values())}")


def test_a_worker_killed_mid_task_is_retried_to_the_same_data(cluster, local, tmp_path):
    out = tmp_path / "killed.h5"
    killed: list[int] = []  # the first worker 0.5 s into a task
    run = run_generator(cluster, out, shard_size=2,
                        on_task=killer(lambda pid, s: not killed and s > 0.5, killed))
    assert len(killed) == 1
    assert run.returncode == 0, run.stderr
    assert check(out) == []
    assert_bit_for_bit(dataset(out), local)


def test_a_task_lost_on_every_attempt_stops_in_one_line_and_resumes(cluster, local, tmp_path):
    """One shard, so one task: its four attempts (max_retries=3) are all killed, the driver
    stops with one line and exit 2, and the same command then makes the same data."""
    out = tmp_path / "lost.h5"
    killed: list[int] = []
    run = run_generator(cluster, out, shard_size=6, on_task=killer(lambda pid, s: True, killed))
    assert run.returncode == 2, run.stderr
    assert len(killed) == 4, killed
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "rerun the same command to resume" in lines[0], run.stderr
    print(f"every attempt killed: exit {run.returncode} in {run.seconds:.1f} s: {lines[0]}")
    again = run_generator(cluster, out, shard_size=6)
    assert again.returncode == 0, again.stderr
    assert_bit_for_bit(dataset(out), local)


def test_sigterm_to_the_driver_stops_it_in_one_line_and_it_resumes(cluster, local, tmp_path):
    out = tmp_path / "term.h5"
    run = run_generator(cluster, out, shard_size=1, sigterm_after=2)
    assert run.returncode == 143, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "terminated (SIGTERM)" in lines[0], run.stderr
    kept = len(list(shard_dir(out).glob("shard-*.h5")))
    assert 2 <= kept < 6 and not list(shard_dir(out).glob(".*"))
    again = run_generator(cluster, out, shard_size=1)
    assert again.returncode == 0, again.stderr
    assert f"{6 - kept} generated, {kept} already there" in again.stdout, again.stdout
    assert_bit_for_bit(dataset(out), local)


def test_a_node_lost_mid_run_has_its_tasks_rerun_on_the_other(cluster, local, tmp_path):
    """The second node is removed (its raylet and workers killed, by the cluster's handle)
    while it runs a task: its tasks run again on the head node, to the same data."""
    out = tmp_path / "node.h5"
    (node,) = cluster.cluster.worker_nodes
    raylet = node.all_processes["raylet"][0].process.pid
    lost: list[float] = []

    def on_task(pid: int, ppid: int, running_s: float) -> None:
        if ppid == raylet and running_s > 0.5 and not lost:
            cluster.note_processes()
            cluster.cluster.remove_node(node, allow_graceful=False)
            lost.append(running_s)

    run = run_generator(cluster, out, shard_size=1, on_task=on_task)
    assert lost, "no task ran on the second node"
    assert run.returncode == 0, run.stderr
    assert check(out) == []
    assert_bit_for_bit(dataset(out), local)
    assert len(cluster.cluster.global_state.node_table()) == 2
    assert [n["Alive"] for n in cluster.cluster.global_state.node_table()].count(True) == 1
    print(f"a node lost mid-run: 6 rolls in {run.seconds:.1f} s")


def test_the_cluster_stops_by_its_handle_and_leaves_no_process(cluster):
    assert cluster.started
    left = cluster.stop()
    assert not left, f"processes of the cluster left running: {left}"
