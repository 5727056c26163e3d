"""Twin sessions on disk: written tick by tick and flushed as they go, so that a fault or Ctrl-C
leaves a valid file up to that moment; read back for replay, comparison and calibration.

Layout (HDF5, SI units, ``unit`` attributes; T ticks, C taxels)::

    attrs: format="etroll-session", version, rate_hz (the twin loop's), object, x0_m, mode
           (live-active, live-passive, replay), config (JSON), phase_names (JSON), ended, ticks,
           object_pose_frame, package_version, placement_known (1: started at a known
           placement, mirrored without the observer; absent in older files: 0)
    /t, /phase, /theta, /theta_dot, /torque, /palm_width, /palm_width_rate
                                 the measured joint states (as a roll file: a session replays)
    /real/raw          (T, C) Pa  the real taxel stream at each tick: the newest sample
                                  received by then (NaN: no sample yet)
    /predicted/raw     (T, C) Pa  the twin's causal prediction for the same tick
    /sensor_inputs/{theta_sensing, palm_width, object_pos, object_quat, strip_force}
                                 what the taxel model was given (for refitting the sensor)
    /object_pos, /object_quat    the simulated object's link frame (= sensor_inputs')
    /observer/correction (T, 6)  the observer's work after each tick (twinmode.observer; version 3):
                                 the correction applied (m along the strip, rad about the
                                 prism axis), the sd of the twin object's remaining error
                                 (m, rad), the measurements used (bits: 1 gap, 2 taxels,
                                 4 torque) and whether the tick brought a new taxel sample
                                 (a replay follows it); zeros and NaN sd with the observer off.
                                 attrs: fields, enabled, reacquired (times the object was
                                 searched for again), edge_radius_m (the real object's edge
                                 radius the observer was told, m), angle0_rad (the twin's
                                 object's starting angle about its axis: the one whose width
                                 the first measured palm width says, twinmode.mirror),
                                 mirror_image (1: the prism's mirror image, mirrored beside it
                                 for the first ticks, fitted the taxels better and was kept;
                                 0: it was not; -1: no choice was made), regrasps (s
                                 since the first tick: when the twin's object had dropped out
                                 of a grasp that still held the real one and was put back,
                                 twinmode.mirror.Mirror.LOST_GRASP_RAD)
    /tick_s            (T,)   s   the tick's own compute time (taxel drain + mirror step; the
                                  session write that follows it is not in it)
    /taxels/used_channels, calibration_slope, calibration_intercept
    /drive_events/{t, finger, drive, torque}   the hardware's drive log (twin.gripper.DriveEvent:
                                 each finger's torque-off and torque-on in a mode), written at
                                 the end (a session cut off by a power loss has none; its
                                 replay then falls back on the phases' pulling finger)
    /taxel_stream/{arrival_s, device_s, raw}   (S,), (S,), (S, C)  s, s, Pa: every taxel sample
                                 received, at the stream's own rate, as ``etroll hw run`` writes
                                 it (arrival: the host's monotonic clock; device: its clock,
                                 unwrapped); flushed with the ticks, so a session shows whether
                                 any sample was missed. Empty in a replay (version 1: absent).
                                 attrs: the reader's counters at the end (dropped, gaps, missed,
                                 malformed, ...), live sessions only
Calibrated traces are computed on read: ``(raw - intercept) / slope``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np

from common.files import open_hdf5
from twin.gripper import GripperState
from twinmode.observer import OBSERVER_FIELDS

_NO_CORRECTION = (0.0, 0.0, np.nan, np.nan, 0, 1)

SESSION_FORMAT = "etroll-session"
SESSION_VERSION = 3  # 2: /taxel_stream; 3: /observer

_SERIES = {  # name: (per-tick shape, unit)
    "t": ((), "s"), "phase": ((), "1"), "theta": ((2,), "rad"), "theta_dot": ((2,), "rad/s"),
    "torque": ((2,), "N m"), "palm_width": ((), "m"), "palm_width_rate": ((), "m/s"),
    "tick_s": ((), "s"),
    "sensor_inputs/theta_sensing": ((), "rad"), "sensor_inputs/palm_width": ((), "m"),
    "sensor_inputs/object_pos": ((3,), "m"), "sensor_inputs/object_quat": ((4,), "1"),
    "sensor_inputs/strip_force": ((), "N"),
    "observer/correction": ((6,), "m, rad, m, rad, 1, 1"),
}


def _stream_datasets(n_taxels: int) -> tuple:
    """/taxel_stream's datasets: (name, per-sample shape, unit, doc)."""
    return (("taxel_stream/arrival_s", (), "s",
             "arrival (monotonic clock) of every sample received"),
            ("taxel_stream/device_s", (), "s", "the device's timestamp, unwrapped"),
            ("taxel_stream/raw", (n_taxels,), "Pa", "every sample as streamed"))


