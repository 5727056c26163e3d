"""The ``etroll`` command. It parses, validates and wires the parts; the work is elsewhere.

Every bad input ends in one line on stderr (``etroll: error: ...``) and exit status 2, and no
output file is left behind.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Sequence

import numpy as np

EXIT_USAGE = 2


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not usage + line
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


def _print(summary: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary, indent=2))
        return
    width = max(map(len, summary), default=0)
    for k, v in summary.items():
        print(f"{k:>{width}}: {v}")


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return v


# ---------------------------------------------------------------------------- roll
def _add_roll(sub: argparse._SubParsersAction) -> None:
    from twin.controllers import PALM_CONTROLLERS
    from urdf.spec import ALL_OBJECTS

    p = sub.add_parser("roll", help="simulate one Table I roll",
                       description="Simulate one roll of the paper's Table I procedure. Unset "
                       "--x-mm/--angle-deg are drawn from --seed as in the paper (within 10 mm "
                       "of the array midpoint, any angle).")
    p.add_argument("--object", default="cylinder", choices=list(ALL_OBJECTS))
    p.add_argument("--seed", type=_nonneg_int, default=0, help="random seed (>= 0)")
    p.add_argument("--x-mm", type=_finite_float, default=None,
                   help="initial object centre along the strip from the array midpoint, mm")
    p.add_argument("--angle-deg", type=_finite_float, default=None,
                   help="initial rotation about the prism axis, deg")
    p.add_argument("--palm", default="dynamic", choices=list(PALM_CONTROLLERS))
    p.add_argument("--out", default=None, help="write the roll to this HDF5 file")
    p.add_argument("--plot", default=None, help="draw the paper's Fig. 10 for this roll (PNG)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_roll)


def cmd_roll(args: argparse.Namespace) -> int:
    from twin.io import check_writable
    from twin.roll import RollConfig, initial_pose, run_roll

    x0, a0 = initial_pose(args.object, args.seed)
    config = RollConfig(object_name=args.object, seed=args.seed, palm=args.palm,
                        x0_m=x0 if args.x_mm is None else args.x_mm * 1e-3,
                        angle0_rad=a0 if args.angle_deg is None else math.radians(args.angle_deg))
    try:
        config.validate()
        for path in (args.out, args.plot):
            if path:
                check_writable(path)
    except (ValueError, OSError) as e:
        raise CliError(str(e)) from None
    from twin.taxels import sense_roll

    roll = run_roll(config)
    traces = sense_roll(roll)
    summary = {**roll.summary(), **traces.summary()}
    if args.out:
        from twin.io import save_roll

        save_roll(roll, args.out, taxels=traces.as_file_dict())
    if args.plot:
        from twin.plots import fig10

        summary["plot_channels"] = [c + 1 for c in fig10(roll, traces, args.plot)]
    _print(summary, args.json)
    return 0


# ---------------------------------------------------------------------------- palm study
def _add_palm_study(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("palm-study", help="reproduce the fixed vs dynamic palm study (Fig. 2)",
                       description="Roll the 30 mm cylinder with the right finger from "
                       "perpendicular to 44 deg, with a fixed 68.5 mm palm and with the eq. (5) "
                       "palm controller, and compare object rotation and contact arc with the "
                       "paper's.")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_palm_study)


def cmd_palm_study(args: argparse.Namespace) -> int:
    from twin.studies import palm_study

    result = palm_study()
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    paper = result["paper"]
    print(f"{'':10} {'rotation (deg)':>22} {'contact arc (mm)':>22}")
    print(f"{'':10} {'ours':>10} {'paper':>11} {'ours':>10} {'paper':>11}")
    for mode in ("fixed", "dynamic"):
        r, q = result[mode], paper[mode]
        print(f"{mode:10} {r['rotation_deg']:>10.1f} {q['rotation_deg']:>11.1f} "
              f"{r['contact_arc_mm']:>10.1f} {q['contact_arc_mm']:>11.1f}")
    print(f"arc increase: {result['arc_increase_pct']:+.1f} % (paper "
          f"{paper['arc_increase_pct']:+.1f} %)")
    print(result["explanation"])
    return 0


# ---------------------------------------------------------------------------- snapshot
def _add_snapshot(sub: argparse._SubParsersAction) -> None:
    from urdf.spec import ALL_OBJECTS

    p = sub.add_parser("snapshot", help="render frames of a roll (headless TinyRenderer)",
                       description="Run a Table I roll in DIRECT mode and render the hand at "
                       "the given times into one PNG.")
    p.add_argument("--object", default="hexagon", choices=list(ALL_OBJECTS))
    p.add_argument("--seed", type=_nonneg_int, default=0)
    p.add_argument("--times", type=_finite_float, nargs="+", default=[0.5, 9.0, 17.0, 25.0, 33.0],
                   help="seconds from the start of the procedure")
    p.add_argument("--out", required=True, help="PNG to write")
    p.set_defaults(func=cmd_snapshot)


def cmd_snapshot(args: argparse.Namespace) -> int:
    from twin.io import check_writable
    from twin.roll import RollConfig, initial_pose

    if any(t < 0 for t in args.times):
        raise CliError("--times must be >= 0")
    try:
        check_writable(args.out)
    except OSError as e:
        raise CliError(str(e)) from None
    from twin.plots import frames_figure
    from twin.render import roll_frames

    x0, a0 = initial_pose(args.object, args.seed)
    cfg = RollConfig(args.object, x0_m=x0, angle0_rad=a0, seed=args.seed)
    frames = roll_frames(cfg, args.times)
    frames_figure([(f"{args.object} t = {t:.1f} s", img) for t, img in frames], args.out,
                  columns=min(5, len(frames)))
    print(args.out)
    return 0


# ---------------------------------------------------------------------------- augment
def _add_augment(sub: argparse._SubParsersAction) -> None:
    from urdf.spec import ALL_OBJECTS

    p = sub.add_parser("augment", help="generate an augmented HDF5 dataset of rolls",
                       description="Generate (or resume) a dataset of Table I rolls with varied "
                       "initial poses and, optionally, physics and sensor parameters. With no "
                       "count it reproduces the paper's 90 rolls (30 per class). Rerun the same "
                       "command to resume after an interruption.")
    p.add_argument("--per-class", type=_positive_int, default=None,
                   help="rolls per object (default 30, or the config file's)")
    p.add_argument("--objects", nargs="+", default=None, choices=list(ALL_OBJECTS),
                   metavar="OBJECT", help=f"objects to roll ({', '.join(ALL_OBJECTS)})")
    p.add_argument("--out", default="etroll_dataset.h5", help="dataset file to write")
    p.add_argument("--seed", type=_nonneg_int, default=None, help="dataset seed (default 0)")
    p.add_argument("--workers", type=_positive_int, default=None,
                   help="parallel workers (default: all cores)")
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--ray-address", default=None, help="Ray cluster address (backend ray)")
    p.add_argument("--config", default=None, help="TOML file of ranges (augment/config.py)")
    p.add_argument("--shard-size", type=_positive_int, default=None,
                   help="rolls per shard (default: from the roll count)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_augment)


def _positive_int(text: str) -> int:
    v = _nonneg_int(text)
    if v == 0:
        raise argparse.ArgumentTypeError("must be >= 1")
    return v


def cmd_augment(args: argparse.Namespace) -> int:
    from augment.config import ConfigError, build_config
    from augment.generate import GeneratorError, generate

    try:
        cfg = build_config(args.config, per_class=args.per_class, seed=args.seed,
                           objects=tuple(args.objects) if args.objects else None)
        summary = generate(cfg, args.out, workers=args.workers, backend=args.backend,
                           ray_address=args.ray_address, progress=not args.no_progress,
                           shard_size=args.shard_size)
    except (ConfigError, GeneratorError) as e:
        raise CliError(str(e)) from None
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{summary['out']}: {summary['rolls']} rolls ({summary['generated']} generated, "
              f"{summary['resumed']} already there) in {summary['seconds']} s "
              f"with {summary['workers']} {summary['backend']} "
              f"worker{'s' if summary['workers'] != 1 else ''}")
    return 0


def _add_dataset(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dataset", help="inspect a dataset (info, check)",
                       description="Summarise or verify a dataset written by etroll augment.")
    dsub = p.add_subparsers(dest="action", metavar="ACTION", parser_class=_Parser)
    dsub.required = True
    pi = dsub.add_parser("info", help="summarise a dataset")
    pi.add_argument("file")
    pi.add_argument("--json", action="store_true")
    pi.set_defaults(func=cmd_dataset_info)
    pc = dsub.add_parser("check", help="verify a dataset; exit 1 and say what is wrong")
    pc.add_argument("file")
    pc.set_defaults(func=cmd_dataset_check)


def cmd_dataset_info(args: argparse.Namespace) -> int:
    from augment.dataset import DatasetError, info

    try:
        summary = info(args.file)
    except DatasetError as e:
        raise CliError(str(e)) from None
    _print(summary, args.json)
    return 0


def cmd_dataset_check(args: argparse.Namespace) -> int:
    from augment.dataset import check

    problems = check(args.file)
    if not problems:
        print(f"{args.file}: ok")
        return 0
    for line in problems:
        prefix = "" if line.startswith(str(args.file)) else f"{args.file}: "
        sys.stderr.write(f"{prefix}{line}\n")
    return 1


# ---------------------------------------------------------------------------- classify
def _add_classify(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("classify", help="Table III: cross-validate the six classifiers",
                       description="Extract the Table II peak features from a dataset's rolls "
                       "and cross-validate the six Table III models (features -> PCA 95 % -> "
                       "model), beside the paper's accuracies.")
    p.add_argument("dataset", help="an etroll augment dataset")
    p.add_argument("--cv", type=_positive_int, default=3, help="folds (default 3)")
    p.add_argument("--seed", type=_nonneg_int, default=0)
    p.add_argument("--method", choices=["paper", "improved"], default="paper",
                   help="peak detector (default: the paper's)")
    p.add_argument("--single-roll", action="store_true",
                   help="use one rolling motion only (one peak per taxel, 40 features)")
    p.add_argument("--out", default=None, help="directory for the figures and results.json")
    p.add_argument("--save-model", default=None, help="save the best model (skops) here")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_classify)


def cmd_classify(args: argparse.Namespace) -> int:
    from pathlib import Path

    from augment.dataset import DatasetError
    from learn.data import load_traces
    from learn.features import PeakFeatures, detector_stats
    from learn.models import PAPER_PCA_COMPONENTS, PAPER_TABLE_III, evaluate

    out_dir = Path(args.out) if args.out else None
    try:
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
        if args.save_model:
            from twin.io import check_writable

            check_writable(args.save_model)
        data = load_traces(args.dataset, "single" if args.single_roll else "full")
    except (DatasetError, ValueError, OSError) as e:
        raise CliError(str(e)) from None
    X, y, names = data["X"], data["y"], data["label_names"]
    counts = np.bincount(y, minlength=len(names))
    if counts.min() < args.cv:
        raise CliError(f"each class needs at least --cv {args.cv} rolls; got "
                       f"{dict(zip(names, counts.tolist(), strict=True))}")
    feats = PeakFeatures(method=args.method, n_peaks=1 if args.single_roll else 2)
    res = evaluate(X, y, cv=args.cv, seed=args.seed, features=feats)
    best = max(res["models"], key=res["models"].get)
    summary = {"models": {k: round(v, 4) for k, v in res["models"].items()},
               "pca_components": res["pca_components"],
               "pca_components_per_fold": res["pca_components_per_fold"],
               "n_features": res["n_features"], "best": best, "rolls": int(len(y)),
               "classes": names, "method": args.method,
               "window": "single" if args.single_roll else "full",
               "detector": detector_stats(X, method=args.method),
               "paper": {"models": PAPER_TABLE_III, "pca_components": PAPER_PCA_COMPONENTS}}
    if out_dir is not None:
        from learn.plots import confusion_figure, peaks_figure

        confusion_figure(res["confusion"][best], names,
                         f"{best}: {res['models'][best]:.1%} ({args.cv}-fold)",
                         out_dir / "confusion.png")
        firsts = [int(np.flatnonzero(y == k)[0]) for k in range(len(names))]
        peaks_figure([X[i] for i in firsts], [names[y[i]] for i in firsts],
                     out_dir / "peaks.png", method=args.method)
        summary["confusion_matrix"] = res["confusion"][best].tolist()
        (out_dir / "results.json").write_text(json.dumps(summary, indent=2))
    if args.save_model:
        from learn.models import make_pipelines, save_model

        model = make_pipelines(args.seed, feats, n_train=len(y))[best].fit(X, y)
        save_model(model, args.save_model, names)
        summary["model_file"] = args.save_model
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"{len(y)} rolls, {', '.join(f'{n} {c}' for n, c in zip(names, counts, strict=True))};"
          f" {res['n_features']} features, PCA kept {res['pca_components']} components "
          f"(paper {PAPER_PCA_COMPONENTS})")
    print(f"{'model':24} {'ours':>8} {'paper':>8}")
    for name, acc in res["models"].items():
        print(f"{name:24} {acc:>8.1%} {PAPER_TABLE_III[name]:>8.1%}")
    return 0


def _add_predict(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("predict", help="apply a saved model to rolls",
                       description="Classify the rolls of a dataset, or one roll file written "
                       "by `etroll roll --out`, with a model saved by `etroll classify "
                       "--save-model`.")
    p.add_argument("--model", required=True, help="skops model file")
    p.add_argument("input", help="dataset or roll file (HDF5)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_predict)


def cmd_predict(args: argparse.Namespace) -> int:
    import h5py

    from augment.dataset import DATASET_FORMAT, DatasetError
    from learn.data import load_roll_trace, load_traces
    from learn.models import ModelFileError, load_model

    try:
        model, names = load_model(args.model)
        try:
            with h5py.File(args.input, "r") as f:
                kind = f.attrs.get("format")
        except OSError:
            raise CliError(f"{args.input}: not an HDF5 file") from None
        if kind == DATASET_FORMAT:
            data = load_traces(args.input)
            X, truth = data["X"], data["y"]
        else:
            X, truth = load_roll_trace(args.input), None
    except (ModelFileError, DatasetError, ValueError, OSError) as e:
        raise CliError(str(e)) from None
    pred = model.predict(X)
    out = {"predictions": [names[int(k)] for k in pred]}
    if truth is not None:
        out["accuracy"] = round(float((pred == truth).mean()), 4)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(", ".join(out["predictions"]))
        if "accuracy" in out:
            print(f"accuracy: {out['accuracy']:.1%}")
    return 0


# ---------------------------------------------------------------------------- main
_COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_roll, _add_palm_study, _add_snapshot, _add_augment, _add_dataset, _add_classify,
    _add_predict]


def build_parser() -> argparse.ArgumentParser:
    from twin import __version__

    parser = _Parser(prog="etroll", description="E-TRoll Twin: the digital twin of the E-TRoll "
                     "tactile rolling gripper.")
    parser.add_argument("--version", action="version", version=f"etroll {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for add in _COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CliError as e:
        sys.stderr.write(f"etroll {args.command}: error: {e}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        sys.stderr.write("etroll: interrupted\n")
        return 130
    except BrokenPipeError:  # e.g. `etroll dataset info F | head`: stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    raise SystemExit(main())
