"""The barometric taxel array: an engine-free model of two TakkStrip 2 strips under rubber.

Stages, each usable and tested alone (paper II-A, III-B; docs/sources.md):

0. contact to surface pressure: the rubber as an elastic (Winkler) foundation turns the normal
   force and the object's boundary near the strip into a pressure profile along the strip
   (:func:`surface_pressure`): an edge concentrates its force, a face landing flat spreads it;
1. spatial response through the rubber: a separable kernel centred on each taxel's *hole*, which
   sits off the package centre, so the response is asymmetric about the package
   (:meth:`BarometerArray.pressure_points`, :meth:`BarometerArray.pressure_patches`);
2. linear in force up to the chip's ceiling, then quantisation and noise
   (:meth:`BarometerArray.digitize`); stages 1+2 together are :meth:`BarometerArray.read`;
3. the rubber's viscoelastic relaxation and the chips' drift, on a trace (:func:`relax`,
   :func:`drift`), switchable;
4. sampling at 45 Hz is not computed here: the procedure loop (:mod:`twin.procedure`) reads the
   state at each sample instant k / 45 s, which the world rounds to the nearest physics step
   (:meth:`twin.world.SimWorld.advance`), so this model sees one sample per 45 Hz tick;
5. calibration with the paper's weights (:func:`calibrate`);
6. the faulty base taxel: twelve raw channels kept, ``used_channels`` marks the paper's ten;
7. the paper's moving average of 20 samples (:func:`moving_average`, scipy).

Units: positions m, forces N, pressures Pa (absolute, as the chip reports), time s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.special import erf

from urdf.spec import DEFAULT_GRIPPER, TaxelLayout

_FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))
_SQRT2 = math.sqrt(2.0)
_SQRT_HALF_PI = math.sqrt(math.pi / 2.0)
#: Standard gravity, m/s^2 (for the calibration weights).
G_N_PER_KG = 9.80665
#: Paper III-B: weights aligned with the centre of each sensor.
CALIBRATION_MASSES_KG = (7.75e-3, 19.04e-3, 29.70e-3)


@dataclass(frozen=True)
class BarometerParams:
    """Everything that defines a barometric array's response. Defaults: a TakkStrip 2 pair."""

    layout: TaxelLayout = field(default_factory=lambda: DEFAULT_GRIPPER.taxels)
    # Spatial kernel. docs/sources.md: near-Gaussian, FWHM 4.4-5.8 mm (median 4.9) at a
    # 6 mm pitch. Assumption: the TakkStrip's rubber spreads in proportion to its 7.5 mm pitch,
    # 4.9 x 7.5 / 6 = 6.1 mm; isotropic (same across).
    fwhm_along_m: float = 6.1e-3
    fwhm_across_m: float = 6.1e-3
    # Far field dips slightly negative, -0.4 % to -4 % of peak at 7-10 mm (docs/sources.md): a wider
    # Gaussian subtracted; 2 % at 2.5 x the width puts the dip at about -1 % near 9 mm.
    dip_fraction: float = 0.02
    dip_width_ratio: float = 2.5
    strip_width_m: float = DEFAULT_GRIPPER.finger_width_m  # rubber across the strip
    # Sensitivity at the hole for a point load, Pa/N. Assumption: a point load of ~1 N
    # saturates a taxel (TakkTile-class sensors, paper ref. [2], saturate at a few N over the
    # whole rubber; our taxel sees a point load), and the calibration weights (<= 0.29 N,
    # paper III-B) stay well inside the linear range.
    gain_pa_per_n: float = 6700.0
    # relative sd between taxels of one unit; docs/sources.md: up to ~40 % between neighbours
    gain_spread: float = 0.15
    # Absolute pressure with no load, Pa: atmosphere (101.325 kPa) plus the cast rubber's
    # preload (assumption: 2 kPa; recordings in docs/sources.md saw clamping move baselines
    # over tens of kPa).
    baseline_pa: float = 103325.0
    baseline_spread_pa: float = 500.0  # between taxels; assumption
    # Chip range (datasheet: Bosch BMP280, 300-1100 hPa; the paper names Bosch barometers):
    # readings pin at the ceiling, as recorded barometers do (docs/sources.md).
    floor_pa: float = 30000.0
    ceiling_pa: float = 110000.0
    quantum_pa: float = 0.16  # datasheet: BMP280 resolution at ultra-high resolution setting
    # sd, Pa; docs/sources.md: 4.7-5.1 Pa in the better assemblies, not load-dependent
    noise_pa: float = 5.0
    # Viscoelastic relaxation (docs/sources.md): 2.4-2.6 % over an 8 s hold in the best assembly,
    # single-exponential time constants 1.7-3.7 s. We take 3 % with tau = 2.5 s.
    relaxation_fraction: float = 0.03
    relaxation_tau_s: float = 2.5
    drift_sd_pa_per_s: float = 50.0 / 60.0  # docs/sources.md: usually < 100 Pa/min
    # The rubber as an elastic (Winkler) foundation: surface pressure = k * local indentation.
    # k = E / h with E = 1.0 MPa (cast urethane/silicone of Shore ~30A, TakkTile-class rubber)
    # over h = 3 mm (assumption), N/m^3. It decides how an edge's force concentrates and how a
    # landing face spreads its force.
    foundation_modulus_n_m3: float = 1.0e6 / 3.0e-3
    profile_step_m: float = 0.25e-3  # grid on which surface pressure is resolved
    filter_window: int = 20  # paper III-C, Fig. 10: moving average of 20 samples
    faulty_channels: tuple[int, ...] = (0,)  # paper III-C: a faulty sensor at the base

    @property
    def n_taxels(self) -> int:
        return self.layout.n_taxels

    @property
    def used_channels(self) -> tuple[int, ...]:
        return self.layout.used_channels

    @property
    def sample_rate_hz(self) -> float:
        return self.layout.sample_rate_hz

    @property
    def saturation_force_n(self) -> float:
        """Point load at the hole that drives a nominal taxel to the ceiling, N."""
        return (self.ceiling_pa - self.baseline_pa) / self.gain_pa_per_n

    @classmethod
    def takkstrip2(cls) -> BarometerParams:
        return cls()

    @classmethod
    def strip(cls, n_taxels: int, pitch_m: float, **kw: object) -> BarometerParams:
        """Another single-row barometric array, e.g. ``strip(16, 6e-3)``: one strip of n,
        the middle n-2 used, centred on the same finger midpoint."""
        layout = replace(DEFAULT_GRIPPER.taxels, n_per_strip=n_taxels, n_strips=1,
                         pitch_m=pitch_m, hole_direction=(+1,),
                         used_channels=tuple(range(1, n_taxels - 1)))
        return cls(layout=layout, **kw)  # type: ignore[arg-type]


