"""The dataset layout: the master file, its shards, their fields and how they are packed.

``FILE.h5`` (what the user opens) holds, at these paths, virtual datasets over the finished
shards in ``FILE.h5.shards/`` (N rolls, S samples padded, C = 12 taxels)::

    /raw_counts     (N, S, C) int32    the chip output in counts of its quantum (attrs
                                       quantum_pa; -1 past a roll's length): raw Pa = counts x
                                       quantum_pa, the calibrated traces (raw - intercept) /
                                       slope, both computed on read (:data:`DERIVED`)
    /length         (N,)      int32         samples in each roll
    /label          (N,)      int16         index into /label_names
    /status         (N,)      int8          0 ok, 1 failed (object lost), 2 truncated, -1 missing
    /phase          (N, S)    int8          Table I step of each sample (attrs phase_names)
    /theta          (N, S, 2) int32    rad  finger angles [sensing, rubber], packed 1e-4
    /palm_width     (N, S)    int32    m    packed 1e-5
    /object_pos     (N, S, 3) int32    m    packed 1e-5
    /object_quat    (N, S, 4) int32         x, y, z, w, packed 1e-4
                    (packed: value = stored x attrs scale_factor, attrs _FillValue past a
                    roll's length; read as float32 through this module: :func:`unpack`)
    /params/<name>  (N,) or (N, C)          every sampled parameter (units in attrs)
    /label_names    (K,)      str
    /calibration/{slope,intercept,r_squared}  (C,)  the unit's fit (Pa/N, Pa, 1): the project's
                    unit, or the calibrated strip of a dataset made with params (config)
    attrs: format, version, package_version, digest, config (JSON), n_rolls, samples,
           rate_hz, shard_size, n_shards, shards, finished_shards, partial_shards, complete,
           used_channels,
           phase_names, quantum_pa

Format version 4 (raw as integer counts, calibrated computed on read, poses packed to stated
steps, HDF5 1.10 file format; versions 1 to 3 are refused: regenerate them):

* Shard ``k`` holds rolls ``k * shard_size`` .. ``min((k + 1) * shard_size, N) - 1`` and is
  named ``shard-<start>-<stop>-<digest>.h5`` (start, stop: 9+ digits; digest: the dataset's
  config digest). A name thus fixes the content, so HDF5's fallback of looking for a missing
  virtual-dataset source relative to the current directory (or ``HDF5_VDS_PREFIX``) can only
  ever find a file of identical content, never another dataset's shard.
* The attribute ``shards`` names the shard directory, relative to the master file's directory;
  the VDS source paths are ``<shards>/<shard name>``, also relative, so a master copied or moved
  together with its shard directory stays readable by plain h5py, h5ls and h5dump from any
  working directory.
* The virtual datasets map only the shards finished when the master was last written (it is
  rewritten as shards finish, every few seconds, and at the end): the master's size grows with
  the finished shards, not with N. Rows of unfinished shards read as the fill values (NaN,
  status -1). ``finished_shards`` counts the mapped shards; ``complete`` is true once all are.
* An interrupted run keeps the rolls its workers had finished: shard ``k``'s first rolls, as a
  *part* ``shard-<start>-<stop'>-<digest>.h5`` with ``stop'`` short of the shard's stop (same
  attributes and layout). The master maps the parts too (``partial_shards`` counts them); a
  resumed run continues each shard from its part's end and, when the shard is whole, removes
  the part. The rolls are the same either way (each follows from the seed and its index).
* Every shard stores ``format`` ("etroll-dataset-shard"), ``digest``, ``start``, ``stop`` and
  ``complete``. :func:`augment.dataset.load`, ``info`` and ``check`` never read through the
  virtual datasets: they look for the shards in the master's own directory only, verify each
  shard's identity (digest, roll range; :func:`verify_shard`) and read it directly; a missing
  shard is reported (its rows stay fill values), a foreign, incomplete or unreadable one is
  reported and never read.

Reading it takes plain h5py::

    import h5py
    with h5py.File("rolls.h5") as f:
        counts = f["raw_counts"][:]        # (N, S, 12); raw Pa = counts * attrs quantum_pa
        length, label = f["length"][:], f["label"][:]
        names = [n.decode() for n in f["label_names"][:]]

or, verifying every shard first (and with ``raw``/``calibrated`` computed),
``augment.dataset.load("rolls.h5", fields=("raw", ...))``.
See docs/dataset.md for every dataset and attribute.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

DATASET_FORMAT = "etroll-dataset"
SHARD_FORMAT = "etroll-dataset-shard"
DATASET_VERSION = 4


@dataclass(frozen=True)
class Field:
    name: str
    shape: tuple  # per roll; "S" samples, "C" taxels
    dtype: Any
    fill: Any
    unit: str
    group: str = ""  # "params" for sampled parameters
    #: packed fields: stored as int32 multiples of ``scale`` (in ``unit``), attrs
    #: ``scale_factor`` and ``_FillValue`` (netCDF-CF packing, which xarray and MATLAB's ncread
    #: decode); read through this module as float32 ``value = stored x scale``, NaN for the fill
    scale: float | None = None

    @property
    def packed(self) -> bool:
        return self.scale is not None

    @property
    def logical_dtype(self) -> Any:
        """The dtype a roll holds in memory and :func:`augment.dataset.load` returns."""
        return np.float32 if self.packed else self.dtype

    @property
    def logical_fill(self) -> Any:
        return _F32NAN if self.packed else self.fill

    @property
    def path(self) -> str:
        """Where the field is in a master file (``params/<name>`` for a sampled parameter)."""
        return f"{self.group}/{self.name}" if self.group else self.name


_F32NAN = np.float32(np.nan)
#: packed fields' fill (no sample): the most negative int32, never a packed value here
PACK_FILL = np.int32(np.iinfo(np.int32).min)
#: ``raw_counts``' fill: no sample (past a roll's length; a count is never negative: the chip's
#: floor is 30 kPa).
COUNT_FILL = np.int32(-1)
ROLL_FIELDS: tuple[Field, ...] = (
    # the chip's output as the integer count of its quantum it is (lossless: raw = counts x
    # attrs["quantum_pa"], the same float64 the sensor model computed)
    Field("raw_counts", ("S", "C"), np.int32, COUNT_FILL, "quantum"),
    Field("length", (), np.int32, 0, "samples"),
    Field("label", (), np.int16, -1, "1"),
    Field("status", (), np.int8, -1, "1"),
    Field("phase", ("S",), np.int8, -1, "1"),
    # poses packed to stated steps (docs/dataset.md, "Precision"): finger angles to 1e-4 rad
    # (15x finer than the XM430's 0.088 deg encoder step, 1.5e-3 rad, datasheet); palm width
    # and object position to 10 um (50x finer than the 0.5 mm slip band); quaternion
    # components to 1e-4 (an orientation within ~2e-4 rad, 0.01 deg)
    Field("theta", ("S", 2), np.int32, PACK_FILL, "rad", scale=1e-4),
    Field("palm_width", ("S",), np.int32, PACK_FILL, "m", scale=1e-5),
    Field("object_pos", ("S", 3), np.int32, PACK_FILL, "m", scale=1e-5),
    Field("object_quat", ("S", 4), np.int32, PACK_FILL, "1", scale=1e-4),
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


#: Fields computed on read from the stored ones (:func:`augment.dataset.load`, ``stored_roll``,
#: with :func:`derive`): ``raw`` (S, C) float64 Pa = raw_counts x quantum (NaN past a roll's
#: length), exactly the sensor model's output; ``calibrated`` (S, C) float32 N = (raw -
#: intercept) / slope with the dataset's /calibration, as the generator computed it.
DERIVED = {"raw": ("S", "C"), "calibrated": ("S", "C")}


def derive(stored: dict, names, quantum_pa: float, slope, intercept) -> dict:
    """The :data:`DERIVED` fields ``names`` from stored ``raw_counts`` (any leading shape)."""
    out = {}
    counts = np.asarray(stored["raw_counts"])
    raw = np.where(counts == COUNT_FILL, np.nan, counts.astype(np.float64))
    raw *= quantum_pa  # the sensor model's own last operation: the same float64 values
    if "raw" in names:
        out["raw"] = raw
    if "calibrated" in names:
        out["calibrated"] = ((raw - np.asarray(intercept)) / np.asarray(slope)).astype(
            np.float32)
    return out


def split_fields(names) -> tuple[list[str], list[str]]:
    """(the stored fields to read, the :data:`DERIVED` ones to compute) for requested
    ``names``; DatasetError for a name that is neither."""
    known = [f.name for f in ROLL_FIELDS]
    unknown = [n for n in names if n not in known and n not in DERIVED]
    if unknown:
        raise DatasetError(f"unknown fields {unknown}; choose from "
                           f"{', '.join([*known, *DERIVED])}")
    derived = [n for n in names if n in DERIVED]
    stored = [n for n in names if n in known]
    if derived and "raw_counts" not in stored:
        stored.append("raw_counts")
    return stored, derived


def pack(fld: Field, values: np.ndarray) -> np.ndarray:
    """A packed field's in-memory values (NaN: no sample) as the int32 it stores."""
    v = np.asarray(values, dtype=np.float64)
    q = np.rint(np.nan_to_num(v / fld.scale, nan=0.0))
    if np.abs(q).max(initial=0) >= np.iinfo(np.int32).max:
        raise DatasetError(f"{fld.name}: value {np.nanmax(np.abs(v))} {fld.unit} too large to "
                           f"pack in steps of {fld.scale}")
    return np.where(np.isnan(v), PACK_FILL, q).astype(np.int32)


