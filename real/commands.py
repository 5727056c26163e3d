"""The hardware commands: ``etroll hw ping``, ``etroll hw run`` and ``etroll emulate``."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time

from common.cli import (
    CliError,
    Parser,
    finite_float,
    nonneg_int,
    output_path,
    print_summary,
    warn,
    wrote,
)

PROCEDURES = ("table1", "palm-study")


def register(sub: argparse._SubParsersAction) -> None:
    _add_hw(sub)
    _add_emulate(sub)
    _add_twin(sub)


def _port_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    p.add_argument("--port", required=required, default=None,
                   help="servo bus port, e.g. /dev/ttyUSB0")
    p.add_argument("--baud", type=int, default=57600, help="servo bus baud rate")
    p.add_argument("--ids", type=int, nargs=3, default=[1, 2, 3],
                   metavar=("SENSING", "RUBBER", "PALM"), help="servo IDs")
    p.add_argument("--latency-timer-ms", type=int, default=None,
                   help="the SDK's LATENCY_TIMER, ms (default 1, a low-latency USB adapter; "
                   "16 for an FTDI adapter left at its default, and on a pseudo-terminal: "
                   "an emulator on this machine, whose replies come late under load)")


def latency_timer_for(port: str | None, given: int | None) -> int:
    """The LATENCY_TIMER to use: the one given, else 16 ms on a pseudo-terminal (no USB
    adapter there: an emulator, e.g. etroll emulate, that shares this machine's cores and
    answers late when they are busy; 1 ms lost its replies under load) and 1 ms otherwise."""
    if given is not None:
        return given
    import os

    real_path = os.path.realpath(port) if port else ""
    return 16 if real_path.startswith("/dev/pts/") else 1


def _hardware_config(args: argparse.Namespace):
    from real.hardware import HardwareConfig

    try:
        return HardwareConfig(port=args.port, baud=args.baud, sensing_id=args.ids[0],
                              rubber_id=args.ids[1], palm_id=args.ids[2],
                              latency_timer_ms=latency_timer_for(args.port,
                                                                 args.latency_timer_ms))
    except ValueError as e:
        raise CliError(str(e)) from None


def _add_hw(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hw", help="the E-TRoll hardware (ping, run)",
                       description="Talk to the E-TRoll's three XM430-W350-R servos (Protocol "
                       "2.0, dynamixel-sdk) and its taxel stream.")
    hsub = p.add_subparsers(dest="action", metavar="ACTION", parser_class=Parser)
    hsub.required = True
    pp = hsub.add_parser("ping", help="list the servos that answer")
    _port_args(pp)
    pp.add_argument("--json", action="store_true")
    pp.set_defaults(func=cmd_hw_ping)
    pr = hsub.add_parser("run", help="run a procedure on the hardware and record it",
                         description="Run the Table I procedure (or the palm study) on the "
                         "hardware with the eq. (5) palm controller, recording joint states "
                         "and the taxel stream in the layout of `etroll roll --out`. Torque is "
                         "off at the end, on a fault, on Ctrl-C and on SIGTERM; the file holds "
                         "every tick up to that moment.")
    _port_args(pr)
    pr.add_argument("--taxel-port", required=True, help="the taxel stream's serial port")
    pr.add_argument("--taxel-baud", type=int, default=115200)
    from urdf.spec import ALL_OBJECTS

    pr.add_argument("--object", required=True, choices=list(ALL_OBJECTS),
                    help="the object in the hand (the recording's label)")
    pr.add_argument("--procedure", choices=PROCEDURES, default="table1")
    from twin.controllers import PALM_CONTROLLERS

    pr.add_argument("--palm", choices=list(PALM_CONTROLLERS), default="dynamic")
    pr.add_argument("--out", required=True, help="roll file to write (HDF5)")
    pr.add_argument("--no-object-check", action="store_true",
                    help="skip the check that the taxels fit the --object named (the twin "
                    "mirrors the run with each of the paper's objects: ~15 s)")
    pr.add_argument("--force", action="store_true", help="replace an existing --out")
    pr.add_argument("--no-progress", action="store_true")
    pr.add_argument("--json", action="store_true")
    pr.set_defaults(func=cmd_hw_run)


def cmd_hw_ping(args: argparse.Namespace) -> int:
    from real import control_table as ct
    from real.bus import ServoBus
    from real.errors import DynamixelError

    config = _hardware_config(args)
    names = {config.sensing_id: "sensing finger", config.rubber_id: "rubber finger",
             config.palm_id: "palm pinion"}
    modes = {ct.CURRENT_MODE: "current", ct.VELOCITY_MODE: "velocity",
             ct.POSITION_MODE: "position", ct.EXTENDED_POSITION_MODE: "extended position",
             ct.CURRENT_BASED_POSITION_MODE: "current-based position", ct.PWM_MODE: "PWM"}
    rows: list[dict] = []
    found: dict = {}
    try:
        bus = ServoBus.from_config(config.bus_config())
        bus.open()
    except DynamixelError as e:
        raise CliError(str(e)) from None
    try:
        found = bus.scan(config.ids)
        if not found:
            raise CliError(f"no servo answers on {args.port} at {args.baud} baud "
                           f"(IDs {', '.join(map(str, config.ids))}); check power, cable, "
                           "baud and IDs")
        for dxl_id, info in sorted(found.items()):
            mode = bus.read_raw(dxl_id, "operating_mode")
            torque = bus.read_raw(dxl_id, "torque_enable")
            pos = bus.read_raw(dxl_id, "present_position")
            rows.append({"id": dxl_id, "role": names.get(dxl_id, "?"),
                         "model": "XM430-W350-R" if info.model_number == ct.MODEL_NUMBER
                         else f"model {info.model_number}",
                         "model_number": info.model_number, "firmware": info.firmware_version,
                         "mode": modes.get(mode, str(mode)), "torque": bool(torque),
                         "position_deg": round(math.degrees(ct.position_to_rad(pos)), 2)})
    except DynamixelError as e:
        raise CliError(str(e)) from None
    finally:
        # torque off, whatever happened; the servos that never answered cannot confirm it,
        # and the missing IDs are reported below, so the bus's own warnings stay quiet here
        import logging

        quiet = logging.getLogger("real.bus")
        level = quiet.level
        quiet.setLevel(logging.ERROR)
        try:
            bus.close()
        finally:
            quiet.setLevel(level)
    missing = [i for i in config.ids if i not in found]
    if args.json:
        print(json.dumps({"port": args.port, "baud": args.baud, "servos": rows,
                          "missing": missing}, indent=2))
        return 0
    for r in rows:
        print(f"ID {r['id']:>3}  {r['role']:<15} {r['model']:<13} firmware {r['firmware']:<3} "
              f"{r['mode']:<9} torque {'on ' if r['torque'] else 'off'}  "
              f"position {r['position_deg']:8.2f} deg")
    if missing:
        sys.stderr.write(f"etroll hw ping: missing IDs: {', '.join(map(str, missing))}\n")
    return 0


class _Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C so that every ``finally`` runs (torque off, file)."""


