"""The dataset layout, and reading, summarising and checking datasets.

``FILE.h5`` (what the user opens) holds, at these paths, virtual datasets over the shards in
``FILE.h5.shards/`` (N rolls, S samples padded, C = 12 taxels)::

    /raw            (N, S, C) float32  Pa   chip output (NaN past a roll's length)
    /calibrated     (N, S, C) float32  N    through the unit's calibration
    /length         (N,)      int32         samples in each roll
    /label          (N,)      int16         index into /label_names
    /status         (N,)      int8          0 ok, 1 failed (object lost), 2 truncated, -1 missing
    /phase          (N, S)    int8          Table I step of each sample (attrs phase_names)
    /theta          (N, S, 2) float32  rad  finger angles [sensing, rubber]
    /palm_width     (N, S)    float32  m
    /object_pos     (N, S, 3) float32  m
    /object_quat    (N, S, 4) float32       x, y, z, w
    /params/<name>  (N,) or (N, C)          every sampled parameter (units in attrs)
    /label_names    (K,)      str
    /calibration/{slope,intercept,r_squared}  (C,)  the unit's fit (Pa/N, Pa, 1)
    attrs: format, version, package_version, digest, config (JSON), n_rolls, samples,
           rate_hz, shard_size, complete, used_channels

Reading it takes plain h5py::

    import h5py
    with h5py.File("rolls.h5") as f:
        raw = f["raw"][:]                  # (N, S, 12)
        length, label = f["length"][:], f["label"][:]
        names = [n.decode() for n in f["label_names"][:]]
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

DATASET_FORMAT = "etroll-dataset"
SHARD_FORMAT = "etroll-dataset-shard"
DATASET_VERSION = 1
RATE_HZ = 45.0


@dataclass(frozen=True)
class Field:
    name: str
    shape: tuple  # per roll; "S" samples, "C" taxels
    dtype: Any
    fill: Any
    unit: str
    group: str = ""  # "params" for sampled parameters


_F32NAN = np.float32(np.nan)
ROLL_FIELDS: tuple[Field, ...] = (
    Field("raw", ("S", "C"), np.float32, _F32NAN, "Pa"),
    Field("calibrated", ("S", "C"), np.float32, _F32NAN, "N"),
    Field("length", (), np.int32, 0, "samples"),
    Field("label", (), np.int16, -1, "1"),
    Field("status", (), np.int8, -1, "1"),
    Field("phase", ("S",), np.int8, -1, "1"),
    Field("theta", ("S", 2), np.float32, _F32NAN, "rad"),
    Field("palm_width", ("S",), np.float32, _F32NAN, "m"),
    Field("object_pos", ("S", 3), np.float32, _F32NAN, "m"),
    Field("object_quat", ("S", 4), np.float32, _F32NAN, "1"),
    Field("x0_m", (), np.float64, np.nan, "m", "params"),
    Field("angle0_rad", (), np.float64, np.nan, "rad", "params"),
    Field("object_friction", (), np.float64, np.nan, "1", "params"),
    Field("strip_friction", (), np.float64, np.nan, "1", "params"),
    Field("rubber_friction", (), np.float64, np.nan, "1", "params"),
    Field("mass_scale", (), np.float64, np.nan, "1", "params"),
    Field("push_torque_nm", (), np.float64, np.nan, "N m", "params"),
    Field("noise_pa", (), np.float64, np.nan, "Pa", "params"),
    Field("taxel_gain", ("C",), np.float64, np.nan, "1", "params"),
    Field("taxel_baseline_pa", ("C",), np.float64, np.nan, "Pa", "params"),
    Field("taxel_hole_m", ("C",), np.float64, np.nan, "m", "params"),
    Field("duration_s", (), np.float64, np.nan, "s", "params"),
    Field("rotation_deg", (), np.float64, np.nan, "deg", "params"),
    Field("max_slip_mm", (), np.float64, np.nan, "mm", "params"),
    Field("object_mass_kg", (), np.float64, np.nan, "kg", "params"),
)
N_TAXELS = 12


class DatasetError(ValueError):
    """The file is not a (complete, intact) E-TRoll dataset; the message says what is wrong."""


def max_samples() -> int:
    """Padded length S: the Table I procedure's nominal duration plus 10 s of margin."""
    from twin.procedure import TABLE_I

    return int(math.ceil((TABLE_I.nominal_duration_s() + 10.0) * RATE_HZ))


