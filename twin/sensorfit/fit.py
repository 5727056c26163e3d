"""The fit of a probe recording (:func:`fit_recording`): every kernel family fitted, compared by
BIC, the twin's own kernel fitted too; then the pitch, the orientation, the hole offsets (from
the package positions, or about a regular grid), the noise from the residuals at rest and the
holds.
"""

from __future__ import annotations

import math
import os

import numpy as np

from twin.sensorfit.family import FamilyFit, fit_family
from twin.sensorfit.kernels import FAMILIES, TWIN
from twin.sensorfit.model import Model
from twin.sensorfit.prepare import find_holds, prepare, residual_noise
from twin.sensorfit.recording import Recording, read_recording
from twin.sensorfit.result import SensorFit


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
    prep = prepare(rec)
    fits: dict[str, FamilyFit] = {}
    models: dict[str, Model] = {}
    g_fit, g_state, models["gaussian"] = fit_family(prep, "gaussian")
    fits["gaussian"] = g_fit
    for fam in families:
        if fam == "gaussian":
            continue
        fits[fam], _, models[fam] = fit_family(prep, fam, prev=g_state)
    twin_fit, _, models["twin"] = fit_family(prep, "gaussian", prev=g_state,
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
        v = residual_noise(np.where(prep.valid[:, k], res_pa[:, k], np.nan), prep.unloaded)
        if math.isfinite(v):
            noise[c] = v
    holds = find_holds(prep)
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
        notes=notes, prep=prep, models=models)
    return result
