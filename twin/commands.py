"""The simulation's commands: ``etroll roll``, ``etroll palm-study``, ``etroll snapshot``.

Registered by the application layer (:mod:`etroll.cli`); they parse, check outputs before the
work, and wire twin's own functions.
"""

from __future__ import annotations

import argparse
import json
import math

from common.cli import (
    CliError,
    finite_float,
    nonneg_int,
    output_path,
    print_summary,
    whole_number,
    wrote,
)


def register(sub: argparse._SubParsersAction) -> None:
    _add_roll(sub)
    _add_palm_study(sub)
    _add_snapshot(sub)
    _add_calibrate(sub)


def _add_pose_args(p: argparse.ArgumentParser) -> None:
    from twin.controllers import PALM_CONTROLLERS
    from urdf.spec import ALL_OBJECTS

    p.add_argument("--object", default="cylinder", choices=list(ALL_OBJECTS))
    p.add_argument("--seed", type=nonneg_int, default=0,
                   help="random seed (>= 0): initial pose and sensor noise")
    p.add_argument("--index", type=nonneg_int, default=0,
                   help="roll index within the seed: `etroll roll --seed S --index I` is roll I "
                   "of `etroll augment --seed S` (same settings, same traces)")
    p.add_argument("--x-mm", type=finite_float, default=None,
                   help="initial object centre along the strip from the array midpoint, mm "
                   "(default: drawn from the seed, within +-10 mm)")
    p.add_argument("--angle-deg", type=finite_float, default=None,
                   help="initial rotation about the prism axis, deg (default: drawn from the "
                   "seed)")
    p.add_argument("--palm", default="dynamic", choices=list(PALM_CONTROLLERS))
    p.add_argument("--force", action="store_true", help="replace existing output files")


def _config(args: argparse.Namespace):
    from twin.roll import RollConfig, initial_pose

    x0, a0 = initial_pose(args.object, args.seed, args.index)
    config = RollConfig(object_name=args.object, seed=args.seed, index=args.index, palm=args.palm,
                        x0_m=x0 if args.x_mm is None else args.x_mm * 1e-3,
                        angle0_rad=a0 if args.angle_deg is None else math.radians(args.angle_deg))
    try:
        config.validate()
    except ValueError as e:
        raise CliError(str(e)) from None
    return config


# ---------------------------------------------------------------------------- roll
def _add_roll(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("roll", help="simulate one Table I roll",
                       description="Simulate one roll of the paper's Table I procedure and sense "
                       "it with the taxel model.")
    _add_pose_args(p)
    p.add_argument("--out", default=None, help="write the roll to this HDF5 file")
    p.add_argument("--plot", default=None, help="draw the paper's Fig. 10 for this roll (PNG)")
    p.add_argument("--params", default=None,
                   help="parameters fitted by etroll calibrate (TOML): the fitted strip instead "
                   "of the default unit, and the [contact] frictions when the file has them")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_roll)


def cmd_roll(args: argparse.Namespace) -> int:
    config = _config(args)
    output_path(args.out, force=args.force, suffixes=(".h5", ".hdf5"))
    output_path(args.plot, force=args.force, suffixes=(".png",))
    from twin.roll import run_roll
    from twin.taxels import sense_roll

    array = calibration = None
    if args.params:
        from dataclasses import replace

        from twin.calibrate import apply_params_to_unit, load_contact

        try:
            array, calibration = apply_params_to_unit(args.params)
            contact = load_contact(args.params)  # {strip_friction, rubber_friction: (v, sd)}
        except (ValueError, OSError) as e:
            raise CliError(str(e)) from None
        if contact:
            physics = replace(config.physics, **{k: v for k, (v, _sd) in contact.items()})
            config = replace(config, physics=physics)
    roll = run_roll(config)
    traces = sense_roll(roll, array, calibration)
    summary = {**roll.summary(), **traces.summary()}
    written = []
    if args.out:
        from twin.io import save_roll

        written.append(save_roll(roll, args.out, taxels=traces, force=args.force))
    if args.plot:
        from twin.plots import fig10

        summary["plot_channels"] = [c + 1 for c in fig10(roll, traces, args.plot,
                                                          force=args.force)]
        written.append(args.plot)
    print_summary(summary, args.json)
    if not args.json:
        for path in written:
            wrote(path)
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
    from common.cli import clean
    from twin.studies import palm_study

    result = clean(palm_study())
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
    p = sub.add_parser("snapshot", help="render frames of a roll (headless TinyRenderer)",
                       description="Run a Table I roll in DIRECT mode and render the hand at "
                       "the given times into one PNG.")
    _add_pose_args(p)
    p.set_defaults(object="hexagon")
    p.add_argument("--times", type=finite_float, nargs="+", default=[0.5, 9.0, 17.0, 25.0, 33.0],
                   help="seconds from the start of the procedure")
    p.add_argument("--width", type=whole_number(16), default=480, help="frame width, pixels")
    p.add_argument("--height", type=whole_number(16), default=360, help="frame height, pixels")
    p.add_argument("--out", required=True, help="PNG to write")
    p.set_defaults(func=cmd_snapshot)


