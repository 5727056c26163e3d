"""The fit figure (``etroll sensor fit --plot``, :meth:`SensorFit.figure`): per taxel the
measured against the modelled response per unit load against probe position; the pooled kernel
against each family; a hold's relaxation; the residuals in noise sds.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from twin.sensorfit.prepare import STRONG_FRACTION, bin_by_position, find_holds

if TYPE_CHECKING:
    from twin.sensorfit.result import SensorFit


def plot_fit(fit: SensorFit, path: str | os.PathLike[str], force: bool = True) -> None:
    """The fit figure (see :meth:`SensorFit.figure`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from twin.plots import save_figure

    prep = fit.prep
    b = fit.best_fit
    model = fit.models[fit.best]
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
        inv, xb = bin_by_position(prep.x_mm[ok])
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
    holds = find_holds(prep)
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
