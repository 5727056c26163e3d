"""The hardware control tick over an emulated session: ``etroll emulate`` in its own process
(the simulated plant behind three emulated XM430s and the taxel stream, both on pseudo-terminals),
driven by :class:`real.hardware.HardwareGripper` on the real dynamixel-sdk at 45 Hz.

The Table I procedure (``--quick``: the palm study once) runs over and over on the same emulator
for ``--minutes`` with the dynamic palm controller, the object staying in the hand from one run to
the next; a run that fails because the object was lost (a phase times out, ProcedureError)
restarts the emulator (a fresh plant, the object held again) and the benchmark goes on; so does
any other failure, counted by kind. A :class:`real.tactile.TaxelStreamReader` drains the taxel
stream at every tick, as ``etroll hw run`` does.

Measured per tick, with ``time.perf_counter`` around the calls in a wrapper of the gripper (the
library is not touched):

- the tick time: from the start of ``state()`` (one Sync Read) through the hook (taxel drain),
  the palm controller and the commands, to the end of the last goal write in ``advance()`` (one
  Sync Write per kind of goal; timed by wrapping the gripper's ``bus.write_goals``), before
  ``advance`` sleeps to the deadline;
- missed 45 Hz deadlines: ``gripper.timing.missed(1/45)`` (a deadline passed by a whole period);
- the work between ticks, outside the tick: the mode switches at a phase's start (operating mode,
  goal and torque written to a servo, several round trips), timed around ``command_finger_*``;
- the taxel samples received against those expected at the stream's nominal 45 Hz over the time
  the reader was open, and the ticks that found no new sample;
- the bytes each tick put on the line and read back (``ServoBus.traffic``, the host's own count),
  the wire time they take at the baud (10 bits a byte and each status's Return Delay Time, 0
  here: :mod:`real.budget`) and the host time, the rest of the tick.

One line per configuration: the servos' baud (the emulator's plant file sets it; Return Delay
Time 0, as ``etroll hw setup`` leaves them) and the tick's layout, ``compact`` (a Fast Sync Read
and one Bulk Write) or ``sync`` (a Sync Read and a Sync Write per kind of goal, the layout first
built).

    python benchmarks/control_tick.py [--minutes 2] [--baud 57600 1000000 3000000]
        [--layout compact sync] [--seed 0] [--quick]

``--minutes`` is per configuration; ``--quick`` runs the palm study once, at 1 Mbaud compact
unless ``--baud``/``--layout`` say otherwise.

Targets, at 1 Mbaud (the E-TRoll's bus): tick p99 under 5 ms (a ninth of the 22.2 ms period) and
no missed deadline. At 57600 the tick cannot keep time (:mod:`real.budget`): its line shows what
that costs.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import re
import select
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

from real.budget import BITS_PER_BYTE, DEFAULT_BAUD
from real.hardware import HardwareConfig, HardwareGripper
from real.tactile import NOMINAL_RATE_HZ, TaxelStreamReader
from twin.controllers import make_palm_controller
from twin.procedure import PALM_STUDY, TABLE_I, ProcedureError, run_procedure

#: Target: the tick's 99th percentile, ms (issue: a ninth of the 45 Hz period).
TARGET_P99_MS = 5.0
#: Target: missed 45 Hz deadlines over the whole benchmark.
TARGET_MISSED = 0
#: Histogram bin edges of the tick time, ms (the last bin: a whole 45 Hz period or more).
BINS_MS = (0.0, 1.0, 2.0, 3.0, 5.0, 10.0, 1e3 / 45, math.inf)
#: How long the emulator may take to print its two ports, s (it imports pybullet, builds the plant).
START_TIMEOUT_S = 60.0
#: How long SIGTERM may take before the emulator is killed, s.
STOP_TIMEOUT_S = 10.0


class Emulator:
    """``etroll emulate`` as a subprocess, stopped by its own Popen handle only."""

    #: the emulator's stdin (None: inherited; a subclass that talks to it: subprocess.PIPE)
    STDIN: int | None = None

    def command(self, seed: int) -> list[str]:
        """The emulator's command line."""
        plant = ["--plant", self.plant] if self.plant else []
        return [sys.executable, "-m", "etroll", "emulate", "--seed", str(seed), *plant]

    def __init__(self, seed: int, plant: str | None = None) -> None:
        self.plant = plant
        self._err = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(self.command(seed), stdin=self.STDIN,
                                     stdout=subprocess.PIPE, stderr=self._err, text=True,
                                     bufsize=1)
        try:
            self.servo_port, self.taxel_port = self._ports()
        except BaseException:
            self.stop()
            raise

    def _ports(self) -> tuple[str, str]:
        lines: list[str] = []
        deadline = time.monotonic() + START_TIMEOUT_S
        fd = self.proc.stdout.fileno()
        buf = b""
        while len(lines) < 2:
            left = deadline - time.monotonic()
            if left <= 0 or self.proc.poll() is not None:
                raise RuntimeError(f"etroll emulate printed no ports: {self.stderr()!r}")
            ready, _, _ = select.select([fd], [], [], left)
            if ready:
                chunk = os.read(fd, 4096)
                if not chunk:
                    continue
                buf += chunk
                *done, buf = buf.split(b"\n")
                lines += [ln.decode().strip() for ln in done if ln.strip()]
        return lines[0], lines[1]

    def stderr(self) -> str:
        self._err.seek(0)
        return self._err.read()

    def stop(self) -> dict:
        """SIGTERM, then SIGKILL after a timeout; what the emulator said about its plant loop."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc.stdout.close()
        text = self.stderr()
        self._err.close()
        m = re.search(r"stopped after (\d+) physics steps \((\d+) late, max lag ([\d.]+) ms\), "
                      r"(\d+) taxel samples", text)
        if not m:
            return {"plant_steps": 0, "plant_late_steps": 0, "plant_max_lag_ms": 0.0,
                    "taxel_samples_sent": 0, "stderr_tail": text[-300:]}
        return {"plant_steps": int(m[1]), "plant_late_steps": int(m[2]),
                "plant_max_lag_ms": float(m[3]), "taxel_samples_sent": int(m[4])}


class TimedGripper:
    """The gripper, with the tick timed around the calls run_procedure makes."""

    def __init__(self, gripper: HardwareGripper) -> None:
        self.g = gripper
        self.ticks_s: list[float] = []  # state() start -> end of the last goal write
        self.read_s: list[float] = []  # state() alone (the Sync Read and its conversion)
        self.write_s: list[float] = []  # the goal writes in advance() alone
        self.switch_s: list[float] = []  # command_finger_* calls that switched a mode
        self.bytes: list[int] = []  # per tick: bytes written and read on the line
        self.read_bytes: list[int] = []  # per tick: those of the state read
        self.stamps: list[float] = []  # per tick: the state's time (the run's clock), s
        self._traffic0 = 0
        self.after_switch: list[bool] = []  # per tick: a mode switch came just before it
        self._tick_start: float | None = None
        self._switched = False
        self._write_end = 0.0
        self._writing = 0.0
        write = gripper.bus.write_goals

        def timed_write(goals):
            t = time.perf_counter()
            write(goals)
            self._write_end = time.perf_counter()
            self._writing += self._write_end - t

        gripper.bus.write_goals = timed_write  # this instance only

    def state(self):
        self._traffic0 = sum(self.g.bus.traffic())
        self._tick_start = time.perf_counter()
        s = self.g.state()
        self.read_s.append(time.perf_counter() - self._tick_start)
        self.read_bytes.append(sum(self.g.bus.traffic()) - self._traffic0)
        self.stamps.append(s.time_s)
        return s

    def _command(self, fn, *args) -> None:
        modes = dict(self.g._modes)
        t = time.perf_counter()
        fn(*args)
        if self.g._modes != modes:
            self.switch_s.append(time.perf_counter() - t)
            self._switched = True

    def command_finger_position(self, finger, theta_rad, profile_velocity_rad_s) -> None:
        self._command(self.g.command_finger_position, finger, theta_rad, profile_velocity_rad_s)

    def command_finger_torque(self, finger, torque_nm) -> None:
        self._command(self.g.command_finger_torque, finger, torque_nm)

    def command_palm_width(self, width_m) -> None:
        self.g.command_palm_width(width_m)

    def advance(self, until_s: float) -> None:
        entered = time.perf_counter()
        self._write_end = entered  # no goal pending: the tick ends where advance starts
        self._writing = 0.0
        self.g.advance(until_s)
        if self._tick_start is not None:
            self.bytes.append(sum(self.g.bus.traffic()) - self._traffic0)
            self.ticks_s.append(max(self._write_end, entered) - self._tick_start)
            self.write_s.append(self._writing)
            self.after_switch.append(self._switched)
            self._tick_start = None
            self._switched = False


def missed_causes(timed: TimedGripper, lateness_s: list[float], period_s: float,
                  into: dict[str, int]) -> dict[str, int]:
    """Each missed deadline of a session by what came before it: the tick itself took a whole
    period (``slow_tick``), the previous tick was already late and the absolute deadlines have
    not been caught up yet (``cascade``), a mode switch ran between the ticks (``mode_switch``),
    else ``other`` (the sleep woke late). ``lateness_s`` and the wrapper's ticks are one per
    ``advance`` call, so they line up."""
    out = dict(into)
    for i, late in enumerate(lateness_s[:len(timed.ticks_s)]):
        if late < period_s:
            continue
        if timed.ticks_s[i] >= period_s:
            cause = "slow_tick"
        elif i > 0 and lateness_s[i - 1] > 0:
            cause = "cascade"
        elif timed.after_switch[i]:
            cause = "mode_switch"
        else:
            cause = "other"
        out[cause] = out.get(cause, 0) + 1
    return out


def session(seed: int, procedure, palm, end_at: float, once: bool, out: dict, *,
            baud: int = DEFAULT_BAUD, compact: bool = True, plant: str | None = None) -> bool:
    """One emulator: runs until ``end_at`` (monotonic) or one run with ``once``. Returns whether
    it ended by a failed run (the caller restarts the emulator)."""
    emu = Emulator(seed, plant)
    reader = TaxelStreamReader(emu.taxel_port)
    gripper = HardwareGripper(HardwareConfig(port=emu.servo_port, baud=baud,
                                             fast_sync_read=compact, bulk_write=compact))
    timed = TimedGripper(gripper)
    failed = False
    new_per_tick: list[int] = []
    opened = None
    device_s: list[float] = []  # device times of the first and last sample received

    def take(samples) -> int:
        if samples:
            if not device_s:
                device_s.append(samples[0].device_time_s)
            device_s[1:] = [samples[-1].device_time_s]
        return len(samples)

    def hook(k, state, phase) -> None:
        new_per_tick.append(take(reader.drain()))

    try:
        opened = time.monotonic()
        reader.start()
        reader.wait_for_first(10.0)
        take(reader.drain())
        gripper.start()
        while True:
            t_run = time.monotonic()
            try:
                run_procedure(timed, procedure, palm, on_sample=hook,
                              start_time_s=gripper.time_s)
                out["runs"] += 1
                out["run_s"].append(time.monotonic() - t_run)
            except ProcedureError as e:
                out["object_lost"] += 1
                out["failures"].append(f"object lost: {e}")
                failed = True
                break
            except Exception as e:  # counted by kind, then a fresh emulator
                out["other_failures"] += 1
                out["failures"].append(f"{type(e).__name__}: {e}")
                failed = True
                break
            if once or time.monotonic() >= end_at:
                break
    finally:
        closed = time.monotonic()
        gripper.close()
        try:
            take(reader.drain())
        except Exception:  # the stream went with the emulator; counted by stats() below
            pass
        stats = reader.stats()
        reader.stop()
        plant = emu.stop()
        out["emulators"] += 1
        out["ticks_s"] += timed.ticks_s
        out["bytes"] += timed.bytes
        out["read_bytes"] += timed.read_bytes
        gaps = np.diff(timed.stamps)  # within a session; a run's restart is one long gap
        out["stamp_gaps"] += gaps[gaps < 2.0 / procedure.rate_hz].tolist()
        out["switch_s"] += timed.switch_s
        out["missed_by_cause"] = missed_causes(timed, gripper.timing.lateness_s,
                                               1.0 / procedure.rate_hz, out["missed_by_cause"])
        out["read_s"] += timed.read_s
        out["write_s"] += timed.write_s
        out["missed"] += gripper.timing.missed(1.0 / procedure.rate_hz)
        out["lateness_s"] += gripper.timing.lateness_s
        out["bus_s"] += gripper.timing.bus_s
        out["new_per_tick"] += new_per_tick
        out["taxel_received"] += stats["samples"]
        if opened is not None:  # one sample a period while the reader ran (wall clock)
            out["taxel_expected_wall"] += int(round((closed - opened) * NOMINAL_RATE_HZ))
        if device_s:  # one a period between the first and the last received (device clock)
            out["taxel_expected"] += 1 + int(round((device_s[-1] - device_s[0])
                                                   * NOMINAL_RATE_HZ))
        for k in ("malformed", "dropped", "gaps", "missed"):
            out[f"taxel_{k}"] += stats[k]
        for k in ("plant_steps", "plant_late_steps", "taxel_samples_sent"):
            out[k] += plant[k]
        out["plant_max_lag_ms"] = max(out["plant_max_lag_ms"], plant["plant_max_lag_ms"])
    return failed


def measure(args, procedure, palm, baud: int, compact: bool, plant_dir: str) -> dict:
    """One configuration's line."""
    out: dict = {k: [] for k in ("ticks_s", "switch_s", "lateness_s", "bus_s", "new_per_tick",
                                 "failures", "run_s", "read_s", "write_s", "bytes",
                                 "stamp_gaps", "read_bytes")}
    out.update(dict.fromkeys(("runs", "object_lost", "other_failures", "emulators", "missed",
                              "taxel_received", "taxel_expected", "taxel_expected_wall",
                              "taxel_malformed",
                              "taxel_dropped", "taxel_gaps", "taxel_missed", "plant_steps",
                              "plant_late_steps", "taxel_samples_sent"), 0))
    out["plant_max_lag_ms"] = 0.0
    out["missed_by_cause"] = {}
    plant = os.path.join(plant_dir, f"plant_{baud}.toml")
    with open(plant, "w") as f:  # the servos as etroll hw setup leaves them, at this baud
        f.write(f"[plant]\nreturn_delay_us = 0\n[hardware]\nbaud = {baud}\n")
    t0 = time.monotonic()
    end_at = t0 + args.minutes * 60.0
    while True:
        failed = session(args.seed + out["emulators"], procedure, palm, end_at, args.quick, out,
                         baud=baud, compact=compact, plant=plant)
        if args.quick and not failed:
            break
        if time.monotonic() >= end_at or (args.quick and out["emulators"] >= 3):
            break
    wall_s = time.monotonic() - t0
    ticks = np.asarray(out["ticks_s"]) * 1e3
    lateness = np.asarray(out["lateness_s"]) * 1e3
    new = np.asarray(out["new_per_tick"], dtype=int)
    nbytes = np.asarray(out["bytes"], dtype=float)
    bus_ms = (np.asarray(out["read_s"]) * 1e3, np.asarray(out["write_s"]) * 1e3)
    wire = nbytes * BITS_PER_BYTE / baud * 1e3  # the line busy a tick (Return Delay Time 0)
    # the state read waits for its own bytes on the wire; a Bulk Write has no answer, so the
    # host does not wait for its bytes (they are still on the line when the tick ends)
    read_wire = np.asarray(out["read_bytes"], dtype=float) * BITS_PER_BYTE / baud * 1e3
    counts, _ = np.histogram(ticks, bins=np.asarray(BINS_MS))
    labels = [f"{lo:g}-{hi:.3g}" if math.isfinite(hi) else f">={lo:.3g}"
              for lo, hi in zip(BINS_MS[:-1], BINS_MS[1:], strict=True)]
    p99 = float(np.percentile(ticks, 99)) if ticks.size else math.nan
    missed = int(out["missed"])
    r = lambda x: round(float(x), 3)  # noqa: E731

    def spread(a: np.ndarray) -> dict:
        return {"p50": r(np.percentile(a, 50)), "p99": r(np.percentile(a, 99)),
                "max": r(a.max())} if a.size else {}

    applies = baud == DEFAULT_BAUD and compact
    quick = " --quick" if args.quick else f" --minutes {args.minutes:g}"
    return {
        "baud": baud, "layout": "compact" if compact else "sync",
        "procedure": "palm_study" if args.quick else "table1", "palm": "dynamic",
        "minutes": round(wall_s / 60.0, 2), "runs_completed": out["runs"],
        "run_s_median": r(np.median(out["run_s"])) if out["run_s"] else None,
        "emulators_started": out["emulators"], "object_lost": out["object_lost"],
        "other_failures": out["other_failures"],
        "failures_by_kind": dict(collections.Counter(f.split(":")[0] for f in out["failures"])),
        "failures": out["failures"][:10],
        "ticks": int(ticks.size),
        "tick_p50_ms": r(np.percentile(ticks, 50)) if ticks.size else None,
        "tick_p99_ms": r(p99), "tick_max_ms": r(ticks.max()) if ticks.size else None,
        "tick_mean_ms": r(ticks.mean()) if ticks.size else None,
        "tick_histogram_ms": dict(zip(labels, counts.tolist(), strict=True)),
        # what the line carried a tick and the time it kept the line busy at the baud; the
        # host's own work (taxel drain, palm controller, commands: Python outside the bus
        # calls); and what the state read took beyond its wire time, the transport: the SDK,
        # the pseudo-terminal and the emulator's own latency (a real bus puts the USB
        # adapter's latency there instead)
        "bytes_per_tick": spread(nbytes), "wire_ms": spread(wire),
        **{f"{name}_ms": spread(a)
           for name, a in (("read", bus_ms[0]), ("write", bus_ms[1]),
                           ("host", ticks - bus_ms[0] - bus_ms[1]),
                           ("transport", bus_ms[0] - read_wire))
           if a.size and a.size == ticks.size == read_wire.size},
        # the samples' spacing: the share within 1 ms of the period (the stamp is when the
        # state read was sent, a fixed point of the tick)
        "stamps_within_1ms_of_period": r(np.mean(np.abs(np.asarray(out["stamp_gaps"])
                                                        - 1.0 / procedure.rate_hz) < 1e-3))
        if out["stamp_gaps"] else None,
        "missed_deadlines": missed, "missed_by_cause": out["missed_by_cause"],
        "late_ticks": int((lateness > 0).sum()),
        "lateness_max_ms": r(lateness.max()) if lateness.size else 0.0,
        "library_bus_p99_ms": r(np.percentile(out["bus_s"], 99) * 1e3) if out["bus_s"] else None,
        "mode_switches": len(out["switch_s"]),
        "mode_switch_max_ms": r(max(out["switch_s"]) * 1e3) if out["switch_s"] else None,
        "taxel_received": int(out["taxel_received"]),
        "taxel_expected": int(out["taxel_expected"]),
        "taxel_received_ratio": r(out["taxel_received"] / max(out["taxel_expected"], 1)),
        "taxel_expected_wall": int(out["taxel_expected_wall"]),
        "taxel_sent_by_emulator": int(out["taxel_samples_sent"]),
        "taxel_malformed": int(out["taxel_malformed"]), "taxel_dropped": int(out["taxel_dropped"]),
        "taxel_gaps": int(out["taxel_gaps"]), "taxel_missed": int(out["taxel_missed"]),
        "ticks_without_new_taxel": int((new == 0).sum()),
        "ticks_with_2plus_taxel": int((new >= 2).sum()),
        "plant_steps": int(out["plant_steps"]), "plant_late_steps": int(out["plant_late_steps"]),
        "plant_max_lag_ms": r(out["plant_max_lag_ms"]),
        "load_avg_1_5_15_at_end": [round(x, 2) for x in os.getloadavg()],
        "target_p99_ms": TARGET_P99_MS, "target_missed_deadlines": TARGET_MISSED,
        "target_applies": applies,  # the targets are the 1 Mbaud compact tick's
        "target_met": bool(applies and ticks.size > 0 and p99 < TARGET_P99_MS
                           and missed <= TARGET_MISSED),
        "command": f"python benchmarks/control_tick.py --baud {baud} --layout "
                   f"{'compact' if compact else 'sync'}{quick}",
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--minutes", type=float, default=2.0, help="per configuration")
    ap.add_argument("--baud", type=int, nargs="+", default=None,
                    help="the servos' rates (default 57600 1000000 3000000; --quick: 1000000)")
    ap.add_argument("--layout", nargs="+", choices=("compact", "sync"), default=None,
                    help="the tick's packets (default both; --quick: compact)")
    ap.add_argument("--seed", type=int, default=0, help="the emulator's --seed")
    ap.add_argument("--quick", action="store_true", help="the palm study once (~15 s)")
    args = ap.parse_args()
    bauds = args.baud or ([DEFAULT_BAUD] if args.quick else [57600, DEFAULT_BAUD, 3_000_000])
    layouts = args.layout or (["compact"] if args.quick else ["compact", "sync"])
    procedure = PALM_STUDY if args.quick else TABLE_I
    palm = make_palm_controller("dynamic")
    with tempfile.TemporaryDirectory() as plant_dir:
        # the 1 Mbaud compact line first: the table's figure (docs/performance_table.py)
        for baud in sorted(bauds, key=lambda b: b != DEFAULT_BAUD):
            for layout in layouts:
                print(json.dumps(measure(args, procedure, palm, baud, layout == "compact",
                                         plant_dir)), flush=True)


if __name__ == "__main__":
    main()
