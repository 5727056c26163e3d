"""The emulated servo bus in a process of its own, joined to its plant by a socket pair.

A plant steps its physics in the interpreter that runs it: in the plant's process, a servo
thread waits for the GIL while a physics step or a taxel sample holds it, and its statuses come
late by that much (docs/dynamixel.md, "The emulated wire"). A real XM430 answers from its own
microcontroller, whatever the robot's load. :class:`BusProcess` gives the servos that: an
:class:`~real.emulator.servo_bus.EmulatedBus` in a fresh interpreter
(``python -m real.emulator.bus_process``), which holds the servos' control tables and rules and
answers the pseudo-terminal, and a :class:`PlantLink` on each side of a socket pair, through
which the plant sends each joint's present state and receives its servo's goals.

The link names joints by their place in the bus's servo list (not their IDs, which the host may
write). The plant sends every physics step's present state (position in the motor's frame,
velocity, current, and its monotonic time stamp: system-wide on Linux, so the two processes
agree); the bus applies the latest before it handles what the host sent (and at least every
``period_s``, 2 ms, when the host is silent), and sends a servo's goals
(:class:`~real.emulator.servo.ServoGoals`) whenever they change.

Nothing listens on a network; the process is stopped by its own handle (:meth:`BusProcess.stop`)
and stops by itself when its parent goes away (its end of the pair closes).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import multiprocessing.connection
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence

from real.emulator.faults import FaultSpec
from real.emulator.servo import EmulatedServo, ServoGoals

#: How long the bus process may take to start and report its port, s (a fresh interpreter that
#: imports numpy and the emulator: about a second here, much longer on a loaded machine).
START_TIMEOUT_S = 60.0
#: How long a stop may take before the process is killed, s.
STOP_TIMEOUT_S = 5.0

Connection = multiprocessing.connection.Connection


class PlantLink:
    """One end of the link between a plant and the emulated servos of ``n`` joints.

    Plant side: :meth:`publish` and :meth:`goals`; bus side: :meth:`apply_present` and
    :meth:`send_goals`. Messages are small tuples; each side only keeps the latest of what it
    receives. Sending is thread-safe."""

    def __init__(self, conn: Connection, n: int) -> None:
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"a link needs at least one joint, got {n!r}")
        self.conn, self.n = conn, n
        self._send_lock = threading.Lock()
        self._goals: list[ServoGoals | None] = [None] * n
        self._sent: list[ServoGoals | None] = [None] * n
        self._present: tuple[float, list] | None = None
        self.stop_requested = threading.Event()
        self.closed = False  # the other end went away

    def send(self, message: tuple) -> None:
        with self._send_lock:
            self.conn.send(message)

    def drain(self) -> None:
        """Take every message waiting (non-blocking), keeping the latest of each kind."""
        try:
            while self.conn.poll(0):
                self.take(*self.conn.recv())
        except (EOFError, OSError):
            self.closed = True
            self.stop_requested.set()

    def take(self, kind: str, value: object) -> None:
        """Keep one received message (the link's own kinds; others are ignored)."""
        if kind == "present":
            self._present = value
        elif kind == "goals":
            for j, g in value:
                self._goals[j] = g
        elif kind == "stop":
            self.stop_requested.set()

    # plant side ---------------------------------------------------------------------------------
    def publish(self, stamp_s: float, joints: Sequence[tuple[float, int, int]]) -> None:
        """Every joint's present state (position in the motor's frame, velocity, current:
        control-table units) at monotonic time ``stamp_s``. ``OSError`` if the bus is gone."""
        if len(joints) != self.n:
            raise ValueError(f"{len(joints)} joints for a link of {self.n}")
        self.send(("present", (float(stamp_s),
                               [(float(p), int(v), int(c)) for p, v, c in joints])))

    def goals(self) -> list[ServoGoals | None]:
        """Every servo's goals as the bus last sent them, by joint (None before the first):
        one look at the link a physics step."""
        self.drain()
        return list(self._goals)

    # bus side -----------------------------------------------------------------------------------
    def apply_present(self, servos: Sequence[EmulatedServo]) -> None:
        """The latest present state the plant sent, into the servos (``set_present`` at the
        plant's stamp, so Overload times the load as the plant saw it)."""
        self.drain()
        if self._present is None:
            return
        stamp, joints = self._present
        self._present = None
        for servo, (pos, vel, cur) in zip(servos, joints, strict=True):
            servo.set_present(pos, vel, cur, now=stamp)

    def send_goals(self, servos: Sequence[EmulatedServo]) -> None:
        """The goals of every servo whose goals changed since they were last sent."""
        changed = []
        for j, servo in enumerate(servos):
            g = servo.goals()
            if g != self._sent[j]:
                changed.append((j, g))
                self._sent[j] = g
        if changed and not self.closed:
            try:
                self.send(("goals", changed))
            except OSError:
                self.closed = True
                self.stop_requested.set()


@dataclasses.dataclass(frozen=True)
class BusReport:
    """What the bus process says when it stops: instructions received by name, faults applied
    by kind, the bytes the servos put on the line, the error that stopped it (or None) and the
    priority it ran at."""

    counts: dict[str, int]
    injected: dict[str, int]
    bytes_sent: int
    error: str | None
    #: the scheduling the process got: "real-time (SCHED_FIFO n)", "nice n" or "normal"
    priority: str = "normal"


class BusProcess:
    """Emulated XM430s on a pseudo-terminal, answering from a process of their own.

    ``registers``: per joint, the raw values its servo starts with by item name (its ``id``
    among them), set over the factory state. ``faults`` / ``seed``: the bus's faults, drawn from
    ``numpy.random.default_rng([seed, 99, 1])`` (a plant's own draws, such as its taxel faults,
    stay apart). ``wire``: keep the line's time (:class:`~real.emulator.servo_bus.EmulatedBus`).

    :meth:`start` takes each joint's present state (as :meth:`PlantLink.publish` takes it),
    starts the process (its servos take that state, power on with Goal Position := Present
    Position, and answer) and returns the pty's slave path; :attr:`link` is then the plant's end
    of the link."""

    def __init__(self, registers: Sequence[Mapping[str, int]], *,
                 faults: FaultSpec | None = None, seed: int = 0, wire: bool = True) -> None:
        if not registers:
            raise ValueError("a bus process needs at least one servo")
        self.registers = [{str(k): int(v) for k, v in r.items()} for r in registers]
        self.faults = faults or FaultSpec()
        self.seed = int(seed)
        self.wire = bool(wire)
        self.port: str | None = None
        self.report: BusReport | None = None
        self.link: PlantLink | None = None
        self._proc: subprocess.Popen | None = None
        self._err = None  # the process's stderr, a temporary file

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def start(self, present: Sequence[tuple[float, int, int]], stamp_s: float) -> str:
        if self._proc is not None:
            raise RuntimeError("BusProcess already started")
        ours, theirs = socket.socketpair()
        env = dict(os.environ)
        # the child finds this package where the parent did (an editable install or a path)
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
        # its stderr in a file, not a pipe: a pipe nobody reads would stop the bus once full
        self._err = tempfile.TemporaryFile()
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "real.emulator.bus_process", "--fd",
                 str(theirs.fileno())], pass_fds=(theirs.fileno(),), env=env,
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._err)
        except BaseException:
            self._err.close()
            raise
        finally:
            theirs.close()
        conn = Connection(ours.detach())
        self.link = PlantLink(conn, len(self.registers))
        try:
            conn.send(("config", {"registers": self.registers, "faults": self.faults,
                                  "seed": self.seed, "wire": self.wire}))
            self.link.publish(stamp_s, present)
            deadline = time.monotonic() + START_TIMEOUT_S
            while True:  # its servos' goals come first, then its port
                if not conn.poll(max(0.0, deadline - time.monotonic())):
                    raise RuntimeError(f"the servo bus process gave no port in "
                                       f"{START_TIMEOUT_S} s")
                kind, value = conn.recv()
                if kind == "port":
                    break
                if kind == "failed":
                    raise RuntimeError(f"the servo bus process failed to start: {value}")
                self.link.take(kind, value)
        except (EOFError, OSError):
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(STOP_TIMEOUT_S)
            why = self._stderr()
            self._kill()
            raise RuntimeError(f"the servo bus process stopped while starting: {why}") from None
        except BaseException:
            self._kill()
            raise
        self.port = value
        return value

    def _stderr(self) -> str:
        """The process's last line on stderr once it has exited."""
        proc, err = self._proc, self._err
        if proc is None or err is None or err.closed or proc.poll() is None:
            return "(no message)"
        err.seek(0)
        text = err.read().decode(errors="replace").strip()
        return text.splitlines()[-1] if text else f"exit code {proc.returncode}"

    def error(self) -> str | None:
        """Why the bus stopped, if it did while running (None while it runs)."""
        if self.link is None:
            return None
        if self.link.closed or (self._proc is not None and self._proc.poll() is not None):
            return f"the servo bus process exited: {self._stderr()}"
        return None

    def stop(self) -> BusReport | None:
        """Stop the bus and its process (idempotent); returns its report when it gave one."""
        proc, link = self._proc, self.link
        if proc is None or link is None:
            return self.report
        try:
            link.send(("stop", None))
            while link.conn.poll(STOP_TIMEOUT_S):
                kind, value = link.conn.recv()
                if kind == "report":
                    self.report = BusReport(**value)
                    break
        except (EOFError, OSError):
            pass
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(STOP_TIMEOUT_S)
        self._kill()
        return self.report

    def _kill(self) -> None:
        proc, link = self._proc, self.link
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(STOP_TIMEOUT_S)
        if self._err is not None:
            self._err.close()
        if link is not None:
            link.conn.close()
        self._proc = None


