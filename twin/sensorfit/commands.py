"""``etroll sensor fit|show``: the command line of twin.sensorfit (parsing, checking the outputs
before the fit, wiring :func:`fit_recording` and :func:`show_params`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
from pathlib import Path

import numpy as np

from twin.sensorfit.fit import fit_recording
from twin.sensorfit.kernels import FAMILIES
from twin.sensorfit.recording import read_recording
from twin.sensorfit.show import show_params


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``etroll sensor fit|show`` to the command's subparsers."""
    from common.cli import Parser

    p = sub.add_parser("sensor", help="characterise a taxel strip from a probe recording",
                       description="Fit the barometer model to a probe recording of a real "
                       "strip (etroll sensor fit), and show a params file beside the twin's "
                       "default model (etroll sensor show). Format: docs/sensor_fit.md.")
    actions = p.add_subparsers(dest="action", metavar="ACTION", parser_class=Parser)
    actions.required = True
    f = actions.add_parser("fit", help="fit a probe recording and write a params file",
                           description="Fit per taxel the centre, hole offset, gain, baseline "
                           "and noise; the kernel's width and shape (Gaussian, Student-t, "
                           "generalised Gaussian, compared by BIC); relaxation, saturation and "
                           "the pitch; and write a params TOML the twin loads (etroll roll / "
                           "augment / twin --params).")
    f.add_argument("recording", help="probe recording: CSV or HDF5 with columns t_s, x_m, "
                   "force_n and/or depth_m, p0_pa .. pN_pa")
    f.add_argument("--out", required=True, help="params file to write (TOML)")
    f.add_argument("--plot", default=None, help="write the fit figure (PNG)")
    f.add_argument("--packages-mm", default=None, metavar="X[,X...]",
                   help="package centres in the recording's x frame, mm: one per taxel, or "
                   "taxel 0's alone (the others at the fitted pitch); they locate the hole "
                   "offsets (default: the recording's packages_mm metadata)")
    f.add_argument("--families", nargs="+", choices=list(FAMILIES), default=list(FAMILIES),
                   help="kernel families to compare (the Gaussian always)")
    f.add_argument("--json", action="store_true", help="print the result as JSON")
    f.add_argument("--force", action="store_true", help="replace existing output files")
    f.set_defaults(func=cmd_sensor_fit)
    s = actions.add_parser("show", help="a params file beside the twin's default model",
                           description="Print a params file (etroll sensor fit or etroll "
                           "calibrate) in a table beside the twin's default model.")
    s.add_argument("params", help="params file (TOML)")
    s.set_defaults(func=cmd_sensor_show)


def _packages_arg(text: str | None) -> list[float] | None:
    from common.cli import CliError

    if text is None:
        return None
    try:
        vals = [float(v) for v in re.split(r"[,\s]+", text.strip()) if v]
    except ValueError:
        raise CliError(f"--packages-mm: expected numbers separated by commas, got "
                       f"{text!r}") from None
    if not vals or not all(math.isfinite(v) for v in vals):
        raise CliError(f"--packages-mm: expected finite numbers, got {text!r}")
    return vals


def _no_nan(v):
    if isinstance(v, dict):
        return {k: _no_nan(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_no_nan(x) for x in v]
    if isinstance(v, np.ndarray):
        return _no_nan(v.tolist())
    if isinstance(v, np.generic):
        v = v.item()
    return None if isinstance(v, float) and not math.isfinite(v) else v


def cmd_sensor_fit(args: argparse.Namespace) -> int:
    from common.cli import CliError, clean, output_path, wrote

    output_path(args.out, force=args.force, suffixes=(".toml",))
    output_path(args.plot, force=args.force, suffixes=(".png",))
    if args.plot and os.path.realpath(args.plot) == os.path.realpath(args.out):
        raise CliError("--out and --plot name the same file")
    packages = _packages_arg(args.packages_mm)
    try:
        rec = read_recording(args.recording)
        result = fit_recording(rec, families=tuple(args.families), packages_mm=packages)
    except ValueError as e:
        raise CliError(str(e).splitlines()[0]) from None
    written = [result.save_params(args.out, force=args.force)]
    if args.plot:
        result.figure(args.plot, force=args.force)
        written.append(Path(args.plot))
    if args.json:
        out = result.to_dict()
        out["written"] = [str(w) for w in written]
        print(json.dumps(_no_nan(clean(_no_nan(out))), indent=2))
        return 0
    print(result.table())
    for w in written:
        wrote(w)
    return 0


def cmd_sensor_show(args: argparse.Namespace) -> int:
    from common.cli import CliError

    try:
        print(show_params(args.params))
    except ValueError as e:
        raise CliError(str(e).splitlines()[0]) from None
    return 0
