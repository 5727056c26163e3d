"""The ``etroll`` subcommands of twin mode: ``twin`` (mirror the hardware live, or a recorded
run), ``compare`` (the gap between a session's real and predicted traces) and ``calibrate``
(fit the strip to sessions), and the object check after ``etroll hw run``."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys

import numpy as np

from common.cli import (
    CliError,
    clean,
    finite_float,
    input_file,
    nonneg_int,
    output_path,
    plural,
    print_summary,
    warn,
    wrote,
)
from real.commands import (
    PROCEDURES,
    check_bus_before_moving,
    hardware_config,
    on_sigterm,
    port_args,
    report_stop,
)

#: The fastest live twin loop, Hz: the twin's compute per tick is up to ~4 ms (p99,
#: benchmarks/twin_loop.py), and a palm-study tick's bus traffic (a median 118 bytes at 10 bits
#: a byte, and three status packets each after the XM430's default 0.5 ms return delay) takes
#: ~2.7 ms even at 1 Mbaud, so 5 ms a tick is the floor.
MAX_RATE_HZ = 200.0


def register(sub: argparse._SubParsersAction) -> None:
    import real.commands

    _add_twin(sub)
    _add_compare(sub)
    _add_calibrate(sub)
    if _check_hw_run not in real.commands.AFTER_RUN:
        real.commands.AFTER_RUN.append(_check_hw_run)


def _check_hw_run(path: str, args: argparse.Namespace) -> dict | None:
    """After ``etroll hw run``: do the taxels fit the object named? (twinmode.object_check)"""
    if getattr(args, "no_object_check", False):
        return None
    from twin.io import read_roll_file

    fit = _object_check(read_roll_file(path))
    if fit is None:
        return None
    if fit.mismatch:
        warn("etroll hw run", fit.message())
    return {"object_check": fit.as_dict()}


def _add_twin(sub: argparse._SubParsersAction) -> None:
    from urdf.spec import ALL_OBJECTS

    p = sub.add_parser("twin", help="mirror the hardware (live or a recorded run) in the twin",
                       description="Twin mode: the simulation follows the hardware's joint "
                       "states tick by tick, predicts every taxel causally, and records the "
                       "prediction beside the real taxel stream in a session file (flushed as "
                       "it goes). Live: --port and --taxel-port, --mode active runs Table I on "
                       "the hardware, --mode passive only listens (no write instruction at all). "
                       "Offline: --replay RUN.h5 (a file of etroll hw run, or a session).")
    port_args(p, required=False)
    p.add_argument("--taxel-port", default=None, help="taxel stream port (live)")
    p.add_argument("--taxel-baud", type=int, default=115200)
    p.add_argument("--object", choices=list(ALL_OBJECTS), default=None,
                   help="the object in the hand (live)")
    p.add_argument("--mode", choices=("active", "passive"), default="active")
    p.add_argument("--procedure", choices=PROCEDURES, default="table1",
                   help="active mode: the procedure to run")
    p.add_argument("--duration-s", type=float, default=None,
                   help="passive mode: listen this long (default: until Ctrl-C)")
    p.add_argument("--rate-hz", type=finite_float, default=None,
                   help="live: the twin loop's rate, Hz (active: the procedure runs at it; "
                   "passive: the polling rate); unset: 45 Hz, the taxel rate")
    p.add_argument("--replay", default=None, help="mirror this recorded run instead")
    p.add_argument("--params", default=None,
                   help="parameters fitted by etroll calibrate (TOML): the fitted strip for the "
                   "prediction and, when the file has them, the [contact] frictions for the "
                   "mirror's physics")
    p.add_argument("--no-object-check", action="store_true",
                   help="skip the check that the real taxels fit the object named (it mirrors "
                   "the run again with each of the paper's objects: ~5 s each)")
    p.add_argument("--no-observer", action="store_true",
                   help="let the twin's object move by the twin's physics alone (default: the "
                   "observer pulls it towards where the joints and the taxels say the real "
                   "object is; docs/twin.md)")
    p.add_argument("--object-edge-mm", type=finite_float, default=0.0, metavar="MM",
                   help="the real object's edges are rounded by this radius, mm (measured on "
                   "it; default 0: as sharp as the twin's prism). The twin's prism is then "
                   "rounded as much: its physics, its taxel loads and the widths the observer "
                   "predicts (docs/twin.md)")
    p.add_argument("--x0-mm", type=finite_float, default=None, metavar="MM",
                   help="the object's known placement along the strip from the array midpoint, "
                   "mm (a jig put it there): the twin's object starts there. With --no-observer "
                   "the session's track then does not come from the taxels, and etroll "
                   "calibrate can fit the hole offset on it (docs/twin.md)")
    p.add_argument("--out", required=True, help="session file to write (HDF5)")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--slow-bus", action="store_true",
                   help="live, active: run even when a tick's bus traffic does not fit the tick "
                   "at --baud (the loop then misses its deadlines; see etroll hw ping)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_twin)


def cmd_twin(args: argparse.Namespace) -> int:
    previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        return _twin(args)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _twin(args: argparse.Namespace) -> int:
    output_path(args.out, force=args.force, suffixes=(".h5", ".hdf5"))
    if args.x0_mm is not None and abs(args.x0_mm) > 50.0:
        raise CliError(f"--x0-mm {args.x0_mm:g} is off the strip (the array spans about "
                       "+-45 mm from its midpoint): give the placement within 50 mm")
    args.x0_m = None if args.x0_mm is None else args.x0_mm * 1e-3
    if not 0.0 <= args.object_edge_mm <= 5.0:
        raise CliError(f"--object-edge-mm {args.object_edge_mm:g} must be 0-5 mm (a prism's "
                       "rounded edge)")
    from twinmode.observer import ObserverParams

    args.observer = ObserverParams(edge_radius_m=args.object_edge_mm * 1e-3)
    args.sensor_unit = args.physics = None
    if args.params:
        from twin.params import apply_params_to_unit, load_contact
        from twin.world import PhysicsParams

        try:
            args.sensor_unit = apply_params_to_unit(args.params)
            contact = load_contact(args.params)
        except (ValueError, OSError) as e:
            raise CliError(str(e)) from None
        if contact:  # the mirror's physics with the calibrated friction
            args.physics = PhysicsParams(**{k: v for k, (v, _) in contact.items()})
    if args.rate_hz is not None and args.rate_hz <= 0:
        raise CliError("--rate-hz must be > 0")
    if args.rate_hz is not None and args.rate_hz > MAX_RATE_HZ:
        raise CliError(f"--rate-hz {args.rate_hz:g} is faster than the twin can tick: at most "
                       f"{MAX_RATE_HZ:g} Hz (its own compute is up to ~4 ms a tick, p99, and "
                       "a Sync Read of three servos ~2.7 ms at 1 Mbaud)")
    if args.replay:
        if args.port or args.taxel_port:
            raise CliError("--replay mirrors a recorded run: give it without --port/--taxel-port")
        if args.rate_hz is not None:
            raise CliError("--replay mirrors the recorded ticks: give it without --rate-hz")
        return _twin_replay(args)
    if not (args.port and args.taxel_port and args.object):
        raise CliError("live twin mode needs --port, --taxel-port and --object "
                       "(or --replay RUN.h5)")
    if args.duration_s is not None and not (math.isfinite(args.duration_s) and
                                            args.duration_s > 0):
        raise CliError("--duration-s must be > 0")
    return _twin_live(args)


def _params_config(args: argparse.Namespace) -> dict:
    """What a session says of the parameters it was mirrored with (and a known placement)."""
    out: dict = {} if getattr(args, "x0_mm", None) is None else {"x0_known_mm": args.x0_mm}
    if not args.params:
        return out
    out["params"] = str(args.params)
    if args.physics is not None:
        out["physics"] = {k: v for k, v in vars(args.physics).items() if v is not None}
    return out


def _object_check(record: dict, known: dict | None = None, **replay_kw):
    """The twin's check of the object named (twinmode.object_check): None when it cannot run
    (a recording too short or without contact)."""
    import numpy as np

    from twinmode.object_check import check_object

    try:
        fit = check_object(record, known=known, **replay_kw)
    except (ValueError, KeyError) as e:
        warn("etroll", f"the object check could not run ({e})")
        return None
    return fit if any(np.isfinite(v) for v in fit.scores.values()) else None


def _twin_replay(args: argparse.Namespace) -> int:
    import time as _time
    from pathlib import Path

    from twin.io import read_roll_file
    from twinmode.mirror import replay
    from twinmode.session import as_record, read_session, save_session

    src = Path(args.replay)
    if not src.is_file():
        raise CliError(f"{args.replay}: " + ("is a directory" if src.is_dir() else
                                             "no such file"))
    t0 = _time.perf_counter()
    try:
        try:
            record = as_record(read_session(args.replay))
        except ValueError:
            record = read_roll_file(args.replay)
        sensor = None
        if args.sensor_unit is not None:
            from twin.taxels import StreamingSensor

            obj = record["config"]["object_name"]
            sensor = StreamingSensor(obj, *args.sensor_unit, None, with_drift=False,
                                     rate_hz=float(record["rate_hz"]))
        session = replay(record, sensor=sensor, params=args.physics,
                         observe=not args.no_observer, x0_m=args.x0_m, observer=args.observer)
    except (ValueError, KeyError, OSError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise CliError(f"{args.replay}: not a recorded run or session ({first})") from None
    from twinmode.observer import session_problems

    problems = session_problems(session["t"], session["real_raw"],
                                session["inputs"].strip_force_n, session["calibration"],
                                session["used_channels"], session["observer"],
                                regrasps=session["regrasps"])
    fit = None
    if not args.no_object_check:
        named = record["config"]["object_name"]
        fit = _object_check(record, known={named: session}, sensor_unit=args.sensor_unit,
                            params=args.physics, observe=not args.no_observer,
                            observer=args.observer)
        if fit is not None and fit.mismatch:
            problems.append(fit.message())
    ended = "diverged: " + "; ".join(problems) if problems else "complete"
    save_session(args.out, session, {"replay": str(args.replay), **_params_config(args)},
                 force=args.force, ended=ended)
    if fit is not None:
        from twinmode.session import note_outcome

        note_outcome(args.out, object_check=fit.as_dict())
    took = _time.perf_counter() - t0
    span = float(session["t"][-1] - session["t"][0]) if len(session["t"]) > 1 else 0.0
    summary = {"replayed": str(args.replay), "ticks": len(session["t"]), "duration_s": span,
               "seconds": round(took, 2),
               "times_real_time": round(span / took, 1) if took > 0 else None,
               "x0_mm": session["x0_m"] * 1e3, "observer": not args.no_observer,
               "ended": ended,
               **({"object_check": fit.as_dict()} if fit is not None else {})}
    print_summary(summary, args.json)
    for line in problems:
        print(f"etroll twin: warning: {line}", file=sys.stderr)
    if not args.json:
        wrote(args.out)
    return 0


def _twin_live(args: argparse.Namespace) -> int:
    from twin.controllers import make_palm_controller
    from twin.procedure import TABLE_I
    from twin.taxels import unit
    from twinmode.live import run_twin, running_error
    from twinmode.session import SessionWriter

    config = hardware_config(args)
    array, calibration = args.sensor_unit or unit()
    used = list(array.params.used_channels)
    from twin.procedure import PALM_STUDY

    procedure = (TABLE_I if args.procedure == "table1" else PALM_STUDY) \
        if args.mode == "active" else None
    phase_names = [p.name for p in procedure.phases] if procedure else ["passive"]
    rate = args.rate_hz or array.params.sample_rate_hz
    per_second = max(1, round(rate))

    def writer(x0: float) -> SessionWriter:
        return SessionWriter(args.out, n_taxels=array.params.n_taxels,
                             rate_hz=rate, object_name=args.object,
                             mode=f"live-{args.mode}", config={"port": args.port,
                                                               "taxel_port": args.taxel_port,
                                                               "mode": args.mode,
                                                               **_params_config(args)},
                             phase_names=phase_names, calibration=calibration,
                             used_channels=used, x0_m=x0, force=args.force,
                             flush_every=per_second,
                             placement_known=args.x0_m is not None and args.no_observer)

    if args.mode == "active":
        check_bus_before_moving("etroll twin", config, slow_ok=args.slow_bus, rate_hz=rate)
    bar = None
    if not args.no_progress and not args.json:
        from tqdm import tqdm

        total = int(procedure.nominal_duration_s() * rate) if procedure else (
            int(args.duration_s * rate) if args.duration_s else None)
        bar = tqdm(total=total, unit="tick", desc=f"twin {args.mode}", dynamic_ncols=True)
    reals, preds = [], []

    def on_tick(k: int, d: dict) -> None:
        reals.append(d["real"])
        preds.append(d["predicted"])
        if bar is not None:
            bar.update(1)
            if k % per_second == per_second - 1:
                err = running_error(np.asarray(reals), np.asarray(preds), calibration, used)
                bar.set_postfix_str(f"median RMSE {err:.3f} N")

    import numpy as np

    try:
        path, error = run_twin(config, args.taxel_port, args.object, writer, mode=args.mode,
                               procedure=procedure, palm=make_palm_controller("dynamic"),
                               duration_s=args.duration_s, taxel_baud=args.taxel_baud,
                               on_tick=on_tick, sensor_unit=args.sensor_unit,
                               rate_hz=args.rate_hz, physics=args.physics,
                               observe=not args.no_observer, x0_m=args.x0_m,
                               observer=args.observer)
    finally:
        if bar is not None:
            bar.close()
    err = running_error(np.asarray(reals), np.asarray(preds), calibration, used) \
        if reals else float("nan")
    if error is not None:
        where = f"; {len(reals)} ticks in {path}" if path else "; nothing recorded"
        return report_stop("etroll twin", error, where)
    from twinmode.session import as_record, note_outcome, read_session

    session = read_session(path)
    ended, fit = session["ended"], None
    if not args.no_object_check and args.mode == "active":
        fit = _object_check(as_record(session), sensor_unit=args.sensor_unit,
                            params=args.physics, observe=not args.no_observer,
                            observer=args.observer)
        if fit is not None:
            if fit.mismatch:
                ended = ("diverged: " + ended.removeprefix("diverged: ") + "; "
                         if ended.startswith("diverged") else "diverged: ") + fit.message()
            note_outcome(path, ended=ended, object_check=fit.as_dict())
    for line in ended.removeprefix("diverged: ").split("; ") if ended != "complete" else ():
        print(f"etroll twin: warning: {line}", file=sys.stderr)
    summary = {"mode": args.mode, "ticks": len(reals), "median_rmse_n": err,
               "session": str(path), "ended": ended,
               **({"object_check": fit.as_dict()} if fit is not None else {})}
    print_summary(summary, args.json)
    if not args.json:
        wrote(args.out)
    return 0


# ---------------------------------------------------------------------------- compare
def _add_compare(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("compare", help="the gap between a session's real and predicted traces",
                       description="Compare the real and the predicted (twin) taxel traces of "
                       "a session file: calibrated, gaps interpolated, filtered by the paper's "
                       "moving average of 20 samples; the time offset between them by "
                       "cross-correlation (positive: the real stream lags), then per channel "
                       "Pearson r, RMSE / range of the real trace, and the Table II peak-time "
                       "error and amplitude and width ratios (real / predicted).")
    p.add_argument("session", metavar="SESSION.h5", help="a session file (etroll-session)")
    p.add_argument("--channels", type=nonneg_int, nargs="+", default=None, metavar="CH",
                   help="0-based channels to compare (default: the session's used channels)")
    p.add_argument("--raw", action="store_true",
                   help="compare the calibrated traces without the moving average")
    p.add_argument("--no-object-check", action="store_true",
                   help="skip the check that the real taxels fit the session's object (the twin "
                   "mirrors the session again with each of the paper's objects: ~15 s)")
    p.add_argument("--max-lag-s", type=finite_float, default=None, metavar="S",
                   help="the largest time offset searched between the streams, s (default 1; "
                   "the hardware lags far less): widen it only for a recording whose clocks "
                   "you know to differ")
    p.add_argument("--floor", default=None, metavar="OTHER.h5",
                   help="a second session of the same hand, object, procedure and placement "
                   "(a jig): its real stream against this one's gives each figure's noise "
                   "floor, shown beside it (what no twin can beat; sessions placed differently "
                   "measure the placement instead; docs/twin.md says how to read the two)")
    p.add_argument("--plot", default=None,
                   help="overlay per channel and the two heatmaps (PNG)")
    p.add_argument("--force", action="store_true", help="replace an existing --plot file")
    p.add_argument("--json", action="store_true", help="print everything as JSON")
    p.set_defaults(func=cmd_compare)


def _json_ready(value: object) -> object:
    """NaN and inf (a metric without a value) as null: JSON has no NaN."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_ready(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def cmd_compare(args: argparse.Namespace) -> int:
    from pathlib import Path

    from twinmode.compare import compare_traces, noise_floor, with_floor
    from twinmode.compare_io import FILTER_WINDOW, SessionError, load_session
    from twinmode.compare_plot import compare_figure

    output_path(args.plot, force=args.force, suffixes=(".png",))
    if args.max_lag_s is not None and args.max_lag_s < 0:
        raise CliError("--max-lag-s must be >= 0")
    try:
        session = load_session(args.session, args.channels, filtered=not args.raw)
        other = None if args.floor is None else \
            load_session(args.floor, session.channels, filtered=not args.raw)
        floor = None if other is None else noise_floor(session, other, args.max_lag_s)
    except SessionError as e:
        raise CliError(str(e)) from None
    res = compare_traces(session.t, session.real, session.predicted, session.rate_hz,
                         session.channels, offset_channels=session.used_channels,
                         max_lag_s=args.max_lag_s)
    res["session"] = session.info()
    if floor is not None:
        with_floor(res, floor)
    if res["offset"]["ambiguous"]:
        warn("etroll compare", f"the alignment of the two streams is ambiguous: "
             f"{res['offset']['ambiguous']}; the figures use {res['offset']['s']:+.3f} s")
    if not res["loaded_channels"]:
        warn("etroll compare", "no compared taxel was loaded (none spans 0.05 N): the strip "
             "never felt the object, and no figure below says anything")
    for name in ("real", "predicted"):
        if not session.rest[name]["rezeroed"]:
            warn("etroll compare", f"the {name} stream has no rest samples at its start (it "
                 "starts in contact): not re-zeroed, its calibration's offsets stand")
    gaps = res["session"]["interpolated"]
    for name in ("real", "predicted"):
        worst = {c: n for c, n in gaps[f"{name}_per_channel"].items() if n > 0.25 * res["samples"]}
        if worst:
            c, n = max(worst.items(), key=lambda kv: kv[1])
            warn("etroll compare", f"the {name} stream misses {n} of {res['samples']} samples "
                 f"on channel {c} (interpolated)")
    if not args.no_object_check:
        from twinmode.object_check import check_object
        from twinmode.session import as_record, read_session

        try:
            fit = check_object(as_record(read_session(args.session)))
        except (ValueError, KeyError) as e:
            warn("etroll compare", f"the object check could not run ({e})")
        else:
            res["object_check"] = fit.as_dict()
            if fit.mismatch:
                warn("etroll compare", fit.message())
    if args.plot:
        try:
            compare_figure(session, res, args.plot, force=args.force)
        except OSError as e:  # checked before the work; only a race gets here
            raise CliError(str(e)) from None
        res["plot"] = args.plot
    out = clean(res)
    if args.json:
        print(json.dumps(_json_ready(out), indent=2))
        return 0

    def num(x: float | None, spec: str) -> str:
        return "-" if x is None or not np.isfinite(x) else format(x, spec)

    off = out["offset"]
    how = f"moving average of {FILTER_WINDOW}" if session.filtered else "unfiltered"
    print(f"{Path(args.session).name}: {plural(out['samples'], 'sample')} at "
          f"{out['rate_hz']:g} Hz, {plural(len(out['channels']), 'channel')}, calibrated, {how}")
    print(f"offset: {off['s']:+.3f} s ({off['samples']:+d} samples; positive = real lags "
          f"predicted), correlation {num(off['correlation'], '.3f')}; "
          f"overlap {out['overlap_samples']} samples")
    if gaps["real_samples"] or gaps["predicted_samples"]:
        print(f"interpolated: {gaps['real_samples']} real and {gaps['predicted_samples']} "
              "predicted samples")
    fl = out.get("floor")

    def pair(row: dict, key: str) -> str:  # the figure, and its floor when there is one
        text = num(row[key], ".3f")
        if fl is None:
            return f"{text:>7}"
        return f"{text:>7} {'(' + num(row['floor_' + key], '.3f') + ')':>8}"

    head = ("r", "NRMSE") if fl is None else ("r (floor)", "NRMSE (floor)")
    width = 7 if fl is None else 16
    print(f"{'taxel':>5} {head[0]:>{width}} {head[1]:>{width}} {'peak dt s':>9} {'amp r/p':>8} "
          f"{'width r/p':>9} {'peaks r/p':>9}")
    for row in out["per_channel"]:
        print(f"{row['taxel']:>5} {pair(row, 'r')} {pair(row, 'nrmse')} "
              f"{num(row['peak_time_error_s'], '+.3f'):>9} "
              f"{num(row['amplitude_ratio'], '.3f'):>8} {num(row['width_ratio'], '.3f'):>9} "
              f"{row['real_peaks']:>5}/{row['predicted_peaks']}"
              + ("" if row["loaded"] else "  not loaded: not in the median"))
    m = dict(out["median"])
    if fl is not None:
        m.update({"floor_r": fl["median"]["r"], "floor_nrmse": fl["median"]["nrmse"]})
    print(f"{'median':>5} {pair(m, 'r')} {pair(m, 'nrmse')} "
          f"{num(m['peak_time_error_s'], '+.3f'):>9} {num(m['amplitude_ratio'], '.3f'):>8} "
          f"{num(m['width_ratio'], '.3f'):>9}  over {len(out['loaded_channels'])} loaded taxels")
    if fl is None:
        print("noise floor: not measured (--floor OTHER.h5, a second session of the same hand "
              "and object, gives it)")
    else:
        print(f"noise floor: {Path(fl['session']).name}'s real stream against this one's "
              f"(offset {fl['offset_s']:+.3f} s); a figure at its floor is as good as any twin "
              "can do")
    if args.plot:
        wrote(args.plot)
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
    p.add_argument("--force", action="store_true",
                   help="replace an existing params file, and write a fit that does not improve "
                   "on the defaults where it is checked (the holdout, or each session's second "
                   "half)")
    p.set_defaults(func=cmd_calibrate)


