"""Writing and reading single rolls as HDF5 (h5py), atomically.

Layout of a roll file (all SI, units in each dataset's ``unit`` attribute)::

    /                 attrs: format="etroll-roll", version, config (JSON), summary (JSON)
    /t                (T,)      s
    /phase            (T,)      index into attrs["phase_names"]
    /theta            (T, 2)    rad    finger angles to the palm [sensing, rubber]
    /theta_dot        (T, 2)    rad/s
    /torque           (T, 2)    N m
    /palm_width       (T,)      m
    /object_pos       (T, 3)    m      link (mesh) frame origin, attrs['object_pose_frame']
    /object_quat      (T, 4)    quaternion x, y, z, w of the link frame
    /strip_contacts   (T, 8, 3) along m, across m, normal force N (zero-force padding)
    /pad_contacts     (T, 8, 3)
    /taxels/...       raw and calibrated readings when a sensor model was applied
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np

from common.files import open_hdf5, write_hdf5_atomically

ROLL_FORMAT = "etroll-roll"
ROLL_FORMAT_VERSION = 2  # 2: object poses in the link (mesh) frame, roll index in the config

#: The convention of every stored object pose (rolls and datasets), said in the files' attrs.
OBJECT_POSE_FRAME = ("object URDF link (mesh) frame in the hand's base frame (x along the palm "
                     "towards the rubber finger, y along the prism axis, z up the fingers); not "
                     "PyBullet's inertial frame")


def _ds(f: h5py.Group, name: str, data, unit: str, doc: str = "") -> None:
    packed = {"compression": "gzip", "compression_opts": 4, "shuffle": True} \
        if np.size(data) else {}  # an empty dataset cannot be chunked
    d = f.create_dataset(name, data=data, **packed)
    d.attrs["unit"] = unit
    if doc:
        d.attrs["doc"] = doc


def save_roll(roll, path: str | os.PathLike[str], taxels=None, force: bool = True) -> Path:
    """Write a :class:`twin.roll.Roll` (and its :class:`twin.taxels.TaxelTraces`, if given) to
    ``path``, atomically; ``force=False`` refuses an existing file."""
    from common import __version__

    def fill(f: h5py.File) -> None:
        f.attrs["format"] = ROLL_FORMAT
        f.attrs["version"] = ROLL_FORMAT_VERSION
        f.attrs["package_version"] = __version__
        f.attrs["config"] = json.dumps(roll.config_dict())
        f.attrs["summary"] = json.dumps(roll.summary())
        f.attrs["rate_hz"] = roll.rate_hz
        f.attrs["object_pose_frame"] = OBJECT_POSE_FRAME
        f.attrs["phase_names"] = json.dumps(list(roll.phase_names))
        _ds(f, "t", roll.t_s, "s")
        _ds(f, "phase", roll.phase, "1", "index into attrs['phase_names']")
        _ds(f, "theta", roll.theta_rad, "rad", "finger angle to the palm [sensing, rubber]")
        _ds(f, "theta_dot", roll.theta_dot_rad_s, "rad/s")
        _ds(f, "torque", roll.torque_nm, "N m", "joint torque, theta sense")
        _ds(f, "palm_width", roll.palm_width_m, "m")
        _ds(f, "object_pos", roll.object_pos_m, "m")
        _ds(f, "object_quat", roll.object_quat_xyzw, "1", "quaternion x, y, z, w")
        _ds(f, "strip_contacts", roll.strip_contacts, "m, m, N",
            "along, across (strip frame), normal force; zero-force rows are padding")
        _ds(f, "pad_contacts", roll.pad_contacts, "m, m, N")
        if taxels is not None:
            g = f.create_group("taxels")
            for name, (data, unit, doc) in taxels.as_file_dict().items():
                _ds(g, name, data, unit, doc)

    return write_hdf5_atomically(path, fill, force=force)


def read_roll_file(path: str | os.PathLike[str]) -> dict:
    """Read a roll file into a dict of arrays plus ``config``/``summary``; raises ``ValueError``
    for a file that is not an E-TRoll roll."""
    with open_hdf5(path) as f:
        if f.attrs.get("format") != ROLL_FORMAT:
            raise ValueError(f"{path}: not an E-TRoll roll file")
        out: dict = {k: f[k][()] for k in f if isinstance(f[k], h5py.Dataset)}
        if "taxels" in f:
            out["taxels"] = {k: f["taxels"][k][()] for k in f["taxels"]}
        if "hw/drive_events" in f:
            out["drive_events"] = read_drive_events(f["hw/drive_events"])
        out["config"] = json.loads(f.attrs["config"])
        out["summary"] = json.loads(f.attrs["summary"])
        for key in ("phase_names", "rate_hz", "source", "ended"):
            if key in f.attrs:
                v = f.attrs[key]
                out[key] = v.item() if hasattr(v, "item") else v
    return out


def write_drive_events(parent: h5py.Group, events) -> None:
    """``parent/drive_events/{t, finger, drive, torque}``: every change of a finger's drive
    (:class:`twin.gripper.DriveEvent`; ``drive`` indexes ``twin.gripper.DRIVES``)."""
    from twin.gripper import DRIVES

    g = parent.create_group("drive_events")
    for name, data, unit, doc in (
            ("t", np.array([e.time_s for e in events], dtype=float), "s", "the gripper's clock"),
            ("finger", np.array([int(e.finger) for e in events], dtype=np.int8), "1",
             "0 sensing, 1 rubber"),
            ("drive", np.array([DRIVES.index(e.drive) for e in events], dtype=np.int8), "1",
             "index into " + ", ".join(DRIVES)),
            ("torque", np.array([e.torque_nm for e in events], dtype=float), "N m",
             "goal torque in current mode (nan otherwise)")):
        _ds(g, name, data, unit, doc)


def read_drive_events(group: h5py.Group) -> list:
    """The :class:`twin.gripper.DriveEvent` list a hardware run or session stored."""
    from twin.gripper import DRIVES, DriveEvent, Finger

    t, finger = group["t"][()], group["finger"][()]
    drive, torque = group["drive"][()], group["torque"][()]
    return [DriveEvent(float(t[i]), Finger(int(finger[i])), DRIVES[int(drive[i])],
                       float(torque[i])) for i in range(len(t))]


#: Per-sample datasets every roll file has (simulated or recorded on the hardware).
_ROLL_SERIES = ("t", "phase", "theta", "theta_dot", "torque", "palm_width")


def roll_file_info(path: str | os.PathLike[str]) -> dict:
    """A summary of a roll file (``etroll roll --out``, ``etroll hw run``): where it came from,
    the object and procedure, its length and how it ended, and its own summary's figures;
    ``ValueError`` (one line) for a file that is not a roll file."""
    import json

    with open_hdf5(path) as f:
        if f.attrs.get("format") != ROLL_FORMAT:
            raise ValueError(f"{path}: not an E-TRoll roll file")
        try:
            summary = json.loads(f.attrs.get("summary", "{}"))
            config = json.loads(f.attrs.get("config", "{}"))
            phases = json.loads(f.attrs.get("phase_names", "[]"))
        except (TypeError, ValueError):
            raise ValueError(f"{path}: a roll file whose attributes are not JSON "
                             "(etroll dataset check says more)") from None
        t = f["t"][()] if "t" in f else None
        out = {"file": str(path), "kind": "roll file",
               "source": str(f.attrs.get("source", "simulation")),
               "object": summary.get("object", config.get("object_name")),
               "procedure": summary.get("procedure", "table1"),  # etroll roll: Table I
               "phases": phases, "ended": str(f.attrs.get("ended", "complete")),
               "samples": int(t.size) if t is not None else None,
               "duration_s": round(float(t[-1] - t[0]), 3) if t is not None and t.size else None,
               "rate_hz": float(f.attrs["rate_hz"]) if "rate_hz" in f.attrs else None,
               "taxels": "taxels" in f,
               "package_version": str(f.attrs.get("package_version", "?"))}
    out["summary"] = {k: v for k, v in summary.items() if k not in out}
    return out


def check_roll_file(path: str | os.PathLike[str]) -> list[str]:
    """Everything wrong with a roll file (simulated or recorded), one line each; empty: it is
    intact and learn/ can use it."""
    import numpy as np

    try:
        f = open_hdf5(path)
    except ValueError as e:
        return [str(e)]
    problems: list[str] = []
    with f:
        if f.attrs.get("format") != ROLL_FORMAT:
            return [f"{path}: not an E-TRoll roll file"]
        missing = [k for k in _ROLL_SERIES if k not in f]
        if missing:
            return [f"{path}: missing datasets {missing}"]
        n = f["t"].shape[0]
        if n == 0:
            return [f"{path}: no samples"]
        for k in _ROLL_SERIES:
            if f[k].shape[0] != n:
                problems.append(f"{path}: /{k} has {f[k].shape[0]} rows, /t has {n}")
        t = f["t"][()]
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            problems.append(f"{path}: /t is not finite and increasing")
        try:
            phases = json.loads(f.attrs["phase_names"])
            ph = f["phase"][()]
            if ph.min() < 0 or ph.max() >= len(phases):
                problems.append(f"{path}: /phase outside attrs['phase_names']")
        except (KeyError, ValueError):
            problems.append(f"{path}: attrs['phase_names'] missing or not JSON")
        if "taxels" not in f or "calibrated" not in f["taxels"] or "raw" not in f["taxels"]:
            problems.append(f"{path}: no taxel traces (/taxels/raw, /taxels/calibrated)")
        else:
            raw = f["taxels/raw"]
            if raw.shape[0] != n or f["taxels/calibrated"].shape != raw.shape:
                problems.append(f"{path}: taxel traces do not match /t ({raw.shape} vs {n})")
        for key in ("config", "summary"):
            try:
                json.loads(f.attrs[key])
            except (KeyError, ValueError):
                problems.append(f"{path}: attrs['{key}'] missing or not JSON")
        ended = f.attrs.get("ended")
        if ended is not None and ended != "complete":
            problems.append(f"{path}: the recording ended early ({ended}); its ticks up to then "
                            "are intact")
    return problems
