"""Run one benchmark and keep what it printed: its JSON lines, the command exactly as run, when,
how long, on which machine and under what load, in ``DIR/NAME.json`` (default docs/benchmarks),
the file docs/performance.md's table is rendered from (``python docs/make_figures.py --only
performance``).

    python benchmarks/record.py NAME.py [ARGS...] [--out-dir DIR]
    python benchmarks/record.py --from-lines FILE --date DATE NAME.py [ARGS...]

The second form records an earlier run whose lines the benchmark itself kept (its
``--json-out FILE``: an hour-long run is not run again to be recorded): ``ARGS`` are the
arguments that run had, ``DATE`` when it ran (UTC, ``YYYY-MM-DDTHH:MM:SSZ``); the record says
``"from_lines": FILE`` and has no duration or load.

``ARGS`` go to the benchmark. ``--out-dir DIR`` is this script's own when it comes before
``NAME.py`` or as the last two arguments; a benchmark that takes an ``--out-dir`` of its own
(collect_emulated_rolls.py) gets it when this script's is given first:
``record.py --out-dir docs/benchmarks collect_emulated_rolls.py --out-dir rolls``.

The benchmark's stderr passes through; its stdout must be JSON objects, one a line. A benchmark
that exits non-zero, prints a line that is not a JSON object, or prints nothing, is not
recorded: one line on stderr says why, and this script exits non-zero. The record replaces an
existing regular file atomically; anything else at the destination is refused before the run.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
DEFAULT_OUT_DIR = ROOT / "docs" / "benchmarks"


def machine() -> str:
    """This machine in one line: CPU model, logical cores, RAM, OS and Python."""
    cpu = platform.processor() or platform.machine() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("model name", "Hardware", "Model") and value.strip():
                cpu = value.strip()
                break
    except OSError:
        pass
    ram = "RAM unknown"
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                ram = f"{int(line.split()[1]) / 2**20:.1f} GiB RAM"
                break
    except (OSError, ValueError, IndexError):
        pass
    return (f"{cpu}, {os.cpu_count()} logical cores, {ram}, "
            f"{platform.system()} {platform.release()}, Python {platform.python_version()}")


def load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


#: ``--from-lines FILE --date DATE`` (an earlier run's kept lines), set by :func:`parse_args`
EARLIER: dict[str, str] = {}


def parse_args(argv: list[str]) -> tuple[str, list[str], Path]:
    """(benchmark file name, its arguments, the output directory); SystemExit(2) on a misuse."""
    out_dir: str | None = None
    rest = list(argv)
    EARLIER.clear()
    while rest and rest[0].startswith("-"):
        opt = rest.pop(0)
        if opt in ("-h", "--help"):
            print(__doc__)
            raise SystemExit(0)
        if opt == "--out-dir" and rest:
            out_dir = rest.pop(0)
        elif opt.startswith("--out-dir="):
            out_dir = opt.split("=", 1)[1]
        elif opt in ("--from-lines", "--date") and rest:
            EARLIER[opt[2:].replace("-", "_")] = rest.pop(0)
        else:
            raise SystemExit(f"record.py: error: unknown option {opt!r} before NAME.py")
    if not rest:
        raise SystemExit("record.py: error: name the benchmark")
    name, args = Path(rest[0]).name, rest[1:]
    if out_dir is None and len(args) >= 2 and args[-2] == "--out-dir":
        out_dir, args = args[-1], args[:-2]
    elif out_dir is None and args and args[-1].startswith("--out-dir="):
        out_dir, args = args[-1].split("=", 1)[1], args[:-1]
    if not name.endswith(".py") or name == Path(__file__).name or not (BENCH / name).is_file():
        known = ", ".join(sorted(p.name for p in BENCH.glob("*.py") if p.name != "record.py"))
        raise SystemExit(f"record.py: error: no benchmark {rest[0]!r} (one of: {known})")
    if out_dir == "":
        raise SystemExit("record.py: error: empty --out-dir")
    if EARLIER and set(EARLIER) != {"from_lines", "date"}:
        raise SystemExit("record.py: error: --from-lines FILE needs --date DATE, and back")
    if EARLIER:
        try:
            datetime.datetime.strptime(EARLIER["date"], "%Y-%m-%dT%H:%M:%SZ")
        except ValueError:
            raise SystemExit(f"record.py: error: --date {EARLIER['date']!r}: give UTC as "
                             "YYYY-MM-DDTHH:MM:SSZ") from None
    return name, args, Path(out_dir) if out_dir is not None else DEFAULT_OUT_DIR


def parse_lines(stdout: str) -> list[dict]:
    """The benchmark's stdout as JSON objects, blank lines skipped; ValueError naming the first
    line that is not one, or when there is none."""
    lines = []
    for i, text in enumerate(stdout.splitlines(), 1):
        if not text.strip():
            continue
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = None
        if not isinstance(value, dict):
            raise ValueError(f"stdout line {i} is not a JSON object: {text[:80]!r}")
        lines.append(value)
    if not lines:
        raise ValueError("it printed no JSON line")
    return lines


def record(name: str, args: list[str], out_dir: Path) -> Path:
    """Run ``benchmarks/NAME`` with ``args`` and write its record; RuntimeError (one line) when
    the benchmark fails or prints what is not JSON, OutputError when the file cannot be
    written (checked before the run)."""
    sys.path.insert(0, str(ROOT))
    from common.files import check_output_dir, write_text_atomically

    dest_name = Path(name).stem + ".json"
    check_output_dir(out_dir, [dest_name])
    command = shlex.join(["python", f"benchmarks/{name}", *args])
    started = datetime.datetime.now(datetime.UTC)
    load_start = load_average()
    t0 = time.perf_counter()
    # stderr inherited: the benchmark's progress and errors show as they come
    proc = subprocess.run([sys.executable, str(BENCH / name), *args], stdout=subprocess.PIPE,
                          stdin=subprocess.DEVNULL, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{command} exited with {proc.returncode}")
    try:
        lines = parse_lines(proc.stdout)
    except ValueError as e:
        raise RuntimeError(f"{command}: {e}") from None
    rec = {"benchmark": name, "command": command,
           "date": started.strftime("%Y-%m-%dT%H:%M:%SZ"), "seconds": round(seconds, 2),
           "machine": machine(), "load_average": [load_start, load_average()], "lines": lines}
    out_dir.mkdir(parents=True, exist_ok=True)
    return write_text_atomically(out_dir / dest_name, dumps(rec))


def record_earlier(name: str, args: list[str], out_dir: Path, lines_file: str,
                   date: str) -> Path:
    """The record of an earlier run of ``benchmarks/NAME`` with ``args`` whose JSON lines the
    benchmark kept in ``lines_file`` (its ``--json-out``), made at ``date``."""
    sys.path.insert(0, str(ROOT))
    from common.files import check_output_dir, input_problem, write_text_atomically

    dest_name = Path(name).stem + ".json"
    check_output_dir(out_dir, [dest_name])
    why = input_problem(lines_file)
    if why is not None:
        raise RuntimeError(f"--from-lines {lines_file}: {why}")
    try:
        lines = parse_lines(Path(lines_file).read_text())
    except ValueError as e:
        raise RuntimeError(f"--from-lines {lines_file}: {e}") from None
    rec = {"benchmark": name, "command": shlex.join(["python", f"benchmarks/{name}", *args]),
           "date": date, "seconds": None, "machine": machine(), "load_average": None,
           "from_lines": lines_file, "lines": lines}
    out_dir.mkdir(parents=True, exist_ok=True)
    return write_text_atomically(out_dir / dest_name, dumps(rec))


def dumps(rec: dict) -> str:
    """The record as JSON, a field a line and a benchmark's line a line (readable diffs)."""
    head = [f" {json.dumps(k)}: {json.dumps(v)}" for k, v in rec.items() if k != "lines"]
    lines = ",\n".join(f"  {json.dumps(x)}" for x in rec["lines"])
    return "{\n" + ",\n".join(head) + ',\n "lines": [\n' + lines + "\n ]\n}\n"


def main(argv: list[str] | None = None) -> int:
    name, args, out_dir = parse_args(sys.argv[1:] if argv is None else argv)
    sys.path.insert(0, str(ROOT))
    from common.files import OutputError

    try:
        path = (record_earlier(name, args, out_dir, EARLIER["from_lines"], EARLIER["date"])
                if EARLIER else record(name, args, out_dir))
    except (RuntimeError, OutputError) as e:
        print(f"record.py: nothing recorded: {e}", file=sys.stderr)
        return 1
    print(f"written to {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