def shard_dir(out: Path) -> Path:
    return out.with_name(out.name + ".shards")


def shard_name(k: int) -> str:
    return f"shard-{k:06d}.h5"


def shard_bounds(n: int, size: int) -> list[tuple[int, int]]:
    return [(s, min(s + size, n)) for s in range(0, n, size)]


def field_shape(f: Field, n: int, samples: int, n_taxels: int = N_TAXELS) -> tuple[int, ...]:
    """Shape of field ``f`` for ``n`` rolls padded to ``samples``."""
    return (n, *(samples if d == "S" else n_taxels if d == "C" else d for d in f.shape))


def _path(f: Field) -> str:
    return f"{f.group}/{f.name}" if f.group else f.name


def write_master(out: Path, cfg, shard_size: int, samples: int, complete: bool) -> None:
    """(Re)write the master file of virtual datasets over every shard, atomically."""
    from common import __version__
    from common.files import write_hdf5_atomically
    from twin.procedure import TABLE_I
    from twin.taxels import unit

    n = cfg.n_rolls
    bounds = shard_bounds(n, shard_size)
    rel = shard_dir(out).name
    _, cal = unit()

    def fill(f: h5py.File) -> None:
        f.attrs["format"] = DATASET_FORMAT
        f.attrs["version"] = DATASET_VERSION
        f.attrs["package_version"] = __version__
        f.attrs["digest"] = cfg.digest()
        f.attrs["config"] = json.dumps(cfg.to_dict(), sort_keys=True)
        f.attrs["n_rolls"] = n
        f.attrs["samples"] = samples
        f.attrs["rate_hz"] = RATE_HZ
        f.attrs["shard_size"] = shard_size
        f.attrs["n_shards"] = len(bounds)
        f.attrs["complete"] = complete
        f.attrs["used_channels"] = np.arange(1, 11)
        f.attrs["phase_names"] = json.dumps([p.name for p in TABLE_I.phases])
        f.attrs["doc"] = __doc__
        for fld in ROLL_FIELDS:
            shape = field_shape(fld, n, samples)
            layout = h5py.VirtualLayout(shape=shape, dtype=fld.dtype)
            for k, (s, e) in enumerate(bounds):
                layout[s:e] = h5py.VirtualSource(f"{rel}/{shard_name(k)}", fld.name,
                                                 shape=(e - s, *shape[1:]))
            ds = f.create_virtual_dataset(_path(fld), layout, fillvalue=fld.fill)
            ds.attrs["unit"] = fld.unit
        names = [c.name for c in cfg.classes]
        f.create_dataset("label_names", data=np.array(names, dtype=h5py.string_dtype()))
        g = f.create_group("calibration")
        g["slope"], g["intercept"], g["r_squared"] = (cal.slope_pa_per_n, cal.intercept_pa,
                                                      cal.r_squared)
        g["slope"].attrs["unit"] = "Pa/N"
        g["intercept"].attrs["unit"] = "Pa"
        g.attrs["masses_kg"] = np.asarray(cal.masses_kg)

    write_hdf5_atomically(out, fill)


# ------------------------------------------------------------------ reading
def _open(path: str | os.PathLike[str]) -> h5py.File:
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: no such file")
    try:
        f = h5py.File(p, "r")
    except OSError:
        raise DatasetError(f"{p}: not an HDF5 file (truncated or foreign)") from None
    if f.attrs.get("format") != DATASET_FORMAT:
        f.close()
        raise DatasetError(f"{p}: an HDF5 file but not an E-TRoll dataset (no format attribute "
                           f"{DATASET_FORMAT!r})")
    return f


