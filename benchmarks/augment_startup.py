"""Start-up and early memory of ``etroll augment`` against the size of the request: for each
requested number of rolls (default 10^3 and 10^6), the generator runs as a process with 2 local
workers for a fixed window (``--window`` s) and is then stopped; this measures the time until
the progress bar shows the first finished roll, the peak resident memory within that window
(VmHWM, read at the end of the window, of every process of the generator then running: the
driver, and the largest worker), and the master file's size; then it stops the generator with
SIGTERM (the generator's clean stop: exit 143, resumable) and checks the exit code.

The memory figures are peaks within the first ``--window`` s of each run only, not over a
whole run (a run of 10^6 rolls takes days): they show whether the request's size costs memory
up front, not what a run holds by its end. For the peak RSS of whole runs against their size,
see ``benchmarks/augment_memory.py``.

    python benchmarks/augment_startup.py [--rolls 1000 1000000] [--window 20] [--workers 2]

Targets (issue "datasets at scale"): the first roll is done within 5 s of the command starting,
for any request; memory flat within the window: the peak RSS within the first ``--window`` s of
the largest request at most 1.10x that of the smallest.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

#: Targets: seconds from the command's start to the first finished roll; peak RSS within the
#: first window of the largest request over the smallest's (dimensionless).
TARGET_FIRST_ROLL_S = 5.0
TARGET_MEMORY_RATIO = 1.10


def _tree(pid: int) -> list[int]:
    """``pid`` and its descendants (from /proc: Linux)."""
    children: dict[int, list[int]] = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += children.get(p, [])
    return out


def _hwm_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            m = re.search(r"^VmHWM:\s+(\d+) kB", f.read(), re.M)
    except OSError:
        return 0.0
    return int(m.group(1)) / 1024.0 if m else 0.0


def measure(n_rolls: int, workers: int, window_s: float, directory: Path) -> dict:
    out = directory / f"d{n_rolls}.h5"
    per_class = math.ceil(n_rolls / 3)
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "etroll", "augment", "--per-class",
                             str(per_class), "--workers", str(workers), "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    first: list[float] = []

    def watch() -> None:  # the tqdm bar: "  1/1000000 [..." once the first roll is done
        buf = ""
        while True:
            ch = proc.stderr.read(1)
            if not ch:
                return
            buf = (buf + ch)[-200:]
            if not first and re.search(r"\b([1-9]\d*)/\d+ \[", buf):
                first.append(time.perf_counter() - t0)

    reader = threading.Thread(target=watch, daemon=True)
    reader.start()
    deadline = t0 + window_s
    while time.perf_counter() < deadline and proc.poll() is None:
        time.sleep(0.1)
    pids = _tree(proc.pid)
    hwm = {p: _hwm_mb(p) for p in pids}
    master_kb = out.stat().st_size / 1024 if out.exists() else 0.0
    proc.send_signal(signal.SIGTERM)
    code = proc.wait(timeout=60)
    reader.join(timeout=5)
    workers_hwm = [v for p, v in hwm.items() if p != proc.pid]
    return {"rolls_requested": n_rolls, "first_roll_s": round(first[0], 2) if first else None,
            "driver_peak_rss_mb_in_window": round(hwm.get(proc.pid, 0.0), 1),
            "worker_peak_rss_mb_in_window": round(max(workers_hwm, default=0.0), 1),
            "master_kb_after_window": round(master_kb, 1), "window_s": window_s,
            "exit_code_after_sigterm": code}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--rolls", type=int, nargs="+", default=[1000, 1_000_000])
    ap.add_argument("--window", type=float, default=20.0, help="seconds each generator runs")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for n in args.rolls:
            row = measure(n, args.workers, args.window, Path(d))
            row["target_first_roll_s"] = TARGET_FIRST_ROLL_S
            row["target_met"] = bool(row["first_roll_s"] is not None
                                     and row["first_roll_s"] <= TARGET_FIRST_ROLL_S
                                     and row["exit_code_after_sigterm"] == 128 + signal.SIGTERM)
            rows.append(row)
            print(json.dumps(row))
    peak = [max(r["driver_peak_rss_mb_in_window"], r["worker_peak_rss_mb_in_window"])
            for r in rows]
    ratio = peak[-1] / peak[0] if peak[0] else float("nan")
    print(json.dumps({"rolls_requested": [r["rolls_requested"] for r in rows],
                      "window_s": args.window,
                      "peak_rss_mb_in_window": peak,
                      "memory_ratio_largest_to_smallest_in_window": round(ratio, 3),
                      "what": f"peak RSS (VmHWM) of the largest process within the first "
                      f"{args.window:g} s of each run, not over a whole run (whole runs: "
                      "benchmarks/augment_memory.py)",
                      "target_memory_ratio_in_window": TARGET_MEMORY_RATIO,
                      "target_met": bool(ratio <= TARGET_MEMORY_RATIO)}))


if __name__ == "__main__":
    main()
