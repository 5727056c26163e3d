"""Characterising a taxel strip from a probe recording (``etroll sensor fit|show``).

Engine-free (no physics): a probe pressed at known positions along a strip, the strip's
readings, and a fit of the barometer model to them, written as a params TOML the twin loads
(:func:`twin.params.load_params`). The recording format, the model and the mapping onto the
twin are documented in ``docs/sensor_fit.md``; in short:

* the recording (:func:`read_recording`): ``t_s``, ``x_m``, ``force_n`` and/or ``depth_m``,
  ``p0_pa .. pN_pa`` (CSV, or HDF5 with the same names), any number of taxels, any pitch;
* the model of taxel ``i`` (:func:`kernel`, :func:`relax_trace`)::

      p_i(t) = b_i + d_i (t - t_mid) + relax(g_i K(x(t) - c_i) L(t)) + noise, quantised, clipped

  with ``L`` the force (``g`` in Pa/N) or, with depth only, ``d_ref (depth / d_ref)^gamma``
  (``g`` in Pa/m: the secant gain at the recording's deepest press ``d_ref``), ``K`` a kernel of
  unit peak with the twin's far-field dip, ``(1 + a) f(u; w) - a f(u; 2.5 w)``, ``f`` one of
  :data:`FAMILIES` of full width at half maximum ``w``, and the twin's first-order relaxation
  (fraction ``r``, time constant ``tau``);
* the fit (:func:`fit_recording`): baselines, noise, quantum and saturation from the data
  directly; then, per kernel family, bounded least squares (scipy.optimize.least_squares) over the
  centres, the width, the shape, the dip and the relaxation, with each taxel's baseline, drift and
  gain solved in closed form inside (variable projection), residuals weighted by each taxel's
  noise; the families compared by BIC; one more fit with the twin's own kernel (a Gaussian with
  its fixed 2 % dip) gives the width, centres, gains and baselines written to ``[sensor]`` (with
  the selected family's relaxation). Uncertainties: one sd from the Jacobian of all residuals with
  respect to all parameters at the optimum (lower bounds: they assume independent residuals).

Units: positions in the recording m, reported in mm; forces N; pressures Pa; time s.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from twin.sensor import BarometerParams

#: Kernel families: today's Gaussian, and two heavier-tailed (or, for gen_gaussian with
#: beta > 2, flatter) ones. Each has the twin's far-field dip (a wider copy subtracted).
FAMILIES = ("gaussian", "student_t", "gen_gaussian")
#: What each family's shape parameter is.
SHAPE_NAMES = {"gaussian": None, "student_t": "nu", "gen_gaussian": "beta"}
#: The columns a recording has (units in the names).
COLUMNS_DOC = "t_s, x_m, force_n and/or depth_m, p0_pa .. pN_pa"
#: Metadata a recording may carry (CSV ``# key = value`` lines before the header, HDF5 root
#: attributes): the package centres in the recording's x frame, mm (one value: taxel 0's, the
#: others at the fitted pitch), which locate the hole offset.
META_KEYS = ("packages_mm",)
#: A sample counts as unloaded when its load is at most this fraction of the recording's largest.
UNLOADED_FRACTION = 0.02
#: Samples loaded above this fraction of the largest load locate the taxels (initial estimates)
#: and draw the response-against-position figure.
STRONG_FRACTION = 0.3
#: A taxel whose largest response stays below this many of its noise sd is dead (not fitted).
DEAD_SNR = 10.0
#: The twin's default strip (the "default model" every comparison is against).
TWIN = BarometerParams()
#: tau is reported as identified when its relative sd is below this (as twinmode.calibrate).
TAU_IDENTIFIED_REL_SD = 0.3
_P_COLUMN = re.compile(r"p(\d+)_pa")
_LN2 = math.log(2.0)


# ====================================================================== the recording
@dataclass
class Recording:
    """A probe recording: ``p_pa`` (T, N) absolute Pa, one column per taxel in order along the
    strip; ``force_n`` and/or ``depth_m`` (T,) (None when absent); ``meta`` from the file."""

    name: str
    t_s: np.ndarray
    x_m: np.ndarray
    p_pa: np.ndarray
    force_n: np.ndarray | None = None
    depth_m: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def n_taxels(self) -> int:
        return self.p_pa.shape[1]

    @property
    def load_kind(self) -> str:
        """"force" when the recording has force (used even with depth), else "depth"."""
        return "force" if self.force_n is not None else "depth"

    @property
    def load(self) -> np.ndarray:
        return self.force_n if self.force_n is not None else self.depth_m

    @property
    def gain_unit(self) -> str:
        return "Pa/N" if self.load_kind == "force" else "Pa/m"


def _hint(name: str) -> str:
    low = name.lower()
    if re.fullmatch(r"(p|pressure|taxel|baro)?_?\d+(_(pa|kpa|hpa|mbar))?", low) and \
            not _P_COLUMN.fullmatch(low):
        return "; taxel columns are named p0_pa, p1_pa, ... (Pa)"
    for suffix, unit in (("_mm", "m"), ("_um", "m"), ("_kpa", "Pa"), ("_hpa", "Pa"),
                         ("_mbar", "Pa"), ("_g", "N"), ("_kg", "N"), ("_ms", "s"), ("_mn", "N")):
        if low.endswith(suffix):
            return f"; give SI units ({unit}): e.g. {low[:-len(suffix)]}_{unit.lower()}"
    return ""


def _columns(names: list[str], where: str) -> tuple[list[int], dict[str, int]]:
    """Column indices of the taxels (in order) and of the named columns; ValueError naming the
    problem otherwise."""
    seen: dict[str, int] = {}
    for i, raw in enumerate(names):
        n = raw.strip()
        if n in seen:
            raise ValueError(f"{where}: column {n!r} appears twice")
        seen[n] = i
    taxels: dict[int, int] = {}
    named: dict[str, int] = {}
    for n, i in seen.items():
        m = _P_COLUMN.fullmatch(n)
        if m:
            taxels[int(m.group(1))] = i
        elif n in ("t_s", "x_m", "force_n", "depth_m"):
            named[n] = i
        else:
            raise ValueError(f"{where}: unknown column {n!r}; expected {COLUMNS_DOC}"
                             + _hint(n))
    for n in ("t_s", "x_m"):
        if n not in named:
            raise ValueError(f"{where}: missing column {n}; expected {COLUMNS_DOC}")
    if "force_n" not in named and "depth_m" not in named:
        raise ValueError(f"{where}: missing column force_n or depth_m (the probe's load: "
                         "either or both)")
    if not taxels:
        raise ValueError(f"{where}: no taxel columns (p0_pa, p1_pa, ... in Pa)")
    missing = [k for k in range(max(taxels) + 1) if k not in taxels]
    if missing:
        raise ValueError(f"{where}: taxel columns must run p0_pa .. p{max(taxels)}_pa without "
                         f"gaps: p{missing[0]}_pa is missing")
    if len(taxels) < 2:
        raise ValueError(f"{where}: one taxel column (p0_pa): the fit needs at least two "
                         "taxels (the pitch, and neighbours to share the load)")
    return [taxels[k] for k in sorted(taxels)], named


def _parse_meta(text: str, where: str) -> dict:
    """A ``key = value`` (or ``key: value``) metadata line's known keys."""
    out = {}
    m = re.fullmatch(r"\s*([A-Za-z_]\w*)\s*[=:]\s*(.*?)\s*", text)
    if not m or m.group(1) not in META_KEYS:
        return out
    key, value = m.group(1), m.group(2).strip("[]() ")
    try:
        nums = [float(v) for v in re.split(r"[,\s]+", value) if v]
    except ValueError:
        raise ValueError(f"{where}: metadata {key} must be numbers, got {value!r}") from None
    if not nums or not all(math.isfinite(v) for v in nums):
        raise ValueError(f"{where}: metadata {key} must be finite numbers, got {value!r}")
    out[key] = nums
    return out


def _read_csv(path: Path) -> tuple[list[str], np.ndarray, list[int], dict]:
    import csv

    meta: dict = {}
    header: list[str] | None = None
    rows: list[list[str]] = []
    lines: list[int] = []
    try:
        with open(path, newline="") as fh:
            for lineno, line in enumerate(fh, start=1):
                s = line.strip()
                if not s:
                    continue
                if s.startswith("#"):
                    if header is None:
                        meta.update(_parse_meta(s[1:], f"{path} line {lineno}"))
                    continue
                cells = next(csv.reader([s]))
                if header is None:
                    header = cells
                    continue
                rows.append(cells)
                lines.append(lineno)
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text CSV file") from None
    if header is None:
        raise ValueError(f"{path}: empty recording (no header line)")
    width = len(header)
    for cells, lineno in zip(rows, lines, strict=True):
        if len(cells) != width:
            raise ValueError(f"{path} line {lineno}: {len(cells)} values, the header has "
                             f"{width} columns")
    try:
        data = np.array(rows, dtype=float).reshape(len(rows), width)
    except ValueError:
        for cells, lineno in zip(rows, lines, strict=True):
            for name, cell in zip(header, cells, strict=True):
                try:
                    float(cell)
                except ValueError:
                    raise ValueError(f"{path} line {lineno}: {name.strip()} = {cell!r} is not "
                                     "a number") from None
        raise
    return [h.strip() for h in header], data, lines, meta


