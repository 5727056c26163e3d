"""The generator's commands: ``etroll augment`` and ``etroll dataset info|check``."""

from __future__ import annotations

import argparse
import json
import sys

from common.cli import (
    CliError,
    Parser,
    nonneg_float,
    nonneg_int,
    plural,
    positive_int,
    print_summary,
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
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_augment)


def cmd_augment(args: argparse.Namespace) -> int:
    from augment.config import ConfigError, build_config
    from augment.generate import GeneratorError, Interrupted, generate

    if args.ray_address and args.backend != "ray":
        raise CliError("--ray-address needs --backend ray")
    try:
        cfg = build_config(args.config, per_class=args.per_class, seed=args.seed,
                           objects=tuple(args.objects) if args.objects else None,
                           params=args.params, params_spread=args.params_spread)
        summary = generate(cfg, args.out, workers=args.workers, backend=args.backend,
                           ray_address=args.ray_address, progress=not args.no_progress,
                           shard_size=args.shard_size)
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
        print(f"written to {summary['out']}")
    return 0


def _add_dataset(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dataset", help="inspect a dataset (info, check)",
                       description="Summarise or verify a dataset written by etroll augment.")
    dsub = p.add_subparsers(dest="action", metavar="ACTION", parser_class=Parser)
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
    print_summary(summary, args.json)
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
