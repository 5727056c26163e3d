"""The twin loop at 100 Hz over an emulated session: ``etroll emulate`` in its own process (the
simulated plant behind three emulated XM430s and the 45 Hz taxel stream, on pseudo-terminals),
mirrored live by :func:`twinmode.live.run_twin` in active mode (the code ``etroll twin --rate-hz
100`` runs): each tick one Sync Read, the taxel stream drained, the mirror stepped (PyBullet
plus the causal taxel model), the tick written to the session, the palm controller and the goal
writes, on the real dynamixel-sdk.

Table I runs over and over for ``--minutes`` in one session (its phases repeated; the object
stays in the hand), so the session's stream proves whether any 45 Hz sample was missed. A
session that fails (the object lost, a bus fault) ends its file; the benchmark restarts the
emulator and goes on, counting failures by kind. ``--quick``: the palm study once. Then one
Table I run (``--quick``: a palm study) is recorded on the same emulator with
:func:`real.record.run_hardware` (45 Hz, as ``etroll hw run``) and mirrored offline by
:func:`twinmode.mirror.replay`, timed against the run's own duration.

Measured, with ``time.perf_counter`` in wrappers (the library is not touched; the gripper,
the mirror and the session writer are wrapped where run_twin builds them):

- the twin's own compute per tick: the session's ``tick_s`` (taxel drain, mirror step, session
  write), split into the mirror's physics, its taxel model and the session write;
- the whole tick: from the start of ``state()`` (the Sync Read) to the end of the last goal write
  (the Sync Writes), split into the read, the twin's compute, the writes and the rest (palm
  controller, commands);
- missed 100 Hz deadlines (a deadline passed by a whole period), by cause;
- the taxel samples in the sessions' ``/taxel_stream`` against those the emulator itself counts
  as sent while the twin listened: the emulator (``etroll emulate``, run with a small hook that
  answers a query on its stdin with the plant's ``taxel_sent``: samples sent so far and the
  last one's device time) is asked right after the twin's taxel reader opened the port and
  right before it stops; the samples sent between the two answers are those with a device
  time in that window, and missed = the emulator's count in the window - the samples received
  with a device time in it (exact at the edges: the window is on the device clock). As a
  secondary check, one sample a period on the device clock from the first to the last
  received; and the reader's drops, gaps and malformed lines;
- the replay's speed: the run's duration over the replay's wall time.

    python benchmarks/twin_loop.py [--minutes 10] [--seed 0] [--quick]

Targets (issue 10): tick p99 under 5 ms, no missed 45 Hz sample, replay faster than 20x real
time; and no missed 100 Hz deadline. One JSON line per figure, each with its target and
``target_met``.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import json
import math
import os
import select
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from control_tick import Emulator, TimedGripper, missed_causes

import real.tactile
import twinmode.live
import twinmode.mirror
from real.hardware import HardwareConfig, HardwareGripper
from real.record import run_hardware, save_hardware_record
from real.tactile import NOMINAL_RATE_HZ
from twin.controllers import make_palm_controller
from twin.io import read_roll_file
from twin.procedure import PALM_STUDY, TABLE_I, ProcedureError
from twin.taxels import unit
from twinmode.session import SessionWriter, read_session

#: The twin loop's rate, Hz (issue 10).
RATE_HZ = 100.0
#: Target: the tick's 99th percentile, ms (issue 10).
TARGET_P99_MS = 5.0
#: Target: missed 100 Hz deadlines over the whole benchmark.
TARGET_MISSED_DEADLINES = 0
#: Target: 45 Hz taxel samples missed by the sessions (issue 10: none).
TARGET_MISSED_SAMPLES = 0
#: Target: the replay's speed, times real time (issue 10: faster than 20x).
TARGET_REPLAY_X = 20.0
#: Histogram bin edges of the tick times, ms (the last bins: a 100 Hz and a 45 Hz period).
BINS_MS = (0.0, 1.0, 2.0, 3.0, 5.0, 10.0, 1e3 / 45, math.inf)
OBJECT = "cylinder"
#: How long the emulator may take to answer a query of its sent taxel samples, s.
QUERY_TIMEOUT_S = 5.0

#: ``etroll emulate`` as the command runs it (its own main), plus a thread answering each line
#: on stdin with the plant's ``taxel_sent`` (real.plant.EmulatedETroll) as one JSON line.
_EMULATE = """
import json, sys, threading
import real.plant
from etroll.cli import main
plants = []
_start = real.plant.EmulatedETroll.start
def start(self):
    plants.append(self)
    return _start(self)
