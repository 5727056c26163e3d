"""Preparing a recording for the fit: baselines, noise, quantum and saturation from the data
directly, the taxels that respond and first estimates; and the holds (the probe loaded, still
and steady) the relaxation shows in.

Positions mm (the recording's m times 1e3), pressures Pa, loads N (force) or m (depth), time s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from twin.sensorfit.recording import Recording

#: A sample counts as unloaded when its load is at most this fraction of the recording's largest.
UNLOADED_FRACTION = 0.02
#: Samples loaded above this fraction of the largest load locate the taxels (initial estimates)
#: and draw the response-against-position figure.
STRONG_FRACTION = 0.3
#: A taxel whose largest response stays below this many of its noise sd is dead (not fitted).
DEAD_SNR = 10.0


@dataclass
class Prepared:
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


def residual_noise(residual_pa: np.ndarray, unloaded: np.ndarray) -> float:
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


def bin_by_position(x_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


def prepare(rec: Recording) -> Prepared:
    """What the fit works on, from the data directly: the unloaded samples, each taxel's
    baseline and noise, the quantum, the samples pinned at the chip's ceiling, the taxels that
    respond (the others ``dead``, with why) and first estimates of their centres, gains and
    width. ValueError (one line) for a recording the fit cannot use."""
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
    inv, centres = bin_by_position(x_mm[strong])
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
    return Prepared(rec=rec, t=t, tc=t - tmid, x_mm=x_mm, load=load, lmax=lmax, lref=lref,
                     unloaded=unloaded, live=live, dead=dead,
                     y=p[:, cols] - base_all[cols], base0=base_all[cols],
                     sigma=noise_fit[cols], valid=~pinned[:, cols], pinned=pinned[:, cols],
                     ceiling_pa=ceiling[cols], quantum_pa=q, c0=c0,
                     g0=np.array([est[c][1] for c in live]),
                     w0=float(np.median([est[c][2] for c in live])), uniform_dt=uniform,
                     d_ref=d_ref, all_noise=noise_all, all_base=base_all)


def find_holds(prep: Prepared, min_s: float = 1.0) -> list[tuple[int, int]]:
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