def unpack(fld: Field, stored: np.ndarray) -> np.ndarray:
    """A packed field as read from a file: float32 ``stored x scale``, NaN for the fill."""
    stored = np.asarray(stored)
    out = (stored.astype(np.float64) * fld.scale).astype(np.float32)
    out[stored == PACK_FILL] = np.nan
    return out


def field_attrs(ds: h5py.Dataset, fld: Field) -> None:
    """A stored dataset's attributes: its unit, and for a packed field the CF packing."""
    ds.attrs["unit"] = fld.unit
    if fld.packed:
        ds.attrs["scale_factor"] = np.float64(fld.scale)
        ds.attrs["add_offset"] = np.float64(0.0)
        ds.attrs["_FillValue"] = PACK_FILL
        ds.attrs["units"] = fld.unit


def to_counts(raw_pa: np.ndarray, quantum_pa: float) -> np.ndarray:
    """The chip's output (Pa, a whole number of quanta) as int32 counts; exact."""
    return np.rint(np.asarray(raw_pa, dtype=np.float64) / quantum_pa).astype(np.int32)


def taxel_params():
    """The sensor every dataset roll is sensed with (the project's unit, twin.taxels.unit): the
    one source of the taxel count, the used channels and the sampling rate. A dataset made
    with calibrated params senses with the fitted strip, which is this unit's layout with
    another hole offset (AugmentConfig.sensor): the same count, channels and rate."""
    from twin.taxels import unit

    return unit()[0].params


