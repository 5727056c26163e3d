"""Arrays for learning, from an augmented dataset (or a single roll file): calibrated traces,
filtered like the paper (moving average of 20 samples), NaN-padded to (n, samples, 12)."""

from __future__ import annotations

import json
import os

import h5py
import numpy as np

from twin.sensor import moving_average

#: Analysis windows: the whole Table I procedure, or one rolling motion (the paper's open
#: question): step 3, the 88 deg roll that sweeps the object once across the whole array.
WINDOWS = ("full", "single")
SINGLE_ROLL_PHASE = "roll_ccw_88"


def _filtered(cal: np.ndarray, n: int, window: int = 20) -> np.ndarray:
    out = np.full(cal.shape, np.nan)
    if n > 0:
        out[:n] = moving_average(cal[:n], window)
    return out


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
    X = np.stack([_filtered(d["calibrated"][i], int(d["length"][i])) for i in ok])
    if window == "single":
        keep = d["phase"][ok] == phase_names.index(SINGLE_ROLL_PHASE)
        X[~keep] = np.nan
    return {"X": X, "y": d["label"][ok].astype(int), "label_names": d["label_names"],
            "index": ok, "rate_hz": d["rate_hz"],
            "used_channels": tuple(int(c) for c in d["used_channels"])}


def load_roll_trace(path: str | os.PathLike[str]) -> np.ndarray:
    """The filtered calibrated trace (1, T, 12) of a roll file written by ``etroll roll --out``."""
    from twin.io import read_roll_file

    r = read_roll_file(path)
    if "taxels" not in r:
        raise ValueError(f"{path}: roll file has no taxel traces")
    cal = np.asarray(r["taxels"]["calibrated"], dtype=float)
    return _filtered(cal, cal.shape[0])[None]
