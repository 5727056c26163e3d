"""The Ray backend of the generator: shards as Ray tasks on a cluster (or a local instance),
each returning its arrays for the driver to write, so the cluster needs no shared disk.

Ray is checked and connected before any output file is created; a cluster address on this
machine and a local instance are kept on the loopback interface.
"""

from __future__ import annotations

import os
import signal
import socket
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from augment.errors import CodeMismatchError, GeneratorError
from augment.simulate import SIM_PACKAGES, compute_shard, write_shard
from common.jobs import SigTerm
from common.pool import bounded

if TYPE_CHECKING:
    from augment.generate import Plan

#: How long a Ray cluster address may take to accept a TCP connection, in seconds.
RAY_CONNECT_TIMEOUT_S = 3.0


def ray_host_port(address: str) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise GeneratorError(f"--ray-address {address!r}: expected HOST:PORT of a Ray cluster's "
                             "head node (e.g. 127.0.0.1:6379)")
    return host, int(port)


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@contextmanager
def ray_session(address: str | None, workers: int) -> Iterator[object]:
    """Ray, connected to the cluster at ``address`` (or to a new local instance of ``workers``
    CPUs), before any output file exists; shut down on exit if started here. Raises
    :class:`GeneratorError` (one line) for a malformed, unreachable or refusing address."""
    if address is not None:
        host, port = ray_host_port(address)
        try:  # fail in seconds, not after Ray's minutes of retries
            socket.create_connection((host, port), timeout=RAY_CONNECT_TIMEOUT_S).close()
        except OSError as e:
            reason = "timed out" if isinstance(e, TimeoutError) else (e.strerror or str(e))
            raise GeneratorError(f"cannot reach the Ray cluster at {address}: {reason}"
                                 ) from None
    loopback = address is None or _is_loopback(host)
    saved_env = os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")
    if loopback:
        # Ray replaces a loopback address by the host's network address, and binds a local
        # instance's servers to it; with this setting it stays on 127.0.0.1.
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    try:
        import ray
    except ImportError:
        raise GeneratorError("the ray backend needs the cluster extra: "
                             "pip install 'etroll-twin[cluster]'") from None
    import logging

    from ray._private import ray_constants

    saved_flag = getattr(ray_constants, "ENABLE_RAY_CLUSTER", None)
    if loopback and saved_flag is not None:
        ray_constants.ENABLE_RAY_CLUSTER = False  # ray imported before: read at import
    started = False
    # one connection attempt (~40 s against a port that is not a Ray head), not Ray's ~20;
    # the caller's own setting wins
    saved_wait = os.environ.get("RAY_gcs_server_port_wait_time_s")
    if address is not None and saved_wait is None:
        os.environ["RAY_gcs_server_port_wait_time_s"] = "1"
    try:
        if not ray.is_initialized():
            kw: dict = {"address": address} if address else {"num_cpus": workers}
            try:
                ray.init(include_dashboard=False, log_to_driver=False,
                         logging_level=logging.WARNING, **kw)
            except SystemExit as e:  # Ray's own SIGTERM handler, during the connection
                raise GeneratorError(f"stopped (exit {e.code}) while connecting to Ray; nothing "
                                     "written") from None
            except Exception as e:
                line = (str(e).strip().splitlines() or [type(e).__name__])[0]
                raise GeneratorError(f"cannot connect to the Ray cluster at "
                                     f"{address or 'a new local instance'}: {line}") from None
            started = True
        yield ray
    finally:
        if started:
            ray.shutdown()
        if address is not None and saved_wait is None:
            os.environ.pop("RAY_gcs_server_port_wait_time_s", None)
        if loopback:
            if saved_flag is not None:
                ray_constants.ENABLE_RAY_CLUSTER = saved_flag
            if saved_env is None:
                os.environ.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)
            else:
                os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = saved_env


def run_ray(ray, plan: Plan, workers: int, on_done: Callable[[int], None]) -> None:
    """Shards as Ray tasks; each returns its arrays and the driver writes the shard (the
    cluster needs no shared disk). A task whose worker process or node dies is run again, up to
    ``retries`` times (a roll follows from (seed, index), so a rerun gives the same arrays; the
    driver writes a shard once, when its task's result arrives); an error raised by the
    simulation itself is not retried."""
    retries = 3
    task = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(compute_shard)
    cfg_dict = ray.put(plan.cfg.to_dict())
    in_flight = 2 * max(1, int(ray.cluster_resources().get("CPU", workers or 1)))
    digest = plan.cfg.digest()
    from common.code import code_digest

    code = code_digest(SIM_PACKAGES)
    lost = (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
            ray.exceptions.LocalRayletDiedError, ray.exceptions.ObjectLostError,
            ray.exceptions.OutOfMemoryError)

    # Ray turns an exception raised by a signal handler inside its calls into a plain
    # KeyboardInterrupt: a SIGTERM must still stop the run as SIGTERM (exit 143, not 130)
    sigterm: list[int] = []
    main = threading.current_thread() is threading.main_thread()
    before = signal.getsignal(signal.SIGTERM) if main else None

    def note_sigterm(signum, frame) -> None:
        sigterm.append(signum)
        if callable(before):
            before(signum, frame)

    def call(fn, *args, **kw):
        try:
            return fn(*args, **kw)
        except KeyboardInterrupt:
            if sigterm:
                raise SigTerm() from None
            raise

    def result(ref) -> dict:
        try:
            return call(ray.get, ref)
        except CodeMismatchError as e:  # Ray's task error subclasses the task's own
            raise GeneratorError(str(getattr(e, "cause", e))) from None
        except lost as e:
            line = (str(e).strip().splitlines() or [""])[0]
            raise GeneratorError(f"a Ray task was lost and not recovered ({type(e).__name__}:"
                                 f" {line}); the finished shards are kept: rerun the same "
                                 "command to resume") from None

    def write(k: int, arrays: dict) -> None:
        write_shard(plan.path(k), arrays, digest, *plan.span(k), part=plan.parts.get(k))
        on_done(k)

    def submit(k: int):
        start, stop = plan.span(k)
        part = plan.parts.get(k)
        return task.remote(cfg_dict, part[0] if part else start, stop, plan.samples, code)

    if callable(before):
        signal.signal(signal.SIGTERM, note_sigterm)
    try:
        bounded(plan.todo, in_flight,
                 submit, result,
                 lambda pending: call(ray.wait, pending, num_returns=1)[0], write)
    finally:
        if callable(before):
            signal.signal(signal.SIGTERM, before)
