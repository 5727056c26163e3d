"""The least-squares problem of one kernel family (variable projection).

The nonlinear parameters (the live taxels' centres, mm; the width, the shape, the dip, the
relaxation and, with depth only, the depth exponent) are fitted by bounded least squares
(scipy.optimize.least_squares); each taxel's baseline, drift and gain are solved in closed form
inside; residuals are weighted by each taxel's noise. Model of taxel ``i``::

    p_i(t) = b_i + d_i (t - t_mid) + relax(g_i K(x(t) - c_i) L(t)) + noise, quantised, clipped

with ``L`` the force (``g`` in Pa/N) or, with depth only, ``d_ref (depth / d_ref)^gamma``.
"""

from __future__ import annotations

import math

import numpy as np

from twin.sensorfit.kernels import TWIN, kernel, relax_trace
from twin.sensorfit.prepare import Prepared

#: The shared nonlinear parameters' (lower, upper, scale); tau and nu are fitted as logarithms,
#: the shape's bounds are per family (SHAPE_BOUNDS).
SHARED_BOUNDS = {
    "fwhm_mm": (0.2, 60.0, 0.1),
    "dip": (0.0, 0.5, 0.01),
    "relax_fraction": (0.0, 0.5, 0.01),
    "log_tau": (math.log(0.05), math.log(120.0), 0.1),
    "gamma": (0.3, 4.0, 0.05),
}
#: Student-t: 1/nu, from 0 (the Gaussian) to 2 (nu = 0.5); generalised Gaussian: beta.
SHAPE_BOUNDS = {"student_t": (0.0, 2.0, 0.02), "gen_gaussian": (0.5, 8.0, 0.05)}