class DatasetError(ValueError):
    """The file is not a (complete, intact) E-TRoll dataset; the message says what is wrong."""


def max_samples() -> int:
    """Padded length S: the Table I procedure's nominal duration plus 10 s of margin."""
    from twin.procedure import TABLE_I

    return int(math.ceil((TABLE_I.nominal_duration_s() + 10.0) * TABLE_I.rate_hz))


def shard_dir(out: Path) -> Path:
    """The shard directory the generator writes for the master file ``out``."""
    return out.with_name(out.name + ".shards")


def shard_name(digest: str, start: int, stop: int) -> str:
    """The file name of the shard of rolls ``start``..``stop``-1 of the dataset ``digest``."""
    return f"shard-{start:09d}-{stop:09d}-{digest}.h5"


_SHARD_RE = re.compile(r"^shard-(\d+)-(\d+)-([0-9a-f]+)\.h5$")


def n_shards(n: int, size: int) -> int:
    return -(-n // size)


def shard_span(k: int, n: int, size: int) -> tuple[int, int]:
    """Rolls ``start``, ``stop`` (exclusive) of shard ``k``."""
    return k * size, min((k + 1) * size, n)


def _named(sdir: Path, digest: str) -> Iterator[tuple[int, int, Path]]:
    """``(start, stop, path)`` of every file in ``sdir`` named as a shard of ``digest``."""
    try:
        entries = list(os.scandir(sdir))
    except (FileNotFoundError, NotADirectoryError):
        return
    for entry in entries:
        m = _SHARD_RE.match(entry.name)
        if m and m.group(3) == digest:
            yield int(m.group(1)), int(m.group(2)), Path(entry.path)


def shard_files(sdir: Path, digest: str, n: int, size: int) -> dict[int, Path]:
    """The shard files of dataset ``digest`` present in ``sdir``, by shard index (by name only:
    nothing is opened). Cost: one directory listing, whatever ``n`` is."""
    return {start // size: path for start, stop, path in _named(sdir, digest)
            if start % size == 0 and start < n
            and shard_span(start // size, n, size) == (start, stop)}


def part_files(sdir: Path, digest: str, n: int, size: int) -> dict[int, tuple[int, Path]]:
    """The parts of dataset ``digest`` in ``sdir`` (the first rolls of a shard an interrupted
    run left unfinished), by shard index: ``(stop, path)`` of the longest part of each (by name
    only: nothing is opened)."""
    found: dict[int, tuple[int, Path]] = {}
    for start, stop, path in _named(sdir, digest):
        k = start // size
        if (start % size == 0 and start < n and start < stop < shard_span(k, n, size)[1]
                and stop > found.get(k, (0, path))[0]):
            found[k] = (stop, path)
    return found


def kept_spans(sdir: Path, digest: str, n: int, size: int, check: bool = True
               ) -> tuple[dict[int, Path], dict[int, tuple[int, Path]]]:
    """The whole shards and the parts of shards without one, in ``sdir``; ``check``: only those
    whose identity and completeness :func:`verify_shard` confirms."""
    whole = shard_files(sdir, digest, n, size)
    parts = {k: v for k, v in part_files(sdir, digest, n, size).items() if k not in whole}
    if check:
        whole = {k: p for k, p in whole.items()
                 if verify_shard(p, digest, *shard_span(k, n, size)) is None}
        parts = {k: (e, p) for k, (e, p) in parts.items()
                 if k not in whole and verify_shard(p, digest, k * size, e) is None}
    return whole, parts


def verify_shard(path: Path, digest: str, start: int, stop: int) -> str | None:
    """Why the shard file at ``path`` is not rolls ``start``..``stop``-1 of dataset ``digest``
    (None: it is, complete)."""
    try:
        with h5py.File(path, "r") as g:
            if g.attrs.get("format") != SHARD_FORMAT:
                return "is not an E-TRoll shard"
            if g.attrs.get("digest") != digest:
                return (f"belongs to another dataset (digest {g.attrs.get('digest')}, this one "
                        f"is {digest}); not read")
            if (int(g.attrs.get("start", -1)), int(g.attrs.get("stop", -1))) != (start, stop):
                return (f"holds rolls {g.attrs.get('start')}-{g.attrs.get('stop')}, not "
                        f"{start}-{stop}; not read")
            if not g.attrs.get("complete"):
                return "is incomplete"
    except OSError as err:
        return f"is unreadable ({type(err).__name__}: {err})"
    return None


def field_shape(f: Field, n: int, samples: int, n_taxels: int | None = None) -> tuple[int, ...]:
    """Shape of field ``f`` for ``n`` rolls padded to ``samples`` (``n_taxels`` default: the
    dataset sensor's, :func:`taxel_params`)."""
    n_taxels = n_taxels or taxel_params().n_taxels
    return (n, *(samples if d == "S" else n_taxels if d == "C" else d for d in f.shape))



def write_master(out: Path, cfg, shard_size: int, samples: int, complete: bool,
                 finished: list[int] | tuple[int, ...] = (),
                 parts: dict[int, int] | None = None) -> None:
    """(Re)write the master file atomically: virtual datasets over the ``finished`` shards and
    the ``parts`` (shard index: the part's stop) only (its size grows with them, not with the
    number of rolls requested)."""
    from common import __version__
    from common.files import write_hdf5_atomically
    from twin.io import OBJECT_POSE_FRAME
    from twin.procedure import TABLE_I

    n = cfg.n_rolls
    digest = cfg.digest()
    rel = shard_dir(out).name
    whole = [shard_span(k, n, shard_size) for k in sorted(finished)]
    part_spans = [(k * shard_size, e) for k, e in sorted((parts or {}).items())
                  if k not in set(finished)]
    spans = sorted(whole + part_spans)
    _, cal = cfg.sensor()  # the project's unit, or the calibrated strip (params)

    def fill(f: h5py.File) -> None:
        f.attrs["format"] = DATASET_FORMAT
        f.attrs["version"] = DATASET_VERSION
        f.attrs["package_version"] = __version__
        f.attrs["digest"] = digest
        f.attrs["config"] = json.dumps(cfg.to_dict(), sort_keys=True)
        f.attrs["n_rolls"] = n
        f.attrs["samples"] = samples
        f.attrs["rate_hz"] = TABLE_I.rate_hz
        f.attrs["shard_size"] = shard_size
        f.attrs["n_shards"] = n_shards(n, shard_size)
        f.attrs["shards"] = rel
        f.attrs["finished_shards"] = len(whole)
        f.attrs["partial_shards"] = len(part_spans)
        f.attrs["complete"] = complete
        f.attrs["used_channels"] = np.asarray(taxel_params().used_channels)
        f.attrs["quantum_pa"] = taxel_params().quantum_pa
        f.attrs["object_pose_frame"] = OBJECT_POSE_FRAME
        f.attrs["phase_names"] = json.dumps([p.name for p in TABLE_I.phases])
        f.attrs["doc"] = __doc__
        for fld in ROLL_FIELDS:
            shape = field_shape(fld, n, samples)
            layout = h5py.VirtualLayout(shape=shape, dtype=fld.dtype)
            for s, e in spans:
                layout[s:e] = h5py.VirtualSource(f"{rel}/{shard_name(digest, s, e)}", fld.name,
                                                 shape=(e - s, *shape[1:]))
            ds = f.create_virtual_dataset(fld.path, layout, fillvalue=fld.fill)
            field_attrs(ds, fld)
        names = [c.name for c in cfg.classes]
        f.create_dataset("label_names", data=np.array(names, dtype=h5py.string_dtype()))
        g = f.create_group("calibration")
        g["slope"], g["intercept"], g["r_squared"] = (cal.slope_pa_per_n, cal.intercept_pa,
                                                      cal.r_squared)
        g["slope"].attrs["unit"] = "Pa/N"
        g["intercept"].attrs["unit"] = "Pa"
        g.attrs["masses_kg"] = np.asarray(cal.masses_kg)

    write_hdf5_atomically(out, fill, libver=("v110", "latest"))  # VDS need 1.10 anyway
