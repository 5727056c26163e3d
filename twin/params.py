"""The params file: the strip's (and the contact's) parameters as a TOML that every command
takes with ``--params`` (``etroll roll``, ``augment``, ``twin``), whoever wrote it (``etroll
calibrate`` from twin sessions, twinmode.calibrate; ``etroll sensor fit`` from a probe
recording, twin.sensorfit): written (:func:`write_params`, tomli_w) and read and validated
here, one way.

Layout::

    [sensor]    hole_offset_mm, fwhm_along_mm, relaxation_fraction, relaxation_tau_s (optional),
                gains (one per taxel, relative to the twin's unit), baselines_pa, and each one's
                ``*_sd``; source, fitted_on, unit_seed, loaded (optional, informative)
    [contact]   strip_friction, rubber_friction (and ``*_sd``, ``identified``): optional
    [fit]       informative (how the fit went)
"""

from __future__ import annotations

import math
import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from twin.sensor import BarometerArray, BarometerParams, Calibration, calibrate

#: Range of a gain a params file may hold, relative to the unit (load_params checks it).
GAIN_RANGE = (0.05, 20.0)


def params_with(base: BarometerParams, x: np.ndarray) -> BarometerParams:
    """``base`` with the nonlinear parameters ``x`` (hole mm, fwhm mm, r, tau s)."""
    layout = replace(base.layout, hole_offset_m=float(x[0]) * 1e-3)
    return replace(base, layout=layout, fwhm_along_m=float(x[1]) * 1e-3,
                   relaxation_fraction=float(x[2]), relaxation_tau_s=float(x[3]))


# ------------------------------------------------------------------------------ params file
REQUIRED = ("hole_offset_mm", "fwhm_along_mm", "relaxation_fraction", "gains", "baselines_pa")
OPTIONAL = ("relaxation_tau_s", "source", "fitted_on", "unit_seed", "loaded")
RANGES = {"hole_offset_mm": (-3.75, 3.75), "fwhm_along_mm": (0.5, 30.0),
           "relaxation_fraction": (0.0, 0.5), "relaxation_tau_s": (0.05, 120.0)}


def load_params(path: str | os.PathLike[str], base_array: BarometerArray | None = None
                ) -> BarometerArray:
    """The strip a params TOML describes, as a :class:`BarometerArray` the twin can use (the
    gains relative to ``base_array``, default the twin's unit). Validated: every required key,
    no unknown key, numbers finite and in range, one value per taxel; a ValueError naming the
    file and the key otherwise."""
    import tomllib

    from twin.taxels import UNIT_SEED, unit

    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such params file") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a directory, not a params file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"{path}: not a params TOML ({e})") from None
    extra_tables = set(data) - {"sensor", "fit", "contact"}
    if extra_tables:
        raise ValueError(f"{path}: unknown table(s) {sorted(extra_tables)}; expected [sensor]"
                         " and optionally [contact]")
    _contact_from(data, path)  # validated here too: a params file is good or refused whole
    sensor = data.get("sensor")
    if not isinstance(sensor, dict):
        raise ValueError(f"{path}: no [sensor] table")
    known = set(REQUIRED) | set(OPTIONAL)
    known |= {k + "_sd" for k in (*REQUIRED, "relaxation_tau_s")}
    unknown = sorted(set(sensor) - known)
    if unknown:
        raise ValueError(f"{path}: unknown key [sensor] {unknown[0]}")
    for k in REQUIRED:
        if k not in sensor:
            raise ValueError(f"{path}: missing key [sensor] {k}")
    if base_array is None:
        seed = sensor.get("unit_seed", UNIT_SEED)
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise ValueError(f"{path}: [sensor] unit_seed must be a whole number >= 0, got "
                             f"{seed!r}")
        base_array = unit(seed=seed)[0]
    bp = base_array.params
    n = bp.n_taxels

    def number(key: str) -> float:
        v = sensor[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"{path}: [sensor] {key} must be a finite number, got {v!r}")
        lo, hi = RANGES[key]
        if not lo <= v <= hi:
            raise ValueError(f"{path}: [sensor] {key} = {v!r} outside [{lo}, {hi}]")
        return float(v)

    def vector(key: str, lo: float, hi: float) -> np.ndarray:
        v = sensor[key]
        if not isinstance(v, list) or len(v) != n:
            got = len(v) if isinstance(v, list) else type(v).__name__
            raise ValueError(f"{path}: [sensor] {key} needs {n} values (one per taxel), got "
                             f"{got}")
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise ValueError(f"{path}: [sensor] {key}[{i}] must be a finite number, got "
                                 f"{x!r}")
            if not lo <= x <= hi:
                raise ValueError(f"{path}: [sensor] {key}[{i}] = {x!r} outside [{lo}, {hi}]")
        return np.asarray(v, dtype=float)

    for k in [k for k in sensor if k.endswith("_sd")]:
        v = sensor[k]
        vals = v if isinstance(v, list) else [v]
        if isinstance(v, list) and len(v) != n:
            raise ValueError(f"{path}: [sensor] {k} needs {n} values, got {len(v)}")
        if any(isinstance(x, bool) or not isinstance(x, int | float) or x < 0 for x in vals):
            raise ValueError(f"{path}: [sensor] {k} must be >= 0 (or nan), got {v!r}")
    if "loaded" in sensor and not (isinstance(sensor["loaded"], list) and
                                   len(sensor["loaded"]) == n and
                                   all(isinstance(b, bool) for b in sensor["loaded"])):
        raise ValueError(f"{path}: [sensor] loaded needs {n} true/false values")
    if "source" in sensor and not isinstance(sensor["source"], str):
        raise ValueError(f"{path}: [sensor] source must be a string")
    if "fitted_on" in sensor and not (isinstance(sensor["fitted_on"], list) and
                                      all(isinstance(x, str) for x in sensor["fitted_on"])):
        raise ValueError(f"{path}: [sensor] fitted_on must be a list of strings")
    hole = number("hole_offset_mm")
    fwhm = number("fwhm_along_mm")
    frac = number("relaxation_fraction")
    tau = number("relaxation_tau_s") if "relaxation_tau_s" in sensor else bp.relaxation_tau_s
    gains = vector("gains", *GAIN_RANGE)
    bases = vector("baselines_pa", bp.floor_pa, bp.ceiling_pa)
    params = params_with(bp, np.array([hole, fwhm, frac, tau]))
    return BarometerArray(params, base_array.gains * gains, bases,
                          params.layout.holes_along_strip())