#: The bus process's real-time priority when the system grants it (SCHED_FIFO, 1-99; a servo's
#: microcontroller answers whatever else runs, and so should its stand-in: a low one, above
#: every normal process and below the kernel's own threads). Else a nice of
#: :data:`NICE`, else the normal priority; :class:`BusReport` says which it got.
RT_PRIORITY = 10
NICE = -10
#: At real-time priority a sleeping thread wakes within tens of microseconds (no timer slack),
#: so the bus spins only the last 0.1 ms of a wait for the wire, s (assumption; it spins 1 ms
#: at normal priority).
RT_SPIN_S = 1e-4


def _raise_priority() -> str:
    """Ask for the priority a servo's stand-in should have (its threads inherit it)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
        return f"real-time (SCHED_FIFO {RT_PRIORITY})"
    except (AttributeError, OSError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, NICE)
        return f"nice {NICE}"
    except (AttributeError, OSError):
        return "normal"


def _serve(conn: Connection) -> int:
    """The bus process: servos and their bus until the parent says stop or goes away."""
    import gc

    import numpy as np

    from real.emulator.servo_bus import EmulatedBus

    kind, cfg = conn.recv()
    if kind != "config":
        raise RuntimeError(f"expected the configuration first, got {kind!r}")
    servos = []
    for regs in cfg["registers"]:
        servo = EmulatedServo()
        for name, raw in regs.items():
            servo.set_raw(name, raw)
        servos.append(servo)
    link = PlantLink(conn, len(servos))
    link.apply_present(servos)
    for servo in servos:
        servo.power_on()
    link.send_goals(servos)
    bus = EmulatedBus(servos, faults=cfg["faults"], rng=np.random.default_rng([cfg["seed"], 99, 1]),
                      default_plant=False, wire=cfg["wire"], switch_interval_s=None,
                      sync=(lambda: link.apply_present(servos), lambda: link.send_goals(servos)))
    priority = _raise_priority()
    if priority.startswith("real-time"):
        bus.spin_s = RT_SPIN_S
    port = bus.start()
    gc.freeze()  # the start-up heap out of the collector's scans (no pause mid-answer)
    link.send(("port", port))
    try:
        while not link.stop_requested.wait(0.05):
            if not bus.running:
                if not bus.vanished:
                    break  # its thread ended by an error
                link.drain()  # unplugged by the vanish fault: only the link's stop is left
    finally:
        bus.stop()
    err = None if bus.error is None else f"{type(bus.error).__name__}: {bus.error}"
    with contextlib.suppress(OSError):
        # plain values: this module is __main__ here, its classes do not unpickle as such there
        link.send(("report", {"counts": bus.counts, "injected": bus.injected,
                              "bytes_sent": bus.bytes_sent, "error": err,
                              "priority": priority}))
    if err is not None:
        print(f"servo bus: {err}", file=sys.stderr)
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m real.emulator.bus_process",
                                     description="The emulated servo bus of a BusProcess (started "
                                                 "by it, over the socket it passes).")
    parser.add_argument("--fd", type=int, required=True, help="the socket's file descriptor")
    args = parser.parse_args(argv)
    try:
        conn = Connection(args.fd)
    except (OSError, ValueError) as e:
        print(f"bus process: --fd {args.fd}: {e}", file=sys.stderr)
        return 2
    try:
        return _serve(conn)
    except (EOFError, OSError) as e:
        print(f"bus process: the link closed ({e or 'EOF'})", file=sys.stderr)
        return 1
    except Exception as e:
        print(f"bus process: {type(e).__name__}: {e}", file=sys.stderr)
        with contextlib.suppress(OSError):
            conn.send(("failed", f"{type(e).__name__}: {e}"))
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
