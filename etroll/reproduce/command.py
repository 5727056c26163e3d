"""The ``etroll reproduce`` command: its arguments, the parts run in order, and the manifest
that makes a rerun resume: a part whose digest is unchanged and whose outputs are all there is
reused; an interrupted run keeps every finished part and says the command that resumes."""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common.cli import (
    CliError,
    nonneg_int,
    output_dir,
    plural,
    positive_int,
    whole_number,
    wrote,
)
from common.jobs import Interrupted
from etroll.reproduce.document import build_report
from etroll.reproduce.parts import OBJECTS, Context, Part, PartError, parts_of

MANIFEST_FORMAT = "etroll-reproduce"
MANIFEST_VERSION = 1
REPORT_FILES = ("report.html", "report.md", "manifest.json")
DEFAULT_SEED = 0
DEFAULT_CV = 3  # the paper's three folds


class Stopped(Interrupted):
    """Ctrl-C or SIGTERM stopped the run; the finished parts are kept in the manifest."""

    def __init__(self, signum: int, command: str, finished: int, total: int) -> None:
        super().__init__(signum, command, finished, total)
        self.command, self.finished, self.total = command, finished, total

    def __str__(self) -> str:
        resume = (f"to resume from {plural(self.finished, 'finished part')} of {self.total}"
                  if self.finished else "to start again (no part had finished)")
        return f"{self.what_stopped}; rerun `{self.command}` {resume}"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="the paper end to end, as one HTML and Markdown report",
                       description="Run the paper end to end on the embedded default: the palm "
                       "study (Fig. 2), a snapshot strip (Fig. 5), a Table I roll of each object "
                       "with its Fig. 10, the 90-roll dataset, Table III with the confusion "
                       "matrix (Figs. 12, 13), and the twin against the emulated E-TRoll; write "
                       "DIR/report.html and DIR/report.md with every number beside the paper's. "
                       "A rerun reuses the parts whose settings did not change.")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for the report")
    p.add_argument("--quick", action="store_true",
                   help="a small run (3 rolls per class instead of 30) for checks")
    p.add_argument("--seed", type=nonneg_int, default=DEFAULT_SEED,
                   help="seed of the rolls, the dataset and the cross-validation folds "
                   "(default 0)")
    p.add_argument("--cv", type=whole_number(2), default=DEFAULT_CV,
                   help="cross-validation folds of Table III (default 3, the paper's)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="parallel workers for the dataset (default: all cores); the rolls do "
                   "not depend on it")
    p.add_argument("--force", action="store_true",
                   help="redo every part, replacing what DIR holds")
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=cmd_reproduce)