class BarometerArray:
    """One physical array: the nominal parameters plus this unit's per-taxel gains and
    baselines.

    ``centers_m`` and ``holes_m`` (shape (n,)) are the package centres and holes along the strip,
    in the strip frame (origin at the array midpoint, along from finger base to tip)."""

    def __init__(self, params: BarometerParams | None = None, gains: np.ndarray | None = None,
                 baselines_pa: np.ndarray | None = None, holes_m: np.ndarray | None = None
                 ) -> None:
        self.params = p = params or BarometerParams()
        n = p.n_taxels
        self.centers_m = p.layout.centers_along_strip()
        self.holes_m = p.layout.holes_along_strip() if holes_m is None else \
            np.asarray(holes_m, dtype=float)
        self.gains = np.ones(n) if gains is None else np.asarray(gains, dtype=float)
        base = np.full(n, p.baseline_pa) if baselines_pa is None else np.asarray(baselines_pa)
        self.baselines_pa = np.round(base / p.quantum_pa) * p.quantum_pa
        if self.gains.shape != (n,) or self.baselines_pa.shape != (n,) or \
                self.holes_m.shape != (n,):
            raise ValueError(f"gains, baselines and holes need shape ({n},)")
        self._s1 = p.fwhm_along_m * _FWHM_TO_SIGMA
        self._t1 = p.fwhm_across_m * _FWHM_TO_SIGMA
        self._r = p.dip_width_ratio
        self._a = p.dip_fraction
        self._gain_pa = p.gain_pa_per_n * self.gains
        self._inv2s2 = 0.5 / self._s1**2
        self._inv2t2 = 0.5 / self._t1**2
        self._neg_inv_r2 = -1.0 / self._r**2

    @classmethod
    def default(cls) -> BarometerArray:
        """A nominal TakkStrip 2 pair: equal gains and baselines."""
        return cls(BarometerParams.takkstrip2())

    @classmethod
    def manufactured(cls, params: BarometerParams | None = None,
                     rng: np.random.Generator | None = None) -> BarometerArray:
        """A unit with the taxel-to-taxel spread of gain and baseline drawn from ``rng``."""
        p = params or BarometerParams()
        rng = rng if rng is not None else np.random.default_rng(0)
        gains = np.clip(1.0 + p.gain_spread * rng.standard_normal(p.n_taxels), 0.3, 3.0)
        base = p.baseline_pa + p.baseline_spread_pa * rng.standard_normal(p.n_taxels)
        return cls(p, gains, base)

    def varied(self, rng: np.random.Generator, gain_spread: float = 0.0,
               offset_sd_pa: float = 0.0, hole_tolerance_m: float = 0.0,
               noise_pa: float | None = None) -> BarometerArray:
        """This unit perturbed (augmentation): relative gain spread, baseline offsets, hole
        position tolerance, another noise level. Draws in a fixed order from ``rng``."""
        n = self.holes_m.size
        g = self.gains * np.clip(1.0 + gain_spread * rng.standard_normal(n), 0.3, 3.0)
        b = self.baselines_pa + offset_sd_pa * rng.standard_normal(n)
        h = self.holes_m + hole_tolerance_m * rng.standard_normal(n)
        p = self.params if noise_pa is None else replace(self.params, noise_pa=noise_pa)
        return BarometerArray(p, g, b, h)

    # ----------------------------------------------------------------- stage 1: spatial
    def pressure_points(self, positions_m: np.ndarray, forces_n: np.ndarray) -> np.ndarray:
        """Pressure above baseline (n,) Pa for point loads at ``positions_m`` (K, 2) (along,
        across) with normal forces ``forces_n`` (K,). Linear, no saturation. Inputs are checked
        as in :meth:`read`."""
        pos, f = _check_point_loads(positions_m, forces_n)
        if f.size == 0:
            return np.zeros(self.holes_m.size)
        dx = pos[:, :1] - self.holes_m  # (K, n)
        q = dx * dx * self._inv2s2 + (pos[:, 1:2] ** 2) * self._inv2t2  # half the Mahalanobis^2
        k = (1 + self._a) * np.exp(-q) - self._a * np.exp(q * self._neg_inv_r2)
        return self._gain_pa * (f @ k)

    def pressure_patches(self, along_lo_m, along_hi_m, cop_m, across_lo_m, across_hi_m,
                         forces_n) -> np.ndarray:
        """Pressure above baseline (..., n) Pa for contact patches, vectorised over any leading
        shape: force spread linearly along [lo, hi] with its centre of pressure at ``cop_m``
        (a trapezoid, or a triangle when the centre lies outside the middle third), and
        uniformly across [across_lo, across_hi]. lo == hi is a line (or point) load."""
        lo, hi, cop = (np.asarray(x, dtype=float)[..., None] for x in
                       (along_lo_m, along_hi_m, cop_m))
        clo, chi, f = (np.asarray(x, dtype=float)[..., None] for x in
                       (across_lo_m, across_hi_m, forces_n))
        a, b, alpha, beta = _linear_density(lo, hi, cop)
        h = self.holes_m
        s1, t1, r, dip = self._s1, self._t1, self._r, self._a
        # separable kernel (1 + d) G1(x) G1(y) - d G2(x) G2(y), integrated over the patch
        k = (1 + dip) * _lin_gauss(a, b, alpha, beta, h, s1) * _box_gauss(clo, chi, t1) \
            - dip * _lin_gauss(a, b, alpha, beta, h, s1 * r) * _box_gauss(clo, chi, t1 * r)
        return self._gain_pa * f * k

    def pressure_profile(self, grid_m: np.ndarray, line_load_n_m: np.ndarray,
                         across_lo_m, across_hi_m) -> np.ndarray:
        """Pressure above baseline (T, n) Pa for line loads ``line_load_n_m`` (T, J) N/m along
        the strip at ``grid_m`` (J,), each spread uniformly across [across_lo, across_hi]
        (shape (T,) or scalars). One matrix product per kernel component."""
        grid = np.asarray(grid_m, dtype=float)
        q = np.atleast_2d(np.asarray(line_load_n_m, dtype=float))
        step = float(grid[1] - grid[0]) if grid.size > 1 else 1.0
        dx = grid[:, None] - self.holes_m  # (J, n)
        g1 = np.exp(-dx * dx * self._inv2s2)
        g2 = g1 ** (1.0 / self._r**2)
        clo = np.asarray(across_lo_m, dtype=float).reshape(-1, 1)
        chi = np.asarray(across_hi_m, dtype=float).reshape(-1, 1)
        a1 = _box_gauss(clo, chi, self._t1)
        a2 = _box_gauss(clo, chi, self._t1 * self._r)
        k = (1 + self._a) * (q @ g1) * a1 - self._a * (q @ g2) * a2
        return self._gain_pa * step * k

    # ----------------------------------------------------------------- stage 2: the chip
    def digitize(self, pressure_pa: np.ndarray, rng: np.random.Generator | None = None,
                 add_baseline: bool = True) -> np.ndarray:
        """Chip output (..., n) Pa from pressure above baseline: plus baseline, plus noise
        (only when ``rng`` is given), clipped to the chip's range, quantised."""
        p = self.params
        x = np.asarray(pressure_pa, dtype=float)
        if add_baseline:
            x = x + self.baselines_pa
        if rng is not None and p.noise_pa > 0:
            x = x + rng.normal(0.0, p.noise_pa, size=x.shape)
        x = np.clip(x, p.floor_pa, p.ceiling_pa)
        x *= 1.0 / p.quantum_pa
        np.rint(x, out=x)
        x *= p.quantum_pa
        return x

    def read(self, positions_m: np.ndarray, forces_n: np.ndarray,
             rng: np.random.Generator | None = None) -> np.ndarray:
        """Raw readings (n,) Pa for point loads: stages 1 and 2 (noise only with ``rng``).

        ``positions_m`` (K, 2): (along, across) of each load in the strip frame, m (one load
        may be given as (2,)); ``forces_n`` (K,): normal forces, N, finite and >= 0. Raises
        ValueError for NaN or infinite values, negative forces, a (2, K) positions array
        (transposed), or different K in the two arrays."""
        pos, f = _check_point_loads(positions_m, forces_n)
        return self.digitize(self.pressure_points(pos, f), rng)


