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
    nonneg_int,
    output_path,
    print_summary,
    warn,
    wrote,
)
from real.budget import DEFAULT_BAUD

PROCEDURES = ("table1", "palm-study")
#: Checks of a finished ``etroll hw run``: ``check(run_path, args) -> dict | None`` (added to the
#: summary). Twin mode registers its object check here (twinmode.commands): the hardware layer
#: never imports twin mode, which sits above it.
AFTER_RUN: list = []


def register(sub: argparse._SubParsersAction) -> None:
    _add_hw(sub)
    _add_emulate(sub)


def port_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    p.add_argument("--port", required=required, default=None,
                   help="servo bus port, e.g. /dev/ttyUSB0")
    p.add_argument("--baud", type=int, default=DEFAULT_BAUD,
                   help=f"servo bus baud rate (default {DEFAULT_BAUD}, as etroll hw setup "
                   "leaves the servos; the XM430's factory rate is 57600)")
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


def hardware_config(args: argparse.Namespace):
    from real.hardware import HardwareConfig

    taxel_baud = getattr(args, "taxel_baud", None)
    if taxel_baud is not None and taxel_baud <= 0:
        raise CliError(f"--taxel-baud must be a positive number of bit/s, got {taxel_baud}")
    try:
        config = HardwareConfig(port=args.port, baud=args.baud, sensing_id=args.ids[0],
                                rubber_id=args.ids[1], palm_id=args.ids[2],
                                latency_timer_ms=latency_timer_for(args.port,
                                                                   args.latency_timer_ms))
        config.bus_config()  # the bus's own checks (baud, IDs, latency timer), before any I/O
    except ValueError as e:
        raise CliError(str(e)) from None
    return config


def _add_hw(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hw", help="the E-TRoll hardware (setup, ping, run)",
                       description="Talk to the E-TRoll's three XM430-W350-R servos (Protocol "
                       "2.0, dynamixel-sdk) and its taxel stream.")
    hsub = p.add_subparsers(dest="action", metavar="ACTION", parser_class=Parser)
    hsub.required = True
    pp = hsub.add_parser("ping", help="list the servos that answer")
    port_args(pp)
    pp.add_argument("--json", action="store_true")
    pp.set_defaults(func=cmd_hw_ping)
    ps = hsub.add_parser("setup", help="bring new XM430-W350-Rs to the E-TRoll's configuration",
                         description="Find the servos at any XM430 rate and give each its "
                         "role's ID, --baud (1 Mbaud), Return Delay Time 0, Drive Mode 0, no "
                         "Homing Offset, position mode and position limits around its joint's "
                         "travel; every "
                         "write with the torque off and read back. New servos all answer as "
                         "ID 1: connect one at a time and give --role. Servos that already "
                         "have their role's IDs are set up together without --role.")
    port_args(ps)
    from real.setup import ROLES

    ps.add_argument("--role", choices=ROLES, default=None,
                    help="set up the one servo connected as this joint's")
    ps.add_argument("--from-baud", type=int, default=None,
                    help="the rate the servos answer at now (default: try every XM430 rate, "
                    "the factory 57600 first)")
    ps.add_argument("--dry-run", action="store_true", help="print the plan, write nothing")
    ps.set_defaults(func=cmd_hw_setup)
    pr = hsub.add_parser("run", help="run a procedure on the hardware and record it",
                         description="Run the Table I procedure (or the palm study) on the "
                         "hardware with the eq. (5) palm controller, recording joint states "
                         "and the taxel stream in the layout of `etroll roll --out`. Torque is "
                         "off at the end, on a fault, on Ctrl-C and on SIGTERM; the file holds "
                         "every tick up to that moment.")
    port_args(pr)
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
    pr.add_argument("--slow-bus", action="store_true",
                    help="run even when the tick's bus traffic does not fit the tick at --baud "
                    "(the run then misses its deadlines; see etroll hw ping)")
    pr.add_argument("--no-progress", action="store_true")
    pr.add_argument("--json", action="store_true")
    pr.set_defaults(func=cmd_hw_run)