def _on_sigterm(signum, frame) -> None:  # noqa: ARG001
    raise _Terminated()


def _report_stop(prog: str, error: BaseException, where: str) -> int:
    """One line for a run that a fault or a signal stopped; its exit status (130 Ctrl-C,
    143 SIGTERM, 1 a fault). Anything else is a bug and is raised."""
    from real.errors import DynamixelError
    from real.tactile import TaxelStreamError
    from twin.procedure import ProcedureError

    if isinstance(error, KeyboardInterrupt):
        sys.stderr.write(f"{prog}: interrupted{where}\n")
        return 143 if isinstance(error, _Terminated) else 130
    if isinstance(error, DynamixelError | TaxelStreamError | ProcedureError | OSError |
                  ValueError):
        sys.stderr.write(f"{prog}: error: {error}{where}\n")
        return 1
    raise error


def cmd_hw_run(args: argparse.Namespace) -> int:
    previous = signal.signal(signal.SIGTERM, _on_sigterm)  # first: before anything can start
    try:
        return _hw_run(args)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _hw_run(args: argparse.Namespace) -> int:
    from real.record import config_dict, hardware_summary, run_hardware, save_hardware_record
    from twin.controllers import make_palm_controller
    from twin.procedure import PALM_STUDY, TABLE_I

    config = _hardware_config(args)
    output_path(args.out, force=args.force, suffixes=(".h5", ".hdf5"))
    procedure = TABLE_I if args.procedure == "table1" else PALM_STUDY
    palm = make_palm_controller(args.palm)
    bar = None
    if not args.no_progress and not args.json:
        from tqdm import tqdm

        bar = tqdm(total=int(procedure.nominal_duration_s() * procedure.rate_hz), unit="tick",
                   desc=f"hw run {args.object}", dynamic_ncols=True)

    def on_tick(k: int, phase: int) -> None:
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(procedure.phases[phase].name, refresh=False)

    try:
        rec, error = run_hardware(config, args.taxel_port, args.object, procedure, palm,
                                  procedure_name=args.procedure, taxel_baud=args.taxel_baud,
                                  on_tick=on_tick)
    finally:
        if bar is not None:
            bar.close()
    summary = None
    if rec.ticks:
        save_hardware_record(rec, args.out, config_dict(config, args.procedure, args.palm,
                                                        args.taxel_port), force=args.force)
        summary = hardware_summary(rec)
    if error is not None:
        where = f"; {rec.ticks} ticks written to {args.out}" if rec.ticks else "; nothing recorded"
        return _report_stop("etroll hw run", error, where + "; torque off")
    if not args.no_object_check:
        from twin.io import read_roll_file

        fit = _object_check(read_roll_file(args.out))
        if fit is not None:
            summary["object_check"] = fit.as_dict()
            if fit.mismatch:
                warn("etroll hw run", fit.message())
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print_summary(summary, False)
        wrote(args.out)
    return 0


