"""The calibration's input: twin sessions read (:func:`load_session`), cut in two for a check
(:func:`split_session`), and prepared for the fit (:func:`prepare`): the surface line loads
computed once from a session's sensor inputs, and the mask of the samples a fit may use (finite,
not pinned at the chip's floor or ceiling, on the ticks whose mirrored and measured contact
agree); :meth:`PreparedSession.shifted` moves the real stream for the time alignment
(:func:`twinmode.calibrate.model.align`)."""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, replace

import numpy as np

from twin.sensor import BarometerArray

#: A taxel counts as loaded when the twin's unit pressure on it reaches this, Pa (forty times
#: the chip's noise): only then is its gain fitted (otherwise held at the unit's, 1).
LOADED_PA = 200.0


def load_session(path: str | os.PathLike[str]) -> dict:
    """A twin session file (:mod:`twinmode.session`) as the dict
    :func:`twinmode.calibrate.fit_sensor` takes; ValueError (one line naming the file) for
    anything that is not a session with sensor inputs."""
    from twinmode.session import read_session

    try:
        s = read_session(path)
    except (OSError, KeyError) as e:
        raise ValueError(f"{path}: not a readable twin session ({e})") from None
    except ValueError as e:
        msg = str(e).splitlines()[0]
        try:
            import h5py

            with h5py.File(path, "r") as f:
                if f.attrs.get("format") == "etroll-roll":
                    msg = (f"{path}: a recorded run, not a twin session: mirror it first "
                           f"(etroll twin --replay {path} --out SESSION.h5) and calibrate on "
                           "the session")
        except OSError:
            pass
        raise ValueError(msg) from None
    names = ("theta_sensing", "palm_width", "object_pos", "object_quat", "strip_force")
    missing = [n for n in names if f"sensor_inputs/{n}" not in s]
    if missing:
        raise ValueError(f"{path}: the session has no /sensor_inputs ({', '.join(missing)}); "
                         "mirror the run again")
    out = {"name": str(path), "real_raw": s["real_raw"], "predicted_raw": s["predicted_raw"],
           "inputs": {n: s[f"sensor_inputs/{n}"] for n in names}, "object": str(s["object"]),
           "rate_hz": float(s["rate_hz"]),
           # the real object's edge radius the twin was told (its object was the rounded one)
           "edge_radius_m": float(s.get("observer_info", {}).get("edge_radius_m", 0.0)),
           # written before the attribute existed: the track is not known to be the truth
           "placement_known": bool(s.get("placement_known", 0))}
    if "used_channels" in s.get("taxels", {}):
        out["used_channels"] = tuple(int(c) for c in s["taxels"]["used_channels"])
    return out


def _inputs_dict(inputs) -> dict[str, np.ndarray]:
    if hasattr(inputs, "as_dict"):
        inputs = inputs.as_dict()
    return {k: np.asarray(v, dtype=float) for k, v in inputs.items()}


@dataclass
class PreparedSession:
    """One session, ready for the fit: real (T, C), stage 0 computed once, masks."""

    name: str
    real: np.ndarray
    rate_hz: float
    grid: np.ndarray
    load: np.ndarray  # (T, J) N/m
    across: np.ndarray  # (T, 2) m
    valid: np.ndarray  # (T, C) bool: finite, not pinned at the chip's range, contact agrees
    used: tuple[int, ...]
    ok_in: np.ndarray  # (T,) bool: the tick's sensor inputs are finite
    twin_loaded: np.ndarray  # (T,) bool: the twin's strip carries force
    limits_pa: tuple[float, float]  # the chip's floor and ceiling, less a quantum
    raw: np.ndarray = None  # (T, C) the real stream as recorded (before any shift)
    lag_samples: int = 0  # the real stream moved this many samples earlier (model.MAX_LAG_S)
    lag_on_bound: bool = False
    fit: np.ndarray = None  # (T, C) bool: valid and not rejected as an outlier (the fit's rows)

    def __post_init__(self) -> None:
        if self.raw is None:
            self.raw = self.real
        if self.fit is None:
            self.fit = self.valid.copy()

    def shifted(self, lag: int, on_bound: bool = False) -> PreparedSession:
        """This session with its recorded real stream moved ``lag`` samples earlier (real[k] is
        what was measured at k + lag; NaN where nothing was), its masks redone."""
        real = np.full_like(self.raw, np.nan)
        if lag > 0:
            real[:-lag] = self.raw[lag:]
        elif lag < 0:
            real[-lag:] = self.raw[:lag]
        else:
            real = self.raw
        valid = _valid_mask(real, self.used, self.ok_in, self.twin_loaded, self.limits_pa)
        return replace(self, real=real, valid=valid, fit=None, lag_samples=int(lag),
                       lag_on_bound=bool(on_bound))