def cmd_hw_ping(args: argparse.Namespace) -> int:
    from real import control_table as ct
    from real.bus import ServoBus
    from real.errors import DynamixelError

    config = hardware_config(args)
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
                           "baud and IDs (new servos answer as ID 1 at 57600 baud: set them "
                           f"up with etroll hw setup --port {args.port})")
        delays = {}
        for dxl_id, info in sorted(found.items()):
            delays[dxl_id] = bus.read_raw(dxl_id, "return_delay_time") * ct.RETURN_DELAY_UNIT_S
            mode = bus.read_raw(dxl_id, "operating_mode")
            torque = bus.read_raw(dxl_id, "torque_enable")
            pos = bus.read_raw(dxl_id, "present_position")
            rows.append({"id": dxl_id, "role": names.get(dxl_id, "?"),
                         "model": "XM430-W350-R" if info.model_number == ct.MODEL_NUMBER
                         else f"model {info.model_number}",
                         "model_number": info.model_number, "firmware": info.firmware_version,
                         "mode": modes.get(mode, str(mode)), "torque": bool(torque),
                         "position_deg": round(math.degrees(ct.position_to_rad(pos)), 2)})
            if dxl_id == config.palm_id:  # the palm width by the configuration's pinion zero
                q = config.palm.sign * (ct.position_to_rad(pos) - config.palm.zero_rad)
                rows[-1]["palm_width_mm"] = round(config.width_from_pinion(q) * 1e3, 1)
        fast = bus.probe_fast_sync_read(sorted(found))  # reads only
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
    budget, timer_ms = bus_budget(args.port, args.baud, max(delays.values(), default=0.0),
                                  fast_sync_read=fast)
    if args.json:
        print(json.dumps({"port": args.port, "baud": args.baud, "servos": rows,
                          "missing": missing,
                          "bus_budget": {"tick_bytes": budget.tx_bytes + budget.rx_bytes,
                                         "return_delay_s": budget.return_delay_s,
                                         "bus_ms": round(budget.bus_s * 1e3, 2),
                                         "tick_ms": round(budget.period_s * 1e3, 2),
                                         "fits": budget.fits,
                                         "fast_sync_read": fast},
                          "usb_latency_timer_ms": timer_ms}, indent=2))
        return 0
    for r in rows:
        print(f"ID {r['id']:>3}  {r['role']:<15} {r['model']:<13} firmware {r['firmware']:<3} "
              f"{r['mode']:<9} torque {'on ' if r['torque'] else 'off'}  "
              f"position {r['position_deg']:8.2f} deg"
              + (f"  palm width {r['palm_width_mm']:.1f} mm" if "palm_width_mm" in r else ""))
    print(f"bus: {budget.advice()}" + ("" if fast else " (the servos do not answer Fast "
                                                    "Sync Read: one status packet each)"))
    if missing:
        sys.stderr.write(f"etroll hw ping: missing IDs: {', '.join(map(str, missing))}\n")
    if timer_ms is not None and timer_ms > 1:
        from real.budget import latency_advice

        warn("etroll hw ping", latency_advice(args.port, timer_ms))
    return 0


def cmd_hw_setup(args: argparse.Namespace) -> int:
    from real import control_table as ct
    from real import setup
    from real.errors import DynamixelError

    config = hardware_config(args)
    rates = setup.SCAN_RATES
    if args.from_baud is not None:
        if args.from_baud not in ct.BAUD_RATES.values():
            raise CliError(f"--from-baud {args.from_baud} is not an XM430 rate; choose from "
                           f"{', '.join(map(str, ct.BAUD_RATES.values()))}")
        rates = (args.from_baud,)
    try:
        setup.target_registers(config, args.role or "sensing")  # --baud and limits, before I/O
        found = setup.scan(config, rates, stop_at_first=args.role is not None,
                           on_rate=lambda b: print(f"scanning {args.port} at {b} baud ...",
                                                   file=sys.stderr))
        if not found:
            raise CliError(f"no servo answers on {args.port} at "
                           f"{', '.join(map(str, rates))} baud; check power and cable")
        plans = setup.plan(config, setup.assign_roles(config, found, args.role))
        for pl in plans:
            print("\n".join(pl.lines()))
        if args.dry_run:
            print("dry run: nothing written")
            return 0
        setup.apply(config, plans)
    except DynamixelError as e:
        raise CliError(str(e)) from None
    ids = " ".join(str(pl.target_id) for pl in plans)
    print(f"done; check with: etroll hw ping --port {args.port} --baud {config.baud}"
          + ("" if args.role else f" --ids {ids}"))
    return 0


def bus_budget(port: str, baud: int, return_delay_s: float, rate_hz: float | None = None,
               fast_sync_read: bool = True):
    """The procedure tick's bus budget at ``baud`` with the servos' Return Delay Time
    (:func:`real.budget.table_i_tick`; ``rate_hz``: the tick rate, default Table I's 45 Hz;
    ``fast_sync_read``: whether the servos answer it), and the port's USB latency timer (ms;
    None: none)."""
    from real.budget import table_i_tick, usb_latency_timer_ms
    from twin.procedure import TABLE_I

    return (table_i_tick(baud, return_delay_s, 1.0 / (rate_hz or TABLE_I.rate_hz),
                         fast_sync_read=fast_sync_read),
            usb_latency_timer_ms(port))