# ---------------------------------------------------------------------------- emulate
def _add_emulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("emulate", help="an emulated E-TRoll on two pseudo-terminals",
                       description="Open a pseudo-terminal answering as the E-TRoll's three "
                       "XM430-W350-R servos (Protocol 2.0) and one streaming its taxels, with "
                       "the project's simulation behind them as the plant, in real time. The "
                       "first two lines printed are the servo port and the taxel port. Runs "
                       "until Ctrl-C or SIGTERM.")
    from urdf.spec import ALL_OBJECTS

    p.add_argument("--plant", default=None, help="plant file (TOML, see real/plant.py)")
    p.add_argument("--object", choices=list(ALL_OBJECTS), default=None,
                   help="the object in the emulated hand (default: the plant file's, or the "
                   "cylinder); a twin must be told the same one (etroll twin --object)")
    p.add_argument("--faults", default=None,
                   help="faults to inject, e.g. 'drop=0.01,crc=0.005,hw_error=3:5@8,"
                   "taxel_garbage=0.02,vanish@20' (docs/dynamixel.md)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the injected faults")
    p.add_argument("--duration-s", type=float, default=None,
                   help="stop by itself after this many seconds")
    p.set_defaults(func=cmd_emulate)


def cmd_emulate(args: argparse.Namespace) -> int:
    from real.plant import EmulatedETroll, PlantError, load_plant_file, parse_faults

    try:
        params, hardware = load_plant_file(args.plant)
        parse_faults(args.faults)
    except (PlantError, ValueError) as e:
        raise CliError(str(e)) from None
    if args.object is not None:
        import dataclasses

        params = dataclasses.replace(params, object=args.object)
    if args.duration_s is not None and not (math.isfinite(args.duration_s) and
                                            args.duration_s > 0):
        raise CliError("--duration-s must be > 0")
    # the plant thread holds the GIL while it steps the physics; a short switch interval lets
    # the servo thread answer within the host's reply window (CPython's default is 5 ms)
    emu = EmulatedETroll(params, hardware, faults=args.faults, seed=args.seed,
                         switch_interval_s=5e-5)
    stop = {"now": False}

    def on_signal(signum, frame) -> None:  # noqa: ARG001
        stop["now"] = True

    old_term = signal.signal(signal.SIGTERM, on_signal)
    old_int = signal.signal(signal.SIGINT, on_signal)
    try:
        servo_port, taxel_port = emu.start()
        print(servo_port, flush=True)
        print(taxel_port, flush=True)
        sys.stderr.write(f"etroll emulate: servos on {servo_port} (IDs "
                         f"{', '.join(map(str, hardware.ids))}, {hardware.baud} baud), taxels "
                         f"on {taxel_port}; plant: {params.object}; Ctrl-C stops\n")
        t0 = time.monotonic()
        while not stop["now"]:
            time.sleep(0.05)
            if emu.error is not None:
                sys.stderr.write(f"etroll emulate: plant stopped: {emu.error}\n")
                return 1
            if args.duration_s is not None and time.monotonic() - t0 >= args.duration_s:
                break
    finally:
        emu.stop()
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)
    s = emu.stats
    sys.stderr.write(f"etroll emulate: stopped after {s.steps} physics steps "
                     f"({s.late_steps} late, max lag {s.max_lag_s * 1e3:.1f} ms), "
                     f"{s.taxel_samples} taxel samples\n")
    return 0


