"""Fitting the taxel model to a real strip: the sensor parameters that make the twin's predicted
raw traces match the measured ones (``etroll calibrate``).

What is fitted, from twin sessions (:func:`twin.io.save_session`, which keep the sensor model's
inputs per tick, so the physics is not rerun):

* per taxel, linear: the gain relative to the twin's unit (:func:`twin.taxels.unit`) and the
  baseline, Pa: for a fixed spatial kernel ``real = baseline + gain * unit_pressure``, solved in
  closed form inside the outer fit (variable projection); a taxel the sessions hardly load (its
  unit pressure never reaches ``LOADED_PA`` with the twin's defaults) keeps the unit's gain (1)
  and gets its baseline only, since its gain would only fit model error;
* for the strip, nonlinear (scipy.optimize.least_squares): the hole's offset along the strip
  from the package centre (the layout's ``hole_offset_m``), the kernel spread ``fwhm_along_m``,
  the relaxation fraction, and its time constant when the data identify it (see
  :func:`fit_sensor`).

The surface line loads depend only on a session's inputs and the rubber's foundation modulus,
so they are computed once per session; each evaluation redoes the spatial response
(:meth:`twin.sensor.BarometerArray.pressure_profile`) and the relaxation
(:func:`twin.sensor.relax`). Samples where the real trace is NaN, or pinned at the chip's floor
or ceiling (censored), are skipped. Residuals are in Pa, every channel weighted equally; the
channels in the nonlinear fit are the sessions' ``used_channels`` (the paper's ten), the others
get their gain and baseline afterwards with the strip parameters held.

Uncertainties: one standard deviation from the Jacobian of all residuals
with respect to all parameters at the optimum, ``sqrt(diag((J^T J)^-1)) * s`` with ``s`` the
residual sd (SSR / (N - p)). This assumes independent residuals; the residuals of a real strip
also hold model error, correlated in time, so these are lower bounds on the real uncertainty.

Metrics: the normalised RMSE of a channel is its RMSE over the valid samples divided by the
session's scale, the largest real swing (max - min) among the used channels; the session's
overall value is the root mean square of its used channels' values (channels weighted equally).
"Before" is the twin's defaults (``base_array``, by default the twin's unit), "after" the fit.

Params file (TOML, :meth:`CalibrationResult.save_params`, :func:`load_params`)::

    [sensor]
    source = "..."                # what wrote it
    fitted_on = ["a.h5", ...]     # the sessions fitted
    unit_seed = 2024              # the twin's unit the gains are relative to
    hole_offset_mm = 0.98         # hole offset along the strip from the package centre, mm
    fwhm_along_mm = 6.1           # kernel spread along the strip, mm
    relaxation_fraction = 0.03    # 1
    relaxation_tau_s = 2.5        # s
    gains = [...]                 # per taxel, relative to the twin's unit, 1
    baselines_pa = [...]          # per taxel, absolute, Pa
    # every value has an ``<name>_sd`` sibling: one standard deviation (nan: not identified)
    [fit]                         # informative, not read back
    [contact]                     # optional (etroll calibrate --fit-contact)
    identified = false            # whether the sessions told frictions apart
    strip_friction = 1.2          # 1; held at the twin's when not identified
    rubber_friction = 1.5         # 1
    # with <name>_sd siblings

Contact (:func:`fit_contact`): the sessions' joint states are mirrored again with both
frictions scaled over a grid, the real traces compared with the fitted sensor's prediction,
and a quadratic in log(scale) fitted to that profile. The mirror position-drives the pulling
finger and the palm, so friction shows only through slip, and rolls that do not slip do not
identify it: the profile is then flat or jumps about at the contact solver's level (as on the
emulated rolls of tests/test_calibrate.py), and the fit says "not identified" and holds the
twin's values.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from twin.params import params_with, write_params
from twin.sensor import BarometerArray, BarometerParams, relax

#: A taxel counts as loaded when the twin's unit pressure on it reaches this, Pa (forty times
#: the chip's noise): only then is its gain fitted (otherwise held at the unit's, 1).
LOADED_PA = 200.0
#: Range of a *fitted* gain relative to the unit (a gain on a bound is held there): real
#: barometer-under-rubber strips spread their neighbours' gains by up to ~40 % (docs/sources.md,
#: the indentation recordings), so a factor of 2 either way is already generous; a fit that
#: wants more is making up for something else (an object in the wrong place).
FIT_GAIN_RANGE = (0.5, 2.0)
#: The barometer's package, m: Bosch BMP280 LGA, 2.0 x 2.5 mm, its vent hole near one end
#: (datasheet; docs/sources.md). The hole lies inside the package, so its offset from the
#: package centre along the strip is at most half the 2.5 mm length.
PACKAGE_HALF_LENGTH_M = 1.25e-3
#: Bounds (uniform priors) of the nonlinear parameters: hole offset mm (within the package),
#: kernel fwhm mm (1-20 mm: the indentation recordings give 4.4-5.8 mm at 6 mm pitch,
#: docs/sources.md; wider bounds, since the TakkStrip's rubber is another), relaxation fraction
#: (0-0.3: 2-25 % recorded), tau s (0.2-30 s: 1.7-3.7 s recorded).
BOUNDS = ((-PACKAGE_HALF_LENGTH_M * 1e3, 1.0, 0.0, 0.2),
          (PACKAGE_HALF_LENGTH_M * 1e3, 20.0, 0.3, 30.0))
#: The time alignment a calibration may apply between the real stream and the mirrored one, s:
#: what the hardware can lag (assumption: a 45 Hz sample's period, 22 ms, plus an FTDI adapter's
#: default 16 ms USB latency timer, plus the chips' conversion, rounded up to 0.1 s). A best
#: alignment on this bound is reported, not widened.
MAX_LAG_S = 0.1
#: What "identified" means for a fitted parameter: its one sd (inflated for the residuals'
#: correlation in time, see _uncertainty) below this, and not on a bound. Set at half the
#: issue's recovery targets (gains within 5 %, hole offset within 0.2 mm), so two sd meet them;
#: kernel fwhm and relaxation fraction at 5 % of their value.
IDENTIFIED_SD = {"hole_offset_m": 0.1e-3, "fwhm_along_m_rel": 0.05,
                 "relaxation_fraction_rel": 0.05, "gain": 0.025}
#: Outlier rejection: residuals beyond this many robust sd of their channel (after a fit) are
#: left out of the next fit. The mirror's first ticks can hold a simulated contact transient
#: of kilopascals that no sensor parameter explains.
REJECT_SD = 6.0
#: tau is reported as identified when its relative sd is below this.
TAU_IDENTIFIED_REL_SD = 0.3
NONLINEAR = ("hole_offset_m", "fwhm_along_m", "relaxation_fraction", "relaxation_tau_s")


# ------------------------------------------------------------------------------ sessions
def load_session(path: str | os.PathLike[str]) -> dict:
    """A twin session file (:mod:`twinmode.session`) as the dict :func:`fit_sensor` takes;
    ValueError (one line naming the file) for anything that is not a session with sensor
    inputs."""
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
class _Prepared:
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
    lag_samples: int = 0  # the real stream was shifted this many samples earlier (see MAX_LAG_S)
    lag_on_bound: bool = False
    fit: np.ndarray = None  # (T, C) bool: valid and not rejected as an outlier (the fit's rows)

    def __post_init__(self) -> None:
        if self.raw is None:
            self.raw = self.real
        if self.fit is None:
            self.fit = self.valid.copy()

    def shifted(self, lag: int, on_bound: bool = False) -> _Prepared:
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


def _prepare(session: dict | str | os.PathLike[str], base: BarometerArray, index: int,
             align: bool = True) -> _Prepared:
    from twin.taxels import across_extent, line_loads
    from urdf.spec import resolve_object

    s = load_session(session) if not isinstance(session, dict) else session
    name = str(s.get("name", f"session {index}"))
    p = base.params
    try:
        real = np.asarray(s["real_raw"], dtype=float)
        inputs = _inputs_dict(s["inputs"])
        obj = resolve_object(s["object"])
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
    return _Prepared(name, real, rate, grid, q, across, valid, used, ok_in, twin_loaded, limits)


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


def _align(s: _Prepared, base: BarometerArray, xs: list[np.ndarray] | None = None
           ) -> _Prepared:
    """The session moved by the lag (samples, within +-MAX_LAG_S) that the sensor model explains
    best: least squares with each channel's gain and baseline projected out, minimised over
    the strip parameter vectors ``xs`` as well (default: the twin's own). While the strip
    rolls, a hole offset and a time lag both shift a taxel's peak; the two rolling directions
    of a session part them (a lag shifts both the same way in time, an offset in opposite
    ways), so the lag is chosen jointly with the offset, not before it."""
    bound = int(round(MAX_LAG_S * s.rate_hz))
    if bound < 1:
        return s
    xs = [_x_of(base.params)] if xs is None else xs
    free = {c: True for c in range(base.params.n_taxels)}
    costs = []
    for lag in range(-bound, bound + 1):
        cand = s.shifted(lag)
        if cand.valid[:, list(cand.used)].sum() < 10:
            costs.append(math.inf)
            continue
        prob = _Problem([cand], base, list(cand.used), False, free)
        best = math.inf
        for x in xs:
            r = prob.residuals(x)
            best = min(best, float(np.mean(r ** 2)) if r.size else math.inf)
        costs.append(best)
    lag = int(np.argmin(costs)) - bound
    return s.shifted(lag, on_bound=abs(lag) == bound) if lag else s


# ------------------------------------------------------------------------------ the model
def _unit_pressure(s: _Prepared, base: BarometerArray, x: np.ndarray) -> np.ndarray:
    """The twin's unit's pressure above baseline (T, C) Pa, relaxed, for parameters ``x``."""
    params = params_with(base.params, x)
    arr = BarometerArray(params, base.gains, base.baselines_pa, params.layout.holes_along_strip())
    pressure = arr.pressure_profile(s.grid, s.load, s.across[:, 0], s.across[:, 1])
    return relax(pressure, params, s.rate_hz)


def _x_of(params: BarometerParams) -> np.ndarray:
    return np.array([params.layout.hole_offset_m * 1e3, params.fwhm_along_m * 1e3,
                     params.relaxation_fraction, params.relaxation_tau_s])


class _Problem:
    """The stacked least-squares problem over sessions: per channel, rows of every session's
    fitted samples; linear parameters per channel: baseline, gain (held at 1 where
    ``free_gain[c]`` is False), a drift rate per session (with ``fit_drift``)."""

    def __init__(self, sessions: list[_Prepared], base: BarometerArray, channels: list[int],
                 fit_drift: bool, free_gain: dict[int, bool]) -> None:
        self.sessions, self.base, self.channels = sessions, base, channels
        self.fit_drift, self.free_gain = fit_drift, free_gain
        self.y = {c: np.concatenate([s.real[s.fit[:, c], c] for s in sessions])
                  for c in channels}
        self.drift_cols = {}
        for c in channels:  # one column per session: time on that session's rows, else 0
            blocks = [np.flatnonzero(s.fit[:, c]) / s.rate_hz for s in sessions]
            d = np.zeros((sum(b.size for b in blocks), len(sessions) if fit_drift else 0))
            if fit_drift:
                o = 0
                for i, b in enumerate(blocks):
                    d[o:o + b.size, i] = b
                    o += b.size
            self.drift_cols[c] = d

    def pressures(self, x: np.ndarray) -> list[np.ndarray]:
        return [_unit_pressure(s, self.base, x) for s in self.sessions]

    def design(self, c: int, pressures: list[np.ndarray]) -> np.ndarray:
        """(N_c, 2 + drift) columns: 1 (baseline), unit pressure (gain), drift terms."""
        pc = np.concatenate([p[s.fit[:, c], c] for s, p in zip(self.sessions, pressures,
                                                                   strict=True)])
        return np.column_stack([np.ones_like(pc), pc, self.drift_cols[c]])

    def solve(self, c: int, a: np.ndarray) -> np.ndarray:
        """Linear parameters of channel ``c`` (baseline, gain, drift...), least squares; a gain
        held (unloaded taxel) or out of ``FIT_GAIN_RANGE`` stays at 1 or its bound."""
        y = self.y[c]
        rest = [j for j in range(a.shape[1]) if j != 1]
        if self.free_gain[c]:
            beta, *_ = np.linalg.lstsq(a, y, rcond=None)
            g = min(max(beta[1], FIT_GAIN_RANGE[0]), FIT_GAIN_RANGE[1])
            if g == beta[1]:
                return beta
        else:
            g = 1.0
        sub, *_ = np.linalg.lstsq(a[:, rest], y - g * a[:, 1], rcond=None)
        return np.insert(sub, 1, g)

    def residuals(self, x: np.ndarray, betas: dict | None = None) -> np.ndarray:
        """Data residuals (Pa) of every channel, stacked; with ``betas`` None the linear
        parameters are projected out (solved for ``x``)."""
        pressures = self.pressures(x)
        out = []
        for c in self.channels:
            a = self.design(c, pressures)
            beta = self.solve(c, a) if betas is None else betas[c]
            out.append(self.y[c] - a @ beta)
        return np.concatenate(out)

    def betas(self, x: np.ndarray) -> dict[int, np.ndarray]:
        pressures = self.pressures(x)
        return {c: self.solve(c, self.design(c, pressures)) for c in self.channels}

    def n_data(self) -> int:
        return int(sum(v.size for v in self.y.values()))


# ------------------------------------------------------------------------------ the result
@dataclass
class CalibrationResult:
    """Fitted sensor parameters, their one-sd uncertainties, and the metrics before and after.

    ``gains`` are relative to the twin's unit (``base_array``), ``baselines_pa`` absolute;
    ``loaded`` marks the taxels whose gain was fitted (the others keep the unit's, 1, with
    an sd of nan).
    ``before``/``after``: per session, ``{"nrmse": overall, "nrmse_per_channel": [...],
    "rmse_pa": overall, "scale_pa": ...}``; ``combined`` pools the sessions."""

    hole_offset_m: float
    fwhm_along_m: float
    relaxation_fraction: float
    relaxation_tau_s: float
    gains: np.ndarray
    baselines_pa: np.ndarray
    sd: dict[str, float]
    gains_sd: np.ndarray
    baselines_pa_sd: np.ndarray
    loaded: np.ndarray
    tau_identified: bool
    before: dict
    after: dict
    residual_sd_pa: float
    n_samples: int  # samples fitted (valid, not rejected), over the fitted channels
    fitted_on: list[str]
    channels: list[int]
    optimizer: dict
    base_array: BarometerArray = field(repr=False)
    drift_pa_per_s: dict = field(default_factory=dict)
    n_rejected: int = 0  # valid samples left out of the fit as outliers (see REJECT_SD)
    #: per strip parameter (NONLINEAR): "" when the data identify it, else why not
    not_identified: dict[str, str] = field(default_factory=dict)
    #: per taxel: whether the data identify its gain (loaded, sd below IDENTIFIED_SD, not on a
    #: bound of FIT_GAIN_RANGE)
    gains_identified: np.ndarray | None = None
    #: per session fitted: the alignment applied (s, the real stream moved earlier) and whether
    #: it is on MAX_LAG_S
    lags_s: list[float] = field(default_factory=list)
    lags_on_bound: list[bool] = field(default_factory=list)

    def identified(self) -> list[str]:
        """Names of what the data identify: strip parameters, then ``taxel N gain``."""
        out = [k for k in NONLINEAR if not self.not_identified.get(k)]
        if self.gains_identified is not None:
            out += [f"taxel {c + 1} gain" for c in np.flatnonzero(self.gains_identified)]
        return out

    # .......................................................................... the model
    def params(self) -> BarometerParams:
        return params_with(self.base_array.params, self._x())

    def _x(self) -> np.ndarray:
        return np.array([self.hole_offset_m * 1e3, self.fwhm_along_m * 1e3,
                         self.relaxation_fraction, self.relaxation_tau_s])

    def array(self) -> BarometerArray:
        """The fitted strip, usable by the twin (e.g. :class:`twin.taxels.StreamingSensor`)."""
        p = self.params()
        return BarometerArray(p, self.base_array.gains * self.gains, self.baselines_pa,
                              p.layout.holes_along_strip())

    def evaluate(self, session: dict | str | os.PathLike[str]) -> dict:
        """Metrics before (``base_array``) and after (the fit) on a session, e.g. a holdout
        not used for fitting: ``{"name", "before": {...}, "after": {...}}``."""
        s = _align(_prepare(session, self.base_array, 0), self.base_array, [self._x()])
        return {"name": s.name, "lag_s": s.lag_samples / s.rate_hz,
                "before": _metrics(s, _default_prediction(s, self.base_array)),
                "after": _metrics(s, self.predict(s))}

    def predict(self, session) -> np.ndarray:
        """Predicted raw (T, C) Pa with the fitted parameters (no drift, no noise)."""
        s = session if isinstance(session, _Prepared) else \
            _align(_prepare(session, self.base_array, 0), self.base_array, [self._x()])
        return self.baselines_pa + self.gains * _unit_pressure(s, self.base_array, self._x())

    # .......................................................................... reporting
    def to_dict(self) -> dict:
        return {"hole_offset_mm": self.hole_offset_m * 1e3,
                "hole_offset_mm_sd": self.sd["hole_offset_m"] * 1e3,
                "fwhm_along_mm": self.fwhm_along_m * 1e3,
                "fwhm_along_mm_sd": self.sd["fwhm_along_m"] * 1e3,
                "relaxation_fraction": self.relaxation_fraction,
                "relaxation_fraction_sd": self.sd["relaxation_fraction"],
                "relaxation_tau_s": self.relaxation_tau_s,
                "relaxation_tau_s_sd": self.sd["relaxation_tau_s"],
                "tau_identified": self.tau_identified,
                "gains": self.gains.tolist(), "gains_sd": self.gains_sd.tolist(),
                "baselines_pa": self.baselines_pa.tolist(),
                "baselines_pa_sd": self.baselines_pa_sd.tolist(),
                "loaded": [bool(b) for b in self.loaded], "channels": self.channels,
                "residual_sd_pa": self.residual_sd_pa, "n_samples": self.n_samples,
                "n_rejected": self.n_rejected,
                "fitted_on": self.fitted_on, "before": self.before, "after": self.after,
                "optimizer": self.optimizer, "identified": self.identified(),
                "not_identified": {k: v for k, v in self.not_identified.items() if v},
                "gains_identified": [] if self.gains_identified is None else
                [bool(b) for b in self.gains_identified],
                "lags_s": list(self.lags_s), "lags_on_bound": list(self.lags_on_bound)}

    def table(self, holdout: dict | None = None) -> str:
        """A plain-text report: the parameters with their sd, then nRMSE per channel."""
        d = self.to_dict()
        p0 = self.base_array.params
        def why(name: str) -> str:
            reason = self.not_identified.get(name, "")
            return f"  (not identified: {reason})" if reason else ""

        lines = ["strip parameters        twin default     fitted (+- 1 sd)",
                 f"hole offset (mm)        {p0.layout.hole_offset_m * 1e3:12.3f}     "
                 f"{d['hole_offset_mm']:.3f} +- {d['hole_offset_mm_sd']:.3f}"
                 + why("hole_offset_m"),
                 f"kernel fwhm along (mm)  {p0.fwhm_along_m * 1e3:12.3f}     "
                 f"{d['fwhm_along_mm']:.3f} +- {d['fwhm_along_mm_sd']:.3f}"
                 + why("fwhm_along_m"),
                 f"relaxation fraction     {p0.relaxation_fraction:12.4f}     "
                 f"{d['relaxation_fraction']:.4f} +- {d['relaxation_fraction_sd']:.4f}"
                 + why("relaxation_fraction"),
                 f"relaxation tau (s)      {p0.relaxation_tau_s:12.3f}     "
                 f"{d['relaxation_tau_s']:.3f} +- {d['relaxation_tau_s_sd']:.3f}"
                 + why("relaxation_tau_s"),
                 f"residual sd {self.residual_sd_pa:.1f} Pa over {self.n_samples} samples "
                 f"({self.n_rejected} outliers left out)"]
        if any(self.lags_s):
            lines.append("alignment (real stream moved earlier, s): " + ", ".join(
                f"{lag:+.3f}" + (" (on its bound)" if b else "")
                for lag, b in zip(self.lags_s, self.lags_on_bound, strict=True)))
        lines.append("")
        sets = [("fit", self.before["combined"], self.after["combined"])]
        if holdout is not None:
            sets.append(("holdout", holdout["before"], holdout["after"]))
        head = "taxel gain (+- sd)    baseline Pa (+- sd)   " + "  ".join(
            f"{name + ' before':>14} {name + ' after':>13}" for name, _, _ in sets)
        lines.append(head)
        for c in range(self.gains.size):
            mark = "*" if not self.loaded[c] else "" if self.gains_identified is None or \
                self.gains_identified[c] else "?"
            row = (f"{c + 1:5d} {self.gains[c]:6.3f} +- {self.gains_sd[c]:5.3f}{mark:1} "
                   f"{self.baselines_pa[c]:10.1f} +- {self.baselines_pa_sd[c]:6.1f}   ")
            row += "  ".join(f"{b['nrmse_per_channel'][c]:14.4f} {a['nrmse_per_channel'][c]:13.4f}"
                             if b["loaded"][c] else f"{'not loaded':>28}" for _, b, a in sets)
            lines.append(row + ("" if c in self.channels else "  (not used)"))
        lines.append("all " + " " * 41 + "  ".join(f"{b['nrmse']:14.4f} {a['nrmse']:13.4f}"
                                                     for _, b, a in sets))
        lines.append("nRMSE (twinmode.trace_metrics): RMSE / range of the taxel's real trace;")
        lines.append("'all': the median over the loaded taxels in use")
        lines.append("* gain held at the unit's (taxel hardly loaded)")
        lines.append(f"? gain fitted, not identified (sd over {IDENTIFIED_SD['gain']:.3f}, "
                     "or on a bound)")
        words = {"hole_offset_m": "hole offset", "fwhm_along_m": "kernel fwhm",
                 "relaxation_fraction": "relaxation fraction", "relaxation_tau_s": "tau"}
        gains = [] if self.gains_identified is None else \
            [c + 1 for c in np.flatnonzero(self.gains_identified)]
        told = [words[k] for k in NONLINEAR if not self.not_identified.get(k)]
        told += [f"the gains of taxels {', '.join(map(str, gains))}"] if gains else []
        untold = [words[k] for k in NONLINEAR if self.not_identified.get(k)]
        lines.append("the data identify: " + (", ".join(told) or "nothing")
                     + ("; not: " + ", ".join(untold) if untold else ""))
        return "\n".join(lines)

    # .......................................................................... params file
    def save_params(self, path: str | os.PathLike[str], force: bool = True,
                    source: str | None = None, contact: ContactFit | None = None) -> Path:
        """Write the params TOML (module docstring), atomically; with ``contact`` (a
        :func:`fit_contact` result) its [contact] table too."""
        from common import __version__
        from twin.taxels import UNIT_SEED

        d = self.to_dict()
        src = source or f"etroll calibrate (twinmode.calibrate.fit_sensor), etroll {__version__}"
        sensor = {"source": src, "fitted_on": self.fitted_on, "unit_seed": UNIT_SEED}
        for key in ("hole_offset_mm", "fwhm_along_mm", "relaxation_fraction",
                    "relaxation_tau_s", "gains", "baselines_pa"):
            sensor |= {key: d[key], key + "_sd": d[key + "_sd"]}
        sensor["loaded"] = d["loaded"]
        comb_b, comb_a = self.before["combined"], self.after["combined"]
        doc = {"sensor": sensor, "fit": {  # informative, not read back
            "tau_identified": self.tau_identified, "identified": self.identified(),
            "lags_s": d["lags_s"], "residual_sd_pa": self.residual_sd_pa,
            "n_samples": self.n_samples, "n_rejected": self.n_rejected,
            "channels": self.channels, "nrmse_before": comb_b["nrmse"],
            "nrmse_after": comb_a["nrmse"]}}
        if contact is not None:  # friction coefficients, 1 (fit_contact)
            doc["contact"] = {"identified": contact.identified}
            for key, (v, sd) in contact.values().items():
                doc["contact"] |= {key: v, key + "_sd": sd}
        return write_params(path, doc, force=force)


# ------------------------------------------------------------------------------ metrics
def _default_prediction(s: _Prepared, base: BarometerArray) -> np.ndarray:
    """What the twin with ``base`` predicts (noise-free, no drift): its own holes too."""
    p = base.params
    pressure = base.pressure_profile(s.grid, s.load, s.across[:, 0], s.across[:, 1])
    return base.baselines_pa + relax(pressure, p, s.rate_hz)


def _metrics(s: _Prepared, predicted: np.ndarray) -> dict:
    """The shared definitions (twinmode.trace_metrics): per channel, RMSE / range of the real
    trace over the compared (valid) samples; a channel is loaded when that range reaches
    LOADED_PA; the session's figure is the median over its loaded used channels."""
    from twinmode.trace_metrics import loaded, nrmse

    real = np.where(s.valid, s.real, np.nan)
    pred = np.where(s.valid, predicted, np.nan)
    per = nrmse(real, pred)
    with warnings.catch_warnings():  # a channel with no valid sample: NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        rmse = np.sqrt(np.nanmean((real - pred) ** 2, axis=0))
    is_loaded = loaded(real, LOADED_PA)
    counted = [c for c in s.used if is_loaded[c] and math.isfinite(per[c])]
    return {"nrmse": float(np.median(per[counted])) if counted else math.nan,
            "nrmse_per_channel": per.tolist(), "rmse_pa_per_channel": rmse.tolist(),
            "loaded": [bool(v) for v in is_loaded], "counted": counted}


def _combine(per_session: list[dict]) -> dict:
    """Sessions pooled: the median over every session's loaded used channels; per channel, the
    median over the sessions that loaded it."""
    pooled = [m["nrmse_per_channel"][c] for m in per_session for c in m["counted"]]
    per = np.array([m["nrmse_per_channel"] for m in per_session], dtype=float)
    mask = np.array([[m["loaded"][c] for c in range(per.shape[1])] for m in per_session])
    with warnings.catch_warnings():  # a channel no session loaded: NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        per_channel = np.nanmedian(np.where(mask, per, np.nan), axis=0)
    return {"nrmse": float(np.median(pooled)) if pooled else math.nan,
            "nrmse_per_channel": per_channel.tolist(),
            "loaded": mask.any(axis=0).tolist(), "n_counted": len(pooled)}


# ------------------------------------------------------------------------------ the fit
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


def validate_fit(sessions: list[dict], holdout: list[dict] | None = None, **fit_kw) -> dict:
    """Does a fit generalise? Fit on data the check does not see and compare the NRMSE before
    (the twin's defaults) and after (the fit) on data it did not fit: the ``holdout`` sessions
    when given; otherwise each session's second half, fitted on the first halves.

    Returns ``{"on": what was checked, "before", "after": pooled nRMSE, "improved": bool}``."""
    if holdout:
        result = fit_sensor(sessions, **fit_kw)
        checks = [result.evaluate(h) for h in holdout]
        on = "the held-out " + ("session" if len(holdout) == 1 else f"{len(holdout)} sessions")
    else:
        halves = [split_session(x) for x in sessions]
        result = fit_sensor([a for a, _ in halves], **fit_kw)
        checks = [result.evaluate(b) for _, b in halves]
        on = "the second half of each session (fitted on the first halves)"
    before = _combine([c["before"] for c in checks])["nrmse"]
    after = _combine([c["after"] for c in checks])["nrmse"]
    return {"on": on, "before": before, "after": after,
            "improved": bool(math.isfinite(after) and after < before)}


def fit_sensor(sessions: list, base_array: BarometerArray | None = None, *,
               fit_tau: bool | None = None, fit_drift: bool = False,
               channels: list[int] | None = None, reject_sd: float | None = None,
               fit_hole: bool | None = None) -> CalibrationResult:
    """Fit the strip's parameters to ``sessions`` (paths of session files, or dicts like
    :func:`twinmode.mirror.replay`'s / :func:`load_session`'s: ``real_raw`` (T, C), ``inputs``
    (a :class:`twinmode.mirror.SensorInputs` or its ``as_dict()``), ``object``, ``rate_hz``,
    optional ``used_channels`` and ``name``).

    ``base_array``: the twin's unit the gains are relative to and the defaults ("before");
    default :func:`twin.taxels.unit`. ``fit_tau``: True fits the relaxation time constant,
    False holds it, None (default) fits it and holds it at the default when its relative sd
    exceeds ``TAU_IDENTIFIED_REL_SD`` or it ends on a bound. ``fit_drift``: a linear drift per
    channel and session as a nuisance (not saved). ``channels``: those in the nonlinear fit
    (default: the sessions' common used channels). ``reject_sd``: samples whose residual
    after a fit exceeds this many robust sd (1.4826 MAD) of their channel's residuals are left
    out and the fit redone (default ``REJECT_SD``; 0 keeps every sample); the metrics still
    count them. ``fit_hole``: True fits the hole offset, False holds it at the twin's, None
    (default) fits it only when every session's object track is known (``placement_known``,
    see below). Raises ValueError for bad sessions.

    Why the hole needs a known track: both strips' holes sit the same way round, so a hole
    offset moves every taxel's response along the strip exactly as moving the object the other
    way does. A session whose object was placed by the taxels (the observer, or
    :func:`twinmode.mirror.estimate_initial_x0`) was placed with the twin's hole offset, and
    fitting the offset on it only finds that again. A session that started at a known
    placement and was mirrored without the observer (``etroll twin --x0-mm X --no-observer``)
    does not: on it the offset is identified. A session dict without ``placement_known`` is
    taken as known (its object poses are the truth, as a simulated roll's); a session file
    without the attribute (written before it existed) as not known."""
    from scipy.optimize import least_squares

    if base_array is None:
        from twin.taxels import unit

        base_array = unit()[0]
    reject_sd = REJECT_SD if reject_sd is None else float(reject_sd)
    if not sessions:
        raise ValueError("fit_sensor needs at least one session")
    loaded_sessions = [load_session(s) if not isinstance(s, dict) else s for s in sessions]
    prepared = [_prepare(s, base_array, i) for i, s in enumerate(loaded_sessions)]
    x_default = np.clip(_x_of(base_array.params), BOUNDS[0], BOUNDS[1])
    unknown = [p.name for p, s in zip(prepared, loaded_sessions, strict=True)
               if not s.get("placement_known", True)]
    hole_reason = ""
    if fit_hole is None:
        fit_hole = not unknown
        if unknown:
            hole_reason = ("held at the twin's: it moves the taxels' responses as the object's "
                           f"place along the strip does, and {unknown[0]}"
                           + (f" (and {len(unknown) - 1} more)" if len(unknown) > 1 else "")
                           + " placed the object by the taxels (a session started at a known "
                           "placement, etroll twin --x0-mm X --no-observer, identifies it)")
    elif not fit_hole:
        hole_reason = "held at the twin's (asked)"
    # each session's time alignment, within what the hardware can lag, chosen jointly with the
    # hole offset over the coarse start grid below
    hole_grid = np.linspace(BOUNDS[0][0], BOUNDS[1][0], 11) if fit_hole else x_default[:1]
    prepared = [_align(s, base_array, [np.r_[h, x_default[1:]] for h in hole_grid])
                for s in prepared]
    n = base_array.params.n_taxels
    if channels is None:
        common = set(prepared[0].used)
        for s in prepared[1:]:
            common &= set(s.used)
        channels = sorted(common)
    channels = [int(c) for c in channels]
    if not channels or min(channels) < 0 or max(channels) >= n:
        raise ValueError(f"channels {channels} outside 0..{n - 1}")
    peak0 = np.max([np.abs(p).max(axis=0) for p in
                    (_unit_pressure(s, base_array, x_default) for s in prepared)], axis=0)
    free_gain = {c: bool(peak0[c] >= LOADED_PA) for c in range(n)}
    lo, hi = np.array(BOUNDS[0], float), np.array(BOUNDS[1], float)

    def run(prob: _Problem, free: np.ndarray, x_start: np.ndarray):
        def fun(z):
            x = x_start.copy()
            x[free] = z
            return prob.residuals(x)
        sol = least_squares(fun, x_start[free], bounds=(lo[free], hi[free]),
                            x_scale=np.array([1.0, 1.0, 0.01, 1.0])[free], method="trf")
        x = x_start.copy()
        x[free] = sol.x
        return x, sol

    def solve(prob: _Problem, x0: np.ndarray):
        free = np.array([fit_hole, True, True, fit_tau is not False])
        x_opt, sol = run(prob, free, x0)
        if fit_tau is None:  # tau kept only when the data identify it
            sd_try = _uncertainty(prob, x_opt, free)[0]
            on_bound = x_opt[3] <= lo[3] * 1.01 or x_opt[3] >= hi[3] * 0.99
            if on_bound or not sd_try[3] < TAU_IDENTIFIED_REL_SD * x_opt[3]:
                free = np.array([fit_hole, True, True, False])
                x_start = x_opt.copy()
                x_start[3] = x_default[3]
                x_opt, sol = run(prob, free, x_start)
        return x_opt, sol, free

    prob = _Problem(prepared, base_array, channels, fit_drift, free_gain)
    # a coarse start over the hole offset (the one parameter with far local minima), then fit
    starts = hole_grid
    costs = []
    for h in starts:
        x = x_default.copy()
        x[0] = h
        costs.append(float(np.sum(prob.residuals(x) ** 2)))
    x0 = x_default.copy()
    x0[0] = starts[int(np.argmin(costs))]
    x_opt, sol, free = solve(prob, x0)
    # outliers (e.g. the mirror's start-up transient): samples further than REJECT_SD robust sd
    # of their channel's residuals from the fit are dropped and the fit is redone, up to 3 times
    for _ in range(3 if reject_sd else 0):
        if not _reject_outliers(prob, x_opt, reject_sd):
            break
        prob = _Problem(prepared, base_array, channels, fit_drift, free_gain)
        x_opt, sol, free = solve(prob, x_opt)
    tau_identified = bool(free[3])
    sd_nl, sd_lin, s_res = _uncertainty(prob, x_opt, free)
    not_identified = _why_not_identified(x_opt, sd_nl, free, lo, hi)
    if hole_reason:
        not_identified["hole_offset_m"] = hole_reason

    # linear parameters of every channel (the unused ones with the strip parameters held)
    gains, bases = np.ones(n), base_array.baselines_pa.astype(float).copy()
    gains_sd, bases_sd = np.full(n, np.nan), np.full(n, np.nan)
    extra = [c for c in range(n) if c not in channels and
             sum(s.fit[:, c].sum() for s in prepared) >= 10]
    lin = {c: (prob, b) for c, b in prob.betas(x_opt).items()}
    if extra:
        prob_extra = _Problem(prepared, base_array, extra, fit_drift, free_gain)
        lin.update({c: (prob_extra, b) for c, b in prob_extra.betas(x_opt).items()})
        sd_lin.update(_uncertainty(prob_extra, x_opt, np.zeros(4, bool))[1])
    drift = {}
    for c, (_, beta) in lin.items():
        bases[c], gains[c] = beta[0], beta[1]
        gains_sd[c], bases_sd[c] = sd_lin[c]
        if fit_drift:
            drift[c] = beta[2:].tolist()
    loaded = np.array([free_gain[c] and c in lin for c in range(n)])
    gains_identified = loaded & (gains_sd < IDENTIFIED_SD["gain"]) & \
        (gains > FIT_GAIN_RANGE[0]) & (gains < FIT_GAIN_RANGE[1])

    result = CalibrationResult(
        hole_offset_m=float(x_opt[0]) * 1e-3, fwhm_along_m=float(x_opt[1]) * 1e-3,
        relaxation_fraction=float(x_opt[2]), relaxation_tau_s=float(x_opt[3]),
        gains=gains, baselines_pa=bases,
        sd={"hole_offset_m": sd_nl[0] * 1e-3, "fwhm_along_m": sd_nl[1] * 1e-3,
            "relaxation_fraction": sd_nl[2], "relaxation_tau_s": sd_nl[3]},
        gains_sd=gains_sd, baselines_pa_sd=bases_sd, loaded=loaded,
        tau_identified=tau_identified, before={}, after={}, residual_sd_pa=s_res,
        n_samples=prob.n_data(), fitted_on=[s.name for s in prepared], channels=channels,
        optimizer={"success": bool(sol.success), "message": str(sol.message),
                   "nfev": int(sol.nfev), "cost": float(sol.cost)},
        base_array=base_array, drift_pa_per_s=drift,
        n_rejected=int(sum((s.valid & ~s.fit)[:, channels].sum() for s in prepared)),
        not_identified=not_identified, gains_identified=gains_identified,
        lags_s=[s.lag_samples / s.rate_hz for s in prepared],
        lags_on_bound=[s.lag_on_bound for s in prepared])
    before = [_metrics(s, _default_prediction(s, base_array)) for s in prepared]
    after = [_metrics(s, result.predict(s)) for s in prepared]
    result.before = {"sessions": before, "combined": _combine(before)}
    result.after = {"sessions": after, "combined": _combine(after)}
    return result


def _why_not_identified(x: np.ndarray, sd: np.ndarray, free: np.ndarray, lo: np.ndarray,
                        hi: np.ndarray) -> dict[str, str]:
    """Per strip parameter: "" when identified (fitted, off its bounds, sd under
    IDENTIFIED_SD), else the reason, in words."""
    limits = (IDENTIFIED_SD["hole_offset_m"] * 1e3, IDENTIFIED_SD["fwhm_along_m_rel"] * x[1],
              IDENTIFIED_SD["relaxation_fraction_rel"] * x[2], TAU_IDENTIFIED_REL_SD * x[3])
    out = {}
    for i, name in enumerate(NONLINEAR):
        span = hi[i] - lo[i]
        if not free[i]:
            out[name] = "held at the twin's value (the data do not tell it)"
        elif x[i] <= lo[i] + 1e-3 * span or x[i] >= hi[i] - 1e-3 * span:
            out[name] = "on its bound"
        elif not sd[i] < limits[i]:
            out[name] = f"sd {sd[i]:.3g} over the {limits[i]:.3g} that identifies it"
        else:
            out[name] = ""
    return out


def _reject_outliers(prob: _Problem, x: np.ndarray, k_sd: float) -> int:
    """Drop from the sessions' fit masks the samples further than ``k_sd`` robust sd of their
    channel's residuals at ``x``; returns how many were newly dropped."""
    pressures = prob.pressures(x)
    betas = prob.betas(x)
    dropped = 0
    for c in prob.channels:
        beta = betas[c]
        res = [s.real[:, c] - (beta[0] + beta[1] * p[:, c]) for s, p in
               zip(prob.sessions, pressures, strict=True)]
        if prob.fit_drift:
            res = [r - beta[2 + i] * np.arange(r.size) / s.rate_hz
                   for i, (r, s) in enumerate(zip(res, prob.sessions, strict=True))]
        pooled = np.concatenate([r[s.fit[:, c]] for r, s in zip(res, prob.sessions,
                                                                 strict=True)])
        med = float(np.median(pooled))
        sd = 1.4826 * float(np.median(np.abs(pooled - med)))
        if sd <= 0:
            continue
        for r, s in zip(res, prob.sessions, strict=True):
            bad = s.fit[:, c] & (np.abs(np.nan_to_num(r - med)) > k_sd * sd)
            dropped += int(bad.sum())
            s.fit[bad, c] = False
    return dropped


def _uncertainty(prob: _Problem, x: np.ndarray, free: np.ndarray
                 ) -> tuple[np.ndarray, dict[int, tuple[float, float]], float]:
    """One-sd uncertainties of the nonlinear parameters ``free`` (NaN where held) and of each
    channel's (gain, baseline) (gain NaN where held), from the joint Jacobian of the residuals
    with respect to all fitted parameters at the optimum; and the residual sd."""
    betas = prob.betas(x)
    r0 = prob.residuals(x, betas)
    cols = []
    for i in np.flatnonzero(free):  # nonlinear columns: central differences, linear held
        h = 1e-4 * max(abs(x[i]), 1.0) if i != 2 else 1e-5
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        cols.append((prob.residuals(xp, betas) - prob.residuals(xm, betas)) / (2 * h))
    pressures = prob.pressures(x)
    offset, lin_index = 0, {}
    for c in prob.channels:
        a = prob.design(c, pressures)
        m = a.shape[0]
        held = not prob.free_gain[c] or \
            not FIT_GAIN_RANGE[0] < betas[c][1] < FIT_GAIN_RANGE[1]
        for j in range(a.shape[1]):
            if j == 1 and held:
                continue
            col = np.zeros(r0.size)
            col[offset:offset + m] = -a[:, j]
            lin_index[(c, j)] = len(cols)
            cols.append(col)
        offset += m
    jac = np.column_stack(cols)
    ssr = float(np.sum(r0**2))
    s = math.sqrt(ssr / max(r0.size - jac.shape[1], 1))
    # residuals correlated in time (model error) carry fewer independent samples than rows:
    # the variances grow by (1 + rho) / (1 - rho), rho the residuals' lag-1 autocorrelation
    # (an AR(1) approximation), so an sd is not a lower bound only
    rho = _lag1_autocorrelation(prob, r0)
    cov = np.linalg.pinv(jac.T @ jac) * s * s * (1.0 + rho) / (1.0 - rho)
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    sd_nl = np.full(4, np.nan)
    sd_nl[free] = sd[:int(free.sum())]
    sd_lin = {c: (float(sd[lin_index[(c, 1)]]) if (c, 1) in lin_index else math.nan,
                  float(sd[lin_index[(c, 0)]])) for c in prob.channels}
    return sd_nl, sd_lin, s


def _lag1_autocorrelation(prob: _Problem, r: np.ndarray) -> float:
    """The residuals' lag-1 autocorrelation, pooled over channels and sessions (each channel's
    rows are its sessions' samples in time order), clipped to [0, 0.99]."""
    num = den = 0.0
    offset = 0
    for c in prob.channels:
        for sess in prob.sessions:
            m = int(sess.fit[:, c].sum())
            block = r[offset:offset + m]
            offset += m
            if block.size > 1:
                block = block - block.mean()
                num += float(block[1:] @ block[:-1])
                den += float(block @ block)
    return float(np.clip(num / den, 0.0, 0.99)) if den > 0 else 0.0


# ------------------------------------------------------------------------------ contact
#: Friction scales tried for the profile (both frictions scaled together), log-spaced: on the
#: twin's strip 1.2 and rubber 1.5 they span 0.3-3.0, what rubber on PLA allows
#: (twin.params.FRICTION_RANGE), and a fit between them stays in it.
CONTACT_GRID = (0.25, 0.35, 0.5, 0.7, 1.0, 1.4, 2.0)
#: Scales a hair from 1 whose spread of residuals is the profile's own noise: the mirror's
#: physics is chaotic at the level of its contact solver, so two nearly equal frictions give
#: residuals as different as far-apart ones when friction does not matter.
CONTACT_NOISE_SCALES = (0.95, 1.0, 1.05)
#: The profile identifies friction when its range over CONTACT_GRID exceeds this many times
#: the noise spread, and a quadratic in log(scale) with its minimum inside the grid explains at
#: least CONTACT_IDENTIFIED_R2 of its variance (a profile that jumps about is solver noise).
CONTACT_IDENTIFIED_X_NOISE = 3.0
CONTACT_IDENTIFIED_R2 = 0.9


@dataclass
class ContactFit:
    """Friction fitted by mirroring the recorded joint states again at other frictions.

    ``scale``: the factor on both the twin's strip and rubber friction that best explains the
    real traces (with the fitted sensor held): the minimum of a quadratic in log(scale) through
    the profile, its one sd ``scale_sd`` from that quadratic's curvature
    (``var = 2 s^2 / SSR''``, s the residual sd). ``identified`` False when the profile is no
    steeper than its own noise (then ``scale`` is 1 and the sd nan). ``profile``: (scale, SSR)
    over the grid; ``noise``: the SSR spread between nearly equal scales;
    ``strip_friction``/``rubber_friction``: the values the scale gives."""

    scale: float
    scale_sd: float
    identified: bool
    strip_friction: float
    rubber_friction: float
    profile: list[tuple[float, float]]
    noise: float
    n_samples: int
    fit_r2: float = math.nan

    def values(self) -> dict[str, tuple[float, float]]:
        """{name: (value, sd)} as a params file's [contact] table holds them."""
        return {"strip_friction": (self.strip_friction, self.scale_sd * self.strip_friction),
                "rubber_friction": (self.rubber_friction, self.scale_sd * self.rubber_friction)}

    def summary(self) -> str:
        prof = ", ".join(f"x{s:g}: {v:.3g}" for s, v in self.profile)
        if not self.identified:
            return (f"friction not identified (held at the twin's: strip "
                    f"{self.strip_friction:.2f}, rubber {self.rubber_friction:.2f}): the "
                    f"residual profile over the friction scale ({prof} Pa^2) varies no more "
                    f"than between nearly equal frictions ({self.noise:.3g} Pa^2) or in no "
                    f"consistent way (quadratic R^2 {self.fit_r2:.2f}): the rolls did not "
                    "slip enough to tell frictions apart")
        return (f"friction x{self.scale:.2f} +- {self.scale_sd:.2f}: strip "
                f"{self.strip_friction:.2f}, rubber {self.rubber_friction:.2f} ({prof} Pa^2)")


def profile_minimum(grid, ssr, noise: float, n_samples: int
                    ) -> tuple[float, float, bool, float]:
    """(scale, sd, identified, R^2) from a residual profile ``ssr`` over ``grid`` (scales):
    a quadratic in log(scale) fitted by least squares (numpy.polyfit); identified when the
    profile's range exceeds ``CONTACT_IDENTIFIED_X_NOISE`` x ``noise``, the quadratic opens
    upward with its minimum inside the grid and explains ``CONTACT_IDENTIFIED_R2`` of the
    variance; sd from its curvature (``var = 2 s^2 / SSR''``, ``s^2 = SSR_min / (n - 1)``).
    Not identified: (1, nan, False, R^2)."""
    z = np.log(np.asarray(grid, dtype=float))
    values = np.asarray(ssr, dtype=float)
    if z.shape != values.shape or z.size < 3 or not np.isfinite(values).all():
        raise ValueError("the profile needs >= 3 finite values, one per scale")
    coef = np.polyfit(z, values, 2)
    a, b = float(coef[0]), float(coef[1])
    fit_r2 = 1.0 - float(np.sum((values - np.polyval(coef, z)) ** 2)) / max(
        float(np.sum((values - values.mean()) ** 2)), 1e-300)
    z_min = -b / (2 * a) if a > 0 else math.nan
    identified = bool(np.ptp(values) > CONTACT_IDENTIFIED_X_NOISE * max(noise, 1e-12)
                      and a > 0 and z[0] < z_min < z[-1] and fit_r2 >= CONTACT_IDENTIFIED_R2)
    if not identified:
        return 1.0, math.nan, False, fit_r2
    scale = math.exp(z_min)
    s2 = float(np.polyval(coef, z_min)) / max(n_samples - 1, 1)
    if not s2 > 0:  # the quadratic dips below zero there: no residual sd to scale by
        return scale, math.nan, True, fit_r2
    # d2 SSR / d scale^2 at the minimum of a quadratic in log(scale) is 2a / scale^2
    return scale, math.sqrt(2 * s2 / (2 * a / scale**2)), True, fit_r2


def fit_contact(records: list[dict], sensor: CalibrationResult, *,
                grid: tuple[float, ...] = CONTACT_GRID, base=None) -> ContactFit:
    """Fit the twin's contact friction to recorded runs (``records``: dicts
    :func:`twinmode.mirror.replay` takes, e.g. :func:`twinmode.session.as_record` of a session, with
    the run's drive log when it has one) given a fitted sensor: each record is mirrored again
    with both frictions scaled by each factor of ``grid`` (and of ``CONTACT_NOISE_SCALES``, for
    the profile's noise), and the real traces compared with the fitted sensor's prediction.
    The mirror drives the pulling finger and the palm, so friction acts only through slip;
    rolls without slip do not identify it, and the result says so (``identified``). The
    replays run without the observer (twinmode.observer), which would correct the very slip that
    friction decides."""
    from twin.world import PhysicsParams
    from twinmode.mirror import replay
    from urdf.spec import DEFAULT_GRIPPER

    if not records:
        raise ValueError("fit_contact needs at least one recorded run")
    grid = tuple(sorted(float(g) for g in grid))
    if len(grid) < 3 or not all(math.isfinite(g) and g > 0 for g in grid):
        raise ValueError("grid needs at least 3 finite scales > 0")
    base = base or PhysicsParams()
    base = replace(base, strip_friction=base.strip_friction or DEFAULT_GRIPPER.strip_friction,
                   rubber_friction=base.rubber_friction or DEFAULT_GRIPPER.rubber_friction)
    n_samples = 0

    def ssr(scale: float) -> float:
        nonlocal n_samples
        params = replace(base, strip_friction=base.strip_friction * scale,
                         rubber_friction=base.rubber_friction * scale)
        total, count = 0.0, 0
        for i, rec in enumerate(records):
            rep = replay(rec, params=params, observe=False)
            rep["name"] = str(rec.get("name", f"run {i}"))
            s = _prepare(rep, sensor.base_array, i)
            r = (s.real - sensor.predict(s))[:, sensor.channels]
            ok = s.valid[:, sensor.channels]
            total += float(np.sum(r[ok] ** 2))
            count += int(ok.sum())
        n_samples = count
        return total

    profile = [(g, ssr(g)) for g in grid]
    near = [ssr(g) for g in CONTACT_NOISE_SCALES]
    noise = float(np.ptp(near))
    scale, sd, identified, fit_r2 = profile_minimum(grid, [v for _, v in profile], noise,
                                                    n_samples)
    return ContactFit(scale=scale, scale_sd=sd, identified=identified,
                      strip_friction=base.strip_friction * scale,
                      rubber_friction=base.rubber_friction * scale, profile=profile,
                      noise=noise, n_samples=n_samples, fit_r2=fit_r2)