def check_bus_before_moving(prog: str, config, *, slow_ok: bool = False,
                            rate_hz: float | None = None) -> None:
    """Before a run moves anything: read the servos' Return Delay Time; refuse in one line
    (:class:`CliError`) when the tick's bus traffic does not fit the tick at the configured baud
    (with ``slow_ok``, warn instead: the run will not keep its rate), and warn when the USB
    adapter's latency timer is above 1 ms. A bus that does not answer is left to the run."""
    from real import control_table as ct
    from real.budget import latency_advice
    from real.bus import ServoBus
    from real.errors import DynamixelError

    delays = []
    try:
        with ServoBus.from_config(config.bus_config()) as bus:
            delays = [bus.read_raw(i, "return_delay_time") * ct.RETURN_DELAY_UNIT_S
                      for i in config.ids]
            fast = bus.probe_fast_sync_read(config.ids)
    except DynamixelError:
        return  # the run opens the bus again and says what is wrong
    budget, timer_ms = bus_budget(config.port, config.baud, max(delays, default=0.0), rate_hz,
                                  fast)
    if not budget.fits and not slow_ok:
        raise CliError(f"the bus is too slow for the tick: {budget.advice()} (or give "
                       "--slow-bus to run anyway, not keeping the procedure's rate)")
    if not budget.fits:
        warn(prog, f"the bus is too slow for the tick: {budget.advice()}")
    if timer_ms is not None and timer_ms > 1:
        warn(prog, latency_advice(config.port, timer_ms))


class _Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C so that every ``finally`` runs (torque off, file)."""


def on_sigterm(signum, frame) -> None:  # noqa: ARG001
    raise _Terminated()


def report_stop(prog: str, error: BaseException, where: str) -> int:
    """One line for a run that a fault or a signal stopped; its exit status (130 Ctrl-C,
    143 SIGTERM, 1 a fault). Anything else is a bug and is raised."""
    from real.errors import DynamixelError
    from real.taxel_format import TaxelStreamError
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
    previous = signal.signal(signal.SIGTERM, on_sigterm)  # first: before anything can start
    try:
        return _hw_run(args)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _hw_run(args: argparse.Namespace) -> int:
    from real.record import config_dict, hardware_summary, run_hardware, save_hardware_record
    from twin.controllers import make_palm_controller
    from twin.procedure import PALM_STUDY, TABLE_I

    config = hardware_config(args)
    output_path(args.out, force=args.force, suffixes=(".h5", ".hdf5"))
    procedure = TABLE_I if args.procedure == "table1" else PALM_STUDY
    check_bus_before_moving("etroll hw run", config, slow_ok=args.slow_bus)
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
        return report_stop("etroll hw run", error, where + "; torque off")
    for check in AFTER_RUN:  # e.g. twin mode's object check (twinmode.commands)
        summary.update(check(args.out, args) or {})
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

    p.add_argument("--plant", default=None, help="plant file (TOML, see real/plant_params.py)")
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
    from real.plant import EmulatedETroll, parse_faults
    from real.plant_params import PlantError, load_plant_file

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
    # the servos answer from a process of their own, as real ones answer from their own
    # microcontrollers: the plant's physics steps hold this interpreter, not theirs
    emu = EmulatedETroll(params, hardware, faults=args.faults, seed=args.seed,
                         switch_interval_s=None, bus_process=True)
    stop = {"now": False}

    def on_signal(signum, frame) -> None:  # noqa: ARG001
        stop["now"] = True

    old_term = signal.signal(signal.SIGTERM, on_signal)
    old_int = signal.signal(signal.SIGINT, on_signal)
    try:
        try:
            servo_port, taxel_port = emu.start()
        except (RuntimeError, OSError) as e:  # the bus process or a pty could not start
            raise CliError(f"the emulator did not start: {e}") from None
        # the start-up heap (pybullet, numpy, scipy, the plant) out of the collector's scans: a
        # full collection of it would pause the plant (and the taxel stream) mid-step
        import gc

        gc.freeze()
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
    bus = emu.bus_report
    served = "" if bus is None else (f", {sum(bus.counts.values())} instructions answered "
                                     f"({bus.bytes_sent} bytes; servos at {bus.priority} "
                                     f"priority)")
    sys.stderr.write(f"etroll emulate: stopped after {s.steps} physics steps "
                     f"({s.late_steps} late, max lag {s.max_lag_s * 1e3:.1f} ms), "
                     f"{s.taxel_samples} taxel samples{served}\n")
    if bus is not None and bus.error is not None:
        sys.stderr.write(f"etroll emulate: the servo bus stopped: {bus.error}\n")
        return 1
    return 0