class Model:
    """The least-squares problem for one kernel family: nonlinear parameters ``theta``
    (the live taxels' centres, mm, then the shared ones), the linear ones per taxel
    (baseline, drift, gain) solved inside."""

    def __init__(self, prep: Prepared, family: str, fixed: dict[str, float]):
        self.prep, self.family, self.fixed = prep, family, dict(fixed)
        names = ["fwhm_mm"]
        if family != "gaussian":
            names.append("shape")
        names += ["dip", "relax_fraction", "log_tau"]
        if prep.rec.load_kind == "depth":
            names.append("gamma")
        self.shared = [n for n in names if n not in self.fixed]
        self.n = len(prep.live)
        self.mask = prep.valid.astype(float)
        self.sel = prep.valid.T.ravel()
        counts = prep.valid.sum(axis=0)
        self.offsets = np.concatenate([[0], np.cumsum(counts)])
        self.ym = np.where(prep.valid, prep.y, 0.0)
        m, tc = self.mask, prep.tc[:, None]
        self.s1, self.st, self.stt = m.sum(0), (m * tc).sum(0), (m * tc * tc).sum(0)
        self.sy, self.sty = self.ym.sum(0), (self.ym * tc).sum(0)

    # .................................................................. parameters
    def bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.prep
        sep = np.min(np.abs(np.diff(p.c0))) if self.n > 1 else 10.0
        half = max(0.6 * sep, 1.0)
        lo = list(p.c0 - half)
        hi = list(p.c0 + half)
        sc = [0.05] * self.n
        for name in self.shared:
            b = SHAPE_BOUNDS[self.family] if name == "shape" else SHARED_BOUNDS[name]
            lo.append(b[0])
            hi.append(b[1])
            sc.append(b[2])
        return np.array(lo), np.array(hi), np.array(sc)

    def params(self, theta: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
        c = theta[:self.n]
        par = dict(self.fixed)
        par.update(zip(self.shared, theta[self.n:], strict=True))
        return c, par

    @staticmethod
    def shape_value(family: str, par: dict) -> float | None:
        if family == "student_t":
            return 1.0 / par["shape"] if par["shape"] > 0 else math.inf
        if family == "gen_gaussian":
            return par["shape"]
        return None

    # .................................................................. the model
    def effective_load(self, par: dict) -> np.ndarray:
        p = self.prep
        if p.rec.load_kind == "force":
            return p.load
        return p.d_ref * (p.load / p.d_ref) ** par.get("gamma", 1.0)

    def basis(self, theta: np.ndarray, relaxation: bool = True) -> np.ndarray:
        """Unit-gain response (T, N) of every live taxel: kernel x load, relaxed."""
        p = self.prep
        c, par = self.params(theta)
        k = kernel(p.x_mm[:, None] - c[None, :], par["fwhm_mm"], self.family,
                   self.shape_value(self.family, par), par["dip"])
        x = k * self.effective_load(par)[:, None]
        if not relaxation:
            return x
        return relax_trace(x, p.t, par["relax_fraction"], math.exp(par["log_tau"]),
                           p.uniform_dt)

    def linear(self, u: np.ndarray) -> np.ndarray:
        """(N, 3): baseline (above the first estimate), drift Pa/s, gain, least squares."""
        m, tc = self.mask, self.prep.tc[:, None]
        mu = m * u
        su, stu, suu, suy = mu.sum(0), (mu * tc).sum(0), (mu * u).sum(0), (u * self.ym).sum(0)
        a = np.empty((self.n, 3, 3))
        a[:, 0, 0], a[:, 0, 1], a[:, 0, 2] = self.s1, self.st, su
        a[:, 1, 1], a[:, 1, 2], a[:, 2, 2] = self.stt, stu, suu
        a[:, 1, 0], a[:, 2, 0], a[:, 2, 1] = self.st, su, stu
        rhs = np.stack([self.sy, self.sty, suy], axis=1)
        a[:, 2, 2] += 1e-12 * (1.0 + suu)
        try:
            return np.linalg.solve(a, rhs[..., None])[..., 0]
        except np.linalg.LinAlgError:
            return np.stack([np.linalg.lstsq(a[i], rhs[i], rcond=None)[0]
                             for i in range(self.n)])

    def residual_matrix(self, u: np.ndarray, beta: np.ndarray) -> np.ndarray:
        tc = self.prep.tc[:, None]
        pred = beta[:, 0] + beta[:, 1] * tc + beta[:, 2] * u
        return (self.prep.y - pred) / self.prep.sigma

    def residuals(self, theta: np.ndarray, beta: np.ndarray | None = None) -> np.ndarray:
        u = self.basis(theta)
        b = self.linear(u) if beta is None else beta
        return self.residual_matrix(u, b).T.ravel()[self.sel]

    def _steps(self, theta: np.ndarray) -> np.ndarray:
        h = np.full(theta.size, 1e-4)
        for j, name in enumerate(self.shared):
            if name == "relax_fraction":
                h[self.n + j] = 1e-5
        return h

    def jacobian(self, theta: np.ndarray, beta: np.ndarray | None = None,
                 r0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """d residuals / d theta by finite differences, compact: ``(dc, js)``, ``dc`` (M,) the
        centres' columns stacked (taxel i's centre moves only its own rows, so all move at
        once and each row holds its own taxel's derivative), ``js`` (M, S) the shared
        parameters'. Central differences (one-sided on a bound), or forward from the residuals
        ``r0`` at ``theta`` when given (the optimiser's steps). With ``beta`` the linear
        parameters are held, otherwise re-solved at each step (variable projection)."""
        h = self._steps(theta)
        lo, hi, _ = self.bounds()

        def diff(dt: np.ndarray, hj: float) -> np.ndarray:
            if r0 is not None:
                return (self.residuals(theta + dt, beta) - r0) / hj
            if np.any(theta - dt < lo - 1e-12):  # on a lower bound: one-sided, inside
                return (self.residuals(theta + dt, beta) - self.residuals(theta, beta)) / hj
            if np.any(theta + dt > hi + 1e-12):
                return (self.residuals(theta, beta) - self.residuals(theta - dt, beta)) / hj
            return (self.residuals(theta + dt, beta) - self.residuals(theta - dt, beta)) / (2 * hj)

        dt = np.zeros(theta.size)
        dt[:self.n] = h[:self.n]
        dc = diff(dt, h[0])
        js = np.empty((dc.size, theta.size - self.n))
        for j in range(self.n, theta.size):
            dt = np.zeros(theta.size)
            dt[j] = h[j]
            js[:, j - self.n] = diff(dt, h[j])
        return dc, js

    # .................................................................. solving
    def start(self, prev: dict | None) -> np.ndarray:
        p = self.prep
        c = p.c0 if prev is None else prev["c"]
        base = {"fwhm_mm": p.w0, "dip": TWIN.dip_fraction, "relax_fraction": 0.03,
                "log_tau": math.log(2.0), "gamma": 1.0,
                "shape": 0.25 if self.family == "student_t" else 2.0}
        if prev is not None:
            base.update({k: v for k, v in prev["par"].items() if k != "shape"})
        return np.concatenate([c, [base[n] for n in self.shared]])

    def dense(self, jac: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """The compact Jacobian as a dense (M, P) matrix."""
        dc, js = jac
        out = np.zeros((dc.size, self.n + js.shape[1]))
        for i in range(self.n):
            sl = slice(self.offsets[i], self.offsets[i + 1])
            out[sl, i] = dc[sl]
        out[:, self.n:] = js
        return out

    def solve(self, theta0: np.ndarray) -> tuple[np.ndarray, dict]:
        """Bounded least squares from ``theta0``: scipy.optimize.least_squares (trf), with the
        model's own finite-difference Jacobian (:meth:`jacobian`: every centre's column in one
        evaluation, since each centre moves only its own taxel's rows)."""
        lo, hi, sc = self.bounds()
        from scipy.optimize import least_squares

        th0 = np.clip(theta0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
        sol = least_squares(self.residuals, th0, bounds=(lo, hi), x_scale=sc, method="trf",
                            jac=lambda th: self.dense(self.jacobian(th, r0=self.residuals(th))),
                            max_nfev=200)
        return sol.x, {"success": bool(sol.success), "message": str(sol.message),
                       "nfev": int(sol.nfev), "njev": int(sol.njev or 0),
                       "nit": int(sol.njev or 0), "cost": 2.0 * float(sol.cost)}

    def cost(self, theta: np.ndarray) -> float:
        return float(np.sum(self.residuals(theta) ** 2))
