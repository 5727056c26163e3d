"""From recorded strip contacts to the twelve taxel traces of a roll (engine-free).

contacts (T, K, 3) -> one contact patch per sample (a convex object touches the flat strip in one
patch) -> spatial response (Pa) -> relaxation -> drift -> chip (baseline, noise, ceiling,
quantum) -> raw (T, 12) Pa -> calibration -> calibrated (T, 12) N -> moving average.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from twin.sensor import (
    BarometerArray,
    BarometerParams,
    Calibration,
    calibrate,
    drift,
    moving_average,
    relax,
)
from urdf.spec import resolve_object

#: Seed of "our" virtual TakkStrip pair: the one physical unit every roll is sensed with, as in
#: the paper's one gripper (its taxel-to-taxel gain and baseline spread are drawn from it).
UNIT_SEED = 2024


@functools.lru_cache(maxsize=8)
def unit(params: BarometerParams | None = None, seed: int = UNIT_SEED
         ) -> tuple[BarometerArray, Calibration]:
    """The virtual unit for ``seed`` and its calibration (paper III-B), cached."""
    array = BarometerArray.manufactured(params or BarometerParams(),
                                        np.random.default_rng([seed, 0]))
    return array, calibrate(array, np.random.default_rng([seed, 1]))


@dataclass(frozen=True)
class Patches:
    """One contact patch per sample, in the strip frame (arrays of shape (T,))."""

    along_lo_m: np.ndarray
    along_hi_m: np.ndarray
    cop_m: np.ndarray
    across_lo_m: np.ndarray
    across_hi_m: np.ndarray
    force_n: np.ndarray


def contact_patches(strip_contacts: np.ndarray, across_extent_m: tuple[float, float] | np.ndarray
                    ) -> Patches:
    """Patches from padded contact points (T, K, 3) = (along, across, force).

    Along, the patch spans the contact points (a line contact's points coincide; a face's lie at
    its edges) with its centre of pressure at their force-weighted mean. Across, the load covers
    ``across_extent_m`` (the object's length over the strip's width): PyBullet's manifold puts
    its points anywhere along the line of contact, not at its ends."""
    c = np.asarray(strip_contacts, dtype=float)
    f = c[..., 2]
    touching = f > 0
    total = f.sum(axis=-1)
    safe = np.where(total > 0, total, 1.0)
    cop = (c[..., 0] * f).sum(axis=-1) / safe
    big = np.finfo(float).max
    lo = np.where(touching, c[..., 0], big).min(axis=-1)
    hi = np.where(touching, c[..., 0], -big).max(axis=-1)
    none = total <= 0
    lo, hi, cop = (np.where(none, 0.0, x) for x in (lo, hi, cop))
    ext = np.broadcast_to(np.asarray(across_extent_m, dtype=float), (c.shape[0], 2))
    return Patches(lo, hi, cop, ext[:, 0].copy(), ext[:, 1].copy(), np.where(none, 0.0, total))


@dataclass
class TaxelTraces:
    """The sensed taxel traces of one roll."""

    raw_pa: np.ndarray  # (T, n) chip output, absolute Pa
    calibrated_n: np.ndarray  # (T, n) N, through the paper's linear calibration
    filtered_n: np.ndarray  # (T, n) N, moving average of 20 samples (paper Fig. 10)
    used_channels: tuple[int, ...]
    calibration: Calibration
    params: BarometerParams
    gains: np.ndarray
    rate_hz: float

    def summary(self) -> dict:
        used = list(self.used_channels)
        peak = self.filtered_n[:, used].max(axis=0)
        return {"taxel_peak_n": [round(float(x), 3) for x in peak],
                "taxel_saturated_samples": int((self.raw_pa >= self.params.ceiling_pa).sum())}

    def as_file_dict(self) -> dict:
        cal = self.calibration
        return {
            "raw": (self.raw_pa.astype(np.float64), "Pa", "chip output, absolute, 12 channels"),
            "calibrated": (self.calibrated_n.astype(np.float32), "N", "linear calibration"),
            "filtered": (self.filtered_n.astype(np.float32), "N", "moving average, 20 samples"),
            "used_channels": (np.asarray(self.used_channels, np.int8), "1",
                              "0-based channels the paper used (the middle ten)"),
            "calibration_slope": (cal.slope_pa_per_n, "Pa/N", "per-taxel fit"),
            "calibration_intercept": (cal.intercept_pa, "Pa", "per-taxel fit"),
            "calibration_r2": (cal.r_squared, "1", "per-taxel fit"),
            "gains": (self.gains, "1", "this unit's relative taxel gains"),
        }


def sense(strip_contacts: np.ndarray, across_extent_m, array: BarometerArray,
          calibration: Calibration, rng: np.random.Generator | None, rate_hz: float = 45.0,
          relaxation: bool = True, with_drift: bool = True) -> TaxelTraces:
    """Run every stage on a recorded contact trace."""
    p = array.params
    patches = contact_patches(strip_contacts, across_extent_m)
    pressure = array.pressure_patches(patches.along_lo_m, patches.along_hi_m, patches.cop_m,
                                      patches.across_lo_m, patches.across_hi_m, patches.force_n)
    if relaxation:
        pressure = relax(pressure, p, rate_hz)
    if with_drift and rng is not None:
        pressure = pressure + drift(pressure.shape[0], p, rng, rate_hz)
    raw = array.digitize(pressure, rng)
    cal = calibration.apply(raw)
    return TaxelTraces(raw_pa=raw, calibrated_n=cal,
                       filtered_n=moving_average(cal, p.filter_window),
                       used_channels=p.used_channels, calibration=calibration, params=p,
                       gains=array.gains.copy(), rate_hz=rate_hz)


def across_extent(object_y_m: float, object_length_m: float, strip_width_m: float
                  ) -> tuple[float, float]:
    """Where along +y the object covers the strip: its length clipped to the strip's width."""
    lo = max(object_y_m - object_length_m / 2, -strip_width_m / 2)
    hi = min(object_y_m + object_length_m / 2, strip_width_m / 2)
    return (lo, max(lo, hi))


def sense_roll(roll, array: BarometerArray | None = None, calibration: Calibration | None = None,
               relaxation: bool = True, noise: bool = True) -> TaxelTraces:
    """Taxel traces for a :class:`twin.roll.Roll`, noise seeded by the roll's seed."""
    if array is None or calibration is None:
        array, calibration = unit()
    obj = resolve_object(roll.config.object_name)
    ys = roll.object_pos_m[:, 1]
    ext = np.array([across_extent(float(y), obj.height_m, array.params.strip_width_m)
                    for y in ys])
    rng = np.random.default_rng([roll.config.seed, 1]) if noise else None
    return sense(roll.strip_contacts, ext, array, calibration, rng, roll.rate_hz,
                 relaxation=relaxation, with_drift=noise)
