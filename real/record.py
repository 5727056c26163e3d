"""A procedure on the hardware, recorded in the layout of a simulated roll file.

:func:`run_hardware` drives a :class:`real.hardware.HardwareGripper` through a procedure with
:func:`twin.procedure.run_procedure` (the code that drives the simulation), reads the taxel
stream at every tick, and writes what it recorded, whatever stopped it (the end, a fault, Ctrl-C,
SIGTERM): the file holds every tick up to that moment and says how the run ended. Torque is off
before the file is written.

Layout (a roll file, ``twin/io.py``; HDF5, SI units, ``unit`` attributes)::

    /                 attrs: format="etroll-roll", source="hardware", config, summary (JSON),
                      rate_hz, phase_names, ended ("complete", "interrupted", "fault: ..."),
                      object_pose_frame
    /t, /phase, /theta, /theta_dot, /torque, /palm_width, /palm_width_rate   as a simulated roll
    /taxels/raw, calibrated, filtered, used_channels, calibration_*          as a simulated roll
    /hw/tick_bus_s        (T,)  s   the tick's bus time (sync write of goals + sync read)
    /hw/tick_lateness_s   (T,)  s   how late the tick's deadline was met (0 on time)
    /hw/taxel_arrival_s   (T,)  s   arrival time of the taxel sample used at the tick (NaN none)
    /hw/taxel_device_s    (T,)  s   its device timestamp
    /hw/taxel_new         (T,)  1   new taxel samples since the previous tick (0: none arrived)
    /hw/drive_events/{t, finger, drive, torque}  each finger's torque-off / torque-on in a mode
                          (twin.gripper.DriveEvent): what held each joint between two reads
    /taxel_stream/{arrival_s, device_s, raw}   every taxel sample received, at its own rate
    attrs of /hw: taxel stream counters (lines, malformed, dropped, gaps), missed deadlines
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from real.hardware import HardwareConfig, HardwareGripper
from twin.gripper import GripperState


@dataclass
class HardwareRecord:
    """What one hardware run recorded, tick by tick."""

    object_name: str
    procedure_name: str
    rate_hz: float
    phase_names: tuple[str, ...]
    n_taxels: int
    rows: list[tuple] = field(default_factory=list)
    taxels: list[np.ndarray] = field(default_factory=list)
    ended: str = "running"
    stream: list = field(default_factory=list)  # every TaxelSample received, in order
    stream_stats: dict = field(default_factory=dict)
    missed_deadlines: int = 0
    drive_events: list = field(default_factory=list)  # twin.gripper.DriveEvent, in order

    def add(self, state: GripperState, phase: int, sample, new: int, bus_s: float,
            lateness_s: float) -> None:
        arrival = device = math.nan
        pressures = np.full(self.n_taxels, np.nan)
        if sample is not None:
            arrival, device = sample.arrival_time_s, sample.device_time_s
            pressures = np.asarray(sample.pressures_pa, dtype=float)
        self.rows.append((state.time_s, phase, *state.theta_rad.tolist(),
                          *state.theta_dot_rad_s.tolist(), *state.torque_nm.tolist(),
                          state.palm_width_m, state.palm_width_rate_m_s, bus_s, lateness_s,
                          arrival, device, new))
        self.taxels.append(pressures)

    @property
    def ticks(self) -> int:
        return len(self.rows)


def run_hardware(config: HardwareConfig, taxel_port: str, object_name: str, procedure,
                 palm, *, procedure_name: str = "table1", taxel_baud: int = 115200,
                 on_tick: Callable[[int, int], None] | None = None,
                 first_sample_timeout_s: float = 5.0
                 ) -> tuple[HardwareRecord, BaseException | None]:
    """Run ``procedure`` on the hardware with the ``palm`` controller. Returns the record
    (``ended`` says how it ended), always after the torque is off, and the exception that
    stopped the run (None when it completed): the caller writes the record, then reports."""
    from real.tactile import TaxelStreamReader
    from twin.procedure import run_procedure
    from twin.taxels import unit

    n_taxels = unit()[0].params.n_taxels
    rec = HardwareRecord(object_name, procedure_name, procedure.rate_hz,
                         tuple(p.name for p in procedure.phases), n_taxels)
    reader = TaxelStreamReader(taxel_port, taxel_baud, n_taxels=n_taxels)
    gripper = HardwareGripper(config)
    error: BaseException | None = None
    try:
        reader.start()
        reader.wait_for_first(first_sample_timeout_s)
        gripper.start()
        timing = gripper.timing

        def hook(k: int, state: GripperState, phase: int) -> None:
            fresh = reader.drain()
            rec.stream.extend(fresh)
            sample = fresh[-1] if fresh else reader.latest()
            bus_s = timing.bus_s[-1] if timing.bus_s else 0.0
            late = timing.lateness_s[-1] if timing.lateness_s else 0.0
            rec.add(state, phase, sample, len(fresh), bus_s, late)
            if on_tick is not None:
                on_tick(k, phase)

        run_procedure(gripper, procedure, palm, on_sample=hook)
        rec.ended = "complete"
    except KeyboardInterrupt as exc:
        rec.ended = "interrupted"
        error = exc
    except BaseException as exc:
        rec.ended = f"fault: {type(exc).__name__}: {exc}"
        error = exc
    finally:
        unconfirmed = gripper.close()  # torque off first, whatever happened
        if unconfirmed:
            rec.ended += f" (torque-off unconfirmed on IDs {sorted(unconfirmed)})"
        try:
            rec.stream_stats = dict(reader.stats())
        except Exception:  # the stream may be gone
            rec.stream_stats = {}
        reader.stop()
        rec.missed_deadlines = gripper.timing.missed(1.0 / procedure.rate_hz)
        rec.drive_events = list(gripper.drive_events)
    return rec, error


def save_hardware_record(rec: HardwareRecord, path: str | Path, config: dict,
                         force: bool = True) -> Path:
    """Write ``rec`` atomically in the roll-file layout (module docstring)."""
    from common import __version__
    from common.files import write_hdf5_atomically
    from twin.io import OBJECT_POSE_FRAME, ROLL_FORMAT, ROLL_FORMAT_VERSION, write_drive_events
    from twin.sensor import moving_average
    from twin.taxels import unit

    array, calibration = unit()
    p = array.params
    a = np.asarray(rec.rows, dtype=float).reshape(-1, 15)
    raw = np.asarray(rec.taxels, dtype=float).reshape(-1, rec.n_taxels)
    cal = calibration.apply(raw)
    filled = np.where(np.isfinite(cal), cal, 0.0)
    filtered = moving_average(filled, p.filter_window) if len(filled) else filled
    summary = hardware_summary(rec, a)

    def ds(g, name, data, unit_, doc=""):
        d = g.create_dataset(name, data=data, compression="gzip", compression_opts=4,
                             shuffle=True)
        d.attrs["unit"] = unit_
        if doc:
            d.attrs["doc"] = doc

    def fill(f) -> None:
        f.attrs["format"] = ROLL_FORMAT
        f.attrs["version"] = ROLL_FORMAT_VERSION
        f.attrs["source"] = "hardware"
        f.attrs["package_version"] = __version__
        f.attrs["config"] = json.dumps({"object_name": rec.object_name, **config})
        f.attrs["summary"] = json.dumps(summary)
        f.attrs["rate_hz"] = rec.rate_hz
        f.attrs["phase_names"] = json.dumps(list(rec.phase_names))
        f.attrs["ended"] = rec.ended
        f.attrs["object_pose_frame"] = OBJECT_POSE_FRAME + " (not measured on the hardware)"
        ds(f, "t", a[:, 0], "s", "time since the torque came on")
        ds(f, "phase", a[:, 1].astype(np.int8), "1", "index into attrs['phase_names']")
        ds(f, "theta", a[:, 2:4], "rad", "finger angle to the palm [sensing, rubber]")
        ds(f, "theta_dot", a[:, 4:6], "rad/s")
        ds(f, "torque", a[:, 6:8], "N m", "joint torque from the present current")
        ds(f, "palm_width", a[:, 8], "m")
        ds(f, "palm_width_rate", a[:, 9], "m/s")
        g = f.create_group("taxels")
        ds(g, "raw", raw, "Pa", "chip output, absolute, as streamed (NaN: no sample yet)")
        ds(g, "calibrated", cal.astype(np.float32), "N", "linear calibration")
        ds(g, "filtered", filtered.astype(np.float32), "N", "moving average, 20 samples")
        ds(g, "used_channels", np.asarray(p.used_channels, np.int8), "1")
        ds(g, "calibration_slope", calibration.slope_pa_per_n, "Pa/N")
        ds(g, "calibration_intercept", calibration.intercept_pa, "Pa")
        ds(g, "calibration_r2", calibration.r_squared, "1")
        h = f.create_group("hw")
        ds(h, "tick_bus_s", a[:, 10], "s", "sync write of the goals + sync read of the state")
        ds(h, "tick_lateness_s", a[:, 11], "s", "lateness of the tick's deadline")
        ds(h, "taxel_arrival_s", a[:, 12], "s", "arrival (monotonic) of the sample used")
        ds(h, "taxel_device_s", a[:, 13], "s", "device time of the sample used")
        ds(h, "taxel_new", a[:, 14].astype(np.int16), "1", "new samples since the last tick")
        for k, v in rec.stream_stats.items():
            if isinstance(v, int | float | str | bool):
                h.attrs[f"stream_{k}"] = v
        h.attrs["missed_deadlines"] = rec.missed_deadlines
        write_drive_events(h, rec.drive_events)
        st = f.create_group("taxel_stream")
        n = len(rec.stream)
        ds(st, "arrival_s", np.array([x.arrival_time_s for x in rec.stream]), "s",
           "arrival (monotonic clock) of every sample received")
        ds(st, "device_s", np.array([x.device_time_s for x in rec.stream]), "s",
           "the device's timestamp, unwrapped")
        ds(st, "raw", np.array([x.pressures_pa for x in rec.stream]).reshape(n, rec.n_taxels),
           "Pa", "every sample as streamed")

    return write_hdf5_atomically(path, fill, force=force)


def hardware_summary(rec: HardwareRecord, a: np.ndarray | None = None) -> dict:
    if a is None:
        a = np.asarray(rec.rows, dtype=float).reshape(-1, 15)
    n = a.shape[0]
    bus = a[:, 10] if n else np.zeros(0)
    out = {"object": rec.object_name, "procedure": rec.procedure_name, "ended": rec.ended,
           "ticks": int(n), "duration_s": round(float(a[-1, 0] - a[0, 0]), 3) if n else 0.0,
           "missed_deadlines": rec.missed_deadlines,
           "ticks_without_new_taxel_sample": int((a[:, 14] == 0).sum()) if n else 0}
    if n:
        out["tick_bus_ms"] = {"p50": round(float(np.percentile(bus, 50)) * 1e3, 3),
                              "p99": round(float(np.percentile(bus, 99)) * 1e3, 3),
                              "max": round(float(bus.max()) * 1e3, 3)}
        out["palm_width_mm"] = [round(float(a[:, 8].min()) * 1e3, 2),
                                round(float(a[:, 8].max()) * 1e3, 2)]
        out["theta_deg"] = {"sensing": [round(math.degrees(a[:, 2].min()), 1),
                                        round(math.degrees(a[:, 2].max()), 1)],
                            "rubber": [round(math.degrees(a[:, 3].min()), 1),
                                       round(math.degrees(a[:, 3].max()), 1)]}
    out["stream"] = {k: v for k, v in rec.stream_stats.items()
                     if isinstance(v, int | float | str | bool)}
    return out


def config_dict(config: HardwareConfig, procedure: str, palm: str, taxel_port: str) -> dict:
    d = asdict(config)
    d.pop("spec", None)
    return {"hardware": d, "procedure": procedure, "palm": palm, "taxel_port": taxel_port,
            "recorded_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