class SessionWriter:
    """Append one tick at a time; ``flush_every`` ticks are flushed to disk together. The file
    is created at a temporary name and renamed into place at once (so the path always holds a
    readable session), then grows in place."""

    def __init__(self, path: str | os.PathLike[str], *, n_taxels: int, rate_hz: float,
                 object_name: str, mode: str, config: dict, phase_names, calibration,
                 used_channels, x0_m: float = 0.0, force: bool = True,
                 flush_every: int = 45, placement_known: bool = False) -> None:
        from common import __version__
        from common.files import check_output
        from twin.io import OBJECT_POSE_FRAME

        self.path = check_output(path, force=force)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        f = h5py.File(tmp, "w")
        f.attrs["format"] = SESSION_FORMAT
        f.attrs["version"] = SESSION_VERSION
        f.attrs["package_version"] = __version__
        f.attrs["rate_hz"] = float(rate_hz)
        f.attrs["object"] = object_name
        f.attrs["x0_m"] = float(x0_m)
        # 1: the object started at a known placement and moved by the twin's physics alone
        # (mirrored without the observer), so its track along the strip does not come from the
        # taxels; only such sessions let a calibration fit the hole offset
        f.attrs["placement_known"] = int(bool(placement_known))
        f.attrs["mode"] = mode
        f.attrs["config"] = json.dumps(config)
        f.attrs["phase_names"] = json.dumps(list(phase_names))
        f.attrs["object_pose_frame"] = OBJECT_POSE_FRAME
        f.attrs["ended"] = "running"
        f.attrs["ticks"] = 0
        self._d: dict[str, h5py.Dataset] = {}
        for name, (shape, unit) in _SERIES.items():
            self._make(f, name, shape, unit)
        for name in ("real/raw", "predicted/raw"):
            self._make(f, name, (n_taxels,), "Pa")
        g = f.create_group("taxels")
        g["used_channels"] = np.asarray(used_channels, np.int8)
        g["calibration_slope"] = calibration.slope_pa_per_n
        g["calibration_slope"].attrs["unit"] = "Pa/N"
        g["calibration_intercept"] = calibration.intercept_pa
        g["calibration_intercept"].attrs["unit"] = "Pa"
        for name, shape, unit, doc in _stream_datasets(n_taxels):
            d = f.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape),
                                 dtype=np.float64, chunks=(256, *shape))
            d.attrs["unit"] = unit
            d.attrs["doc"] = doc
        f.flush()
        f.close()
        os.replace(tmp, self.path)
        self.f = h5py.File(self.path, "a")
        self._d = {name: self.f[name] for name in (*_SERIES, "real/raw", "predicted/raw")}
        self._s = [self.f[name] for name, *_ in _stream_datasets(n_taxels)]
        self.n = 0
        self.samples = 0  # taxel samples written to /taxel_stream
        self.flush_every = max(1, int(flush_every))
        self._rows: list[dict] = []
        self._stream: list = []

    def _make(self, f: h5py.File, name: str, shape: tuple, unit: str) -> None:
        dtype = np.int8 if name == "phase" else np.float64
        d = f.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                             chunks=(256, *shape))
        d.attrs["unit"] = unit

    def add(self, state: GripperState, phase: int, real_raw, predicted_raw, inputs: tuple,
            tick_s: float = 0.0, correction=None) -> None:
        """One tick; ``correction``: the observer's row (twinmode.observer.Correction.as_row)."""
        theta_s, width_s, pos, quat, force = inputs
        self._rows.append({
            "t": state.time_s, "phase": phase, "theta": state.theta_rad,
            "theta_dot": state.theta_dot_rad_s, "torque": state.torque_nm,
            "palm_width": state.palm_width_m, "palm_width_rate": state.palm_width_rate_m_s,
            "tick_s": tick_s, "sensor_inputs/theta_sensing": theta_s,
            "sensor_inputs/palm_width": width_s, "sensor_inputs/object_pos": pos,
            "sensor_inputs/object_quat": quat, "sensor_inputs/strip_force": force,
            "real/raw": real_raw, "predicted/raw": predicted_raw,
            "observer/correction": correction if correction is not None else _NO_CORRECTION})
        if len(self._rows) >= self.flush_every:
            self.flush()

    def add_stream(self, samples) -> None:
        """Taxel samples received (:class:`real.taxel_format.TaxelSample`, oldest first), every
        one of them; written to ``/taxel_stream`` at the next flush, with the ticks."""
        self._stream.extend(samples)

    def flush(self) -> None:
        if not self._rows and not self._stream:
            return
        k = len(self._rows)
        if k:
            for name, d in self._d.items():
                d.resize(self.n + k, axis=0)
                d[self.n:] = np.asarray([r[name] for r in self._rows], dtype=d.dtype)
            self.n += k
            self._rows.clear()
            self.f.attrs["ticks"] = self.n
        m = len(self._stream)
        if m:
            arrival, device, raw = self._s
            for d in self._s:
                d.resize(self.samples + m, axis=0)
            arrival[self.samples:] = [x.arrival_time_s for x in self._stream]
            device[self.samples:] = [x.device_time_s for x in self._stream]
            raw[self.samples:] = np.asarray([x.pressures_pa for x in self._stream], dtype=float)
            self.samples += m
            self._stream.clear()
        self.f.flush()

    def close(self, ended: str = "complete", stream_stats: dict | None = None,
              drive_events=None, observer: dict | None = None) -> Path:
        """Flush, say how the session ended; ``stream_stats``: the taxel reader's counters
        (:meth:`real.tactile.TaxelStreamReader.stats`), kept as attributes of /taxel_stream;
        ``drive_events``: the hardware's drive log (:class:`twin.gripper.DriveEvent`), kept in
        /drive_events so that a replay of the session mirrors it as the live twin did."""
        self.flush()
        if drive_events is not None:
            from twin.io import write_drive_events

            write_drive_events(self.f, list(drive_events))
        self.f.attrs["ended"] = ended
        g = self.f["observer"]
        g.attrs["fields"] = json.dumps(OBSERVER_FIELDS)
        for k, v in (observer or {"enabled": False}).items():
            g.attrs[k] = v
        for k, v in (stream_stats or {}).items():
            if isinstance(v, int | float | str | bool):
                self.f["taxel_stream"].attrs[k] = v
        self.f.flush()
        self.f.close()
        return self.path


