"""Arrays for learning, from an augmented dataset (or a single roll file): calibrated traces,
filtered like the paper (moving average of 20 samples), NaN-padded to (n, samples, 12)."""

from __future__ import annotations

import json
import os

import h5py
import numpy as np

from common.files import open_hdf5
from twin.sensor import moving_average

#: Analysis windows: the whole Table I procedure, or one rolling motion (the paper's open
#: question): step 3, the 88 deg roll that sweeps the object once across the whole array.
WINDOWS = ("full", "single")
SINGLE_ROLL_PHASE = "roll_ccw_88"
#: The paper's moving-average filter, in samples (Fig. 10).
FILTER_SAMPLES = 20


def _filtered(cal: np.ndarray, n: int, window: int = FILTER_SAMPLES) -> np.ndarray:
    out = np.full(cal.shape, np.nan)
    if n > 0:
        out[:n] = moving_average(cal[:n], window)
    return out


def filtered_traces(calibrated: np.ndarray, length: np.ndarray, phase: np.ndarray,
                    phase_names: list[str] | tuple[str, ...], window: str = "full",
                    rows: np.ndarray | None = None) -> np.ndarray:
    """The rolls ``rows`` (default all) of a dataset's calibrated traces (n, S, C), each
    filtered over its own ``length`` samples and NaN past it: (len(rows), S, C) float64.
    ``window="single"`` keeps only the samples of one rolling motion (NaN elsewhere), found by
    ``phase`` (n, S) and the dataset's ``phase_names``. The one place a dataset's traces
    become classifier input (:func:`load_traces`, :mod:`learn.store`)."""
    if window not in WINDOWS:
        raise ValueError(f"window must be one of {WINDOWS}")
    rows = np.arange(len(length)) if rows is None else np.asarray(rows)
    X = np.stack([_filtered(calibrated[i], int(length[i])) for i in rows])
    if window == "single":
        keep = np.asarray(phase)[rows] == list(phase_names).index(SINGLE_ROLL_PHASE)
        X[~keep] = np.nan
    return X


def load_traces(path: str | os.PathLike[str], window: str = "full") -> dict:
    """Filtered calibrated traces of every good roll of a dataset: ``X`` (n, S, 12), ``y`` (n,),
    ``label_names``, ``index`` (rows of the dataset used). ``window="single"`` keeps only the
    samples of one rolling motion (NaN elsewhere; times still count from the procedure start)."""
    from augment.dataset import load

    if window not in WINDOWS:
        raise ValueError(f"window must be one of {WINDOWS}")
    d = load(path, fields=("calibrated", "length", "label", "status", "phase"))
    ok = np.flatnonzero(d["status"] == 0)
    if ok.size == 0:
        raise ValueError(f"{path}: no finished rolls to learn from")
    with h5py.File(path, "r") as f:
        phase_names = json.loads(f.attrs["phase_names"])
    X = filtered_traces(d["calibrated"], d["length"], d["phase"], phase_names, window, ok)
    return {"X": X, "y": d["label"][ok].astype(int), "label_names": d["label_names"],
            "index": ok, "rate_hz": d["rate_hz"],
            "used_channels": tuple(int(c) for c in d["used_channels"]), "source": "dataset"}


def load_roll_trace(path: str | os.PathLike[str], calibration=None) -> np.ndarray:
    """The filtered calibrated trace (1, T, 12) of a roll file written by ``etroll roll --out``
    (or ``etroll hw run``). ``calibration`` (a :class:`twin.sensor.Calibration`, e.g. a params
    file's, :func:`twin.params.apply_params_to_unit`): calibrate the file's raw stream with
    it instead of using the calibrated traces stored (which went through the project's unit);
    samples before the first reading (NaN raw) count as zero, as when the file was written."""
    from twin.io import read_roll_file

    r = read_roll_file(path)
    if "taxels" not in r:
        raise ValueError(f"{path}: roll file has no taxel traces")
    if calibration is None:
        cal = np.asarray(r["taxels"]["calibrated"], dtype=float)
        return _filtered(cal, cal.shape[0])[None]
    try:
        return raw_trace(r["taxels"]["raw"], calibration)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def raw_trace(raw_pa: np.ndarray, calibration) -> np.ndarray:
    """A raw taxel stream (T, C) Pa as classifier input (1, T, C): calibrated with
    ``calibration`` (a :class:`twin.sensor.Calibration`), samples before the first reading
    (NaN) as zero, then the paper's moving average; what :func:`load_roll_trace` does to a roll
    file's raw stream, for a recording in memory (e.g. :func:`real.plant.lockstep_run`'s)."""
    raw = np.asarray(raw_pa, dtype=float)
    if raw.ndim != 2 or raw.shape[1] != np.size(calibration.slope_pa_per_n):
        raise ValueError(f"raw traces {raw.shape} do not fit a calibration of "
                         f"{np.size(calibration.slope_pa_per_n)} taxels")
    cal = calibration.apply(raw)
    cal = np.where(np.isfinite(cal), cal, 0.0)
    return _filtered(cal, cal.shape[0])[None]


def load_roll_files(paths, window: str = "full", calibration=None) -> dict:
    """:func:`load_traces` for roll files (``etroll roll --out``, ``etroll hw run``): each file
    one roll, labelled by the object named in its configuration; NaN-padded to the longest.
    ``calibration``: as :func:`load_roll_trace`."""
    import json

    import h5py

    if window not in WINDOWS:
        raise ValueError(f"window must be one of {WINDOWS}")
    traces, objects, rates, used = [], [], set(), set()
    for path in paths:
        trace = load_roll_trace(path, calibration)[0]
        with h5py.File(path, "r") as f:
            cfg = json.loads(f.attrs["config"])
            rates.add(float(f.attrs["rate_hz"]))
            used.add(tuple(int(c) for c in f["taxels/used_channels"][()]))
            if window == "single":
                names = json.loads(f.attrs["phase_names"])
                if SINGLE_ROLL_PHASE not in names:
                    raise ValueError(f"{path}: no {SINGLE_ROLL_PHASE!r} phase for --single-roll")
                trace[f["phase"][()] != names.index(SINGLE_ROLL_PHASE)] = np.nan
        name = cfg.get("object_name")
        if not name:
            raise ValueError(f"{path}: its configuration names no object (no label)")
        traces.append(trace)
        objects.append(str(name))
    if len(rates) > 1 or len(used) > 1:
        raise ValueError("the roll files were sampled at different rates or with other taxels")
    n = max(t.shape[0] for t in traces)
    X = np.full((len(traces), n, traces[0].shape[1]), np.nan)
    for i, t in enumerate(traces):
        X[i, : t.shape[0]] = t
    names = sorted(set(objects), key=objects.index)
    return {"X": X, "y": np.array([names.index(o) for o in objects]), "label_names": names,
            "index": np.arange(len(traces)), "rate_hz": rates.pop(),
            "used_channels": used.pop(), "source": "rolls"}


def load_any(paths, window: str = "full") -> dict:
    """One dataset (``etroll augment``) or any number of roll files."""

    paths = [str(p) for p in paths]
    kinds = []
    for path in paths:
        with open_hdf5(path) as f:
            kinds.append(f.attrs.get("format"))
    if all(k == "etroll-roll" for k in kinds):
        return load_roll_files(paths, window)
    if len(paths) == 1:
        return load_traces(paths[0], window)
    raise ValueError("give one dataset, or roll files only")
