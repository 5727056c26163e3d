"""The sensor model as the calibration fits it: the strip parameters (their order
:data:`NONLINEAR`, bounds, what identifies them), the twin's unit's pressure for a parameter
vector (:func:`unit_pressure`), the stacked least-squares problem over sessions with each
channel's gain, baseline and drift solved in closed form (:class:`Problem`, variable projection),
the time alignment chosen jointly with the hole offset (:func:`align`), and what the twin's
defaults predict (:func:`default_prediction`)."""

from __future__ import annotations

import math

import numpy as np

from twin.params import params_with
from twin.sensor import BarometerArray, BarometerParams, relax
from twinmode.calibrate.sessions import PreparedSession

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
#: correlation in time, see twinmode.calibrate.fit) below this, and not on a bound. Set at half the
#: issue's recovery targets (gains within 5 %, hole offset within 0.2 mm), so two sd meet them;
#: kernel fwhm and relaxation fraction at 5 % of their value.
IDENTIFIED_SD = {"hole_offset_m": 0.1e-3, "fwhm_along_m_rel": 0.05,
                 "relaxation_fraction_rel": 0.05, "gain": 0.025}
#: tau is reported as identified when its relative sd is below this.
TAU_IDENTIFIED_REL_SD = 0.3
#: The strip parameters the fit's vector holds, in its order (units: mm, mm, 1, s).
NONLINEAR = ("hole_offset_m", "fwhm_along_m", "relaxation_fraction", "relaxation_tau_s")


def align(s: PreparedSession, base: BarometerArray, xs: list[np.ndarray] | None = None
          ) -> PreparedSession:
    """The session moved by the lag (samples, within +-MAX_LAG_S) that the sensor model explains
    best: least squares with each channel's gain and baseline projected out, minimised over
    the strip parameter vectors ``xs`` as well (default: the twin's own). While the strip
    rolls, a hole offset and a time lag both shift a taxel's peak; the two rolling directions
    of a session part them (a lag shifts both the same way in time, an offset in opposite
    ways), so the lag is chosen jointly with the offset, not before it."""
    bound = int(round(MAX_LAG_S * s.rate_hz))
    if bound < 1:
        return s
    xs = [x_of(base.params)] if xs is None else xs
    free = {c: True for c in range(base.params.n_taxels)}
    costs = []
    for lag in range(-bound, bound + 1):
        cand = s.shifted(lag)
        if cand.valid[:, list(cand.used)].sum() < 10:
            costs.append(math.inf)
            continue
        prob = Problem([cand], base, list(cand.used), False, free)
        best = math.inf
        for x in xs:
            r = prob.residuals(x)
            best = min(best, float(np.mean(r ** 2)) if r.size else math.inf)
        costs.append(best)
    lag = int(np.argmin(costs)) - bound
    return s.shifted(lag, on_bound=abs(lag) == bound) if lag else s


def unit_pressure(s: PreparedSession, base: BarometerArray, x: np.ndarray) -> np.ndarray:
    """The twin's unit's pressure above baseline (T, C) Pa, relaxed, for parameters ``x``."""
    params = params_with(base.params, x)
    arr = BarometerArray(params, base.gains, base.baselines_pa, params.layout.holes_along_strip())
    pressure = arr.pressure_profile(s.grid, s.load, s.across[:, 0], s.across[:, 1])
    return relax(pressure, params, s.rate_hz)


def x_of(params: BarometerParams) -> np.ndarray:
    """The strip parameter vector of ``params`` in :data:`NONLINEAR`'s order, in the fit's
    units (mm, mm, 1, s)."""
    return np.array([params.layout.hole_offset_m * 1e3, params.fwhm_along_m * 1e3,
                     params.relaxation_fraction, params.relaxation_tau_s])


class Problem:
    """The stacked least-squares problem over sessions: per channel, rows of every session's
    fitted samples; linear parameters per channel: baseline, gain (held at 1 where
    ``free_gain[c]`` is False), a drift rate per session (with ``fit_drift``)."""

    def __init__(self, sessions: list[PreparedSession], base: BarometerArray,
                 channels: list[int], fit_drift: bool, free_gain: dict[int, bool]) -> None:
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
        return [unit_pressure(s, self.base, x) for s in self.sessions]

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


def default_prediction(s: PreparedSession, base: BarometerArray) -> np.ndarray:
    """What the twin with ``base`` predicts (noise-free, no drift): its own holes too."""
    p = base.params
    pressure = base.pressure_profile(s.grid, s.load, s.across[:, 0], s.across[:, 1])
    return base.baselines_pa + relax(pressure, p, s.rate_hz)

