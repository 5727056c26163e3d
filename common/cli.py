"""Command-line conventions shared by every package's commands.

Every bad input ends in one line on stderr (``etroll CMD: error: ...``) and exit status 2, and no
output file is left behind. Printed numbers are rounded to what they mean (no 16-digit floats,
no ``-0.0``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import Any

EXIT_USAGE = 2


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


class _DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows a default that says something: not None, not a flag's False, and not when the
    help text already names its default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default in (None, False, argparse.SUPPRESS) or "default" in text:
            return text
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """One-line errors; ``--help`` shows every default."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _DefaultsFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # one line, not usage + line
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


def clean(value: Any, digits: int = 4) -> Any:
    """Round floats to ``digits`` significant decimals (at least 3 after the point for small
    values), turn ``-0.0`` into ``0.0`` and numpy scalars into Python ones, recursively."""
    if isinstance(value, dict):
        return {k: clean(v, digits) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [clean(v, digits) for v in value]
    if hasattr(value, "item") and callable(value.item) and getattr(value, "ndim", 1) == 0:
        value = value.item()
    if isinstance(value, float):
        if not math.isfinite(value):
            return value
        if value == 0:
            return 0.0
        mag = math.floor(math.log10(abs(value)))
        value = round(value, max(3, digits - 1 - mag))
        return value + 0.0  # -0.0 -> 0.0
    return value


def print_summary(summary: dict, as_json: bool) -> None:
    summary = clean(summary)
    if as_json:
        print(json.dumps(summary, indent=2))
        return
    width = max(map(len, summary), default=0)
    for k, v in summary.items():
        print(f"{k:>{width}}: {v}")


def plural(n: int, word: str, many: str | None = None) -> str:
    return f"{n} {word if n == 1 else (many or word + 's')}"


def whole_number(minimum: int) -> Any:
    """An argparse type: a whole number >= ``minimum`` (one message for every bound)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {v}")
        return v

    parse.__name__ = f"whole number >= {minimum}"
    return parse


nonneg_int = whole_number(0)
positive_int = whole_number(1)


def finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return v


def nonneg_float(text: str) -> float:
    v = finite_float(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return v


def input_file(path: str, what: str = "") -> str:
    """Check an input before opening it: it must exist, be a regular file (a fifo would block
    the reader forever, a directory or a device is not data) and be readable. Raises
    :class:`CliError` with the reason in words; ``what`` names the input (e.g. "model")."""
    from common.files import input_problem

    why = input_problem(path)
    if why is not None:
        raise CliError(f"{path}{' (' + what + ')' if what else ''}: {why}")
    return path


#: The outputs the running command was asked for, as checked (:func:`output_path`,
#: :func:`output_dir`): an interrupted command says which of them it wrote.
ASKED: list[str] = []


def interrupted_outputs() -> str:
    """What an interrupted command wrote of the outputs it was asked for: "" if it was asked
    for none, else "; written: A; not written: B" (a directory counts as written when a file
    in it was)."""
    from pathlib import Path

    from common.files import WRITTEN

    if not ASKED:
        return ""
    done, missing = [], []
    for name in dict.fromkeys(ASKED):
        p = Path(name).resolve()
        (done if any(w == p or p in w.parents for w in WRITTEN) else missing).append(name)
    parts = [f"written: {', '.join(done)}"] if done else []
    parts += [f"not written: {', '.join(missing)}"] if missing else []
    return "; " + "; ".join(parts)


def output_path(path: str | None, *, force: bool = True, suffixes: tuple[str, ...] = ()
                ) -> str | None:
    """Check an output path before the work (see :func:`common.files.check_output`); with
    ``suffixes``, refuse any other file extension. Raises :class:`CliError`. The path is
    noted in :data:`ASKED`."""
    if path is None:
        return None
    from pathlib import Path

    from common.files import OutputError, check_output

    if os.path.exists(path) and not os.path.isfile(path):  # a device, fifo, directory: say so
        try:
            check_output(path, force=force)
        except OutputError as e:
            raise CliError(str(e)) from None
    if suffixes and Path(path).suffix.lower() not in suffixes:
        raise CliError(f"{path}: unsupported format {Path(path).suffix or '(none)'}; "
                       f"use {' or '.join(suffixes)}")
    try:
        check_output(path, force=force)
    except OutputError as e:
        raise CliError(str(e)) from None
    ASKED.append(path)
    return path


def output_dir(path: str | None, names: tuple[str, ...], *, force: bool = True) -> str | None:
    """Check an output directory and the files ``names`` it will receive, before the work,
    creating nothing (see :func:`common.files.check_output_dir`). Raises :class:`CliError`."""
    if path is None:
        return None
    from common.files import OutputError, check_output_dir

    try:
        check_output_dir(path, names, force=force)
    except OutputError as e:
        raise CliError(str(e)) from None
    ASKED.append(path)
    return path


def warn(prog: str, message: str) -> None:
    """One warning line on stderr: ``etroll CMD: warning: ...`` (the work goes on)."""
    sys.stderr.write(f"{prog}: warning: {message}\n")


def wrote(path: Any) -> None:
    """The line every command prints after writing a file."""
    print(f"written to {path}")