def info(path: str | os.PathLike[str]) -> dict:
    """A summary of a dataset: size, classes, completeness, lengths, parameters."""
    with _open(path) as f:
        cfg = json.loads(f.attrs["config"])
        status = f["status"][:]
        length = f["length"][:]
        label = f["label"][:]
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["label_names"][:]]
        ok = status == 0
        out = {
            "file": str(path), "rolls": int(f.attrs["n_rolls"]),
            "complete": bool(f.attrs["complete"]) and bool((status >= 0).all()),
            "done": int((status >= 0).sum()), "failed": int((status == 1).sum()),
            "truncated": int((status == 2).sum()),
            "classes": {n: int((label[ok] == i).sum()) for i, n in enumerate(names)},
            "samples_padded": int(f.attrs["samples"]), "rate_hz": float(f.attrs["rate_hz"]),
            "shards": int(f.attrs["n_shards"]), "seed": cfg["seed"],
            "package_version": str(f.attrs["package_version"]), "digest": str(f.attrs["digest"]),
        }
        if ok.any():
            d = length[ok] / float(f.attrs["rate_hz"])
            out["length_samples"] = [int(length[ok].min()), int(length[ok].max())]
            out["duration_s"] = [round(float(d.min()), 2), round(float(d.max()), 2)]
        varied = {}
        for fld in ROLL_FIELDS:
            if fld.group == "params" and fld.shape == ():
                v = f[_path(fld)][:][ok]
                if v.size and np.nanmax(v) > np.nanmin(v):
                    varied[fld.name] = [float(np.nanmin(v)), float(np.nanmax(v))]
        out["varied"] = varied
    return out


def check(path: str | os.PathLike[str]) -> list[str]:
    """Everything wrong with a dataset, one line each (empty: it is complete and intact)."""
    problems: list[str] = []
    try:
        f = _open(path)
    except DatasetError as e:
        return [str(e)]
    with f:
        n = int(f.attrs["n_rolls"])
        size = int(f.attrs["shard_size"])
        sdir = shard_dir(Path(path))
        for k, (s, e) in enumerate(shard_bounds(n, size)):
            sp = sdir / shard_name(k)
            if not sp.exists():
                problems.append(f"shard {sp.name} (rolls {s}-{e - 1}) is missing")
                continue
            try:
                with h5py.File(sp, "r") as g:
                    if g.attrs.get("digest") != f.attrs["digest"] or not g.attrs.get("complete"):
                        problems.append(f"shard {sp.name} belongs to another dataset or is "
                                        "incomplete")
                        continue
                    for fld in ROLL_FIELDS:
                        g[fld.name][...]  # reads every chunk: catches truncation/corruption
            except (OSError, KeyError) as err:
                problems.append(f"shard {sp.name} is unreadable ({type(err).__name__}: {err})")
        if not problems:
            status = f["status"][:]
            length = f["length"][:]
            if not f.attrs["complete"]:
                problems.append("the generator did not finish: rerun the same command to resume")
            if (status < 0).any():
                problems.append(f"{int((status < 0).sum())} rolls missing")
            ok = status == 0
            raw = f["raw"]
            for i in np.flatnonzero(ok)[:: max(1, int(ok.sum()) // 64)]:  # spot check rows
                row = raw[i, : length[i] + 1]
                if np.isnan(row[: length[i]]).any() or (length[i] < row.shape[0]
                                                        and not np.isnan(row[length[i]]).all()):
                    problems.append(f"roll {i}: raw trace does not match its length")
                    break
    return problems


def load(path: str | os.PathLike[str], fields: tuple[str, ...] = ("calibrated", "length",
                                                                  "label", "status")) -> dict:
    """Arrays of a dataset as numpy, plus label names and the config."""
    with _open(path) as f:
        out: dict[str, Any] = {}
        by_name = {fl.name: fl for fl in ROLL_FIELDS}
        for name in fields:
            out[name] = f[_path(by_name[name])][:]
        out["label_names"] = [n.decode() if isinstance(n, bytes) else str(n)
                              for n in f["label_names"][:]]
        out["config"] = json.loads(f.attrs["config"])
        out["rate_hz"] = float(f.attrs["rate_hz"])
        out["used_channels"] = np.asarray(f.attrs["used_channels"])
    return out