def read_session(path: str | os.PathLike[str]) -> dict:
    """A session as a dict of arrays and attributes (``ValueError``: not a session)."""
    with open_hdf5(path) as f:
        if f.attrs.get("format") != SESSION_FORMAT:
            raise ValueError(f"{path}: not an E-TRoll twin session")
        out: dict = {k: f[k][()] for k in _SERIES if k in f}
        if "observer" in f:  # version 3
            info = {}
            for k, v in f["observer"].attrs.items():  # arrays (regrasps) stay arrays
                info[k] = np.asarray(v) if np.ndim(v) else v.item() if hasattr(v, "item") else v
            out["observer_info"] = info
        out["real_raw"] = f["real/raw"][()]
        out["predicted_raw"] = f["predicted/raw"][()]
        out["taxels"] = {k: f["taxels"][k][()] for k in f["taxels"]}
        # every taxel sample received: {arrival_s, device_s, raw}, and the reader's counters
        out["taxel_stream"], out["taxel_stream_stats"] = {}, {}
        for name, shape, *_ in _stream_datasets(out["real_raw"].shape[1]):
            key = name.split("/")[1]
            out["taxel_stream"][key] = f[name][()] if name in f else np.zeros((0, *shape))
        if "taxel_stream" in f:  # version 1: none
            out["taxel_stream_stats"] = {k: v.item() if hasattr(v, "item") else v
                                         for k, v in f["taxel_stream"].attrs.items()}
        if "drive_events" in f:
            from twin.io import read_drive_events

            out["drive_events"] = read_drive_events(f["drive_events"])
        for k, v in f.attrs.items():
            out[k] = v.item() if hasattr(v, "item") else v
        out["config"] = json.loads(out["config"])
    return out