real.plant.EmulatedETroll.start = start
def answer():  # null: a plant without the counter (an older real.plant)
    for _ in sys.stdin:
        sent = getattr(plants[-1], "taxel_sent", None) if plants else (0, -1)
        sys.stdout.write(json.dumps({"sent": sent}) + "\\n")
        sys.stdout.flush()
threading.Thread(target=answer, daemon=True).start()
sys.exit(main(["emulate", "--seed", sys.argv[1]]))
"""


def host_config(port: str) -> HardwareConfig:
    """An emulator on the same machine: the SDK's 16 ms LATENCY_TIMER and two retries
    (``EmulatedETroll.host_config``): a reply window, not a delay."""
    return HardwareConfig(port=port, latency_timer_ms=16, retries=2)


class CountingEmulator(Emulator):
    """control_tick's emulator (``etroll emulate`` in its own process, stopped by its handle),
    which also says how many taxel samples it has sent (:meth:`taxel_sent`)."""

    STDIN = subprocess.PIPE

    def command(self, seed: int) -> list[str]:
        return [sys.executable, "-c", _EMULATE, str(seed)]

    def taxel_sent(self) -> tuple[int, int] | None:
        """(samples the emulator has sent, the last one's device time in us), or None if it
        does not answer within QUERY_TIMEOUT_S (or its plant has no such counter)."""
        try:
            self.proc.stdin.write("sent\n")
            self.proc.stdin.flush()
        except (OSError, ValueError):
            return None
        fd, buf = self.proc.stdout.fileno(), b""
        deadline = time.monotonic() + QUERY_TIMEOUT_S
        while not buf.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                return None
            chunk = os.read(fd, 4096)
            if not chunk:
                return None
            buf += chunk
        sent = json.loads(buf.decode().strip().splitlines()[-1])["sent"]
        return None if sent is None else (int(sent[0]), int(sent[1]))

    def stop(self) -> dict:
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
        return super().stop()


def windowed_reader(emu: CountingEmulator, window: dict) -> type:
    """run_twin's taxel reader, which asks the emulator for its sent count right after it has
    opened the port (pyserial flushes the input then) and right before it stops."""

    class WindowedReader(real.tactile.TaxelStreamReader):
        def start(self):
            out = super().start()
            window["start"] = emu.taxel_sent()
            return out

        def stop(self) -> None:
            if "start" in window and "end" not in window:
                window["end"] = emu.taxel_sent()
            super().stop()

    return WindowedReader


class TwinTimedGripper(TimedGripper):
    """control_tick's timed gripper with the rest of the gripper run_twin uses."""

    def start(self) -> TwinTimedGripper:
        self.g.start()
        return self

    def close(self):
        return self.g.close()

    def __getattr__(self, name: str):  # time_s, timing and anything else: the gripper's
        if name == "g":
            raise AttributeError(name)
        return getattr(self.g, name)


class Probe:
    """What the wrappers measured in one session, one entry per tick."""

    def __init__(self) -> None:
        self.gripper: TwinTimedGripper | None = None
        self.mirror_s: list[float] = []  # Mirror.step, whole
        self.mirror_cpu_s: list[float] = []  # its thread's CPU time (time.thread_time)
        self.sensor_s: list[float] = []  # its taxel model (the rest of it is the physics)
        self.observer_s: list[float] = []  # its observer (0 on a tick without a new sample)
        self.write_s: list[float] = []  # SessionWriter.add (a flush included when it runs)
        self.flush_s: list[float] = []  # the flushes alone


def timed_mirror(probe: Probe) -> type:
    class TimedMirror(twinmode.mirror.Mirror):
        def _observe(self, *a):
            t = time.perf_counter()
            super()._observe(*a)
            self._observer_s += time.perf_counter() - t

        def step(self, state, pulling, real_raw=None, fresh=True):
            self._observer_s = 0.0
            if "step" not in self.sensor.__dict__:  # this instance's sensor, once
                sense = self.sensor.step

                def timed_sense(*a):
                    t = time.perf_counter()
                    out = sense(*a)
                    probe.sensor_s.append(time.perf_counter() - t)
                    return out

                self.sensor.step = timed_sense
            t, c = time.perf_counter(), time.thread_time()
            out = super().step(state, pulling, real_raw, fresh)
            probe.mirror_cpu_s.append(time.thread_time() - c)
            probe.mirror_s.append(time.perf_counter() - t)
            probe.observer_s.append(self._observer_s)
            return out

    return TimedMirror


class TimedWriter(SessionWriter):
    probe: Probe

    def add(self, *a, **kw) -> None:
        t = time.perf_counter()
        super().add(*a, **kw)
        self.probe.write_s.append(time.perf_counter() - t)

    def flush(self) -> None:
        t = time.perf_counter()
        super().flush()
        self.probe.flush_s.append(time.perf_counter() - t)


@contextlib.contextmanager
def patched(obj, name: str, value):
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


def twin_session(emu: CountingEmulator, procedure, path: Path, out: dict
                 ) -> BaseException | None:
    """One run_twin session on ``emu``; what it measured goes into ``out``."""
    probe = Probe()
    window: dict = {}  # the emulator's (sent, device_us) as the twin starts and stops listening
    array, calibration = unit()

    def gripper(config):
        probe.gripper = TwinTimedGripper(HardwareGripper(config))
        return probe.gripper

    def writer(x0: float) -> SessionWriter:  # as etroll twin --rate-hz 100 writes it
        w = TimedWriter(
            path,
            n_taxels=array.params.n_taxels,
            rate_hz=RATE_HZ,
            object_name=OBJECT,
            mode="live-active",
            config={"benchmark": "twin_loop"},
            phase_names=[p.name for p in procedure.phases],
            calibration=calibration,
            used_channels=array.params.used_channels,
            x0_m=x0,
            flush_every=max(1, round(RATE_HZ)),
        )
        w.probe = probe
        return w

    with (
        patched(twinmode.live, "HardwareGripper", gripper),
        patched(twinmode.mirror, "Mirror", timed_mirror(probe)),
        patched(real.tactile, "TaxelStreamReader", windowed_reader(emu, window)),
    ):
        _, error = twinmode.live.run_twin(
            host_config(emu.servo_port),
            emu.taxel_port,
            OBJECT,
            writer,
            mode="active",
            procedure=procedure,
            palm=make_palm_controller("dynamic"),
            rate_hz=RATE_HZ,
        )
    if isinstance(error, KeyboardInterrupt):
        raise error
    out["sessions"] += 1
    if error is not None:
        kind = "object lost" if isinstance(error, ProcedureError) else type(error).__name__
        out["failures"].append(f"{kind}: {error}")
    if not path.exists():  # failed before its first tick: no session to compare against
        out["taxel_windows_without_session"] += "start" in window
        return error
    s = read_session(path)
    timed = probe.gripper
    n = min(
        len(s["tick_s"]),
        len(timed.ticks_s),
        len(probe.mirror_s),
        len(probe.mirror_cpu_s),
        len(probe.sensor_s),
        len(probe.observer_s),
        len(probe.write_s),
    )
    out["ticks_twin_s"] += list(s["tick_s"][:n])
    out["mirror_s"] += probe.mirror_s[:n]
    out["mirror_cpu_s"] += probe.mirror_cpu_s[:n]
    out["sensor_s"] += probe.sensor_s[:n]
    out["observer_s"] += probe.observer_s[:n]
    out["session_write_s"] += probe.write_s[:n]
    out["flush_s"] += probe.flush_s
    out["ticks_whole_s"] += timed.ticks_s[:n]
    out["read_s"] += timed.read_s[:n]
    out["bus_write_s"] += timed.write_s[:n]
    lateness = timed.g.timing.lateness_s
    out["lateness_s"] += lateness
    out["tick_index"] += list(range(n))
    out["tick_phase"] += [int(x) for x in s["phase"][:n]]
    start = 0  # the session's start: its first tick and the late ticks right after it
    while start < len(lateness) and lateness[start] > 0:
        start += 1
    out["missed_at_start"] += sum(1 for x in lateness[:start] if x >= 1.0 / RATE_HZ)
    out["missed"] += timed.g.timing.missed(1.0 / RATE_HZ)
    out["missed_by_cause"] = missed_causes(timed, lateness, 1.0 / RATE_HZ, out["missed_by_cause"])
    out["first_tick_ms"].append(round(float(timed.ticks_s[0]) * 1e3, 1) if timed.ticks_s else None)
    out["mode_switches"] += len(timed.switch_s)
    out["mode_switch_s"] += timed.switch_s
    out["session_s"] += float(s["t"][-1] - s["t"][0]) if len(s["t"]) > 1 else 0.0
    dev = np.asarray(s["taxel_stream"]["device_s"])
    st = s["taxel_stream_stats"]
    out["taxel_received"] += len(dev)
    start, end = window.get("start"), window.get("end")
    if start is not None and end is not None:
        dev_us = np.round(dev * 1e6).astype(np.int64)
        inside = int(((dev_us > start[1]) & (dev_us <= end[1])).sum())
        out["taxel_sent_in_window"] += end[0] - start[0]
        out["taxel_received_in_window"] += inside
        out["taxel_received_outside_window"] += len(dev) - inside
        out["taxel_windows"] += 1
    elif "start" in window:  # listened, but the emulator did not answer: not counted
        out["taxel_windows_unmeasured"] += 1
    if len(dev):
        steps = np.round(np.diff(dev) * NOMINAL_RATE_HZ).astype(int)
        out["taxel_expected"] += 1 + int(steps.sum())
        out["taxel_gap_samples"] += int(np.clip(steps - 1, 0, None).sum())
        out["taxel_backwards"] += int((steps < 1).sum())
    for k in ("dropped", "gaps", "missed", "malformed"):
        out[f"reader_{k}"] += int(st.get(k, 0))
    return error


def record(emu: Emulator, procedure, path: Path) -> str:
    """A run recorded as ``etroll hw run`` records it; how it ended."""
    rec, error = run_hardware(
        host_config(emu.servo_port),
        emu.taxel_port,
        OBJECT,
        procedure,
        make_palm_controller("dynamic"),
    )
    if rec.ticks < 2:
        return f"nothing recorded: {error}"
    save_hardware_record(rec, path, {})
    return rec.ended


def timed_replay(path: Path, ended: str) -> dict:
    """The recorded run mirrored offline (the emulator stopped), timed."""
    t = time.perf_counter()
    record = read_roll_file(path)
    read_s = time.perf_counter() - t
    t = time.perf_counter()
    session = twinmode.mirror.replay(record)
    replay_s = time.perf_counter() - t
    duration = float(record["t"][-1] - record["t"][0])
    return {
        "ended": ended,
        "ticks": int(len(session["t"])),
        "rate_hz": record["rate_hz"],
        "duration_s": round(duration, 2),
        "replay_s": round(replay_s, 3),
        "per_tick_ms": round(replay_s / len(session["t"]) * 1e3, 3),
        "read_file_s": round(read_s, 3),
        "times_real_time": round(duration / replay_s, 1),
    }


def dist(a_ms: np.ndarray) -> dict:
    if not a_ms.size:
        return {}
    r = lambda x: round(float(x), 3)  # noqa: E731
    return {
        "p50": r(np.percentile(a_ms, 50)),
        "p90": r(np.percentile(a_ms, 90)),
        "p99": r(np.percentile(a_ms, 99)),
        "max": r(a_ms.max()),
        "mean": r(a_ms.mean()),
    }


def histogram(a_ms: np.ndarray) -> dict:
    counts, _ = np.histogram(a_ms, bins=np.asarray(BINS_MS))
    labels = [
        f"{lo:g}-{hi:.3g}" if math.isfinite(hi) else f">={lo:.3g}"
        for lo, hi in zip(BINS_MS[:-1], BINS_MS[1:], strict=True)
    ]
    return dict(zip(labels, counts.tolist(), strict=True))


def tail_composition(total_ms: np.ndarray, parts: dict[str, np.ndarray]) -> dict:
    """The mean of each part over the slowest 1 % of ticks (those at or above the p99)."""
    if not total_ms.size:
        return {}
    tail = total_ms >= np.percentile(total_ms, 99)
    return {
        "ticks": int(tail.sum()),
        "total_ms": round(float(total_ms[tail].mean()), 3),
        **{f"{k}_ms": round(float(v[tail].mean()), 3) for k, v in parts.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0, help="the emulator's --seed")
    ap.add_argument("--quick", action="store_true", help="the palm study once, and its replay")
    args = ap.parse_args()
    command = "python benchmarks/twin_loop.py" + (
        " --quick" if args.quick else f" --minutes {args.minutes:g}"
    )
    out: dict = collections.defaultdict(int)
    for k in (
        "failures",
        "ticks_twin_s",
        "mirror_s",
        "mirror_cpu_s",
        "sensor_s",
        "observer_s",
        "session_write_s",
        "flush_s",
        "ticks_whole_s",
        "read_s",
        "bus_write_s",
        "lateness_s",
        "first_tick_ms",
        "mode_switch_s",
        "tick_index",
        "tick_phase",
    ):
        out[k] = []
    out["missed_by_cause"] = {}
    out["session_s"] = 0.0
    plant = collections.Counter()
    t0 = time.monotonic()
    end_at = t0 + args.minutes * 60.0
    replayed: dict = {}

    def stopped(emu: Emulator) -> None:
        stats = emu.stop()
        for k in ("plant_steps", "plant_late_steps", "taxel_samples_sent"):
            plant[k] += stats[k]
        plant["plant_max_lag_ms"] = max(plant["plant_max_lag_ms"], stats["plant_max_lag_ms"])

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        while True:
            emu = CountingEmulator(args.seed + out["emulators"])
            out["emulators"] += 1
            try:
                if args.quick:
                    procedure = PALM_STUDY
                else:  # Table I over and over, in one session, for the time left
                    left = end_at - time.monotonic()
                    reps = max(1, math.ceil(left / TABLE_I.nominal_duration_s()))
                    procedure = dataclasses.replace(TABLE_I, phases=TABLE_I.phases * reps)
                error = twin_session(emu, procedure, tmp / f"s{out['emulators']}.h5", out)
            finally:
                stopped(emu)
            if time.monotonic() >= end_at or (
                args.quick and (error is None or out["emulators"] >= 3)
            ):
                break
        twin_wall_s = time.monotonic() - t0
        for attempt in range(3):  # the recorded run, on a fresh plant as a first etroll hw run
            emu = Emulator(args.seed + 1000 + attempt)
            try:
                ended = record(emu, PALM_STUDY if args.quick else TABLE_I, tmp / "run.h5")
            finally:
                stopped(emu)
            if ended == "complete":
                break
        replayed = (
            timed_replay(tmp / "run.h5", ended) if (tmp / "run.h5").exists() else {"ended": ended}
        )
    ms = {
        k: np.asarray(out[k], dtype=float) * 1e3
        for k in (
            "ticks_twin_s",
            "mirror_s",
            "mirror_cpu_s",
            "sensor_s",
            "observer_s",
            "session_write_s",
            "ticks_whole_s",
            "read_s",
            "bus_write_s",
            "lateness_s",
            "flush_s",
            "mode_switch_s",
        )
    }
    twin_ms, whole_ms = ms["ticks_twin_s"], ms["ticks_whole_s"]
    physics = ms["mirror_s"] - ms["sensor_s"] - ms["observer_s"]
    other_twin = twin_ms - ms["mirror_s"]  # the taxel drain (and the first tick's setup)
    # the palm controller, the commands, the call overhead
    host = whole_ms - ms["read_s"] - ms["bus_write_s"] - twin_ms - ms["session_write_s"]
    run = {
        "rate_hz": RATE_HZ,
        "procedure": "palm_study" if args.quick else "table1_repeated",
        "minutes": round(twin_wall_s / 60.0, 2),
        "session_s": round(out["session_s"], 1),
        "ticks": int(twin_ms.size),
        "sessions": out["sessions"],
        "emulators_started": out["emulators"],
        "failures": out["failures"][:10],
        "failures_by_kind": dict(collections.Counter(f.split(":")[0] for f in out["failures"])),
        "bus": "dynamixel-sdk, LATENCY_TIMER 16 ms, 2 retries (an emulator on the same "
        "machine), on a pseudo-terminal whose emulated servos keep the wire's time at 1 Mbaud; "
        "one Fast Sync Read and one Bulk Write a tick",
        "plant_steps": plant["plant_steps"],
        "plant_late_steps": plant["plant_late_steps"],
        "plant_max_lag_ms": round(plant["plant_max_lag_ms"], 1),
        "cpus": os.cpu_count(),
        "load_avg_1_5_15_at_end": [round(x, 2) for x in os.getloadavg()],
    }
    lines = []

    twin_p99 = float(np.percentile(twin_ms, 99)) if twin_ms.size else math.nan
    parts_twin = {
        "mirror_physics": physics,
        "taxel_model": ms["sensor_s"],
        "observer": ms["observer_s"],
        "drain_and_rest": other_twin,
    }
    line = {
        "figure": "tick_twin_ms",
        "what": "the twin's own compute per tick (the session's "
        "tick_s: taxel drain and mirror step; the session write that follows is in the "
        "whole tick)",
        **dist(twin_ms),
        "histogram": histogram(twin_ms),
        "parts": {k: dist(v) for k, v in parts_twin.items()},
        "slowest_1pct": tail_composition(twin_ms, parts_twin),
        # the mirror step's wall time against its thread's CPU time: what the step computed,
        # and what it waited for a CPU the emulator's processes had
        "mirror_step_wall_ms": dist(ms["mirror_s"]),
        "mirror_step_cpu_ms": dist(ms["mirror_cpu_s"]),
        "session_flush_ms": dist(ms["flush_s"]),
        "first_tick_of_session_ms": out["first_tick_ms"],
        "target_p99_ms": TARGET_P99_MS,
        "target_met": bool(twin_p99 < TARGET_P99_MS),
    }
    if not line["target_met"] and line["slowest_1pct"]:
        t = line["slowest_1pct"]
        line["note"] = (
            f"p99 {twin_p99:.2f} ms over the {TARGET_P99_MS:g} ms target; in the slowest 1 % "
            f"(mean {t['total_ms']:.2f} ms): physics {t['mirror_physics_ms']:.2f}, taxel model "
            f"{t['taxel_model_ms']:.2f}, drain and the rest {t['drain_and_rest_ms']:.2f} ms "
            f"(against p50s of {line['parts']['mirror_physics']['p50']:.2f} and "
            f"{line['parts']['taxel_model']['p50']:.2f} ms: the same work, preempted; "
            f"{os.cpu_count()} CPUs shared with the emulator's plant). The mirror step's "
            f"own CPU time (time.thread_time) is p99 {line['mirror_step_cpu_ms']['p99']:.2f} ms "
            f"against its wall time's {line['mirror_step_wall_ms']['p99']:.2f} ms."
        )
    lines.append(line)

    whole_p99 = float(np.percentile(whole_ms, 99)) if whole_ms.size else math.nan
    parts_whole = {
        "sync_read": ms["read_s"],
        "twin": twin_ms,
        "session_write": ms["session_write_s"],
        "sync_write": ms["bus_write_s"],
        "host_rest": host,
    }
    tail = tail_composition(whole_ms, parts_whole)
    line = {
        "figure": "tick_whole_ms",
        "what": "the whole tick: start of the Sync Read to the end of the goal writes",
        **dist(whole_ms),
        "histogram": histogram(whole_ms),
        "parts": {k: dist(v) for k, v in parts_whole.items()},
        "slowest_1pct": tail,
        "target_p99_ms": TARGET_P99_MS,
        "target_met": bool(whole_p99 < TARGET_P99_MS),
    }
    if not line["target_met"] and tail:
        over = whole_ms >= TARGET_P99_MS
        stack = np.stack([parts_whole[k] for k in parts_whole])
        largest = collections.Counter(np.asarray(list(parts_whole))[stack[:, over].argmax(0)])
        line["over_target_by_largest_part"] = {k: int(largest.get(k, 0)) for k in parts_whole}
        worst = max(parts_whole, key=lambda k: tail[f"{k}_ms"])
        why = {
            "sync_read": "the emulated servos' replies to the Sync Read (the emulator's plant "
            "thread steps PyBullet at 240 Hz in its own process, on the same CPUs as the "
            "twin's mirror, while the SDK polls for the reply)",
            "sync_write": "the goal writes to the emulated servos",
            "twin": "the twin's own compute (the mirror's physics and taxel model)",
            "session_write": "the session's once-a-second flush to HDF5",
            "host_rest": "the palm controller and the commands",
        }[worst]
        line["note"] = (
            f"p99 {whole_p99:.2f} ms over the {TARGET_P99_MS:g} ms target, set by {why}. Of the "
            f"{int(over.sum())} ticks of {TARGET_P99_MS:g} ms or more, the largest part was: "
            + ", ".join(
                f"{k.replace('_', ' ')} {v}"
                for k, v in line["over_target_by_largest_part"].items()
                if v
            )
            + f". In the slowest 1 % (mean {tail['total_ms']:.2f} ms): Sync Read "
            f"{tail['sync_read_ms']:.2f}, twin {tail['twin_ms']:.2f}, session write "
            f"{tail['session_write_ms']:.2f}, Sync Write {tail['sync_write_ms']:.2f}, the rest "
            f"{tail['host_rest_ms']:.2f} ms. The twin's own p99: {twin_p99:.2f} ms; "
            f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at the end."
        )
    order = np.argsort(whole_ms)[::-1][:5]
    line["slowest_ticks"] = [
        {
            "tick": int(out["tick_index"][i]),
            "phase": int(out["tick_phase"][i]),
            "total_ms": round(float(whole_ms[i]), 2),
            **{f"{k}_ms": round(float(v[i]), 2) for k, v in parts_whole.items()},
        }
        for i in order
    ]
    lines.append(line)

    missed = int(out["missed"])
    lateness = ms["lateness_s"]
    lines.append(
        {
            "figure": "missed_deadlines_100hz",
            "missed": missed,
            "by_cause": out["missed_by_cause"],
            "at_session_start": int(out["missed_at_start"]),
            "late_ticks": int((lateness > 0).sum()),
            "lateness_ms": dist(lateness[lateness > 0]),
            "mode_switches": out["mode_switches"],
            "mode_switch_ms": dist(ms["mode_switch_s"]),
            "target_missed_deadlines": TARGET_MISSED_DEADLINES,
            "target_met": bool(whole_ms.size > 0 and missed <= TARGET_MISSED_DEADLINES),
        }
    )
    if missed > TARGET_MISSED_DEADLINES:
        c = out["missed_by_cause"]
        lines[-1]["note"] = (
            f"{missed} deadlines missed: {c.get('slow_tick', 0)} by a tick longer than the "
            f"10 ms period, {c.get('mode_switch', 0)} after a mode switch between ticks, "
            f"{c.get('other', 0)} by a late wake-up, {c.get('cascade', 0)} in the catch-up after "
            f"one of those (run_procedure keeps absolute deadlines). {out['missed_at_start']} of "
            "them at a session's start: its first tick builds the mirror's world and the session "
            f"file (first ticks {out['first_tick_ms']} ms) so that a replay starts identically."
        )

    # the emulator's own count of what it sent while the twin listened, against what arrived
    lost = int(out["taxel_sent_in_window"] - out["taxel_received_in_window"])
    lost_clock = int(out["taxel_expected"] - out["taxel_received"])  # gaps on the device clock
    lines.append(
        {
            "figure": "taxel_samples_45hz",
            "received": int(out["taxel_received_in_window"]),
            "sent_while_listening": int(out["taxel_sent_in_window"]),
            "missed": int(lost),
            "listening_windows": int(out["taxel_windows"]),
            "windows_unmeasured": int(out["taxel_windows_unmeasured"]),
            "windows_without_session": int(out["taxel_windows_without_session"]),
            "received_total": int(out["taxel_received"]),
            "received_outside_window": int(out["taxel_received_outside_window"]),
            "device_clock_check": {
                "expected": int(out["taxel_expected"]),
                "received": int(out["taxel_received"]),
                "missed": lost_clock,
                "what": "one sample a period on the device clock from the first to the last "
                "sample each session received (derived from the received samples: blind to "
                "samples lost at a session's edges)",
            },
            "gap_samples_device_clock": int(out["taxel_gap_samples"]),
            "reader_dropped": int(out["reader_dropped"]),
            "reader_gaps": int(out["reader_gaps"]),
            "reader_malformed": int(out["reader_malformed"]),
            "backwards": int(out["taxel_backwards"]),
            "sent_by_emulator_total": int(plant["taxel_samples_sent"]),
            "what": "sent while listening: the emulator's own count of the samples it sent "
            "between the twin's reader opening the port and its stop (asked of the emulator "
            "at both; a write the full pty buffer dropped counts as sent); received: the "
            "session's samples with a device time in that window; missed = sent - received. "
            "The emulator's total also counts the samples before and between sessions and "
            "the replayed run's",
            "target_missed": TARGET_MISSED_SAMPLES,
            "target_met": bool(
                out["taxel_received_in_window"] > 0
                and out["taxel_windows_unmeasured"] == 0
                and lost <= TARGET_MISSED_SAMPLES
                and out["reader_dropped"] == 0
                and out["reader_malformed"] == 0
            ),
        }
    )

    x = replayed.get("times_real_time")
    lines.append(
        {
            "figure": "replay",
            **replayed,
            "target_times_real_time": TARGET_REPLAY_X,
            "target_met": bool(x is not None and x > TARGET_REPLAY_X),
        }
    )

    for line in lines:
        line["run"] = (
            run if line is lines[0] else {"ticks": run["ticks"], "minutes": run["minutes"]}
        )
        line["command"] = command
        print(json.dumps(line))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