def write_params(path: str | os.PathLike[str], document: dict, *, force: bool = True) -> Path:
    """Write a params file, atomically: ``document``'s tables (``sensor``, optionally
    ``contact`` and an informative ``fit``; a nested dict is a sub-table) as TOML by tomli_w,
    the one TOML writer. numpy arrays and scalars are written as TOML arrays and numbers;
    floats exactly (repr), nan and inf as TOML's ``nan`` and ``inf``."""
    import tomli_w

    from common.files import write_text_atomically

    return write_text_atomically(path, tomli_w.dumps(_plain(document)), force=force)


def _plain(v: object) -> object:
    """``v`` with numpy arrays as lists and numpy scalars as Python numbers and bools."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


#: Friction coefficient of a finger surface against the objects' PLA, 1 (PyBullet multiplies the
#: two surfaces' coefficients; the objects' is 1.0): from 0.3, hard or dusty rubber, to 3.0, a
#: soft tacky cast rubber (assumption from published elastomer-on-plastic values, whose static
#: coefficients run from about 0.3 to above 2). A fit or a params file outside is refused.
FRICTION_RANGE = (0.3, 3.0)
#: The contact parameters a params file may hold ([contact]), with their ranges (1).
CONTACT_KEYS = {"strip_friction": FRICTION_RANGE, "rubber_friction": FRICTION_RANGE}


def _contact_from(data: dict, path) -> dict[str, tuple[float, float]]:
    contact = data.get("contact", {})
    if not isinstance(contact, dict):
        raise ValueError(f"{path}: [contact] must be a table")
    known = set(CONTACT_KEYS) | {k + "_sd" for k in CONTACT_KEYS} | {"source", "fitted_on",
                                                                      "identified"}
    unknown = sorted(set(contact) - known)
    if unknown:
        raise ValueError(f"{path}: unknown key [contact] {unknown[0]}")
    out = {}
    for key, (lo, hi) in CONTACT_KEYS.items():
        if key not in contact:
            continue
        v, sd = contact[key], contact.get(key + "_sd", math.nan)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"{path}: [contact] {key} must be a finite number, got {v!r}")
        if not lo <= v <= hi:
            raise ValueError(f"{path}: [contact] {key} = {v!r} outside [{lo}, {hi}]")
        if isinstance(sd, bool) or not isinstance(sd, int | float) or sd < 0:
            raise ValueError(f"{path}: [contact] {key}_sd must be >= 0 (or nan), got {sd!r}")
        out[key] = (float(v), float(sd))
    return out


def load_contact(path: str | os.PathLike[str]) -> dict[str, tuple[float, float]]:
    """The contact parameters of a params file's ``[contact]`` table: ``{name: (value, sd)}``
    for the keys present (``CONTACT_KEYS``, friction coefficients, 1; sd nan when not
    identified); empty when the file has no ``[contact]``. The whole file is validated
    (:func:`load_params`), so a file accepted here is usable for the sensor too."""
    import tomllib

    load_params(path)
    return _contact_from(tomllib.loads(Path(path).read_text()), path)


def apply_params_to_unit(path: str | os.PathLike[str], base_array: BarometerArray | None = None
                         ) -> tuple[BarometerArray, Calibration]:
    """The fitted strip and its calibration (the paper's weights, III-B, with the unit's
    calibration noise stream), ready for :class:`twin.taxels.StreamingSensor` or
    :func:`twin.mirror.replay`'s ``sensor``."""
    from twin.taxels import UNIT_SEED

    array = load_params(path, base_array)
    return array, calibrate(array, np.random.default_rng([UNIT_SEED, 1]))


def load_params_sd(path: str | os.PathLike[str]) -> dict[str, float | np.ndarray]:
    """The one-sd uncertainties a params file states (``<key>_sd`` in [sensor]; nan where not
    identified or not given), in the file's units: ``hole_offset_mm``, ``fwhm_along_mm``,
    ``relaxation_fraction``, ``relaxation_tau_s`` (floats) and ``gains``, ``baselines_pa``
    ((n,) arrays). The file is validated whole (:func:`load_params`)."""
    import tomllib

    array = load_params(path)
    sensor = tomllib.loads(Path(path).read_text())["sensor"]
    n = array.params.n_taxels
    out: dict[str, float | np.ndarray] = {}
    for key in ("hole_offset_mm", "fwhm_along_mm", "relaxation_fraction", "relaxation_tau_s"):
        out[key] = float(sensor.get(key + "_sd", math.nan))
    for key in ("gains", "baselines_pa"):
        v = sensor.get(key + "_sd", [math.nan] * n)
        out[key] = np.asarray(v if isinstance(v, list) else [v] * n, dtype=float)
    return out
