"""Calibrated parameters in a dataset: a params file (``etroll calibrate``) held by value.

:class:`CalibratedParams` is the content of a params TOML (twinmode.calibrate's format: the strip's
hole offset, kernel fwhm, relaxation, per-taxel gains and baselines, their one-sd
uncertainties, the optional ``[contact]`` frictions), read and validated by twin.params
(:func:`~twin.params.load_params`, :func:`~twin.params.load_params_sd`,
:func:`~twin.params.load_contact`). A dataset's config stores it whole
(:meth:`CalibratedParams.to_dict`), so the dataset is reproducible without the file and its
digest changes with any value in it.

Each roll's strip (and frictions) follows from :meth:`CalibratedParams.draw`: with a spread
``K`` every value is drawn from a normal distribution about the calibrated value with sd
``K x`` the file's sd (an sd not identified, nan, or infinite: the value is held), clipped to
the ranges :func:`~twin.params.load_params` accepts; ``K = 0`` gives the calibrated values
exactly. :meth:`CalibratedParams.array` builds the strip as :func:`twin.params.load_params`
does, so ``etroll roll --params P`` and ``etroll augment --params P`` sense with the same one.
"""

from __future__ import annotations

import functools
import math
import os
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

#: The strip's scalar values, in draw order (units in the names, as in the params file).
STRIP_KEYS = ("hole_offset_mm", "fwhm_along_mm", "relaxation_fraction", "relaxation_tau_s")