def _json(value: Any) -> Any:
    """JSON-ready: numpy to Python, NaN and inf to None, rounded (common.cli.clean)."""
    from common.cli import clean

    if isinstance(value, dict):
        return {str(k): _json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json(value.tolist())
    value = clean(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return value.item()
    return value


def _read_manifest(out: Path) -> dict | None:
    """The previous run's manifest, or None when DIR holds none of ours."""
    path = out / "manifest.json"
    if not path.is_file():
        return None
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(m, dict) or m.get("format") != MANIFEST_FORMAT \
            or not isinstance(m.get("parts"), dict):
        return None
    return m


def _outputs_there(out: Path, names: tuple[str, ...]) -> bool:
    return all((out / n).is_file() and (out / n).stat().st_size > 0 for n in names)


def _reusable(out: Path, part: Part, digest: str, entry: dict | None) -> bool:
    """Whether a manifest's entry is the part's result: same digest, a result, every output."""
    return bool(entry and entry.get("digest") == digest and entry.get("result") is not None
                and _outputs_there(out, part.outputs))


def resume_command(args: argparse.Namespace) -> str:
    """The command that resumes a run of ``args``: the same, without --force (which would redo
    the parts it finished)."""
    argv = ["etroll", "reproduce", "--out", args.out]
    if args.quick:
        argv.append("--quick")
    if args.seed != DEFAULT_SEED:
        argv += ["--seed", str(args.seed)]
    if args.cv != DEFAULT_CV:
        argv += ["--cv", str(args.cv)]
    if args.workers:
        argv += ["--workers", str(args.workers)]
    if args.no_progress:
        argv.append("--no-progress")
    return shlex.join(argv)


def _say(ctx: Context, text: str) -> None:
    if ctx.progress:
        sys.stderr.write(f"etroll reproduce: {text}\n")
        sys.stderr.flush()


def _all_names(parts: list[Part]) -> tuple[str, ...]:
    return REPORT_FILES + tuple(n for p in parts for n in p.outputs)


def cmd_reproduce(args: argparse.Namespace) -> int:
    from datetime import UTC, datetime

    from common.files import write_text_atomically
    from learn.models import check_folds

    t_start = time.perf_counter()
    out = Path(args.out)
    if not out.parent.is_dir():  # as every other command: the report's folder, not its parents
        raise CliError(f"{out.parent}: no such directory (create it first, or give --out in an "
                       "existing one)")
    per_class = 3 if args.quick else 30
    try:  # the folds must train every model on the rolls this run will make
        check_folds(np.repeat(np.arange(len(OBJECTS)), per_class), args.cv, args.seed)
    except ValueError as e:
        raise CliError(f"--cv {args.cv}: {e} ({per_class} rolls per class"
                       f"{' with --quick' if args.quick else ''})") from None
    previous = _read_manifest(out) if out.is_dir() else None
    ctx = Context(out=out, seed=args.seed, cv=args.cv, per_class=per_class, quick=args.quick,
                  workers=args.workers, progress=not args.no_progress, force=args.force,
                  previous={} if previous is None or args.force else previous["parts"])
    parts = parts_of(ctx)
    # before any work: DIR and every file it will receive; files of an earlier report are ours
    output_dir(args.out, _all_names(parts), force=args.force or previous is not None)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"quick": args.quick, "seed": args.seed, "cv": args.cv, "per_class": per_class,
                "objects": list(OBJECTS)}
    old = ctx.previous
    # the earlier run's entries stay until their part is reached (an interrupted run keeps them)
    manifest = {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "settings": settings,
                "parts": {k: old[k] for k in (p.key for p in parts) if k in old}}

    def save_manifest() -> None:
        write_text_atomically(out / "manifest.json", json.dumps(_json(manifest), indent=2))

    try:
        failed = _run_parts(ctx, parts, manifest, save_manifest)
    except KeyboardInterrupt as e:  # Ctrl-C (or SIGTERM): the finished parts stay in the manifest
        finished = sum(_reusable(out, p, p.digest, manifest["parts"].get(p.key)) for p in parts)
        stop = Stopped(Stopped.signal_of(e), resume_command(args), finished, len(parts))
        sys.stderr.write(f"etroll reproduce: {stop}\n")
        return stop.exit_code
    manifest["finished"] = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    manifest["seconds"] = time.perf_counter() - t_start
    page, md = build_report(_json(manifest))
    write_text_atomically(out / "report.html", page)
    write_text_atomically(out / "report.md", md)
    save_manifest()
    _say(ctx, f"report in {manifest['seconds']:.1f} s")
    wrote(out / "report.html")
    wrote(out / "report.md")
    if failed:
        sys.stderr.write(f"etroll reproduce: error: {plural(len(failed), 'part')} failed "
                         f"({', '.join(failed)}); the report says so, rerun to retry\n")
        return 1
    return 0


def _run_parts(ctx: Context, parts: list[Part], manifest: dict,
               save_manifest: Callable[[], None]) -> list[str]:
    """Run or reuse each part in order, the manifest saved as each starts and ends; the titles
    of the parts that failed returned (a stop, KeyboardInterrupt, leaves the running part's
    entry as "running": not reused)."""
    from datetime import UTC, datetime

    failed: list[str] = []
    old = ctx.previous
    for i, part in enumerate(parts, 1):
        digest = part.digest
        before = old.get(part.key)
        label = f"[{i}/{len(parts)}] {part.title}"
        if _reusable(ctx.out, part, digest, before):
            manifest["parts"][part.key] = {**before, "status": "reused"}
            _say(ctx, f"{label}: reused")
            continue
        t0 = time.perf_counter()
        entry = {"title": part.title, "settings": part.settings, "digest": digest,
                 "outputs": list(part.outputs)}
        # until it finishes, the part's outputs are not to be reused (an interrupted run)
        manifest["parts"][part.key] = {**entry, "status": "running", "seconds": 0.0,
                                       "result": None}
        save_manifest()
        ctx.digest = digest
        try:
            result = part.run(ctx)
        except Exception as e:  # the other parts still run; the report says what failed
            where = traceback.extract_tb(e.__traceback__)[-1]
            error = (f"{type(e).__name__}: {e}" if not isinstance(e, PartError) else str(e))
            manifest["parts"][part.key] = {
                **entry, "status": "failed", "seconds": time.perf_counter() - t0,
                "error": f"{error} ({Path(where.filename).name}:{where.lineno})",
                "result": None}
            failed.append(part.title)
            save_manifest()
            sys.stderr.write(f"etroll reproduce: error: {part.title}: {error}\n")
            continue
        seconds = time.perf_counter() - t0
        manifest["parts"][part.key] = {
            **entry, "status": "done", "seconds": seconds,
            "finished": datetime.now(UTC).isoformat(timespec="seconds"),
            "result": _json(result)}
        save_manifest()  # a finished part survives an interrupted run
        _say(ctx, f"{label}: done in {seconds:.1f} s")
    return failed
