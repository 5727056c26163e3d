"""What a calibration returns (:class:`CalibrationResult`): the fitted sensor parameters with
their one-sd uncertainties, what the data identify, the metrics before and after
(:func:`session_metrics`, :func:`pooled_metrics`: twinmode.trace_metrics's definitions), the
fitted strip as the twin uses it, the plain-text table and the params TOML (with a contact fit's
[contact] table)."""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from twin.params import params_with, write_params
from twin.sensor import BarometerArray, BarometerParams
from twinmode.calibrate.model import (
    IDENTIFIED_SD,
    NONLINEAR,
    align,
    default_prediction,
    unit_pressure,
)
from twinmode.calibrate.sessions import LOADED_PA, PreparedSession, prepare

if TYPE_CHECKING:
    from twinmode.calibrate.contact import ContactFit


@dataclass
class CalibrationResult:
    """Fitted sensor parameters, their one-sd uncertainties, and the metrics before and after.

    ``gains`` are relative to the twin's unit (``base_array``), ``baselines_pa`` absolute;
    ``loaded`` marks the taxels whose gain was fitted (the others keep the unit's, 1, with
    an sd of nan).
    ``before``/``after``: per session, ``{"nrmse": overall, "nrmse_per_channel": [...],
    "rmse_pa": overall, "scale_pa": ...}``; ``combined`` pools the sessions."""

    hole_offset_m: float
    fwhm_along_m: float
    relaxation_fraction: float
    relaxation_tau_s: float
    gains: np.ndarray
    baselines_pa: np.ndarray
    sd: dict[str, float]
    gains_sd: np.ndarray
    baselines_pa_sd: np.ndarray
    loaded: np.ndarray
    tau_identified: bool
    before: dict
    after: dict
    residual_sd_pa: float
    n_samples: int  # samples fitted (valid, not rejected), over the fitted channels
    fitted_on: list[str]
    channels: list[int]
    optimizer: dict
    base_array: BarometerArray = field(repr=False)
    drift_pa_per_s: dict = field(default_factory=dict)
    n_rejected: int = 0  # valid samples left out of the fit as outliers (see REJECT_SD)
    #: per strip parameter (NONLINEAR): "" when the data identify it, else why not
    not_identified: dict[str, str] = field(default_factory=dict)
    #: per taxel: whether the data identify its gain (loaded, sd below IDENTIFIED_SD, not on a
    #: bound of FIT_GAIN_RANGE)
    gains_identified: np.ndarray | None = None
    #: per session fitted: the alignment applied (s, the real stream moved earlier) and whether
    #: it is on MAX_LAG_S
    lags_s: list[float] = field(default_factory=list)
    lags_on_bound: list[bool] = field(default_factory=list)

    def identified(self) -> list[str]:
        """Names of what the data identify: strip parameters, then ``taxel N gain``."""
        out = [k for k in NONLINEAR if not self.not_identified.get(k)]
        if self.gains_identified is not None:
            out += [f"taxel {c + 1} gain" for c in np.flatnonzero(self.gains_identified)]
        return out

    # .......................................................................... the model
    def params(self) -> BarometerParams:
        return params_with(self.base_array.params, self._x())

    def _x(self) -> np.ndarray:
        return np.array([self.hole_offset_m * 1e3, self.fwhm_along_m * 1e3,
                         self.relaxation_fraction, self.relaxation_tau_s])

    def array(self) -> BarometerArray:
        """The fitted strip, usable by the twin (e.g. :class:`twin.taxels.StreamingSensor`)."""
        p = self.params()
        return BarometerArray(p, self.base_array.gains * self.gains, self.baselines_pa,
                              p.layout.holes_along_strip())

    def evaluate(self, session: dict | str | os.PathLike[str]) -> dict:
        """Metrics before (``base_array``) and after (the fit) on a session, e.g. a holdout
        not used for fitting: ``{"name", "before": {...}, "after": {...}}``."""
        s = align(prepare(session, self.base_array, 0), self.base_array, [self._x()])
        return {"name": s.name, "lag_s": s.lag_samples / s.rate_hz,
                "before": session_metrics(s, default_prediction(s, self.base_array)),
                "after": session_metrics(s, self.predict(s))}

    def predict(self, session) -> np.ndarray:
        """Predicted raw (T, C) Pa with the fitted parameters (no drift, no noise)."""
        s = session if isinstance(session, PreparedSession) else \
            align(prepare(session, self.base_array, 0), self.base_array, [self._x()])
        return self.baselines_pa + self.gains * unit_pressure(s, self.base_array, self._x())

    # .......................................................................... reporting
    def to_dict(self) -> dict:
        return {"hole_offset_mm": self.hole_offset_m * 1e3,
                "hole_offset_mm_sd": self.sd["hole_offset_m"] * 1e3,
                "fwhm_along_mm": self.fwhm_along_m * 1e3,
                "fwhm_along_mm_sd": self.sd["fwhm_along_m"] * 1e3,
                "relaxation_fraction": self.relaxation_fraction,
                "relaxation_fraction_sd": self.sd["relaxation_fraction"],
                "relaxation_tau_s": self.relaxation_tau_s,
                "relaxation_tau_s_sd": self.sd["relaxation_tau_s"],
                "tau_identified": self.tau_identified,
                "gains": self.gains.tolist(), "gains_sd": self.gains_sd.tolist(),
                "baselines_pa": self.baselines_pa.tolist(),
                "baselines_pa_sd": self.baselines_pa_sd.tolist(),
                "loaded": [bool(b) for b in self.loaded], "channels": self.channels,
                "residual_sd_pa": self.residual_sd_pa, "n_samples": self.n_samples,
                "n_rejected": self.n_rejected,
                "fitted_on": self.fitted_on, "before": self.before, "after": self.after,
                "optimizer": self.optimizer, "identified": self.identified(),
                "not_identified": {k: v for k, v in self.not_identified.items() if v},
                "gains_identified": [] if self.gains_identified is None else
                [bool(b) for b in self.gains_identified],
                "lags_s": list(self.lags_s), "lags_on_bound": list(self.lags_on_bound)}

    def table(self, holdout: dict | None = None) -> str:
        """A plain-text report: the parameters with their sd, then nRMSE per channel."""
        d = self.to_dict()
        p0 = self.base_array.params
        def why(name: str) -> str:
            reason = self.not_identified.get(name, "")
            return f"  (not identified: {reason})" if reason else ""

        lines = ["strip parameters        twin default     fitted (+- 1 sd)",
                 f"hole offset (mm)        {p0.layout.hole_offset_m * 1e3:12.3f}     "
                 f"{d['hole_offset_mm']:.3f} +- {d['hole_offset_mm_sd']:.3f}"
                 + why("hole_offset_m"),
                 f"kernel fwhm along (mm)  {p0.fwhm_along_m * 1e3:12.3f}     "
                 f"{d['fwhm_along_mm']:.3f} +- {d['fwhm_along_mm_sd']:.3f}"
                 + why("fwhm_along_m"),
                 f"relaxation fraction     {p0.relaxation_fraction:12.4f}     "
                 f"{d['relaxation_fraction']:.4f} +- {d['relaxation_fraction_sd']:.4f}"
                 + why("relaxation_fraction"),
                 f"relaxation tau (s)      {p0.relaxation_tau_s:12.3f}     "
                 f"{d['relaxation_tau_s']:.3f} +- {d['relaxation_tau_s_sd']:.3f}"
                 + why("relaxation_tau_s"),
                 f"residual sd {self.residual_sd_pa:.1f} Pa over {self.n_samples} samples "
                 f"({self.n_rejected} outliers left out)"]
        if any(self.lags_s):
            lines.append("alignment (real stream moved earlier, s): " + ", ".join(
                f"{lag:+.3f}" + (" (on its bound)" if b else "")
                for lag, b in zip(self.lags_s, self.lags_on_bound, strict=True)))
        lines.append("")
        sets = [("fit", self.before["combined"], self.after["combined"])]
        if holdout is not None:
            sets.append(("holdout", holdout["before"], holdout["after"]))
        head = "taxel gain (+- sd)    baseline Pa (+- sd)   " + "  ".join(
            f"{name + ' before':>14} {name + ' after':>13}" for name, _, _ in sets)
        lines.append(head)
        for c in range(self.gains.size):
            mark = "*" if not self.loaded[c] else "" if self.gains_identified is None or \
                self.gains_identified[c] else "?"
            row = (f"{c + 1:5d} {self.gains[c]:6.3f} +- {self.gains_sd[c]:5.3f}{mark:1} "
                   f"{self.baselines_pa[c]:10.1f} +- {self.baselines_pa_sd[c]:6.1f}   ")
            row += "  ".join(f"{b['nrmse_per_channel'][c]:14.4f} {a['nrmse_per_channel'][c]:13.4f}"
                             if b["loaded"][c] else f"{'not loaded':>28}" for _, b, a in sets)
            lines.append(row + ("" if c in self.channels else "  (not used)"))
        lines.append("all " + " " * 41 + "  ".join(f"{b['nrmse']:14.4f} {a['nrmse']:13.4f}"
                                                     for _, b, a in sets))
        lines.append("nRMSE (twinmode.trace_metrics): RMSE / range of the taxel's real trace;")
        lines.append("'all': the median over the loaded taxels in use")
        lines.append("* gain held at the unit's (taxel hardly loaded)")
        lines.append(f"? gain fitted, not identified (sd over {IDENTIFIED_SD['gain']:.3f}, "
                     "or on a bound)")
        words = {"hole_offset_m": "hole offset", "fwhm_along_m": "kernel fwhm",
                 "relaxation_fraction": "relaxation fraction", "relaxation_tau_s": "tau"}
        gains = [] if self.gains_identified is None else \
            [c + 1 for c in np.flatnonzero(self.gains_identified)]
        told = [words[k] for k in NONLINEAR if not self.not_identified.get(k)]
        told += [f"the gains of taxels {', '.join(map(str, gains))}"] if gains else []
        untold = [words[k] for k in NONLINEAR if self.not_identified.get(k)]
        lines.append("the data identify: " + (", ".join(told) or "nothing")
                     + ("; not: " + ", ".join(untold) if untold else ""))
        return "\n".join(lines)

    # .......................................................................... params file
    def save_params(self, path: str | os.PathLike[str], force: bool = True,
                    source: str | None = None, contact: ContactFit | None = None) -> Path:
        """Write the params TOML (its format: :mod:`twinmode.calibrate`), atomically; with
        ``contact`` (a :func:`twinmode.calibrate.contact.fit_contact` result) its [contact]
        table too."""
        from common import __version__
        from twin.taxels import UNIT_SEED

        d = self.to_dict()
        src = source or f"etroll calibrate (twinmode.calibrate.fit_sensor), etroll {__version__}"
        sensor = {"source": src, "fitted_on": self.fitted_on, "unit_seed": UNIT_SEED}
        for key in ("hole_offset_mm", "fwhm_along_mm", "relaxation_fraction",
                    "relaxation_tau_s", "gains", "baselines_pa"):
            sensor |= {key: d[key], key + "_sd": d[key + "_sd"]}
        sensor["loaded"] = d["loaded"]
        comb_b, comb_a = self.before["combined"], self.after["combined"]
        doc = {"sensor": sensor, "fit": {  # informative, not read back
            "tau_identified": self.tau_identified, "identified": self.identified(),
            "lags_s": d["lags_s"], "residual_sd_pa": self.residual_sd_pa,
            "n_samples": self.n_samples, "n_rejected": self.n_rejected,
            "channels": self.channels, "nrmse_before": comb_b["nrmse"],
            "nrmse_after": comb_a["nrmse"]}}
        if contact is not None:  # friction coefficients, 1 (fit_contact)
            doc["contact"] = {"identified": contact.identified}
            for key, (v, sd) in contact.values().items():
                doc["contact"] |= {key: v, key + "_sd": sd}
        return write_params(path, doc, force=force)