def _sd(v: float) -> float | None:
    """A stated sd, or None when it is not identified (nan) or unbounded (inf)."""
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass(frozen=True)
class CalibratedParams:
    """The content of a params file: values and one-sd uncertainties (None: not identified)."""

    hole_offset_mm: float
    fwhm_along_mm: float
    relaxation_fraction: float
    relaxation_tau_s: float
    gains: tuple[float, ...]  # relative to the twin's unit of ``unit_seed``
    baselines_pa: tuple[float, ...]
    hole_offset_mm_sd: float | None = None
    fwhm_along_mm_sd: float | None = None
    relaxation_fraction_sd: float | None = None
    relaxation_tau_s_sd: float | None = None
    gains_sd: tuple[float | None, ...] = ()
    baselines_pa_sd: tuple[float | None, ...] = ()
    # [contact]: (name, value, sd) for the frictions that apply (twin.params.CONTACT_KEYS)
    contact: tuple[tuple[str, float, float | None], ...] = ()
    unit_seed: int = 0
    source: str | None = None
    fitted_on: tuple[str, ...] = ()
    file: str | None = None  # where it was read from: informative, not part of the digest

    # ...................................................................... reading, storing
    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> CalibratedParams:
        """Read and validate a params file; ValueError (one line naming the file) if bad."""
        from twin.params import load_contact, load_params, load_params_sd
        from twin.taxels import UNIT_SEED

        array = load_params(path)  # validates the whole file ([sensor] and [contact])
        sd = load_params_sd(path)
        contact = load_contact(path)
        try:
            sensor = tomllib.loads(Path(path).read_text())["sensor"]
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, KeyError) as e:
            raise ValueError(f"{path}: not a params TOML ({e})") from None
        return cls(
            hole_offset_mm=float(sensor["hole_offset_mm"]),
            fwhm_along_mm=float(sensor["fwhm_along_mm"]),
            relaxation_fraction=float(sensor["relaxation_fraction"]),
            relaxation_tau_s=float(sensor.get("relaxation_tau_s", array.params.relaxation_tau_s)),
            gains=tuple(float(g) for g in sensor["gains"]),
            baselines_pa=tuple(float(b) for b in sensor["baselines_pa"]),
            **{k + "_sd": _sd(sd[k]) for k in STRIP_KEYS},
            gains_sd=tuple(_sd(v) for v in sd["gains"]),
            baselines_pa_sd=tuple(_sd(v) for v in sd["baselines_pa"]),
            contact=tuple((k, float(v), _sd(s)) for k, (v, s) in contact.items()),
            unit_seed=int(sensor.get("unit_seed", UNIT_SEED)),
            source=sensor.get("source"),
            fitted_on=tuple(sensor.get("fitted_on", ())),
            file=str(path),
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data (no NaN: an sd not identified is null)."""
        d: dict[str, Any] = {
            k: getattr(self, k) for k in (*STRIP_KEYS, *(k + "_sd" for k in STRIP_KEYS))
        }
        for k in ("gains", "baselines_pa", "gains_sd", "baselines_pa_sd", "fitted_on"):
            d[k] = list(getattr(self, k))
        d["contact"] = {name: {"value": v, "sd": sd} for name, v, sd in self.contact}
        d.update(unit_seed=self.unit_seed, source=self.source, file=self.file)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CalibratedParams:
        """From :meth:`to_dict` (a dataset's stored config)."""
        d = dict(d)
        for k in ("gains", "baselines_pa", "gains_sd", "baselines_pa_sd", "fitted_on"):
            d[k] = tuple(d.get(k, ()))
        d["contact"] = tuple(
            (name, float(c["value"]), c.get("sd")) for name, c in d.get("contact", {}).items()
        )
        return cls(**d)

    def without_contact(self, names) -> CalibratedParams:
        """These params with the named frictions left out (the config sets them itself)."""
        return replace(self, contact=tuple(c for c in self.contact if c[0] not in set(names)))

    @property
    def contact_values(self) -> dict[str, float]:
        return {name: v for name, v, _ in self.contact}

    # ...................................................................... the strip
    def values(self) -> dict[str, Any]:
        """The calibrated values, as :meth:`draw` returns them (spread 0)."""
        out: dict[str, Any] = {k: getattr(self, k) for k in STRIP_KEYS}
        out["gains"] = np.asarray(self.gains, dtype=float)
        out["baselines_pa"] = np.asarray(self.baselines_pa, dtype=float)
        out.update(self.contact_values)
        return out

    def draw(self, spread: float, rng: np.random.Generator) -> dict[str, Any]:
        """One roll's values: each one normal about its calibrated value with sd ``spread`` x
        the stated sd (None: held at the value), clipped to the ranges load_params accepts.
        Always the same number of draws in the same order (strip scalars, gains, baselines,
        every contact key), so an sd or a friction present or not never shifts the others."""
        from twin.params import CONTACT_KEYS, GAIN_RANGE, RANGES

        n = len(self.gains)
        z = rng.standard_normal(len(STRIP_KEYS) + 2 * n + len(CONTACT_KEYS))
        out = self.values()
        if spread == 0:
            return out

        def around(value, sd, zz, lo, hi):
            return value if sd is None else float(np.clip(value + spread * sd * zz, lo, hi))

        for i, k in enumerate(STRIP_KEYS):
            out[k] = around(getattr(self, k), getattr(self, k + "_sd"), z[i], *RANGES[k])
        j = len(STRIP_KEYS)
        bp = self.base_array().params
        out["gains"] = np.array(
            [
                around(g, s, zz, *GAIN_RANGE)
                for g, s, zz in zip(self.gains, self._sds("gains"), z[j : j + n], strict=True)
            ]
        )
        out["baselines_pa"] = np.array(
            [
                around(b, s, zz, bp.floor_pa, bp.ceiling_pa)
                for b, s, zz in zip(
                    self.baselines_pa, self._sds("baselines_pa"), z[j + n : j + 2 * n], strict=True
                )
            ]
        )
        sds = {name: sd for name, _, sd in self.contact}
        for zz, (name, (lo, hi)) in zip(z[j + 2 * n :], CONTACT_KEYS.items(), strict=True):
            if name in sds:
                out[name] = around(out[name], sds[name], zz, lo, hi)
        return out

    def _sds(self, key: str) -> tuple[float | None, ...]:
        sds = getattr(self, key + "_sd")
        return sds if len(sds) == len(self.gains) else (None,) * len(self.gains)

    def base_array(self):
        """The twin's unit the gains are relative to."""
        from twin.taxels import unit

        return unit(seed=self.unit_seed)[0]

    def array(self, values: dict[str, Any] | None = None):
        """The strip (:class:`twin.sensor.BarometerArray`) for ``values`` (default: the calibrated
        ones), built as :func:`twin.params.load_params` builds it."""
        from twin.sensor import BarometerArray

        v = self.values() if values is None else values
        base = self.base_array()
        bp = base.params
        layout = replace(bp.layout, hole_offset_m=float(v["hole_offset_mm"]) * 1e-3)
        params = replace(
            bp,
            layout=layout,
            fwhm_along_m=float(v["fwhm_along_mm"]) * 1e-3,
            relaxation_fraction=float(v["relaxation_fraction"]),
            relaxation_tau_s=float(v["relaxation_tau_s"]),
        )
        return BarometerArray(
            params,
            base.gains * np.asarray(v["gains"], dtype=float),
            np.asarray(v["baselines_pa"], dtype=float),
            params.layout.holes_along_strip(),
        )

    def calibration(self):
        """The calibrated strip's calibration (the paper's weights), as
        :func:`twin.params.apply_params_to_unit` computes it; one per dataset."""
        return _calibration(self)


@functools.lru_cache(maxsize=4)
def _calibration(p: CalibratedParams):
    from twin.sensor import calibrate
    from twin.taxels import UNIT_SEED

    return calibrate(p.array(), np.random.default_rng([UNIT_SEED, 1]))


def params_stream(sensor_ss: np.random.SeedSequence) -> np.random.SeedSequence:
    """The stream a roll's calibrated values are drawn from: the first child of its sensor-unit
    stream (twin.seeds.roll_streams), so it depends on (seed, index) only and leaves the
    existing streams as they were."""
    return np.random.SeedSequence(
        sensor_ss.entropy, spawn_key=(*sensor_ss.spawn_key, 0), pool_size=sensor_ss.pool_size
    )
