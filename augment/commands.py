"""The generator's commands: ``etroll augment`` and ``etroll dataset info|check``."""

from __future__ import annotations

import argparse
import json
import sys

from common.cli import (
    CliError,
    Parser,
    input_file,
    nonneg_float,
    nonneg_int,
    output_dir,
    output_path,
    plural,
    positive_int,
    print_summary,
    warn,
    wrote,
)


def register(sub: argparse._SubParsersAction) -> None:
    _add_augment(sub)
    _add_dataset(sub)


def _add_augment(sub: argparse._SubParsersAction) -> None:
    from urdf.spec import ALL_OBJECTS

    p = sub.add_parser("augment", help="generate an augmented HDF5 dataset of rolls",
                       description="Generate (or resume) a dataset of Table I rolls with varied "
                       "initial poses and, optionally, physics and sensor parameters. With no "
                       "count it reproduces the paper's 90 rolls (30 per class). Rerun the same "
                       "command to resume after an interruption.")
    p.add_argument("--per-class", type=positive_int, default=None,
                   help="rolls per object (default 30, or the config file's)")
    p.add_argument("--objects", nargs="+", default=None, choices=list(ALL_OBJECTS),
                   metavar="OBJECT", help=f"objects to roll ({', '.join(ALL_OBJECTS)}; default "
                   "cylinder hexagon square)")
    p.add_argument("--out", default="etroll_dataset.h5", help="dataset file to write")
    p.add_argument("--seed", type=nonneg_int, default=None, help="dataset seed (default 0)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="parallel workers (default: all cores)")
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster address, host:port (needs --backend ray)")
    p.add_argument("--config", default=None, help="TOML file of ranges (augment/config.py)")
    p.add_argument("--params", default=None, metavar="PARAMS.toml",
                   help="parameters fitted by etroll calibrate: every roll is sensed with the "
                   "calibrated strip, and the file's [contact] frictions replace the default "
                   "ones (unless --config sets them); default: the project's unit, or the "
                   "config file's params")
    p.add_argument("--params-spread", type=nonneg_float, default=None, metavar="K",
                   help="randomise around the calibrated values: each roll draws them from "
                   "normals with sd = K x the params file's sd (needs --params; default 0, the "
                   "calibrated values exactly)")
    p.add_argument("--shard-size", type=positive_int, default=None,
                   help="rolls per shard (default: from the roll count)")
    p.add_argument("--snapshots", type=positive_int, default=None, metavar="K",
                   help="also keep the snapshot strips of the first K rolls for visual checks, "
                   "in <out stem>_snapshots/roll_00000.png ... (replaced when run again): each "
                   "roll run again with the frame hook through the generator's own roll "
                   "function and checked against the stored one; the dataset is the same "
                   "with and without")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_augment)


def cmd_augment(args: argparse.Namespace) -> int:
    from augment.config import ConfigError, build_config
    from augment.generate import GeneratorError, Interrupted, generate

    if args.ray_address and args.backend != "ray":
        raise CliError("--ray-address needs --backend ray")
    from pathlib import Path

    if Path(args.out).suffix.lower() not in (".h5", ".hdf5"):  # resumable: no force check here
        raise CliError(f"{args.out}: unsupported format {Path(args.out).suffix or '(none)'}; "
                       "a dataset is HDF5: use .h5 or .hdf5")
    try:
        cfg = build_config(args.config, per_class=args.per_class, seed=args.seed,
                           objects=tuple(args.objects) if args.objects else None,
                           params=args.params, params_spread=args.params_spread)
    except ConfigError as e:
        raise CliError(str(e)) from None
    if args.snapshots is not None:  # checked before the work, like every output
        from augment.snapshots import snapshot_dir, snapshot_name

        if args.snapshots > cfg.n_rolls:
            raise CliError(f"--snapshots {args.snapshots}: the dataset has "
                           f"{plural(cfg.n_rolls, 'roll')}")
        output_dir(str(snapshot_dir(args.out)),
                   tuple(snapshot_name(i) for i in range(args.snapshots)))
    try:
        summary = generate(cfg, args.out, workers=args.workers, backend=args.backend,
                           ray_address=args.ray_address, progress=not args.no_progress,
                           shard_size=args.shard_size)
        if args.snapshots is not None:
            from augment.layout import DatasetError
            from augment.snapshots import write_snapshots

            try:
                snaps = write_snapshots(args.out, args.snapshots)
            except DatasetError as e:
                raise CliError(str(e)) from None
            summary["snapshots"] = snaps
            if snaps["differ"]:
                warn("etroll augment", f"re-run for its snapshot, roll(s) "
                     f"{', '.join(map(str, snaps['differ']))} differ from the stored ones "
                     "(written by another etroll version?); the strips show the re-runs")
    except (ConfigError, GeneratorError) as e:
        raise CliError(str(e)) from None
    except Interrupted as e:  # Ctrl-C or SIGTERM: one line, the finished shards kept
        sys.stderr.write(f"etroll augment: {e}\n")
        return e.exit_code
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{summary['out']}: {plural(summary['rolls'], 'roll')} "
              f"({summary['generated']} generated, {summary['resumed']} already there) in "
              f"{summary['seconds']} s with "
              f"{plural(summary['workers'], summary['backend'] + ' worker')}")
        if "snapshots" in summary:
            snaps = summary["snapshots"]
            print(f"snapshot strips of the first {plural(len(snaps['files']), 'roll')} "
                  f"(rendered by {snaps['renderer']}): written to {snaps['dir']}")
        print(f"written to {summary['out']}")
    return 0


