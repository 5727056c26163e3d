"""The model's kernels and the twin's relaxation on a trace.

The kernel of taxel ``i`` along the strip has unit peak and the twin's far-field dip,
``(1 + a) f(u; w) - a f(u; 2.5 w)``, ``f`` one of :data:`FAMILIES` of full width at half
maximum ``w``; the relaxation is the twin's first-order one (fraction ``r``, time constant
``tau``). Offsets and widths in the same unit (mm in the fit), time s.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from twin.sensor import BarometerParams

#: Kernel families: today's Gaussian, and two heavier-tailed (or, for gen_gaussian with
#: beta > 2, flatter) ones. Each has the twin's far-field dip (a wider copy subtracted).
FAMILIES = ("gaussian", "student_t", "gen_gaussian")
#: What each family's shape parameter is.
SHAPE_NAMES = {"gaussian": None, "student_t": "nu", "gen_gaussian": "beta"}
#: The twin's default strip (the "default model" every comparison is against).
TWIN = BarometerParams()
_LN2 = math.log(2.0)


def _base(u: np.ndarray, w: float, family: str, shape: float | None) -> np.ndarray:
    """A family's shape of unit peak and full width at half maximum ``w`` at offsets ``u``."""
    z = u / w
    if family == "gaussian":
        return np.exp(-4.0 * _LN2 * z * z)
    if family == "student_t":
        nu = float(shape)
        if not nu < 1e9:  # the Gaussian is the limit
            return np.exp(-4.0 * _LN2 * z * z)
        # half maximum at u = s sqrt(nu (2^(2/(nu+1)) - 1)) = w / 2
        c = 4.0 * (2.0 ** (2.0 / (nu + 1.0)) - 1.0)
        return (1.0 + c * z * z) ** (-(nu + 1.0) / 2.0)
    if family == "gen_gaussian":
        return np.exp(-_LN2 * np.abs(2.0 * z) ** float(shape))
    raise ValueError(f"unknown kernel family {family!r}; expected one of {FAMILIES}")


def kernel(u: ArrayLike, fwhm: float, family: str = "gaussian", shape: float | None = None,
           dip: float = TWIN.dip_fraction, dip_ratio: float = TWIN.dip_width_ratio
           ) -> np.ndarray:
    """The spatial kernel (unit peak at ``u = 0``): ``(1 + dip) f(u; fwhm) - dip f(u; ratio
    fwhm)``; ``f`` Gaussian, Student-t (``shape`` = nu, 1: Lorentzian) or generalised Gaussian
    (``shape`` = beta, 2: Gaussian). ``u`` and ``fwhm`` in the same unit. With the defaults
    (Gaussian, the twin's dip) this is the twin's kernel along the strip."""
    u = np.asarray(u, dtype=float)
    k = _base(u, fwhm, family, shape)
    if dip:
        k = (1.0 + dip) * k - dip * _base(u, fwhm * dip_ratio, family, shape)
    return k


def effective_fwhm(fwhm: float, family: str = "gaussian", shape: float | None = None,
                   dip: float = TWIN.dip_fraction, dip_ratio: float = TWIN.dip_width_ratio
                   ) -> float:
    """The full width at half maximum of the whole kernel (dip included), same unit as
    ``fwhm``."""
    from scipy.optimize import brentq

    def f(u):
        return float(kernel(u, fwhm, family, shape, dip, dip_ratio)) - 0.5

    hi = fwhm
    while f(hi) > 0 and hi < 1e3 * fwhm:
        hi *= 2.0
    return 2.0 * brentq(f, 1e-9 * fwhm, hi, xtol=1e-12 * fwhm)


def relax_trace(x: np.ndarray, t_s: np.ndarray, fraction: float, tau_s: float,
                uniform_dt: float | None = None) -> np.ndarray:
    """The twin's relaxation (:func:`twin.sensor.relax`) on a trace (T, ...) sampled at
    ``t_s``: ``x - fraction * lowpass_tau(x)``, a first-order low-pass exact for a zero-order
    hold, zero initial state. Uniform sampling (``uniform_dt``) runs scipy's lfilter; any other
    sampling the same recursion with each interval's own coefficient."""
    x = np.asarray(x, dtype=float)
    if fraction == 0:
        return x
    if uniform_dt is not None:
        from scipy.signal import lfilter

        k = math.exp(-uniform_dt / tau_s)
        return x - fraction * lfilter([1.0 - k], [1.0, -k], x, axis=0)
    return x - fraction * _lowpass_irregular(x, np.asarray(t_s, dtype=float), tau_s)


def _lowpass_irregular(x: np.ndarray, t: np.ndarray, tau: float, span: float = 50.0
                       ) -> np.ndarray:
    """``low[j] = a_j low[j-1] + (1 - a_j) x[j]``, ``a_j = exp(-(t_j - t_{j-1}) / tau)`` (the
    first sample's ``a`` from the median interval), vectorised: within blocks of at most
    ``span`` time constants ``low_j = exp(-s_j) sum_k (1 - a_k) x_k exp(s_k)`` with
    ``s = t / tau`` from the block's start, the state carried from block to block."""
    a = np.exp(-np.diff(t) / tau)
    w = np.concatenate([[1.0 - math.exp(-float(np.median(np.diff(t))) / tau)], 1.0 - a])
    s = (t - t[0]) / tau
    out = np.empty_like(x)
    state = np.zeros(x.shape[1:])
    start = 0
    while start < t.size:
        end = max(int(np.searchsorted(s, s[start] + span, side="right")), start + 1)
        ss = s[start:end] - s[start]
        shape = (-1,) + (1,) * (x.ndim - 1)
        acc = np.cumsum((w[start:end] * np.exp(ss)).reshape(shape) * x[start:end], axis=0)
        carry = state * (math.exp(-(s[start] - s[start - 1])) if start else 0.0)
        out[start:end] = np.exp(-ss).reshape(shape) * (acc + carry)
        state = out[end - 1]
        start = end
    return out