def _read_hdf5(path: Path) -> tuple[list[str], np.ndarray, list[int], dict]:
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path}: not a readable HDF5 file ({e})") from None
    with f:
        names = [k for k in f.keys() if isinstance(f[k], h5py.Dataset)]
        if not names:
            raise ValueError(f"{path}: no datasets at the root (expected {COLUMNS_DOC})")
        cols = []
        for n in names:
            v = np.asarray(f[n][()])
            if v.ndim != 1 or not np.issubdtype(v.dtype, np.number):
                raise ValueError(f"{path}: dataset {n} must be a 1-D numeric column, got "
                                 f"shape {v.shape} {v.dtype}")
            cols.append(v.astype(float))
        lengths = {c.size for c in cols}
        if len(lengths) != 1:
            raise ValueError(f"{path}: columns of different lengths {sorted(lengths)}")
        meta = {}
        for key in META_KEYS:
            if key in f.attrs:
                meta.update(_parse_meta(f"{key} = {' '.join(map(str, np.ravel(f.attrs[key])))}",
                                        str(path)))
    data = np.column_stack(cols)
    return names, data, list(range(1, data.shape[0] + 1)), meta


def read_recording(path: str | os.PathLike[str]) -> Recording:
    """A probe recording (CSV or HDF5, ``docs/sensor_fit.md``), validated; ValueError with one
    line naming the file and the problem (missing or unknown columns, non-numbers, NaN,
    non-increasing time, one taxel, a probe that never touches or never moves)."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{path}: no such file")
    if not p.is_file():
        raise ValueError(f"{path}: not a regular file")
    with open(p, "rb") as fh:
        magic = fh.read(8)
    is_h5 = magic.startswith(b"\x89HDF") or p.suffix.lower() in (".h5", ".hdf5")
    names, data, lines, meta = _read_hdf5(p) if is_h5 else _read_csv(p)
    where = "row" if is_h5 else "line"
    taxel_cols, named = _columns(names, str(path))
    if data.shape[0] < 20:
        raise ValueError(f"{path}: {data.shape[0]} samples; a recording needs at least 20")
    bad = ~np.isfinite(data)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise ValueError(f"{path} {where} {lines[r]}: {names[c]} is {data[r, c]} (every value "
                         "must be a finite number)")
    t = data[:, named["t_s"]]
    dt = np.diff(t)
    if (dt <= 0).any():
        k = int(np.flatnonzero(dt <= 0)[0]) + 1
        raise ValueError(f"{path} {where} {lines[k]}: t_s = {t[k]:g} s after {t[k - 1]:g} s; "
                         "time must increase from sample to sample")
    x = data[:, named["x_m"]]
    force = data[:, named["force_n"]] if "force_n" in named else None
    depth = data[:, named["depth_m"]] if "depth_m" in named else None
    if np.ptp(x) <= 0:
        raise ValueError(f"{path}: x_m never changes: the probe must visit several positions "
                         "along the strip")
    if np.ptp(x) > 2.0:
        raise ValueError(f"{path}: x_m spans {np.ptp(x):g} m; positions are in metres "
                         "(x_mm / 1000)")
    load, lname = (force, "force_n") if force is not None else (depth, "depth_m")
    if not (load > 0).any():
        raise ValueError(f"{path}: the probe never touches the strip ({lname} is never > 0)")
    if force is not None and force.min() < -0.2 * force.max():
        raise ValueError(f"{path}: force_n goes down to {force.min():g} N against a largest "
                         f"{force.max():g} N: a press is positive (into the strip)")
    return Recording(name=str(path), t_s=t, x_m=x, p_pa=data[:, taxel_cols], force_n=force,
                     depth_m=depth, meta=meta)


def write_recording(path: str | os.PathLike[str], t_s, x_m, p_pa, force_n=None, depth_m=None,
                    meta: dict | None = None, comment: str | None = None,
                    force: bool = True) -> Path:
    """Write a recording as CSV (the format :func:`read_recording` reads), atomically:
    ``meta`` as ``# key = value`` lines (e.g. ``packages_mm``), ``comment`` as ``#`` lines."""
    from common.files import write_text_atomically

    p = np.atleast_2d(np.asarray(p_pa, dtype=float))
    cols = [("t_s", np.asarray(t_s, float), "{:.4f}"), ("x_m", np.asarray(x_m, float), "{:.7f}")]
    if force_n is not None:
        cols.append(("force_n", np.asarray(force_n, float), "{:.5f}"))
    if depth_m is not None:
        cols.append(("depth_m", np.asarray(depth_m, float), "{:.8f}"))
    cols += [(f"p{i}_pa", p[:, i], "{:.2f}") for i in range(p.shape[1])]
    out = []
    for line in (comment or "").splitlines():
        out.append(f"# {line}".rstrip())
    for k, v in (meta or {}).items():
        vals = np.ravel(v)
        out.append(f"# {k} = " + ", ".join(f"{float(x):.4f}" for x in vals))
    out.append(",".join(c[0] for c in cols))
    fmts = [c[2] for c in cols]
    arr = np.column_stack([c[1] for c in cols])
    for row in arr:
        out.append(",".join(f.format(v) for f, v in zip(fmts, row, strict=True)))
    return write_text_atomically(path, "\n".join(out) + "\n", force=force)


# ====================================================================== the model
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