def _add_dataset(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dataset", help="inspect a dataset (info, check, show)",
                       description="Summarise, verify or draw a dataset written by etroll "
                       "augment.")
    dsub = p.add_subparsers(dest="action", metavar="ACTION", parser_class=Parser)
    dsub.required = True
    pi = dsub.add_parser("info", help="summarise a dataset")
    pi.add_argument("file")
    pi.add_argument("--json", action="store_true")
    pi.set_defaults(func=cmd_dataset_info)
    pc = dsub.add_parser("check", help="verify a dataset; exit 1 and say what is wrong")
    pc.add_argument("file")
    pc.set_defaults(func=cmd_dataset_check)
    from twin.render import RENDERER_CHOICES

    ps = dsub.add_parser("show", help="draw one stored roll (its traces; --frames: its strip)",
                         description="Draw roll I of a dataset from its stored arrays: the "
                         "temporal heatmap of the calibrated taxel readings (moving average "
                         "20, as the paper's Fig. 10) over the whole roll with the Table I "
                         "steps marked, two channels' traces, the finger angles and the palm "
                         "width. --frames runs the roll again from the dataset's stored "
                         "parameters, with the frame hook, and draws its snapshot strip.")
    ps.add_argument("file")
    ps.add_argument("--index", type=nonneg_int, required=True, help="roll number (0-based)")
    ps.add_argument("--out", required=True, help="PNG to write: the roll's traces")
    ps.add_argument("--frames", default=None, metavar="STRIP.png",
                    help="also run the roll again and write its snapshot strip (frames at the "
                    "start and the end of each Table I step) to this PNG")
    ps.add_argument("--renderer", choices=list(RENDERER_CHOICES), default="auto",
                    help="for --frames (see etroll snapshot --help)")
    ps.add_argument("--force", action="store_true", help="replace existing output files")
    ps.set_defaults(func=cmd_dataset_show)


def cmd_dataset_info(args: argparse.Namespace) -> int:
    from augment.dataset import info
    from augment.layout import DatasetError
    from common.files import open_hdf5
    from twin.io import ROLL_FORMAT, roll_file_info

    input_file(args.file)
    try:
        with open_hdf5(args.file, DatasetError) as f:
            kind = f.attrs.get("format")
        # a roll file (etroll roll --out, etroll hw run), which dataset check accepts too
        summary = roll_file_info(args.file) if kind == ROLL_FORMAT else info(args.file)
    except (DatasetError, ValueError) as e:
        raise CliError(str(e)) from None
    print_summary(summary, args.json)
    return 0


def cmd_dataset_check(args: argparse.Namespace) -> int:
    from augment.dataset import check

    input_file(args.file)
    problems = check(args.file)
    if not problems:
        print(f"{args.file}: ok")
        return 0
    for line in problems:
        prefix = "" if line.startswith(str(args.file)) else f"{args.file}: "
        sys.stderr.write(f"{prefix}{line}\n")
    return 1


def cmd_dataset_show(args: argparse.Namespace) -> int:
    import os

    from augment.dataset import stored_roll
    from augment.layout import DatasetError
    from augment.simulate import STATUS_FAILED
    from augment.snapshots import snapshot_stored_roll

    output_path(args.out, force=args.force, suffixes=(".png",))
    output_path(args.frames, force=args.force, suffixes=(".png",))
    if args.frames and os.path.realpath(args.frames) == os.path.realpath(args.out):
        raise CliError("--out and --frames name the same file")
    input_file(args.file)
    try:
        row = stored_roll(args.file, args.index)
    except DatasetError as e:
        raise CliError(str(e)) from None
    status = int(row["status"])
    if status < 0:
        raise CliError(f"{args.file}: roll {args.index} is missing (its shard is not written); "
                       "rerun the same etroll augment command to resume")
    if status == STATUS_FAILED:
        raise CliError(f"{args.file}: roll {args.index} failed in the simulation (object "
                       "lost): nothing stored to draw")
    import math

    import numpy as np

    from twin.plots import stored_roll_figure
    from twin.sensor import BarometerParams

    n = int(row["length"])
    names = row["label_names"]
    label = int(row["label"])
    obj = names[label] if 0 <= label < len(names) else "?"
    angle = math.degrees(float(row["angle0_rad"]))
    title = (f"{os.path.basename(args.file)} roll {args.index}: {obj}, x0 "
             f"{float(row['x0_m']) * 1e3:+.1f} mm, angle {angle:.0f} deg, "
             f"{row['config'].get('palm', 'dynamic')} palm, seed {row['config']['seed']}"
             + (" (truncated)" if status == 2 else ""))
    t = np.arange(n) / row["rate_hz"]
    stored_roll_figure(t, np.asarray(row["calibrated"][:n], float), row["used_channels"],
                       np.asarray(row["phase"][:n]), row["phase_names"],
                       np.asarray(row["theta"][:n], float),
                       np.asarray(row["palm_width"][:n], float), title, args.out,
                       filter_window=BarometerParams().filter_window, force=args.force)
    wrote(args.out)
    if args.frames:
        try:
            res = snapshot_stored_roll(args.file, args.index, args.frames,
                                       renderer=args.renderer, force=args.force)
        except DatasetError as e:
            raise CliError(str(e)) from None
        if not res["matches_stored"]:
            warn("etroll dataset show", f"roll {args.index} run again differs from the stored "
                 f"one in {', '.join(res['differs'])} (written by another etroll version?); "
                 "the strip shows the re-run")
        wrote(args.frames)
    return 0
