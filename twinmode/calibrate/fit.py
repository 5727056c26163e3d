"""The sensor fit (:func:`fit_sensor`, ``etroll calibrate``) and its check on data it did not
fit (:func:`validate_fit`): the coarse start over the hole offset, bounded least squares over
the strip parameters with the linear ones projected out, outlier rejection, the uncertainties
(widened for residuals correlated in time) and what the data identify."""

from __future__ import annotations

import math

import numpy as np

from twin.sensor import BarometerArray
from twinmode.calibrate.model import (
    BOUNDS,
    FIT_GAIN_RANGE,
    IDENTIFIED_SD,
    NONLINEAR,
    TAU_IDENTIFIED_REL_SD,
    Problem,
    align,
    default_prediction,
    unit_pressure,
    x_of,
)
from twinmode.calibrate.result import CalibrationResult, pooled_metrics, session_metrics
from twinmode.calibrate.sessions import LOADED_PA, load_session, prepare, split_session

#: Outlier rejection: residuals beyond this many robust sd of their channel (after a fit) are
#: left out of the next fit. The mirror's first ticks can hold a simulated contact transient
#: of kilopascals that no sensor parameter explains.
REJECT_SD = 6.0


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
    before = pooled_metrics([c["before"] for c in checks])["nrmse"]
    after = pooled_metrics([c["after"] for c in checks])["nrmse"]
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
    prepared = [prepare(s, base_array, i) for i, s in enumerate(loaded_sessions)]
    x_default = np.clip(x_of(base_array.params), BOUNDS[0], BOUNDS[1])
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
    prepared = [align(s, base_array, [np.r_[h, x_default[1:]] for h in hole_grid])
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
                    (unit_pressure(s, base_array, x_default) for s in prepared)], axis=0)
    free_gain = {c: bool(peak0[c] >= LOADED_PA) for c in range(n)}
    lo, hi = np.array(BOUNDS[0], float), np.array(BOUNDS[1], float)

    def run(prob: Problem, free: np.ndarray, x_start: np.ndarray):
        def fun(z):
            x = x_start.copy()
            x[free] = z
            return prob.residuals(x)
        sol = least_squares(fun, x_start[free], bounds=(lo[free], hi[free]),
                            x_scale=np.array([1.0, 1.0, 0.01, 1.0])[free], method="trf")
        x = x_start.copy()
        x[free] = sol.x
        return x, sol

    def solve(prob: Problem, x0: np.ndarray):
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

    prob = Problem(prepared, base_array, channels, fit_drift, free_gain)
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
        prob = Problem(prepared, base_array, channels, fit_drift, free_gain)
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
        prob_extra = Problem(prepared, base_array, extra, fit_drift, free_gain)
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
    before = [session_metrics(s, default_prediction(s, base_array)) for s in prepared]
    after = [session_metrics(s, result.predict(s)) for s in prepared]
    result.before = {"sessions": before, "combined": pooled_metrics(before)}
    result.after = {"sessions": after, "combined": pooled_metrics(after)}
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


def _reject_outliers(prob: Problem, x: np.ndarray, k_sd: float) -> int:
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


def _uncertainty(prob: Problem, x: np.ndarray, free: np.ndarray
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


def _lag1_autocorrelation(prob: Problem, r: np.ndarray) -> float:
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


