"""One kernel family fitted (:func:`fit_family`): the parameters, their uncertainties and the
fit's quality (:class:`FamilyFit`); and whether its relaxation time constant is identified.

Uncertainties: one sd from the Jacobian of all residuals with respect to all parameters (the
nonlinear and the linear ones) at the optimum; lower bounds: they assume independent residuals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from twin.sensorfit.kernels import effective_fwhm, kernel
from twin.sensorfit.model import SHARED_BOUNDS, Model
from twin.sensorfit.prepare import Prepared

#: tau is reported as identified when its relative sd is below this (as twinmode.calibrate).
TAU_IDENTIFIED_REL_SD = 0.3


def _try_starts(model: Model, theta: np.ndarray, name: str, values) -> np.ndarray:
    """``theta`` with the shared parameter ``name`` set to the value of ``values`` that gives
    the smallest cost (a coarse start for a parameter with far local minima)."""
    if name not in model.shared:
        return theta
    j = model.n + model.shared.index(name)
    lo, hi, _ = model.bounds()
    best, best_cost = theta, math.inf
    for v in values:
        th = theta.copy()
        th[j] = min(max(v, lo[j]), hi[j])
        cst = model.cost(th)
        if cst < best_cost:
            best, best_cost = th, cst
    return best


@dataclass
class FamilyFit:
    """One kernel family fitted: the parameters, their sds, and the fit's quality."""

    family: str
    centres_mm: np.ndarray
    centres_mm_sd: np.ndarray
    gains: np.ndarray  # Pa/N or Pa/m
    gains_sd: np.ndarray
    baselines_pa: np.ndarray  # at the recording's mid time
    baselines_pa_sd: np.ndarray
    drift_pa_per_s: np.ndarray
    fwhm_mm: float
    fwhm_mm_sd: float
    shape: float | None
    shape_sd: float
    dip: float
    dip_sd: float
    relax_fraction: float
    relax_fraction_sd: float
    relax_tau_s: float
    relax_tau_s_sd: float
    gamma: float
    gamma_sd: float
    effective_fwhm_mm: float
    ssr: float  # noise-weighted
    n_residuals: int
    n_params: int
    r2: np.ndarray
    rms_pa: np.ndarray
    optimizer: dict
    theta: np.ndarray = field(repr=False)
    beta: np.ndarray = field(repr=False)
    cov_centres: np.ndarray = field(repr=False)
    fixed: tuple = ()

    @property
    def bic(self) -> float:
        n = self.n_residuals
        return n * math.log(self.ssr / n) + self.n_params * math.log(n)

    @property
    def aic(self) -> float:
        n = self.n_residuals
        return n * math.log(self.ssr / n) + 2 * self.n_params

    def kernel(self, u_mm: ArrayLike) -> np.ndarray:
        """The fitted kernel (unit peak) at offsets ``u_mm`` from a centre, mm."""
        return kernel(u_mm, self.fwhm_mm, self.family, self.shape, self.dip)