def prepare(session: dict | str | os.PathLike[str], base: BarometerArray,
            index: int) -> PreparedSession:
    """One session (a path or :func:`load_session`'s dict; ``index`` names one without a name)
    ready for the fit against the twin's unit ``base``: its stage 0 (line loads) computed once,
    its masks; ValueError (one line naming the session) for a session the fit cannot use."""
    from twin.taxels import across_extent, line_loads
    from urdf.spec import resolve_object, rounded_prism

    s = load_session(session) if not isinstance(session, dict) else session
    name = str(s.get("name", f"session {index}"))
    p = base.params
    try:
        real = np.asarray(s["real_raw"], dtype=float)
        inputs = _inputs_dict(s["inputs"])
        # the object the twin mirrored: rounded as the real one, if it was told so
        obj = rounded_prism(resolve_object(s["object"]), float(s.get("edge_radius_m", 0.0)))
    except KeyError as e:
        raise ValueError(f"{name}: a session needs real_raw, inputs and object ({e})") from None
    n = p.n_taxels
    if real.ndim != 2 or real.shape[1] != n or real.shape[0] < 2:
        raise ValueError(f"{name}: real raw must be (T, {n}) with T >= 2, got {real.shape}")
    t = real.shape[0]
    for k, v in inputs.items():
        if v.shape[0] != t:
            raise ValueError(f"{name}: sensor input {k} has {v.shape[0]} rows, real raw {t}")
    rate = float(s.get("rate_hz", p.sample_rate_hz))
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"{name}: rate_hz must be > 0, got {rate!r}")
    force = inputs["strip_force"]
    ok_in = np.isfinite(force) & np.isfinite(inputs["object_pos"]).all(1) & \
        np.isfinite(inputs["object_quat"]).all(1) & np.isfinite(inputs["theta_sensing"]) & \
        np.isfinite(inputs["palm_width"])
    quat = np.where(ok_in[:, None], inputs["object_quat"], [0.0, 0.0, 0.0, 1.0])
    pos = np.where(ok_in[:, None], inputs["object_pos"], 0.0)
    grid, q = line_loads(obj, p, np.where(ok_in, inputs["theta_sensing"], 0.0),
                         np.where(ok_in, inputs["palm_width"], 0.07), pos, quat,
                         np.where(ok_in, np.maximum(force, 0.0), 0.0))
    q[~ok_in] = 0.0
    across = np.array([across_extent(float(y), obj.height_m, p.strip_width_m)
                       for y in pos[:, 1]])
    used = tuple(int(c) for c in s.get("used_channels", p.used_channels))
    if not used or min(used) < 0 or max(used) >= n:
        raise ValueError(f"{name}: used_channels {used} outside 0..{n - 1}")
    limits = (p.floor_pa + p.quantum_pa, p.ceiling_pa - p.quantum_pa)
    twin_loaded = np.where(ok_in, force, 0.0) > 0
    valid = _valid_mask(real, used, ok_in, twin_loaded, limits)
    if valid[:, list(used)].sum() < 10:
        raise ValueError(f"{name}: fewer than 10 valid real samples on the used channels")
    return PreparedSession(name, real, rate, grid, q, across, valid, used, ok_in, twin_loaded,
                           limits)


def _valid_mask(real: np.ndarray, used: tuple[int, ...], ok_in: np.ndarray,
                twin_loaded: np.ndarray, limits: tuple[float, float]) -> np.ndarray:
    """(T, C): the samples a fit may use. Finite, not pinned at the chip's floor or ceiling
    (censored), on ticks with sensor inputs, and only on the ticks on which the mirrored contact
    agrees with the measured one: the real strip loaded (a used taxel LOADED_PA above its own
    rest) exactly when the twin's strip carries force; elsewhere the twin's object is not where
    the real one is, and no sensor parameter should bend to make up for it."""
    from twinmode.trace_metrics import rest_samples

    valid = np.isfinite(real) & (real > limits[0]) & (real < limits[1]) & ok_in[:, None]
    cols = list(used)
    n_rest = rest_samples(real[:, cols], LOADED_PA)
    with warnings.catch_warnings():  # a tick with no real sample yet: not loaded
        warnings.simplefilter("ignore", RuntimeWarning)
        rest = np.nanmedian(real[:max(n_rest, 1)], axis=0)
        real_loaded = np.nan_to_num(np.nanmax(real[:, cols] - rest[cols], axis=1),
                                    nan=0.0) > LOADED_PA
    return valid & (real_loaded == twin_loaded)[:, None]


def split_session(session: dict, fraction: float = 0.5) -> tuple[dict, dict]:
    """A session (:func:`load_session`'s dict) cut in two at ``fraction`` of its ticks: the
    first part to fit on, the second to check the fit on (its name says which half)."""
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must be in (0, 1), got {fraction!r}")
    n = int(np.asarray(session["real_raw"]).shape[0])
    k = int(round(n * fraction))
    if k < 2 or n - k < 2:
        raise ValueError(f"{session.get('name', 'session')}: too short to split ({n} ticks)")
    inputs = _inputs_dict(session["inputs"])

    def part(sl: slice, what: str) -> dict:
        out = dict(session)
        out["name"] = f"{session.get('name', 'session')} ({what})"
        for key in ("real_raw", "predicted_raw"):
            if key in session:
                out[key] = np.asarray(session[key])[sl]
        out["inputs"] = {name: v[sl] for name, v in inputs.items()}
        return out

    return part(slice(0, k), "first part"), part(slice(k, n), "second part")

