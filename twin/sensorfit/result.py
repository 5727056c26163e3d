"""The result of a probe fit (:class:`SensorFit`): onto the twin (``[sensor]``), as a report
(table, JSON) and as a params TOML written with tomli_w (read back by
:func:`twin.params.load_params` and :func:`twin.sensorfit.show.show_params`).

Units: positions mm (the recording's frame), pressures Pa, gains Pa/N (force) or Pa/m (depth
only), time s.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from twin.sensorfit.family import FamilyFit, tau_is_identified
from twin.sensorfit.kernels import SHAPE_NAMES
from twin.sensorfit.model import Model
from twin.sensorfit.plots import plot_fit
from twin.sensorfit.prepare import Prepared

if TYPE_CHECKING:
    from twin.sensor import BarometerArray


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
    prep: Prepared | None = field(default=None, repr=False)  # what the fit worked on
    models: dict[str, Model] = field(default_factory=dict, repr=False)  # by family, and "twin"

    @property
    def best_fit(self) -> FamilyFit:
        return self.families[self.best]

    @property
    def tau_identified(self) -> bool:
        """Whether the relaxation time constant is identified (the selected family's, the
        value written to [sensor])."""
        return tau_is_identified(self.best_fit)

    # .................................................................. onto the twin
    def twin_params(self, base_array: BarometerArray | None = None) -> dict:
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
        model = self.models[name]
        u = model.basis(f.theta, relaxation=relaxation)
        b = f.beta
        return self.prep.base0 + b[:, 0] + b[:, 1] * self.prep.tc[:, None] + b[:, 2] * u

    def to_dict(self) -> dict:
        """Everything as plain values (``etroll sensor fit --json``; nan where not known)."""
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
        """A plain-text report: the families compared, the taxels, the strip, the twin's values."""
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
                  + ("" if tau_is_identified(b) else " (tau not identified)"),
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
    def params_document(self) -> dict:
        """The params file's tables (what :meth:`save_params` writes): ``sensor``, as
        :func:`twin.params.load_params` reads it (the twin's model, a Gaussian kernel with its
        2 % dip, fitted to the probe, the relaxation the selected family's, mapped onto the
        twin's strip; gains relative to ``twin.taxels.unit(seed=unit_seed)``; ``<key>_sd`` one
        sd, nan: not identified), and ``fit``, the strip as the probe measured it (informative:
        not read back by the twin; ``taxels`` the live taxels of the selected family's fit in
        the recording's frame, mm; ``kernel.NAME`` each family's fit and the twin's kernel's)."""
        from common import __version__
        from twin.taxels import UNIT_SEED

        tw = self.twin_params()
        d = self.to_dict()
        sensor: dict = {"source": f"etroll sensor fit (twin.sensorfit), etroll {__version__}",
                        "fitted_on": [self.recording], "unit_seed": UNIT_SEED}
        for key in ("hole_offset_mm", "fwhm_along_mm", "relaxation_fraction",
                    "relaxation_tau_s", "gains", "baselines_pa"):
            sensor |= {key: tw[key], key + "_sd": tw[key + "_sd"]}
        sensor["loaded"] = tw["loaded"]
        b = self.best_fit
        dead = sorted(self.dead)
        fit: dict = {
            "kind": "probe", "recording": self.recording, "load": self.load_kind,
            "gain_unit": self.gain_unit, "n_taxels": self.n_taxels, "samples": self.n_samples,
            "duration_s": self.duration_s, "live_taxels": list(self.live), "dead_taxels": dead,
            "dead_why": [self.dead[c] for c in dead], "kernel_selected": self.best,
            "pitch_mm": self.pitch_mm, "pitch_mm_sd": self.pitch_mm_sd,
            "orientation": self.orientation, "hole_reference": self.hole_reference,
            "noise_pa_median": d["noise_pa_median"], "quantum_pa": self.quantum_pa,
            "ceiling_pa": d["ceiling_pa"], "relaxation_tau_identified": self.tau_identified,
            "holds": len(self.holds)}
        if self.load_kind == "depth":
            fit |= {"depth_exponent": self.twin.gamma, "depth_exponent_sd": self.twin.gamma_sd,
                    "depth_ref_m": self.d_ref_m}
        fit["notes"] = self.notes + tw["notes"]
        fit["taxels"] = {
            "taxel": list(self.live), "centre_mm": b.centres_mm,
            "centre_mm_sd": b.centres_mm_sd, "hole_offset_mm": self.hole_offsets_mm,
            "hole_offset_mm_sd": self.hole_offsets_mm_sd, "gain": b.gains,
            "gain_sd": b.gains_sd, "baseline_pa": b.baselines_pa,
            "baseline_pa_sd": b.baselines_pa_sd, "noise_pa": self.noise_pa[self.live],
            "drift_pa_per_min": b.drift_pa_per_s * 60, "r2": b.r2,
            "residual_rms_pa": b.rms_pa, "ceiling_pa": self.ceiling_pa,
            "saturation_load": self.saturation_load()}
        fit["kernel"] = {}
        for name, f in [*self.families.items(), ("twin", self.twin)]:
            k = d["twin_kernel_fit"] if name == "twin" else d["kernels"][name]
            fit["kernel"][name] = {key: math.nan if k[key] is None else k[key] for key in (
                "fwhm_mm", "fwhm_mm_sd", "effective_fwhm_mm", "shape", "shape_sd",
                "dip_fraction", "dip_fraction_sd", "relaxation_fraction",
                "relaxation_fraction_sd", "relaxation_tau_s", "relaxation_tau_s_sd", "bic",
                "aic", "r2_median")} | {"delta_bic": f.bic - b.bic}
        return {"sensor": sensor, "fit": fit}

    def save_params(self, path: str | os.PathLike[str], force: bool = True) -> Path:
        """Write the params TOML (:meth:`params_document`), atomically."""
        from twin.params import write_params

        return write_params(path, self.params_document(), force=force)

    # .................................................................. figure
    def figure(self, path: str | os.PathLike[str], force: bool = True) -> None:
        """Measured against modelled response per unit load against probe position, one
        panel per taxel; the pooled kernel against each family; a hold's relaxation."""
        plot_fit(self, path, force=force)