def fit_family(prep: Prepared, family: str, prev: dict | None = None,
               fixed: dict[str, float] | None = None) -> tuple[FamilyFit, dict, Model]:
    """Fit one kernel ``family`` to ``prep``: from ``prev`` (a previous fit's ``{"c", "par"}``,
    e.g. the Gaussian's) or the first estimates, with the shared parameters ``fixed`` held.
    Returns the fit, its ``{"c", "par"}`` (a start for the next family) and its model."""
    model = Model(prep, family, fixed or {})
    theta = model.start(prev)
    if prev is None:
        theta = _try_starts(model, theta, "log_tau", [math.log(v) for v in (0.3, 1, 3, 10)])
    if family == "student_t":
        theta = _try_starts(model, theta, "shape", (1.0, 0.4, 0.125, 0.02, 0.0))  # 1 / nu
    if family == "gen_gaussian":
        theta = _try_starts(model, theta, "shape", (1.0, 1.5, 2.0, 3.0))
    theta, sol = model.solve(theta)
    u = model.basis(theta)
    beta = model.linear(u)
    res = model.residual_matrix(u, beta)
    mvalid = prep.valid
    r_vec = res.T.ravel()[model.sel]
    ssr = float(np.sum(r_vec**2))
    n_res = r_vec.size
    p_lin = 3 * model.n
    k = theta.size + p_lin
    # uncertainties: the whole Jacobian (nonlinear at fixed linear, linear analytic)
    dc, js = jac = model.jacobian(theta, beta)
    jtj = np.zeros((k, k))
    dense = model.dense(jac)
    jtj[:theta.size, :theta.size] = dense.T @ dense
    n_sh = js.shape[1]
    for i in range(model.n):
        a, b = model.offsets[i], model.offsets[i + 1]
        rows = mvalid[:, i]
        cols = -np.column_stack([np.ones(rows.sum()), prep.tc[rows], u[rows, i]]) / prep.sigma[i]
        q = slice(theta.size + 3 * i, theta.size + 3 * i + 3)
        jtj[q, q] = cols.T @ cols
        cross = np.zeros((theta.size, 3))  # this taxel's rows: its centre and the shared
        cross[i] = dc[a:b] @ cols
        if n_sh:
            cross[model.n:] = js[a:b].T @ cols
        jtj[:theta.size, q] = cross
        jtj[q, :theta.size] = cross.T
    s2 = ssr / max(n_res - k, 1)
    cov = np.linalg.pinv(jtj) * s2
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    c, par = model.params(theta)
    sdn = dict(zip(model.shared, sd[model.n:theta.size], strict=True))
    lin_sd = sd[theta.size:].reshape(model.n, 3)
    tau = math.exp(par["log_tau"])
    shape = Model.shape_value(family, par)
    if family == "student_t":  # fitted as 1 / nu
        inv = par["shape"]
        shape_sd = sdn.get("shape", math.nan) / inv**2 if inv > 0 else math.inf
    else:
        shape_sd = sdn.get("shape", math.nan)
    y_abs = prep.y
    r2, rms = np.zeros(model.n), np.zeros(model.n)
    for i in range(model.n):
        v = mvalid[:, i]
        rr = res[v, i] * prep.sigma[i]
        yy = y_abs[v, i]
        rms[i] = float(np.sqrt(np.mean(rr**2)))
        r2[i] = 1.0 - float(np.sum(rr**2)) / max(float(np.sum((yy - yy.mean()) ** 2)), 1e-300)
    fit = FamilyFit(
        family=family, centres_mm=c.copy(), centres_mm_sd=sd[:model.n].copy(),
        gains=beta[:, 2].copy(), gains_sd=lin_sd[:, 2].copy(),
        baselines_pa=prep.base0 + beta[:, 0], baselines_pa_sd=lin_sd[:, 0].copy(),
        drift_pa_per_s=beta[:, 1].copy(), fwhm_mm=par["fwhm_mm"],
        fwhm_mm_sd=sdn.get("fwhm_mm", math.nan), shape=shape, shape_sd=shape_sd,
        dip=par["dip"], dip_sd=sdn.get("dip", math.nan), relax_fraction=par["relax_fraction"],
        relax_fraction_sd=sdn.get("relax_fraction", math.nan), relax_tau_s=tau,
        relax_tau_s_sd=tau * sdn.get("log_tau", math.nan), gamma=par.get("gamma", 1.0),
        gamma_sd=sdn.get("gamma", math.nan),
        effective_fwhm_mm=effective_fwhm(par["fwhm_mm"], family, shape, par["dip"]),
        ssr=ssr, n_residuals=n_res, n_params=k, r2=r2, rms_pa=rms,
        optimizer=sol,
        theta=theta, beta=beta, cov_centres=cov[:model.n, :model.n].copy(),
        fixed=tuple(sorted((fixed or {}).items())))
    return fit, {"c": c.copy(), "par": par}, model


def tau_is_identified(f: FamilyFit) -> bool:
    """tau identified: off its bounds, relative sd below TAU_IDENTIFIED_REL_SD, and a
    relaxation fraction more than twice its sd (no relaxation has no time constant)."""
    lo, hi = SHARED_BOUNDS["log_tau"][:2]
    on_bound = not (math.exp(lo) * 1.01 < f.relax_tau_s < math.exp(hi) * 0.99)
    return bool(not on_bound and f.relax_tau_s_sd < TAU_IDENTIFIED_REL_SD * f.relax_tau_s
                and f.relax_fraction > 2 * f.relax_fraction_sd)