def cmd_calibrate(args: argparse.Namespace) -> int:
    import os

    from twinmode.calibrate import fit_sensor, load_session, validate_fit

    output_path(args.out, force=args.force, suffixes=(".toml",))
    paths = list(args.sessions) + ([args.holdout] if args.holdout else [])
    real = [os.path.realpath(x) for x in args.sessions]
    if len(set(real)) != len(real):
        raise CliError("a session is given twice")
    if args.holdout and os.path.realpath(args.holdout) in real:
        raise CliError(f"--holdout {args.holdout} is also a fitting session; hold out another")
    loaded = {}
    for path in paths:  # every input read and checked before the fit
        input_file(path)
        try:
            loaded[path] = load_session(path)
        except ValueError as e:
            raise CliError(str(e)) from None
    contact = None
    try:
        result = fit_sensor([loaded[x] for x in args.sessions])
        if args.fit_contact:
            from twinmode.calibrate import fit_contact
            from twinmode.session import as_record, read_session

            records = []
            for x in args.sessions:
                rec = as_record(read_session(x))
                rec["name"] = x
                records.append(rec)
            contact = fit_contact(records, result)
        holdout = result.evaluate(loaded[args.holdout]) if args.holdout else None
        check = validate_fit([loaded[x] for x in args.sessions],
                             [loaded[args.holdout]] if args.holdout else None)
    except ValueError as e:
        raise CliError(str(e)) from None
    if not check["improved"] and not args.force:
        sys.stderr.write(f"etroll calibrate: the fit does not generalise: on {check['on']} its "
                         f"nRMSE is {check['after']:.4f} against the defaults' "
                         f"{check['before']:.4f}; nothing written (--force writes it anyway)\n")
        return 1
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
        out["validation"] = check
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
    print(f"checked on {check['on']}: nRMSE {check['before']:.4f} with the defaults, "
          f"{check['after']:.4f} fitted" + ("" if check["improved"] else
                                            ": no better (written because of --force)"))
    if contact is not None:
        print(contact.summary())
    wrote(written)
    return 0
