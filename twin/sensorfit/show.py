"""A params file as a table beside the twin's default model (``etroll sensor show``): the
strip's parameters, the probe's values when the file has them (``[fit]`` with ``kind =
"probe"``), and per taxel the gain (Pa/N) and baseline, default and file.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np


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