# ---------------------------------------------------------------------------- twin
def _add_twin(sub: argparse._SubParsersAction) -> None:
    from urdf.spec import ALL_OBJECTS

    p = sub.add_parser("twin", help="mirror the hardware (live or a recorded run) in the twin",
                       description="Twin mode: the simulation follows the hardware's joint "
                       "states tick by tick, predicts every taxel causally, and records the "
                       "prediction beside the real taxel stream in a session file (flushed as "
                       "it goes). Live: --port and --taxel-port, --mode active runs Table I on "
                       "the hardware, --mode passive only listens (no write instruction at all). "
                       "Offline: --replay RUN.h5 (a file of etroll hw run, or a session).")
    _port_args(p, required=False)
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
    p.add_argument("--out", required=True, help="session file to write (HDF5)")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_twin)


def cmd_twin(args: argparse.Namespace) -> int:
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _twin(args)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _twin(args: argparse.Namespace) -> int:
    output_path(args.out, force=args.force, suffixes=(".h5", ".hdf5"))
    args.sensor_unit = args.physics = None
    if args.params:
        from twin.calibrate import apply_params_to_unit, load_contact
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
    """What a session says of the parameters it was mirrored with."""
    if not args.params:
        return {}
    out: dict = {"params": str(args.params)}
    if args.physics is not None:
        out["physics"] = {k: v for k, v in vars(args.physics).items() if v is not None}
    return out


def _object_check(record: dict, known: dict | None = None, **replay_kw):
    """The twin's check of the object named (twin.object_check): None when it cannot run
    (a recording too short or without contact)."""
    import numpy as np

    from twin.object_check import check_object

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
    from twin.mirror import replay
    from twin.session import as_record, read_session, save_session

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
                         observe=not args.no_observer)
    except (ValueError, KeyError, OSError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise CliError(f"{args.replay}: not a recorded run or session ({first})") from None
    from twin.observer import session_problems

    problems = session_problems(session["t"], session["real_raw"],
                                session["inputs"].strip_force_n, session["calibration"],
                                session["used_channels"], session["observer"])
    fit = None
    if not args.no_object_check:
        named = record["config"]["object_name"]
        fit = _object_check(record, known={named: session}, sensor_unit=args.sensor_unit,
                            params=args.physics, observe=not args.no_observer)
        if fit is not None and fit.mismatch:
            problems.append(fit.message())
    ended = "diverged: " + "; ".join(problems) if problems else "complete"
    save_session(args.out, session, {"replay": str(args.replay), **_params_config(args)},
                 force=args.force, ended=ended)
    if fit is not None:
        from twin.session import note_outcome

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
    from real.twinmode import run_twin, running_error
    from twin.controllers import make_palm_controller
    from twin.procedure import TABLE_I
    from twin.session import SessionWriter
    from twin.taxels import unit

    config = _hardware_config(args)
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
                             flush_every=per_second)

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
                               observe=not args.no_observer)
    finally:
        if bar is not None:
            bar.close()
    err = running_error(np.asarray(reals), np.asarray(preds), calibration, used) \
        if reals else float("nan")
    if error is not None:
        where = f"; {len(reals)} ticks in {path}" if path else "; nothing recorded"
        return _report_stop("etroll twin", error, where)
    from twin.session import as_record, note_outcome, read_session

    session = read_session(path)
    ended, fit = session["ended"], None
    if not args.no_object_check and args.mode == "active":
        fit = _object_check(as_record(session), sensor_unit=args.sensor_unit,
                            params=args.physics, observe=not args.no_observer)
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