def kernel(u, fwhm, family: str = "gaussian", shape: float | None = None,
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


def effective_fwhm(fwhm, family: str = "gaussian", shape: float | None = None,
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


# ====================================================================== preparation
@dataclass
class _Prepared:
    """What the fit works on: the live taxels' readings, masks, first estimates."""

    rec: Recording
    t: np.ndarray
    tc: np.ndarray  # t - t_mid, s
    x_mm: np.ndarray
    load: np.ndarray  # force N or depth m (clipped at 0 for depth)
    lmax: float
    lref: float  # a typical press: the 75th percentile of the loaded samples' loads
    unloaded: np.ndarray  # (T,) bool
    live: list[int]
    dead: dict[int, str]  # taxel -> why it is not fitted
    y: np.ndarray  # (T, N) live readings minus their first baseline
    base0: np.ndarray  # (N,) first baselines (median at rest), Pa
    sigma: np.ndarray  # (N,) noise sd, Pa
    valid: np.ndarray  # (T, N) bool: not pinned at the chip's range
    pinned: np.ndarray  # (T, N) bool
    ceiling_pa: np.ndarray  # (N,) pinned value, nan when never pinned
    quantum_pa: float  # nan when the readings are not quantised
    c0: np.ndarray  # (N,) mm
    g0: np.ndarray  # (N,)
    w0: float  # mm
    uniform_dt: float | None
    d_ref: float  # m (depth) or 1 (force)
    all_noise: np.ndarray  # (n_taxels,) noise of every taxel, Pa
    all_base: np.ndarray  # (n_taxels,) median at rest of every taxel, Pa


def _noise_sd(v: np.ndarray, triples: np.ndarray) -> float:
    """A reading's noise sd from its second differences over unloaded samples (robust: 1.4826
    MAD / sqrt(6)); second differences leave out slow drift and the relaxation's recovery."""
    d = (v[2:] - 2.0 * v[1:-1] + v[:-2])[triples]
    if d.size < 5:
        return math.nan
    sd = 1.4826 * float(np.median(np.abs(d - np.median(d)))) / math.sqrt(6.0)
    if sd == 0:
        sd = float(np.std(d)) / math.sqrt(6.0)
    return sd


def _residual_noise(residual_pa: np.ndarray, unloaded: np.ndarray) -> float:
    """The noise sd of a fitted taxel: robust sd of its residuals over the unloaded samples."""
    r = residual_pa[unloaded & np.isfinite(residual_pa)]
    if r.size < 5:
        return math.nan
    return 1.4826 * float(np.median(np.abs(r - np.median(r))))


def _quantum(p: np.ndarray) -> float:
    """The readings' step, Pa (the smallest gap between distinct values, when every value is a
    whole multiple of it), nan when the readings are not quantised."""
    steps = []
    for c in range(p.shape[1]):
        u = np.unique(p[:, c])
        if u.size > 1:
            steps.append(float(np.min(np.diff(u))))
    if not steps:
        return math.nan
    q = min(steps)
    if q <= 0:
        return math.nan
    frac = (p - p[0]) / q
    ok = np.mean(np.abs(frac - np.round(frac)) < 0.02)
    return round(q, 6) if ok > 0.99 and q > 1e-4 else math.nan


def _bin_by_position(x_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bins of probe positions: the positions a rig steps to, or fine bins for a sliding
    probe. Returns (bin index per sample, bin centres mm)."""
    r = np.round(x_mm, 3)
    u, inv = np.unique(r, return_inverse=True)
    if u.size <= max(0.5 * x_mm.size, 3):
        return inv, u
    width = max(np.ptp(x_mm) / 200.0, 0.05)
    idx = np.floor((x_mm - x_mm.min()) / width).astype(int)
    u2, inv2 = np.unique(idx, return_inverse=True)
    centres = np.array([x_mm[inv2 == k].mean() for k in range(u2.size)])
    return inv2, centres


def _half_max(xb: np.ndarray, yb: np.ndarray) -> tuple[float, float, bool]:
    """(centre, fwhm, inside) of a binned response: the midpoint of the half-maximum
    crossings around its peak; ``inside`` False when the peak sits on the scanned range's end."""
    k = int(np.argmax(yb))
    half = 0.5 * yb[k]
    left = k
    while left > 0 and yb[left - 1] > half:
        left -= 1
    right = k
    while right < yb.size - 1 and yb[right + 1] > half:
        right += 1
    inside = 0 < left and right < yb.size - 1
    if left > 0:
        x1, x2, y1, y2 = xb[left - 1], xb[left], yb[left - 1], yb[left]
        xl = x1 + (half - y1) * (x2 - x1) / (y2 - y1) if y2 != y1 else x1
    else:
        xl = xb[0]
    if right < yb.size - 1:
        x1, x2, y1, y2 = xb[right], xb[right + 1], yb[right], yb[right + 1]
        xr = x1 + (half - y1) * (x2 - x1) / (y2 - y1) if y2 != y1 else x2
    else:
        xr = xb[-1]
    return 0.5 * (xl + xr), max(xr - xl, 1e-3), inside


def _prepare(rec: Recording) -> _Prepared:
    load = rec.load.astype(float)
    if rec.load_kind == "depth":
        load = np.clip(load, 0.0, None)
    lmax = float(load.max())
    unloaded = load <= UNLOADED_FRACTION * lmax
    if unloaded.sum() < 10:
        raise ValueError(f"{rec.name}: fewer than 10 unloaded samples: the recording needs the "
                         "probe off the strip between presses (baselines and noise are taken "
                         "there)")
    p = rec.p_pa
    t = rec.t_s
    dt = np.diff(t)
    uniform = float(np.median(dt)) if np.ptp(dt) <= 0.01 * np.median(dt) else None
    triples = unloaded[2:] & unloaded[1:-1] & unloaded[:-2]
    base_all = np.median(p[unloaded], axis=0)
    noise_all = np.array([_noise_sd(p[:, c], triples) for c in range(p.shape[1])])
    q = _quantum(p)
    floor_sd = (q / math.sqrt(12.0)) if math.isfinite(q) else 1e-3
    noise_fit = np.where(np.isfinite(noise_all) & (noise_all > 0), noise_all, floor_sd)
    noise_fit = np.maximum(noise_fit, floor_sd)
    # pinned at the chip's ceiling: the same largest value, at least 3 times, far above rest
    tol = (q / 2.0) if math.isfinite(q) else 1e-6
    pinned = np.zeros(p.shape, bool)
    ceiling = np.full(p.shape[1], np.nan)
    for c in range(p.shape[1]):
        top = p[:, c].max()
        at = p[:, c] >= top - tol
        if at.sum() >= 3 and top - base_all[c] > 20 * noise_fit[c] and not at[unloaded].any():
            pinned[:, c] = at
            ceiling[c] = top
    # first estimates: the response per unit load on strong samples, binned by position
    x_mm = rec.x_m * 1e3
    lref = float(np.percentile(load[~unloaded], 75)) if (~unloaded).any() else lmax
    strong = load >= STRONG_FRACTION * lref
    inv, centres = _bin_by_position(x_mm[strong])
    dead: dict[int, str] = {}
    est = {}
    for c in range(p.shape[1]):
        if noise_all[c] == 0 and np.ptp(p[:, c]) == 0:
            dead[c] = "constant reading (dead)"
            continue
        ok = strong & ~pinned[:, c]
        ratio = (p[:, c] - base_all[c]) / np.where(load > 0, load, 1.0)
        sums = np.bincount(inv, weights=np.where(ok[strong], ratio[strong], 0.0),
                           minlength=centres.size)
        n_ok = np.bincount(inv, weights=ok[strong].astype(float), minlength=centres.size)
        keep = n_ok > 0
        if keep.sum() < 3:
            dead[c] = "too few unsaturated loaded samples"
            continue
        xb, yb = centres[keep], sums[keep] / n_ok[keep]
        peak_response = float(yb.max()) * lref
        if peak_response < DEAD_SNR * noise_fit[c]:
            dead[c] = (f"no response above noise (largest {peak_response:.3g} Pa against "
                       f"noise sd {noise_fit[c]:.3g} Pa): dead, or never under the probe")
            continue
        c0, w0, inside = _half_max(xb, yb)
        if not inside:
            dead[c] = ("its response peaks at the end of the scanned range (centre not "
                       "covered by the probe)")
            continue
        est[c] = (c0, float(yb.max()), w0)
    live = sorted(est)
    if len(live) < 2:
        why = "; ".join(f"p{c}_pa: {dead[c]}" for c in sorted(dead))
        raise ValueError(f"{rec.name}: {len(live)} taxel(s) respond to the probe; the fit needs "
                         f"at least two ({why})")
    c0 = np.array([est[c][0] for c in live])
    order = np.argsort(c0)
    if not (np.all(np.diff(order) == 1) or np.all(np.diff(order) == -1)):
        raise ValueError(f"{rec.name}: the taxels' responses are not in column order along the "
                         f"strip (centres at {np.round(c0, 2).tolist()} mm); the columns "
                         "p0_pa .. pN_pa must follow the strip")
    tmid = 0.5 * (t[0] + t[-1])
    cols = list(live)
    d_ref = lmax if rec.load_kind == "depth" else 1.0
    return _Prepared(rec=rec, t=t, tc=t - tmid, x_mm=x_mm, load=load, lmax=lmax, lref=lref,
                     unloaded=unloaded, live=live, dead=dead,
                     y=p[:, cols] - base_all[cols], base0=base_all[cols],
                     sigma=noise_fit[cols], valid=~pinned[:, cols], pinned=pinned[:, cols],
                     ceiling_pa=ceiling[cols], quantum_pa=q, c0=c0,
                     g0=np.array([est[c][1] for c in live]),
                     w0=float(np.median([est[c][2] for c in live])), uniform_dt=uniform,
                     d_ref=d_ref, all_noise=noise_all, all_base=base_all)


# ====================================================================== the fit
#: The shared nonlinear parameters' (lower, upper, scale); tau and nu are fitted as logarithms,
#: the shape's bounds are per family (_SHAPE_BOUNDS).
_SHARED = {
    "fwhm_mm": (0.2, 60.0, 0.1),
    "dip": (0.0, 0.5, 0.01),
    "relax_fraction": (0.0, 0.5, 0.01),
    "log_tau": (math.log(0.05), math.log(120.0), 0.1),
    "gamma": (0.3, 4.0, 0.05),
}
#: Student-t: 1/nu, from 0 (the Gaussian) to 2 (nu = 0.5); generalised Gaussian: beta.
_SHAPE_BOUNDS = {"student_t": (0.0, 2.0, 0.02), "gen_gaussian": (0.5, 8.0, 0.05)}


class _Model:
    """The least-squares problem for one kernel family: nonlinear parameters ``theta``
    (the live taxels' centres, mm, then the shared ones), the linear ones per taxel
    (baseline, drift, gain) solved inside."""

    def __init__(self, prep: _Prepared, family: str, fixed: dict[str, float]):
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
            b = _SHAPE_BOUNDS[self.family] if name == "shape" else _SHARED[name]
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


def _try_starts(model: _Model, theta: np.ndarray, name: str, values) -> np.ndarray:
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

    def kernel(self, u_mm) -> np.ndarray:
        return kernel(u_mm, self.fwhm_mm, self.family, self.shape, self.dip)


def _fit_family(prep: _Prepared, family: str, prev: dict | None = None,
                fixed: dict[str, float] | None = None
                ) -> tuple[FamilyFit, dict, _Model]:
    model = _Model(prep, family, fixed or {})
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
    shape = _Model.shape_value(family, par)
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


# ====================================================================== the result
@dataclass
class SensorFit:
    """A strip characterised from a probe recording (:func:`fit_recording`).

    ``families``: every kernel family's fit; ``best``: the one BIC selects; ``twin``: the twin's
    own kernel (Gaussian with its fixed dip) fitted, whose values :meth:`twin_params` maps onto
    the twin's strip. Per-taxel arrays of ``best`` and ``twin`` cover the live taxels
    (``live``); ``dead`` says why the others were not fitted."""

    recording: str
    n_taxels: int
    load_kind: str
    gain_unit: str
    live: list[int]
    dead: dict[int, str]
    noise_pa: np.ndarray  # every taxel
    rest_pa: np.ndarray  # every taxel: median reading at rest
    quantum_pa: float
    ceiling_pa: np.ndarray  # live taxels, nan: never pinned
    n_pinned: np.ndarray  # live taxels: samples pinned at the ceiling (left out)
    families: dict[str, FamilyFit]
    best: str
    twin: FamilyFit
    pitch_mm: float
    pitch_mm_sd: float
    orientation: int  # +1: centres grow from p0 to pN along x, -1: they fall
    packages_mm: np.ndarray | None  # live taxels, recording frame; None: not given
    hole_offsets_mm: np.ndarray  # live taxels (twin fit): from the packages, or from the grid
    hole_offsets_mm_sd: np.ndarray
    twin_hole_offsets_mm: np.ndarray  # the same from the twin-kernel fit (for [sensor])
    hole_reference: str  # "packages" or "grid"
    n_samples: int
    duration_s: float
    d_ref_m: float
    holds: list[tuple[float, float]]  # (start, end) s of the holds found
    notes: list[str] = field(default_factory=list)
    _prep: _Prepared | None = field(default=None, repr=False)
    _models: dict = field(default_factory=dict, repr=False)

    @property
    def best_fit(self) -> FamilyFit:
        return self.families[self.best]

    @property
    def tau_identified(self) -> bool:
        """Whether the relaxation time constant is identified (the selected family's, the
        value written to [sensor])."""
        return _tau_identified(self.best_fit)

    # .................................................................. onto the twin
    def twin_params(self, base_array=None) -> dict:
        """The [sensor] values for the twin (``twinmode.calibrate``'s keys): the twin-kernel fit
        mapped onto the twin's strip of ``base_array`` (default the twin's unit)."""
        from twin.taxels import unit

        base = base_array if base_array is not None else unit()[0]
        bp = base.params
        n_twin = bp.n_taxels
        f = self.twin
        notes = []
        nominal = bp.gain_pa_per_n
        # hole offset: one for the strip (the twin holds one)
        if self.hole_reference == "packages":
            cov = f.cov_centres
            hole = float(np.mean(self.twin_hole_offsets_mm))
            hole_sd = float(math.sqrt(max(np.sum(cov), 0.0))) / len(self.live)
            lo, hi = -3.75, 3.75
            if not lo <= hole <= hi:
                notes.append(f"hole offset {hole:.2f} mm outside the twin's [{lo}, {hi}] mm: "
                             "clipped (check packages_mm)")
                hole = min(max(hole, lo), hi)
        else:
            hole, hole_sd = bp.layout.hole_offset_m * 1e3, math.nan
            notes.append("hole offset: no package positions given (packages_mm), so only the "
                         "holes' scatter about a regular grid is measured; the twin's "
                         f"{hole:.2f} mm is kept")
        fwhm = min(max(f.fwhm_mm, 0.5), 30.0)
        best = self.best_fit  # the rubber's relaxation: from the family the data select
        frac, frac_sd = min(max(best.relax_fraction, 0.0), 0.5), best.relax_fraction_sd
        if self.tau_identified:
            tau, tau_sd = best.relax_tau_s, best.relax_tau_s_sd
        else:
            tau, tau_sd = bp.relaxation_tau_s, math.nan
            notes.append("relaxation time constant not identified by the holds: the twin's "
                         f"{tau:g} s is kept")
        live = self.live
        gains, gains_sd = np.ones(n_twin), np.full(n_twin, np.nan)
        loaded = np.zeros(n_twin, bool)
        g, gsd = f.gains, f.gains_sd
        per_taxel = self.n_taxels == n_twin
        if self.load_kind == "force":
            if per_taxel:
                for k, c in enumerate(live):
                    gains[c] = g[k] / (nominal * base.gains[c])
                    gains_sd[c] = gsd[k] / (nominal * base.gains[c])
                    loaded[c] = True
            else:
                med = float(np.median(g))
                gains[:] = med / nominal
                gains_sd[:] = 1.2533 * float(np.std(g)) / math.sqrt(len(g)) / nominal \
                    if len(g) > 1 else math.nan
                loaded[:] = True
                notes.append(f"{self.n_taxels} taxels against the twin's {n_twin}: the twin's "
                             f"unit scaled to the strip's median gain ({med:.0f} Pa/N against "
                             f"its nominal {nominal:.0f}; the unit keeps its own taxel-to-taxel "
                             "spread) and every baseline the strip's median")
        else:
            if per_taxel:
                med = float(np.median(g))
                for k, c in enumerate(live):
                    gains[c] = g[k] / med / base.gains[c]
                    gains_sd[c] = gsd[k] / med / base.gains[c]
                    loaded[c] = True
            notes.append("depth only: gains are Pa/m, so the twin keeps its nominal "
                         f"{nominal:.0f} Pa/N" + (" with the strip's relative spread"
                                                   if per_taxel else ""))
        # baselines
        bases = np.array(base.baselines_pa, dtype=float)
        bases_sd = np.full(n_twin, np.nan)
        if per_taxel:
            for k, c in enumerate(live):
                bases[c], bases_sd[c] = f.baselines_pa[k], f.baselines_pa_sd[k]
            for c in self.dead:
                bases[c] = self.rest_pa[c]
        else:
            bases[:] = float(np.median(f.baselines_pa))
            bases_sd[:] = 1.2533 * float(np.std(f.baselines_pa)) / math.sqrt(len(live))
        lo_b, hi_b = bp.floor_pa + 1.0, bp.ceiling_pa - 1.0
        if ((bases < lo_b) | (bases > hi_b)).any():
            head = np.nanmedian(self.ceiling_pa - f.baselines_pa) if \
                np.isfinite(self.ceiling_pa).any() else math.nan
            if math.isfinite(head):
                shifted = np.full(n_twin, bp.ceiling_pa - head)
                why = f"the strip's {head:.0f} Pa headroom below the twin's ceiling"
            else:
                shifted = bp.baseline_pa + (bases - np.median(bases))
                why = "the twin's nominal baseline plus the strip's spread"
            notes.append(f"baselines {np.min(f.baselines_pa):.0f}-{np.max(f.baselines_pa):.0f} "
                         "Pa outside the "
                         f"twin's chip range ({bp.floor_pa:.0f}-{bp.ceiling_pa:.0f} Pa): "
                         f"written as {why}")
            bases = np.clip(shifted, lo_b, hi_b)
        gains = np.clip(gains, 0.05, 20.0)
        return {"hole_offset_mm": hole, "hole_offset_mm_sd": hole_sd, "fwhm_along_mm": fwhm,
                "fwhm_along_mm_sd": f.fwhm_mm_sd, "relaxation_fraction": frac,
                "relaxation_fraction_sd": frac_sd, "relaxation_tau_s": tau,
                "relaxation_tau_s_sd": tau_sd, "gains": gains, "gains_sd": gains_sd,
                "baselines_pa": bases, "baselines_pa_sd": bases_sd, "loaded": loaded,
                "notes": notes}

    # .................................................................. reporting
    def model_trace(self, family: str | None = None, relaxation: bool = True
                    ) -> np.ndarray:
        """The fitted model's readings (T, live) Pa, absolute, without noise (for figures)."""
        name = family or self.best
        f = self.twin if name == "twin" else self.families[name]
        model = self._models[name]
        u = model.basis(f.theta, relaxation=relaxation)
        b = f.beta
        return self._prep.base0 + b[:, 0] + b[:, 1] * self._prep.tc[:, None] + b[:, 2] * u

    def to_dict(self) -> dict:
        def fam(f: FamilyFit) -> dict:
            return {"fwhm_mm": f.fwhm_mm, "fwhm_mm_sd": f.fwhm_mm_sd,
                    "effective_fwhm_mm": f.effective_fwhm_mm,
                    "shape_name": SHAPE_NAMES.get(f.family), "shape": f.shape,
                    "shape_sd": f.shape_sd, "dip_fraction": f.dip, "dip_fraction_sd": f.dip_sd,
                    "relaxation_fraction": f.relax_fraction,
                    "relaxation_fraction_sd": f.relax_fraction_sd,
                    "relaxation_tau_s": f.relax_tau_s, "relaxation_tau_s_sd": f.relax_tau_s_sd,
                    "bic": f.bic, "aic": f.aic, "ssr_weighted": f.ssr,
                    "n_params": f.n_params, "r2_median": float(np.median(f.r2)),
                    "optimizer": f.optimizer}

        b = self.best_fit
        taxels = []
        for k, c in enumerate(self.live):
            taxels.append({
                "taxel": c, "centre_mm": b.centres_mm[k], "centre_mm_sd": b.centres_mm_sd[k],
                "hole_offset_mm": self.hole_offsets_mm[k],
                "hole_offset_mm_sd": self.hole_offsets_mm_sd[k],
                "gain": b.gains[k], "gain_sd": b.gains_sd[k],
                "baseline_pa": b.baselines_pa[k], "baseline_pa_sd": b.baselines_pa_sd[k],
                "noise_pa": self.noise_pa[c], "drift_pa_per_min": b.drift_pa_per_s[k] * 60,
                "r2": b.r2[k], "residual_rms_pa": b.rms_pa[k],
                "ceiling_pa": self.ceiling_pa[k],
                "saturation_load": self.saturation_load()[k],
                "samples_saturated": int(self.n_pinned[k])})
        tw = self.twin_params()
        return {
            "recording": self.recording, "n_taxels": self.n_taxels, "load": self.load_kind,
            "gain_unit": self.gain_unit, "samples": self.n_samples,
            "duration_s": self.duration_s, "live_taxels": self.live,
            "dead_taxels": {str(k): v for k, v in self.dead.items()},
            "kernel_selected": self.best,
            "kernel_delta_bic": {k: f.bic - self.best_fit.bic for k, f in self.families.items()},
            "kernels": {k: fam(f) for k, f in self.families.items()},
            "twin_kernel_fit": fam(self.twin),
            "pitch_mm": self.pitch_mm, "pitch_mm_sd": self.pitch_mm_sd,
            "orientation": self.orientation, "hole_reference": self.hole_reference,
            "hole_offset_mm_mean": float(np.mean(self.hole_offsets_mm)),
            "noise_pa_median": float(np.nanmedian(self.noise_pa[self.live])),
            "quantum_pa": self.quantum_pa,
            "ceiling_pa": float(np.nanmax(self.ceiling_pa)) if
            np.isfinite(self.ceiling_pa).any() else math.nan,
            "relaxation_tau_identified": self.tau_identified,
            "depth_exponent": self.twin.gamma if self.load_kind == "depth" else None,
            "depth_exponent_sd": self.twin.gamma_sd if self.load_kind == "depth" else None,
            "depth_ref_m": self.d_ref_m if self.load_kind == "depth" else None,
            "holds": len(self.holds), "taxels": taxels,
            "twin": {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                     for k, v in tw.items()},
            "notes": self.notes + tw["notes"]}

    def saturation_load(self) -> np.ndarray:
        """Per live taxel, the load (N, or m of depth) that drives it to its ceiling at its
        centre (nan: never pinned)."""
        f = self.best_fit
        head = self.ceiling_pa - f.baselines_pa
        if self.load_kind == "force":
            return head / f.gains
        base = head / f.gains / self.d_ref_m  # (d/d_ref)^gamma
        return self.d_ref_m * np.abs(base) ** (1.0 / f.gamma)

    def table(self) -> str:
        b = self.best_fit
        u = self.gain_unit
        lines = [f"{self.recording}: {self.n_taxels} taxels, {self.n_samples} samples over "
                 f"{self.duration_s:.1f} s, load from {self.load_kind}"
                 + (f" (secant gain at {self.d_ref_m * 1e3:.3g} mm, exponent "
                    f"{self.twin.gamma:.3f} +- {self.twin.gamma_sd:.3f})"
                    if self.load_kind == "depth" else ""), "",
                 "kernel family    fwhm mm     shape          dip      eff. fwhm  "
                 "delta BIC  delta AIC"]
        for name, f in self.families.items():
            shape = "-" if f.shape is None else f"{SHAPE_NAMES[name]} {f.shape:.3g}"
            lines.append(f"{name:14}  {f.fwhm_mm:6.3f}+-{f.fwhm_mm_sd:<6.2g} {shape:13} "
                         f"{f.dip:6.3f}  {f.effective_fwhm_mm:8.3f}  "
                         f"{f.bic - b.bic:9.1f}  {f.aic - b.aic:9.1f}"
                         + ("  <- selected (BIC)" if name == self.best else ""))
        lines += ["", f"taxels ({self.best} fit)", "ch   centre mm (+-sd)   hole mm (+-sd)   "
                  f"gain {u} (+-sd)     baseline Pa (+-sd)  noise Pa  drift Pa/min  R^2     "
                  "rms Pa"]
        for k, c in enumerate(self.live):
            lines.append(f"p{c:<3d} {b.centres_mm[k]:8.3f} +- {b.centres_mm_sd[k]:<6.2g} "
                         f"{self.hole_offsets_mm[k]:6.3f} +- {self.hole_offsets_mm_sd[k]:<6.2g} "
                         f"{b.gains[k]:10.4g} +- {b.gains_sd[k]:<8.3g} "
                         f"{b.baselines_pa[k]:10.1f} +- {b.baselines_pa_sd[k]:<6.2g} "
                         f"{self.noise_pa[c]:7.2f}  {b.drift_pa_per_s[k] * 60:10.1f}  "
                         f"{b.r2[k]:.5f} {b.rms_pa[k]:6.2f}")
        for c, why in sorted(self.dead.items()):
            lines.append(f"p{c:<3d} not fitted: {why}")
        sat = self.saturation_load()
        f = self.twin
        lines += ["",
                  f"pitch {self.pitch_mm:.3f} +- {self.pitch_mm_sd:.3f} mm; hole offsets "
                  + ("from the given package positions" if self.hole_reference == "packages"
                     else "about a regular grid (no package positions: relative)"),
                  f"relaxation {b.relax_fraction:.4f} +- {b.relax_fraction_sd:.2g}, tau "
                  f"{b.relax_tau_s:.3f} +- {b.relax_tau_s_sd:.2g} s "
                  f"({len(self.holds)} holds of 1 s or more)"
                  + ("" if _tau_identified(b) else " (tau not identified)"),
                  "noise median {:.2f} Pa, quantum {}".format(
                      float(np.median(self.noise_pa[self.live])),
                      "none found" if not math.isfinite(self.quantum_pa)
                      else f"{self.quantum_pa:g} Pa"),
                  ("saturation: ceiling {:.0f} Pa, at {} {}".format(
                      float(np.nanmax(self.ceiling_pa)),
                      ", ".join(f"p{c} {s:.3g}" for c, s in zip(self.live, sat, strict=True)
                                if math.isfinite(s)),
                      "N" if self.load_kind == "force" else "m")
                   if np.isfinite(self.ceiling_pa).any()
                   else "saturation: not reached")]
        tw = self.twin_params()
        lines += ["", "for the twin ([sensor]: the twin's Gaussian kernel with its 2 % dip "
                  "fitted, the relaxation of the selected family): hole offset {:.3f} mm, "
                  "fwhm {:.3f} mm, relaxation {:.4f}, tau {:.3f} s, median R^2 {:.5f}".format(
                      tw["hole_offset_mm"], tw["fwhm_along_mm"], tw["relaxation_fraction"],
                      tw["relaxation_tau_s"], float(np.median(f.r2)))]
        lines += [f"note: {n}" for n in self.notes + tw["notes"]]
        return "\n".join(lines)

    # .................................................................. params file
    def save_params(self, path: str | os.PathLike[str], force: bool = True) -> Path:
        """The params TOML: [sensor] as :func:`twin.params.load_params` reads it, [fit]
        with the probe's own values (informative: not read back by the twin)."""
        from common import __version__
        from common.files import write_text_atomically
        from twin.taxels import UNIT_SEED

        tw = self.twin_params()
        d = self.to_dict()
        fl, st = _toml_float, _toml_str

        def arr(v) -> str:
            return "[" + ", ".join(fl(x) for x in np.ravel(v)) + "]"

        out = ["# E-TRoll Twin sensor parameters from a probe recording (twin.sensorfit).",
               "# [sensor]: the twin's model (Gaussian kernel, its 2 % dip) fitted to the probe",
               "# (the relaxation: the selected family's) and mapped onto the twin's strip;",
               "# gains relative to the twin's unit",
               "# (twin.taxels.unit(seed=unit_seed)); <key>_sd: one sd (nan: not identified).",
               "# [fit]: the strip as the probe measured it (informative: not read back).",
               "[sensor]",
               f"source = {st(f'etroll sensor fit (twin.sensorfit), etroll {__version__}')}",
               f"fitted_on = [{st(self.recording)}]",
               f"unit_seed = {UNIT_SEED}"]
        for key in ("hole_offset_mm", "fwhm_along_mm", "relaxation_fraction",
                    "relaxation_tau_s"):
            out += [f"{key} = {fl(tw[key])}", f"{key}_sd = {fl(tw[key + '_sd'])}"]
        for key in ("gains", "gains_sd", "baselines_pa", "baselines_pa_sd"):
            out.append(f"{key} = {arr(tw[key])}")
        out.append("loaded = [" + ", ".join("true" if v else "false" for v in tw["loaded"])
                   + "]")
        b = self.best_fit
        out += ["", "[fit]  # informative: not read back by the twin (etroll sensor show)",
                'kind = "probe"',
                f"recording = {st(self.recording)}",
                f"load = {st(self.load_kind)}",
                f"gain_unit = {st(self.gain_unit)}",
                f"n_taxels = {self.n_taxels}",
                f"samples = {self.n_samples}",
                f"duration_s = {fl(self.duration_s)}",
                "live_taxels = [" + ", ".join(str(c) for c in self.live) + "]",
                "dead_taxels = [" + ", ".join(str(c) for c in sorted(self.dead)) + "]",
                "dead_why = [" + ", ".join(st(self.dead[c]) for c in sorted(self.dead)) + "]",
                f"kernel_selected = {st(self.best)}",
                f"pitch_mm = {fl(self.pitch_mm)}",
                f"pitch_mm_sd = {fl(self.pitch_mm_sd)}",
                f"orientation = {self.orientation}",
                f"hole_reference = {st(self.hole_reference)}",
                f"noise_pa_median = {fl(d['noise_pa_median'])}",
                f"quantum_pa = {fl(self.quantum_pa)}",
                f"ceiling_pa = {fl(d['ceiling_pa'])}",
                f"relaxation_tau_identified = {'true' if self.tau_identified else 'false'}",
                f"holds = {len(self.holds)}"]
        if self.load_kind == "depth":
            out += [f"depth_exponent = {fl(self.twin.gamma)}",
                    f"depth_exponent_sd = {fl(self.twin.gamma_sd)}",
                    f"depth_ref_m = {fl(self.d_ref_m)}"]
        out.append("notes = [" + ", ".join(st(n) for n in self.notes + tw["notes"]) + "]")
        out += ["", f"[fit.taxels]  # live taxels, the {self.best} fit; positions in the "
                "recording's frame, mm",
                "taxel = [" + ", ".join(str(c) for c in self.live) + "]",
                f"centre_mm = {arr(b.centres_mm)}", f"centre_mm_sd = {arr(b.centres_mm_sd)}",
                f"hole_offset_mm = {arr(self.hole_offsets_mm)}",
                f"hole_offset_mm_sd = {arr(self.hole_offsets_mm_sd)}",
                f"gain = {arr(b.gains)}", f"gain_sd = {arr(b.gains_sd)}",
                f"baseline_pa = {arr(b.baselines_pa)}",
                f"baseline_pa_sd = {arr(b.baselines_pa_sd)}",
                f"noise_pa = {arr(self.noise_pa[self.live])}",
                f"drift_pa_per_min = {arr(b.drift_pa_per_s * 60)}",
                f"r2 = {arr(b.r2)}", f"residual_rms_pa = {arr(b.rms_pa)}",
                f"ceiling_pa = {arr(self.ceiling_pa)}",
                f"saturation_load = {arr(self.saturation_load())}"]
        for name, f in [*self.families.items(), ("twin", self.twin)]:
            k = d["twin_kernel_fit"] if name == "twin" else d["kernels"][name]
            out += ["", f"[fit.kernel.{name}]"
                    + ("  # the twin's kernel (Gaussian, fixed dip): the [sensor] values"
                       if name == "twin" else "")]
            for key in ("fwhm_mm", "fwhm_mm_sd", "effective_fwhm_mm", "shape", "shape_sd",
                        "dip_fraction", "dip_fraction_sd", "relaxation_fraction",
                        "relaxation_fraction_sd", "relaxation_tau_s", "relaxation_tau_s_sd",
                        "bic", "aic", "r2_median"):
                v = k[key]
                out.append(f"{key} = {fl(math.nan if v is None else v)}")
            out.append(f"delta_bic = {fl(f.bic - b.bic)}")
        out.append("")
        return write_text_atomically(path, "\n".join(out), force=force)

    # .................................................................. figure
    def figure(self, path: str | os.PathLike[str], force: bool = True) -> None:
        """Measured against modelled response per unit load against probe position, one
        panel per taxel; the pooled kernel against each family; a hold's relaxation."""
        plot_fit(self, path, force=force)


def _tau_identified(f: FamilyFit) -> bool:
    """tau identified: off its bounds, relative sd below TAU_IDENTIFIED_REL_SD, and a
    relaxation fraction more than twice its sd (no relaxation has no time constant)."""
    lo, hi = _SHARED["log_tau"][:2]
    on_bound = not (math.exp(lo) * 1.01 < f.relax_tau_s < math.exp(hi) * 0.99)
    return bool(not on_bound and f.relax_tau_s_sd < TAU_IDENTIFIED_REL_SD * f.relax_tau_s
                and f.relax_fraction > 2 * f.relax_fraction_sd)


def _toml_str(s: str) -> str:
    return '"' + str(s).replace("\\", "\\\\").replace('"', '\\"') + '"'


def _toml_float(v) -> str:
    v = float(v)
    if math.isnan(v):
        return "nan"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return repr(float(f"{v:.8g}"))


def _holds(prep: _Prepared, min_s: float = 1.0) -> list[tuple[int, int]]:
    """Runs of samples with the probe loaded, still and its load steady (from sample to
    sample within 2 % of a typical press, over the run within 5 % of its median) lasting at
    least ``min_s``: (first, last) sample indices."""
    load, x = prep.load, prep.x_mm
    loaded = load > STRONG_FRACTION * prep.lref
    step_ok = (np.abs(np.diff(load)) <= 0.02 * prep.lref) & (np.abs(np.diff(x)) < 0.01) & \
        loaded[1:] & loaded[:-1]
    out = []
    i, n = 0, step_ok.size
    while i < n:
        if not step_ok[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and step_ok[j + 1]:
            j += 1
        a, b = i, j + 1  # samples a..b
        seg = load[a:b + 1]
        med = float(np.median(seg))
        if prep.t[b] - prep.t[a] >= min_s and np.all(np.abs(seg - med) <= 0.05 * med):
            out.append((a, b))
        i = j + 1
    return out


def fit_recording(rec: Recording | str | os.PathLike[str], *,
                  families: tuple[str, ...] = FAMILIES,
                  packages_mm: list[float] | None = None) -> SensorFit:
    """Fit the strip of a probe recording (a :class:`Recording` or a path). ``packages_mm``:
    the package centres in the recording's x frame, mm (one per taxel, or taxel 0's alone with
    the others at the fitted pitch), overriding the recording's metadata; they locate the hole
    offsets. Raises ValueError (one line) for a recording the fit cannot use."""
    if not isinstance(rec, Recording):
        rec = read_recording(rec)
    families = tuple(families)
    for f in families:
        if f not in FAMILIES:
            raise ValueError(f"unknown kernel family {f!r}; expected one of {FAMILIES}")
    if "gaussian" not in families:
        families = ("gaussian", *families)
    prep = _prepare(rec)
    fits: dict[str, FamilyFit] = {}
    models: dict[str, _Model] = {}
    g_fit, g_state, models["gaussian"] = _fit_family(prep, "gaussian")
    fits["gaussian"] = g_fit
    for fam in families:
        if fam == "gaussian":
            continue
        fits[fam], _, models[fam] = _fit_family(prep, fam, prev=g_state)
    twin_fit, _, models["twin"] = _fit_family(prep, "gaussian", prev=g_state,
                                               fixed={"dip": TWIN.dip_fraction})
    best = min(fits, key=lambda k: fits[k].bic)
    live = prep.live
    idx = np.array(live, dtype=float)
    notes: list[str] = []

    def pitch_of(f: FamilyFit) -> tuple[float, float, float]:
        w = 1.0 / np.maximum(f.centres_mm_sd, 1e-6) ** 2
        a = np.column_stack([np.ones_like(idx), idx])
        cov = np.linalg.inv(a.T @ (a * w[:, None]))
        coef = cov @ (a.T @ (w * f.centres_mm))
        res = f.centres_mm - a @ coef
        dof = len(idx) - 2
        chi2 = float(np.sum(w * res**2) / dof) if dof > 0 else 1.0
        return float(coef[1]), float(math.sqrt(cov[1, 1] * max(chi2, 1.0))), float(coef[0])

    slope, slope_sd, _ = pitch_of(fits[best])
    orientation = 1 if slope > 0 else -1
    pk = packages_mm if packages_mm is not None else rec.meta.get("packages_mm")
    packages = None
    if pk is not None:
        pk = [float(v) for v in pk]
        if len(pk) == 1:
            packages = (pk[0] + np.arange(rec.n_taxels) * slope)[live]
        elif len(pk) == rec.n_taxels:
            packages = np.array(pk)[live]
        else:
            raise ValueError(f"{rec.name}: packages_mm has {len(pk)} values; give one per "
                             f"taxel ({rec.n_taxels}) or taxel 0's alone")

    def offsets_of(f: FamilyFit) -> np.ndarray:
        """Hole offsets along the strip (p0 towards pN), mm: from the packages, or about the
        centres' own regular grid (relative: mean 0)."""
        if packages is not None:
            return orientation * (f.centres_mm - packages)
        s, _, icpt = pitch_of(f)
        return orientation * (f.centres_mm - (icpt + s * idx))

    reference = "packages" if packages is not None else "grid"
    offsets, twin_offsets = offsets_of(fits[best]), offsets_of(twin_fit)
    # the noise: from the selected fit's residuals at rest (the model holds the relaxation's
    # recovery after each release); the taxels not fitted keep the data's own estimate
    noise = prep.all_noise.copy()
    bm, bf = models[best], fits[best]
    res_pa = bm.residual_matrix(bm.basis(bf.theta), bf.beta) * prep.sigma
    for k, c in enumerate(live):
        v = _residual_noise(np.where(prep.valid[:, k], res_pa[:, k], np.nan), prep.unloaded)
        if math.isfinite(v):
            noise[c] = v
    holds = _holds(prep)
    if not holds:
        notes.append("no hold of 1 s or more at a steady load: relaxation rests on the presses")
    result = SensorFit(
        recording=rec.name, n_taxels=rec.n_taxels, load_kind=rec.load_kind,
        gain_unit=rec.gain_unit, live=live, dead=prep.dead, noise_pa=noise,
        rest_pa=prep.all_base, quantum_pa=prep.quantum_pa, ceiling_pa=prep.ceiling_pa,
        n_pinned=prep.pinned.sum(axis=0), families=fits, best=best, twin=twin_fit,
        pitch_mm=abs(slope), pitch_mm_sd=slope_sd, orientation=orientation,
        packages_mm=packages, hole_offsets_mm=offsets,
        hole_offsets_mm_sd=fits[best].centres_mm_sd.copy(), twin_hole_offsets_mm=twin_offsets,
        hole_reference=reference,
        n_samples=int(rec.t_s.size), duration_s=float(rec.t_s[-1] - rec.t_s[0]),
        d_ref_m=prep.d_ref, holds=[(float(prep.t[a]), float(prep.t[b])) for a, b in holds],
        notes=notes, _prep=prep, _models=models)
    return result


# ====================================================================== the figure
def plot_fit(fit: SensorFit, path: str | os.PathLike[str], force: bool = True) -> None:
    """The fit figure (see :meth:`SensorFit.figure`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from twin.plots import save_figure

    prep = fit._prep
    b = fit.best_fit
    model = fit._models[fit.best]
    pred = fit.model_trace()
    leff = model.effective_load(dict(zip(model.shared, b.theta[model.n:], strict=True)) |
                                dict(b.fixed))
    strong = prep.load >= STRONG_FRACTION * prep.lref
    n = len(fit.live)
    cols = max(min(4, n), 4)
    rows = -(-n // cols)
    fig = plt.figure(figsize=(3.5 * cols, 2.45 * rows + 3.1))
    gs = fig.add_gridspec(rows + 1, cols, height_ratios=[1] * rows + [1.3])
    # gains shown in Pa/N, or kPa/mm with depth (1e6 Pa/m)
    unit, scale = (fit.gain_unit, 1.0) if fit.load_kind == "force" else ("kPa/mm", 1e-6)
    base = b.baselines_pa[None, :] + b.drift_pa_per_s[None, :] * prep.tc[:, None]
    safe = np.where(leff > 0, leff, 1.0)
    pitch = fit.pitch_mm if fit.pitch_mm > 0 else b.effective_fwhm_mm
    half_window = max(2.5 * b.effective_fwhm_mm, 1.6 * pitch)
    pooled_u, pooled_v = [], []
    for k, c in enumerate(fit.live):
        ax = fig.add_subplot(gs[k // cols, k % cols])
        ok = strong & prep.valid[:, k]
        meas = (prep.y[:, k] + prep.base0[k] - base[:, k]) / safe
        modl = (pred[:, k] - base[:, k]) / safe
        inv, xb = _bin_by_position(prep.x_mm[ok])
        cnt = np.bincount(inv, minlength=xb.size)
        mb = np.bincount(inv, weights=meas[ok], minlength=xb.size) / np.maximum(cnt, 1)
        pb = np.bincount(inv, weights=modl[ok], minlength=xb.size) / np.maximum(cnt, 1)
        order = np.argsort(xb)
        xs, mb, pb = xb[order], mb[order] * scale, pb[order] * scale
        g = b.gains[k] * scale
        if g > 0:
            pooled_u.append(xs - b.centres_mm[k])
            pooled_v.append(mb / g)
        lo, hi = b.centres_mm[k] - half_window, b.centres_mm[k] + half_window
        xx = np.linspace(lo, hi, 600)
        ax.plot(xx, g * b.kernel(xx - b.centres_mm[k]), ":", lw=0.9, color="k",
                label="kernel, no relaxation")
        ax.plot(xs, pb, "-", lw=1.3, color="tab:red", label=f"model ({fit.best})")
        ax.plot(xs, mb, "o", ms=2.6, color="tab:blue", label="measured", zorder=3)
        sat = prep.pinned[:, k] & strong
        if sat.any():
            xsat = np.unique(np.round(prep.x_mm[sat], 3))
            ax.plot(xsat, np.full(xsat.size, g), "x", ms=5, color="tab:orange",
                    label="saturated press (left out)", zorder=4)
        ax.axvline(b.centres_mm[k], color="0.6", lw=0.6)
        ax.axhline(0, color="0.8", lw=0.5)
        ax.set_xlim(lo, hi)
        ax.set_title(f"p{c}: centre {b.centres_mm[k]:.2f} mm, gain {g:.4g} {unit}, R$^2$ "
                     f"{b.r2[k]:.4f}", fontsize=8)
        ax.tick_params(labelsize=7)
        if k % cols == 0:
            ax.set_ylabel(f"response / load ({unit})", fontsize=7)
        ax.set_xlabel("probe position x (mm)", fontsize=7)
        if k == 0:
            ax.legend(fontsize=6, loc="upper left")
    # pooled kernel and the families
    pu, pv = np.concatenate(pooled_u), np.concatenate(pooled_v)
    w = fit.families["gaussian"].effective_fwhm_mm
    uu = np.linspace(-3 * w, 3 * w, 800)
    for j, (ylim, title) in enumerate([((-0.08, 1.12), "kernel: every taxel / its gain"),
                                       ((-0.06, 0.2), "kernel tails (zoom)")]):
        ax = fig.add_subplot(gs[rows, j])
        for name, f in fit.families.items():
            lab = f"{name}" + (f", nu {f.shape:.2g}" if name == "student_t" else
                               f", beta {f.shape:.2g}" if name == "gen_gaussian" else "")
            lab += f" (dBIC {f.bic - b.bic:.0f})"
            ax.plot(uu, f.kernel(uu), lw=1.4 if name == fit.best else 0.9,
                    ls="-" if name == fit.best else "--", label=lab)
        keep = np.abs(pu) <= 3 * w
        ax.plot(pu[keep], pv[keep], ".", ms=2.2, color="0.25", label="measured", zorder=3)
        ax.axhline(0, color="0.7", lw=0.5)
        ax.set_xlim(-3 * w, 3 * w)
        ax.set_ylim(*ylim)
        ax.set_xlabel("x - centre (mm)", fontsize=7)
        ax.set_title(title, fontsize=8)
        ax.tick_params(labelsize=7)
        if j == 0:
            ax.legend(fontsize=6, loc="upper right")
    # a hold's relaxation
    ax = fig.add_subplot(gs[rows, 2])
    holds = _holds(prep)
    if holds:
        # the longest hold, among those the probe leaves by a release when there are some
        # (the recovery shows), within its own window
        def released(h):
            after = prep.unloaded[h[1]:min(h[1] + max(int(0.2 * (h[1] - h[0])), 3),
                                           prep.t.size)]
            return bool(after.any())

        pool = [h for h in holds if released(h)] or holds
        a, e = max(pool, key=lambda h: prep.t[h[1]] - prep.t[h[0]])
        seg = slice(a, e + 1)
        k = int(np.argmax(np.abs(prep.y[seg]).mean(axis=0)))
        t0 = prep.t[a]
        span = prep.t[e] - t0
        lo = int(np.searchsorted(prep.t, t0 - 0.25 * span - 0.5))
        hi = int(np.searchsorted(prep.t, prep.t[e] + 0.6 * span + 1.0))
        win = slice(max(lo, 0), min(hi, prep.t.size))
        tt = prep.t[win] - t0
        flat = fit.model_trace(relaxation=False)
        ax.plot(tt, flat[win, k] - base[win, k], "--", color="k", lw=0.8,
                label="model without relaxation")
        ax.plot(tt, pred[win, k] - base[win, k], "-", color="tab:red", lw=1.3,
                label=f"model: r {b.relax_fraction:.3f}, tau {b.relax_tau_s:.2f} s")
        ax.plot(tt, prep.y[win, k] + prep.base0[k] - base[win, k], ".", ms=2.2,
                color="tab:blue", label="measured", zorder=3)
        ax.set_xlabel("time from the hold's start (s)", fontsize=7)
        ax.set_ylabel("reading above baseline (Pa)", fontsize=7)
        ax.set_title(f"relaxation: p{fit.live[k]}, a {span:.1f} s hold at x "
                     f"{prep.x_mm[a]:.2f} mm", fontsize=8)
        ax.legend(fontsize=6, loc="upper right")
        top = float(np.max(pred[seg, k] - base[seg, k]))
        ax.set_ylim(-0.15 * top, 1.4 * top)
    else:
        ax.text(0.5, 0.5, "no hold of 1 s or more\nat a steady load", ha="center",
                va="center", transform=ax.transAxes)
        ax.set_axis_off()
    ax.tick_params(labelsize=7)
    # residuals over the recording, in noise sds
    ax = fig.add_subplot(gs[rows, 3])
    res = (prep.y + prep.base0 - pred) / prep.sigma
    res = np.where(prep.valid, res, np.nan)
    step = max(1, prep.t.size // 4000)
    for k in range(n):
        ax.plot(prep.t[::step], res[::step, k], lw=0.4, alpha=0.6)
    lim = max(4.0, float(np.nanpercentile(np.abs(res), 99.9)) * 1.1)
    ax.set_ylim(-lim, lim)
    ax.set_xlabel("time (s)", fontsize=7)
    ax.set_ylabel("residual / noise sd", fontsize=7)
    ax.set_title(f"residuals, every taxel (rms {float(np.sqrt(np.nanmean(res**2))):.2f} "
                 "noise sd)", fontsize=8)
    ax.tick_params(labelsize=7)
    dead = ", ".join(f"p{c}" for c in sorted(fit.dead))
    fig.suptitle(f"{Path(fit.recording).name}: {fit.n_taxels} taxels, load from "
                 f"{fit.load_kind}; kernel {fit.best} selected by BIC; pitch "
                 f"{fit.pitch_mm:.2f} mm" + (f"; not fitted: {dead}" if dead else ""),
                 fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, force=force)


# ====================================================================== show
def show_params(path: str | os.PathLike[str]) -> str:
    """A params file (``etroll sensor fit`` or ``etroll calibrate``) as a table beside the
    twin's default model; ValueError (one line) for a file the twin would refuse."""
    import tomllib

    from twin.params import load_params
    from twin.taxels import UNIT_SEED, unit

    array = load_params(path)  # validated whole, as every command taking --params does
    data = tomllib.loads(Path(path).read_text())
    sensor, fitd = data["sensor"], data.get("fit", {})
    seed = sensor.get("unit_seed", UNIT_SEED)
    base = unit(seed=seed)[0]
    p0 = base.params
    nominal = p0.gain_pa_per_n

    def sd(key, scale=1.0):
        v = sensor.get(key + "_sd", math.nan)
        return "" if not isinstance(v, float | int) or not math.isfinite(v) else \
            f" +- {v * scale:.3g}"

    lines = [f"{path}: {sensor.get('source', 'params')}",
             "strip (the twin's model)      twin default        this file",
             f"hole offset (mm)              {p0.layout.hole_offset_m * 1e3:12.3f}        "
             f"{sensor['hole_offset_mm']:.3f}{sd('hole_offset_mm')}",
             f"kernel fwhm along (mm)        {p0.fwhm_along_m * 1e3:12.3f}        "
             f"{sensor['fwhm_along_mm']:.3f}{sd('fwhm_along_mm')}",
             f"relaxation fraction           {p0.relaxation_fraction:12.4f}        "
             f"{sensor['relaxation_fraction']:.4f}{sd('relaxation_fraction')}",
             f"relaxation tau (s)            {p0.relaxation_tau_s:12.3f}        "
             f"{array.params.relaxation_tau_s:.3f}{sd('relaxation_tau_s')}"]
    if fitd.get("kind") == "probe":
        def num(key, fmt="{:.3g}"):
            v = fitd.get(key, math.nan)
            return "-" if not isinstance(v, int | float) or not math.isfinite(v) else \
                fmt.format(v)

        sel = str(fitd.get("kernel_selected", ""))  # [fit.kernel.NAME]: each family's fit
        kern = fitd.get("kernel", {}) if isinstance(fitd.get("kernel"), dict) else {}
        lines += ["", "the strip as the probe measured it   twin default        probe",
                  f"taxels                               {p0.n_taxels:12d}        "
                  f"{fitd.get('n_taxels', '-')}"
                  + (f" (dead: {fitd.get('dead_taxels')})" if fitd.get("dead_taxels") else ""),
                  f"pitch (mm)                           {p0.layout.pitch_m * 1e3:12.3f}        "
                  f"{num('pitch_mm', '{:.3f}')} +- {num('pitch_mm_sd')}",
                  f"noise sd (Pa)                        {p0.noise_pa:12.2f}        "
                  f"{num('noise_pa_median', '{:.2f}')}",
                  f"quantum (Pa)                         {p0.quantum_pa:12.3g}        "
                  f"{num('quantum_pa', '{:.3g}')}",
                  f"ceiling (Pa)                         {p0.ceiling_pa:12.0f}        "
                  f"{num('ceiling_pa', '{:.0f}')}",
                  f"far-field dip (fraction)             {p0.dip_fraction:12.3f}        "
                  + (f"{kern.get(sel, {}).get('dip_fraction', math.nan):.3f}" if sel else "-"),
                  f"kernel family                        {'gaussian':>12}        "
                  f"{sel or '-'} (by BIC; load from {fitd.get('load', '-')}, gains in "
                  f"{fitd.get('gain_unit', '-')})"]
        for name, k in kern.items():
            if not isinstance(k, dict):
                continue
            shape = k.get("shape", math.nan)
            label = "twin (fixed dip, [sensor])" if name == "twin" else name
            lines.append(f"  {label:26} fwhm {k.get('fwhm_mm', math.nan):6.3f} mm, effective "
                         f"{k.get('effective_fwhm_mm', math.nan):6.3f} mm, shape "
                         f"{'-' if math.isnan(shape) else f'{shape:.3g}'}, dip "
                         f"{k.get('dip_fraction', math.nan):.3f}, delta BIC "
                         f"{k.get('delta_bic', math.nan):.1f}, median R^2 "
                         f"{k.get('r2_median', math.nan):.5f}")
        for note in fitd.get("notes", []):
            lines.append(f"  note: {note}")
    gains = np.asarray(sensor["gains"], dtype=float)
    gsd = np.broadcast_to(np.asarray(sensor.get("gains_sd", math.nan), dtype=float),
                          gains.shape)
    bases = np.asarray(sensor["baselines_pa"], dtype=float)
    loaded = sensor.get("loaded", [True] * gains.size)
    lines += ["", "ch   gain Pa/N: default   this file (relative +- sd)        baseline Pa: "
              "default   this file"]
    for c in range(gains.size):
        g_def = nominal * base.gains[c]
        g_new = nominal * array.gains[c]  # the loaded strip's absolute gain
        rel = f"{gains[c]:.3f}" + (f" +- {gsd[c]:.2g}" if math.isfinite(gsd[c]) else "")
        lines.append(f"{c:2d}   {g_def:17.0f}   {g_new:9.0f} ({rel:>15})"
                     f"{'' if loaded[c] else ' *':2}   {base.baselines_pa[c]:18.1f}   "
                     f"{bases[c]:9.1f}")
    if not all(loaded):
        lines.append("* not fitted: the twin's unit's gain kept")
    tax = fitd.get("taxels") if isinstance(fitd.get("taxels"), dict) else None
    if tax:
        lines += ["", f"probe, per taxel (recording frame; gains in {fitd.get('gain_unit')})",
                  "ch   centre mm   hole mm   gain          baseline Pa   noise Pa   R^2      "
                  "rms Pa"]
        for j, c in enumerate(tax.get("taxel", [])):
            def v(key, _j=j):
                x = tax.get(key, [])
                return x[_j] if _j < len(x) else math.nan
            lines.append(f"p{c:<3d} {v('centre_mm'):9.3f}  {v('hole_offset_mm'):8.3f}   "
                         f"{v('gain'):<12.5g}  {v('baseline_pa'):11.1f}  {v('noise_pa'):8.2f}"
                         f"   {v('r2'):.5f}  {v('residual_rms_pa'):6.2f}")
    return "\n".join(lines)


# ====================================================================== the command
def register(sub: argparse._SubParsersAction) -> None:
    """Add ``etroll sensor fit|show`` to the command's subparsers."""
    from common.cli import Parser

    p = sub.add_parser("sensor", help="characterise a taxel strip from a probe recording",
                       description="Fit the barometer model to a probe recording of a real "
                       "strip (etroll sensor fit), and show a params file beside the twin's "
                       "default model (etroll sensor show). Format: docs/sensor_fit.md.")
    actions = p.add_subparsers(dest="action", metavar="ACTION", parser_class=Parser)
    actions.required = True
    f = actions.add_parser("fit", help="fit a probe recording and write a params file",
                           description="Fit per taxel the centre, hole offset, gain, baseline "
                           "and noise; the kernel's width and shape (Gaussian, Student-t, "
                           "generalised Gaussian, compared by BIC); relaxation, saturation and "
                           "the pitch; and write a params TOML the twin loads (etroll roll / "
                           "augment / twin --params).")
    f.add_argument("recording", help="probe recording: CSV or HDF5 with columns t_s, x_m, "
                   "force_n and/or depth_m, p0_pa .. pN_pa")
    f.add_argument("--out", required=True, help="params file to write (TOML)")
    f.add_argument("--plot", default=None, help="write the fit figure (PNG)")
    f.add_argument("--packages-mm", default=None, metavar="X[,X...]",
                   help="package centres in the recording's x frame, mm: one per taxel, or "
                   "taxel 0's alone (the others at the fitted pitch); they locate the hole "
                   "offsets (default: the recording's packages_mm metadata)")
    f.add_argument("--families", nargs="+", choices=list(FAMILIES), default=list(FAMILIES),
                   help="kernel families to compare (the Gaussian always)")
    f.add_argument("--json", action="store_true", help="print the result as JSON")
    f.add_argument("--force", action="store_true", help="replace existing output files")
    f.set_defaults(func=cmd_sensor_fit)
    s = actions.add_parser("show", help="a params file beside the twin's default model",
                           description="Print a params file (etroll sensor fit or etroll "
                           "calibrate) in a table beside the twin's default model.")
    s.add_argument("params", help="params file (TOML)")
    s.set_defaults(func=cmd_sensor_show)


def _packages_arg(text: str | None) -> list[float] | None:
    from common.cli import CliError

    if text is None:
        return None
    try:
        vals = [float(v) for v in re.split(r"[,\s]+", text.strip()) if v]
    except ValueError:
        raise CliError(f"--packages-mm: expected numbers separated by commas, got "
                       f"{text!r}") from None
    if not vals or not all(math.isfinite(v) for v in vals):
        raise CliError(f"--packages-mm: expected finite numbers, got {text!r}")
    return vals


def _no_nan(v):
    if isinstance(v, dict):
        return {k: _no_nan(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_no_nan(x) for x in v]
    if isinstance(v, np.ndarray):
        return _no_nan(v.tolist())
    if isinstance(v, np.generic):
        v = v.item()
    return None if isinstance(v, float) and not math.isfinite(v) else v


def cmd_sensor_fit(args: argparse.Namespace) -> int:
    from common.cli import CliError, clean, output_path, wrote

    output_path(args.out, force=args.force, suffixes=(".toml",))
    output_path(args.plot, force=args.force, suffixes=(".png",))
    if args.plot and os.path.realpath(args.plot) == os.path.realpath(args.out):
        raise CliError("--out and --plot name the same file")
    packages = _packages_arg(args.packages_mm)
    try:
        rec = read_recording(args.recording)
        result = fit_recording(rec, families=tuple(args.families), packages_mm=packages)
    except ValueError as e:
        raise CliError(str(e).splitlines()[0]) from None
    written = [result.save_params(args.out, force=args.force)]
    if args.plot:
        result.figure(args.plot, force=args.force)
        written.append(Path(args.plot))
    if args.json:
        out = result.to_dict()
        out["written"] = [str(w) for w in written]
        print(json.dumps(_no_nan(clean(_no_nan(out))), indent=2))
        return 0
    print(result.table())
    for w in written:
        wrote(w)
    return 0


def cmd_sensor_show(args: argparse.Namespace) -> int:
    from common.cli import CliError

    try:
        print(show_params(args.params))
    except ValueError as e:
        raise CliError(str(e).splitlines()[0]) from None
    return 0