def _check_point_loads(positions_m: np.ndarray, forces_n: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Validated point loads for :meth:`BarometerArray.read`: positions (K, 2), forces (K,)."""
    pos = np.asarray(positions_m, dtype=float)
    f = np.asarray(forces_n, dtype=float)
    if pos.ndim == 1 and pos.size == 2:
        pos = pos[None, :]  # one load, (along, across)
    if f.ndim == 0:
        f = f[None]
    if pos.ndim == 2 and pos.shape[1] != 2 and pos.shape[0] == 2:
        raise ValueError(f"positions_m must be (K, 2) rows of (along, across), got shape "
                         f"{pos.shape}: transposed? pass positions_m.T")
    if not (pos.ndim == 2 and pos.shape[1] == 2) and pos.size:
        raise ValueError(f"positions_m must be (K, 2) rows of (along, across), got shape "
                         f"{pos.shape}")
    if f.ndim != 1:
        raise ValueError(f"forces_n must be (K,), one force per load, got shape {f.shape}")
    pos = pos.reshape(-1, 2)
    if pos.shape[0] != f.size:
        raise ValueError(f"{pos.shape[0]} positions but {f.size} forces: positions_m (K, 2) "
                         "and forces_n (K,) need the same K")
    if not np.isfinite(pos).all():
        raise ValueError("positions_m must be finite (no NaN or inf)")
    if not np.isfinite(f).all():
        raise ValueError("forces_n must be finite (no NaN or inf)")
    if (f < 0).any():
        raise ValueError(f"forces_n must be >= 0 (a normal force pushes), got {f.min():g} N")
    return pos, f


# --------------------------------------------------------------------- stage 0: contact
def profile_grid(params: BarometerParams, strip_lo_m: float, strip_hi_m: float) -> np.ndarray:
    """Along-strip grid (J,) on which surface pressure is resolved, covering the strip."""
    n = int(round((strip_hi_m - strip_lo_m) / params.profile_step_m)) + 1
    return np.linspace(strip_lo_m, strip_hi_m, n)


def gap_profile(boundary_along_m: np.ndarray, boundary_normal_m: np.ndarray,
                grid_m: np.ndarray) -> np.ndarray:
    """Gap (T, J) between a convex polygon and the strip surface at each grid point, relative
    to the closest point (so the profile touches at 0), inf where the object does not reach.

    ``boundary_*`` (T, V): the polygon's vertices in order, in the strip frame (along, distance
    from the surface along its normal). The side facing the strip is a convex function of
    along: the maximum of the lines through its edges, which vectorises over samples."""
    a = np.asarray(boundary_along_m, dtype=float)
    n = np.asarray(boundary_normal_m, dtype=float)
    a1, n1 = np.roll(a, -1, axis=1), np.roll(n, -1, axis=1)
    da, dn = a1 - a, n1 - n
    orientation = np.sign((a * n1 - a1 * n).sum(axis=1, keepdims=True))  # shoelace
    facing = orientation * da > 1e-12  # edges on the strip side run towards +along if CCW
    slope = dn / np.where(facing, da, 1.0)
    lines = n[:, :, None] + slope[:, :, None] * (grid_m - a[:, :, None])
    g = np.where(facing[:, :, None], lines, -np.inf).max(axis=1)
    inside = (grid_m >= a.min(axis=1, keepdims=True)) & (grid_m <= a.max(axis=1, keepdims=True))
    g = np.where(inside, g, np.inf)
    lowest = g.min(axis=1, keepdims=True)  # inf on a sample whose object spans no grid point
    return np.where(np.isfinite(lowest), g - np.where(np.isfinite(lowest), lowest, 0.0), np.inf)


def circle_gap_profile(center_along_m: np.ndarray, radius_m: float,
                       grid_m: np.ndarray) -> np.ndarray:
    """:func:`gap_profile` for a circle of ``radius_m`` centred at ``center_along_m`` (T,)."""
    u = grid_m - np.asarray(center_along_m, dtype=float).reshape(-1, 1)
    inside = np.abs(u) < radius_m
    return np.where(inside, radius_m - np.sqrt(np.maximum(radius_m**2 - u * u, 0.0)), np.inf)


def surface_pressure(gap_m: np.ndarray, force_n: np.ndarray, width_m, step_m: float,
                     modulus_n_m3: float) -> np.ndarray:
    """Line load (T, J) N/m on an elastic foundation: q = k w (d - gap)+, with the approach d
    solved per sample so that sum(q) step = force (exact, by sorting the gaps)."""
    gap = np.asarray(gap_m, dtype=float)
    f = np.asarray(force_n, dtype=float).reshape(-1)
    w = np.broadcast_to(np.asarray(width_m, dtype=float), f.shape)
    # area of indentation needed: sum (d - gap_i)+ = F / (k w step) =: target
    target = f / np.maximum(modulus_n_m3 * w * step_m, 1e-300)
    g = np.sort(gap, axis=1)
    finite = np.isfinite(g)
    g_f = np.where(finite, g, 0.0)
    m = np.arange(1, g.shape[1] + 1)
    csum = np.cumsum(g_f, axis=1)
    # with the m smallest gaps under load, d = (target + S_m) / m; valid while d <= g_(m+1)
    d = (target[:, None] + csum) / m
    nxt = np.concatenate([g[:, 1:], np.full((g.shape[0], 1), np.inf)], axis=1)
    ok = (d <= nxt) & finite
    first = np.where(ok.any(axis=1), ok.argmax(axis=1), g.shape[1] - 1)
    depth = d[np.arange(g.shape[0]), first]
    q = modulus_n_m3 * w[:, None] * np.clip(depth[:, None] - gap, 0.0, None)
    q[~np.isfinite(q)] = 0.0
    q[f <= 0] = 0.0
    return q


def _linear_density(lo, hi, cop):
    """Support [a, b] and coefficients of a density alpha + beta x of unit mass whose centroid
    is ``cop``: a trapezoid on [lo, hi] when cop lies in its middle third, else a triangle that
    ends at the nearer end. Degenerate (lo == hi) gives a point at lo."""
    length = hi - lo
    cop = np.clip(cop, lo, hi)
    mid = 0.5 * (lo + hi)
    off = cop - mid
    safe = np.where(length > 1e-9, length, 1.0)
    trapezoid = np.abs(off) <= safe / 6
    # trapezoid: p = (1/L) (1 + 12 off (x - mid) / L^2)
    beta_t = 12.0 * off / safe**3
    alpha_t = 1.0 / safe - beta_t * mid
    # triangle with its tall end at the nearer end e, base 3|e - cop|
    up = off > 0
    e = np.where(up, hi, lo)
    base = np.maximum(3.0 * np.abs(e - cop), 1e-12)
    start = np.where(up, e - base, e + base)
    slope = 2.0 / base**2 * np.where(up, 1.0, -1.0)
    alpha_r, beta_r = -slope * start, slope
    a = np.where(trapezoid, lo, np.where(up, start, e))
    b = np.where(trapezoid, hi, np.where(up, e, start))
    alpha = np.where(trapezoid, alpha_t, alpha_r)
    beta = np.where(trapezoid, beta_t, beta_r)
    point = length <= 1e-9
    return np.where(point, lo, a), np.where(point, lo, b), np.where(point, np.nan, alpha), \
        np.where(point, 0.0, beta)


def _lin_gauss(a, b, alpha, beta, h, s):
    """Integral over [a, b] of (alpha + beta x) exp(-(x-h)^2 / 2 s^2); a point mass at a where
    alpha is NaN (gives exp(-(a-h)^2 / 2 s^2))."""
    point = np.isnan(alpha)
    alpha = np.where(point, 0.0, alpha)
    ua, ub = a - h, b - h
    c0 = alpha + beta * h
    gauss_int = s * _SQRT_HALF_PI * (erf(ub / (s * _SQRT2)) - erf(ua / (s * _SQRT2)))
    moment = -s * s * (np.exp(-0.5 * (ub / s) ** 2) - np.exp(-0.5 * (ua / s) ** 2))
    val = c0 * gauss_int + beta * moment
    return np.where(point, np.exp(-0.5 * (ua / s) ** 2), val)


def _box_gauss(lo, hi, s):
    """Mean of exp(-y^2 / 2 s^2) over [lo, hi] (the value at lo when lo == hi)."""
    width = hi - lo
    wide = width > 1e-9
    mean = s * _SQRT_HALF_PI * (erf(hi / (s * _SQRT2)) - erf(lo / (s * _SQRT2))) / \
        np.where(wide, width, 1.0)
    return np.where(wide, mean, np.exp(-0.5 * (lo / s) ** 2))


# --------------------------------------------------------------------- stage 3: memory
def relax(pressure_pa: np.ndarray, params: BarometerParams, rate_hz: float | None = None,
          axis: int = 0) -> np.ndarray:
    """Viscoelastic relaxation of the rubber on a trace: y = x - r * lowpass_tau(x).

    Under a held load the reading creeps down by the fraction r with time constant tau; after
    release it undershoots by r and recovers (docs/sources.md: -1 % to +3 %). A first-order discrete
    low-pass (exact for a zero-order hold, scipy.signal.lfilter), zero initial state."""
    r, tau = params.relaxation_fraction, params.relaxation_tau_s
    if r == 0:
        return np.asarray(pressure_pa, dtype=float)
    fs = rate_hz or params.sample_rate_hz
    k = math.exp(-1.0 / (fs * tau))
    from scipy import signal  # ~0.4 s to import (scipy 1.17): only where relaxation runs

    low = signal.lfilter([1.0 - k], [1.0, -k], pressure_pa, axis=axis)
    return pressure_pa - r * low


def drift(n_samples: int, params: BarometerParams, rng: np.random.Generator,
          rate_hz: float | None = None) -> np.ndarray:
    """Per-taxel linear baseline drift (n_samples, n) Pa, rates drawn from ``rng``."""
    fs = rate_hz or params.sample_rate_hz
    rates = rng.normal(0.0, params.drift_sd_pa_per_s, size=params.n_taxels)
    return np.arange(n_samples)[:, None] / fs * rates


# --------------------------------------------------------------------- stage 5: calibration
@dataclass(frozen=True)
class Calibration:
    """Per-taxel linear fit reading = slope * force + intercept (Pa/N, Pa), from the paper's
    three weights centred on each taxel."""

    slope_pa_per_n: np.ndarray
    intercept_pa: np.ndarray
    r_squared: np.ndarray
    masses_kg: tuple[float, ...] = CALIBRATION_MASSES_KG

    def apply(self, raw_pa: np.ndarray) -> np.ndarray:
        """Calibrated readings, N (the force a centred weight would have to apply)."""
        return (np.asarray(raw_pa) - self.intercept_pa) / self.slope_pa_per_n


def calibrate(array: BarometerArray, rng: np.random.Generator | None = None,
              repeats: int = 10, masses_kg: tuple[float, ...] = CALIBRATION_MASSES_KG,
              footprint_m: float = 0.0) -> Calibration:
    """The paper's calibration (III-B), virtually: each weight placed on each taxel's package
    centre, ``repeats`` readings averaged, a straight line fitted per taxel (with zero load as
    a fourth point, the rig's tare). ``footprint_m`` > 0 spreads the weight over a square pad."""
    n = array.centers_m.size
    forces = np.array([0.0, *masses_kg]) * G_N_PER_KG
    readings = np.zeros((forces.size, n))
    half = footprint_m / 2
    for j, f in enumerate(forces):
        for i in range(n):
            c = array.centers_m[i]
            p = array.pressure_patches(c - half, c + half, c, -half, half, f)
            raw = array.digitize(np.broadcast_to(p, (repeats, n)), rng)
            readings[j, i] = raw[:, i].mean()
    fit = np.polynomial.polynomial.polyfit(forces, readings, 1)  # (2, n): intercept, slope
    pred = fit[0] + np.outer(forces, fit[1])
    ss_res = ((readings - pred) ** 2).sum(axis=0)
    ss_tot = ((readings - readings.mean(axis=0)) ** 2).sum(axis=0)
    return Calibration(slope_pa_per_n=fit[1], intercept_pa=fit[0],
                       r_squared=1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0),
                       masses_kg=tuple(masses_kg))


# --------------------------------------------------------------------- stage 7: filter
def moving_average(trace: np.ndarray, window: int = 20, axis: int = 0) -> np.ndarray:
    """The paper's moving-average filter (window 20 samples, Fig. 10), centred, edges held."""
    from scipy.ndimage import uniform_filter1d

    return uniform_filter1d(np.asarray(trace, dtype=float), size=window, axis=axis,
                            mode="nearest")