def cmd_snapshot(args: argparse.Namespace) -> int:
    if any(t < 0 for t in args.times):
        raise CliError("--times must be >= 0")
    config = _config(args)
    output_path(args.out, force=args.force, suffixes=(".png",))
    from twin.plots import frames_figure
    from twin.render import roll_frames

    frames = roll_frames(config, args.times, width=args.width, height=args.height)
    frames_figure([(f"{args.object} t = {t:.1f} s", img) for t, img in frames], args.out,
                  columns=min(5, len(frames)), force=args.force,
                  caption="seen from -y, the rolling plane: left, the sensing finger (the "
                  "taxel strip, dark); right, the rubber finger (red pad)")
    wrote(args.out)
    return 0


# ---------------------------------------------------------------------------- calibrate
def _add_calibrate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="fit the taxel model to a real strip from twin sessions",
                       description="Fit the sensor model's parameters (per-taxel gains and "
                       "baselines; the strip's hole offset, kernel spread and relaxation) so "
                       "that the twin's predicted raw traces match the real ones, from twin "
                       "sessions (etroll twin --out), and write them to a params TOML.")
    p.add_argument("sessions", nargs="+", metavar="SESSION.h5",
                   help="twin session files to fit on")
    p.add_argument("--out", required=True, help="params file to write (TOML)")
    p.add_argument("--holdout", default=None, metavar="SESSION.h5",
                   help="a session not used for fitting: the metrics before and after on it")
    p.add_argument("--fit-contact", action="store_true",
                   help="also fit the contact friction: mirror the sessions' joint states "
                   "again at a range of frictions (about 10 replays per session, ~1.5 s each "
                   "for a Table I roll) and say whether the traces tell frictions apart")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--force", action="store_true", help="replace an existing params file")
    p.set_defaults(func=cmd_calibrate)


def cmd_calibrate(args: argparse.Namespace) -> int:
    import os

    from twin.calibrate import fit_sensor, load_session

    output_path(args.out, force=args.force, suffixes=(".toml",))
    paths = list(args.sessions) + ([args.holdout] if args.holdout else [])
    real = [os.path.realpath(x) for x in args.sessions]
    if len(set(real)) != len(real):
        raise CliError("a session is given twice")
    if args.holdout and os.path.realpath(args.holdout) in real:
        raise CliError(f"--holdout {args.holdout} is also a fitting session; hold out another")
    loaded = {}
    for path in paths:  # every input read and checked before the fit
        if not os.path.isfile(path):
            raise CliError(f"{path}: no such file" if not os.path.exists(path) else
                           f"{path}: not a regular file")
        try:
            loaded[path] = load_session(path)
        except ValueError as e:
            raise CliError(str(e)) from None
    contact = None
    try:
        result = fit_sensor([loaded[x] for x in args.sessions])
        if args.fit_contact:
            from twin.calibrate import fit_contact
            from twin.session import as_record, read_session

            records = []
            for x in args.sessions:
                rec = as_record(read_session(x))
                rec["name"] = x
                records.append(rec)
            contact = fit_contact(records, result)
        holdout = result.evaluate(loaded[args.holdout]) if args.holdout else None
    except ValueError as e:
        raise CliError(str(e)) from None
    written = result.save_params(args.out, force=args.force, contact=contact)
    if args.json:
        from common.cli import clean

        out = result.to_dict()
        if contact is not None:
            out["contact"] = {"identified": contact.identified, "scale": contact.scale,
                              "scale_sd": contact.scale_sd, "profile": contact.profile,
                              "noise": contact.noise, "fit_r2": contact.fit_r2,
                              **{k: v for k, (v, _) in contact.values().items()}}
        if holdout is not None:
            out["holdout"] = holdout
        out["written"] = str(written)

        def no_nan(v):  # JSON has no NaN: null (an uncertainty not identified)
            if isinstance(v, dict):
                return {k: no_nan(x) for k, x in v.items()}
            if isinstance(v, list):
                return [no_nan(x) for x in v]
            return None if isinstance(v, float) and not math.isfinite(v) else v

        print(json.dumps(no_nan(clean(out)), indent=2))
        return 0
    print(result.table(holdout))
    if contact is not None:
        print(contact.summary())
    wrote(written)
    return 0