def note_outcome(path, ended: str | None = None, **attrs) -> None:
    """After the fact, on a closed session: replace how it ended (``ended``) and keep more
    attributes (JSON-encoded when not a plain number or string), e.g. an object check."""
    with h5py.File(path, "a") as f:
        if f.attrs.get("format") != SESSION_FORMAT:
            raise ValueError(f"{path}: not an E-TRoll twin session")
        if ended is not None:
            f.attrs["ended"] = ended
        for k, v in attrs.items():
            f.attrs[k] = v if isinstance(v, int | float | str) else json.dumps(v)


def as_record(session: dict) -> dict:
    """A session in the shape :func:`twinmode.mirror.replay` takes (like a roll file's)."""
    rec = {k: session[k] for k in ("t", "phase", "theta", "theta_dot", "torque", "palm_width",
                                   "palm_width_rate") if k in session}
    rec["taxels"] = {"raw": session["real_raw"]}
    rec["config"] = {"object_name": session["object"]}
    rec["phase_names"] = session["phase_names"]
    rec["rate_hz"] = session["rate_hz"]
    if "drive_events" in session:
        rec["drive_events"] = session["drive_events"]
    if "observer/correction" in session and len(session["observer/correction"]):
        rec["fresh"] = session["observer/correction"][:, 5]
    return rec


def save_session(path, session: dict, config: dict, *, mode: str = "replay",
                 force: bool = True, ended: str = "complete") -> Path:
    """Write a whole session (twinmode.mirror.replay's dict plus the measured states) at once;
    ``ended``: how it ended (twinmode.observer.session_problems says when it is not complete)."""
    n = len(session["t"])
    w = SessionWriter(path, n_taxels=session["real_raw"].shape[1], rate_hz=session["rate_hz"],
                      object_name=session["object"], mode=mode, config=config,
                      phase_names=session["phase_names"], calibration=session["calibration"],
                      used_channels=session["used_channels"], x0_m=session["x0_m"], force=force,
                      flush_every=max(n, 1),
                      placement_known=bool(session.get("placement_known", False)))
    inp = session["inputs"]
    corr = session.get("observer")
    for k in range(n):
        st = session["states"][k]
        w.add(st, int(session["phase"][k]), session["real_raw"][k], session["predicted_raw"][k],
              (inp.theta_sensing_rad[k], inp.palm_width_m[k], inp.object_pos_m[k],
               inp.object_quat_xyzw[k], inp.strip_force_n[k]),
              correction=None if corr is None else corr[k])
    return w.close(ended, drive_events=session.get("drive_events"),
                   observer={"enabled": corr is not None,
                             "reacquired": int(session.get("reacquired", 0)),
                             "edge_radius_m": float(session.get("edge_radius_m", 0.0)),
                             "angle0_rad": float(session.get("angle0_rad", 0.0)),
                             "mirror_image": int(session.get("mirror_image", -1)),
                             "regrasps": np.asarray(session.get("regrasps", ()), dtype=float)})