def session_metrics(s: PreparedSession, predicted: np.ndarray) -> dict:
    """The shared definitions (twinmode.trace_metrics): per channel, RMSE / range of the real
    trace over the compared (valid) samples; a channel is loaded when that range reaches
    LOADED_PA; the session's figure is the median over its loaded used channels."""
    from twinmode.trace_metrics import loaded, nrmse

    real = np.where(s.valid, s.real, np.nan)
    pred = np.where(s.valid, predicted, np.nan)
    per = nrmse(real, pred)
    with warnings.catch_warnings():  # a channel with no valid sample: NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        rmse = np.sqrt(np.nanmean((real - pred) ** 2, axis=0))
    is_loaded = loaded(real, LOADED_PA)
    counted = [c for c in s.used if is_loaded[c] and math.isfinite(per[c])]
    return {"nrmse": float(np.median(per[counted])) if counted else math.nan,
            "nrmse_per_channel": per.tolist(), "rmse_pa_per_channel": rmse.tolist(),
            "loaded": [bool(v) for v in is_loaded], "counted": counted}


def pooled_metrics(per_session: list[dict]) -> dict:
    """Sessions pooled: the median over every session's loaded used channels; per channel, the
    median over the sessions that loaded it."""
    pooled = [m["nrmse_per_channel"][c] for m in per_session for c in m["counted"]]
    per = np.array([m["nrmse_per_channel"] for m in per_session], dtype=float)
    mask = np.array([[m["loaded"][c] for c in range(per.shape[1])] for m in per_session])
    with warnings.catch_warnings():  # a channel no session loaded: NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        per_channel = np.nanmedian(np.where(mask, per, np.nan), axis=0)
    return {"nrmse": float(np.median(pooled)) if pooled else math.nan,
            "nrmse_per_channel": per_channel.tolist(),
            "loaded": mask.any(axis=0).tolist(), "n_counted": len(pooled)}

