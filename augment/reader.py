"""Streaming a dataset in batches, or roll by roll, in memory that does not grow with it.

:func:`augment.dataset.load` reads a whole dataset at once: (N, S, 12) float32 calibrated
traces are ~95 KB a Table I roll, so 10^6 rolls would need ~95 GB. :func:`open_dataset`
verifies the shards exactly as ``load`` does (the same checks, the same one-line
:class:`~augment.layout.DatasetError` for a foreign, incomplete or unreadable shard; never
reading through the master's virtual datasets) and then reads the shards directly, batch by
batch::

    from augment import open_dataset

    with open_dataset("rolls.h5") as ds:
        train = ds.select(classes=("cylinder", "square"), params={"x0_m": (-0.005, 0.005)})
        for batch in train.batches(64, fields=("calibrated", "length", "label"),
                                   shuffle=True, seed=0, trim=True):
            ...   # batch["calibrated"]: (<= 64, L, 12) float32 N, batch["index"]: dataset rows

Memory:

* selecting reads only the small per-roll fields (``label``, ``status``, ``length``: 7 bytes a
  roll, read once and kept; a ``/params`` scalar: 8 bytes a roll, read for the ``select`` that
  asks for it), never the traces; a selection holds its rows (8 bytes a selected roll);
* a batch holds at most ``batch_size`` rolls of the fields asked for, read straight into it
  from at most a few shards (the rolls of one shard at a time, in one read per field), so
  what ``batches`` holds is O(batch_size) whatever N is;
* at most ``max_open_shards`` shard files are open at once (least recently used closed).

A :class:`Selection` is also a map-style dataset for ``torch.utils.data.DataLoader``:
``len(sel)`` and ``sel[i]`` (one roll, as a dict of numpy arrays; the fields of
:meth:`Selection.with_fields`). Shard handles are reopened in a forked worker process and not
pickled (spawned workers open their own).
"""

from __future__ import annotations

import json
import math
import numbers
import os
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from augment.dataset import open_master, refuse_bad, scan_shards
from augment.layout import (
    ROLL_FIELDS,
    DatasetError,
    Field,
    derive,
    field_shape,
    split_fields,
    unpack,
)

#: What :meth:`Selection.__getitem__` returns unless :meth:`Selection.with_fields` says
#: otherwise: ``load``'s default fields.
DEFAULT_FIELDS = ("calibrated", "length", "label", "status")
#: ``/status`` codes by name (docs/dataset.md)
STATUS = {"ok": 0, "failed": 1, "truncated": 2, "missing": -1}
_BY_NAME: dict[str, Field] = {f.name: f for f in ROLL_FIELDS}
#: the scalar ``/params`` fields a ``params=`` predicate can range over
PARAM_SCALARS = tuple(f.name for f in ROLL_FIELDS if f.group == "params" and f.shape == ())
#: the small per-roll fields kept in memory once read (selection, ``trim``)
_SMALL = ("label", "status", "length")


def _is_int(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _whole(name: str, v: Any, least: int) -> int:
    if not _is_int(v) or v < least:
        raise ValueError(f"{name} must be a whole number >= {least}, got {v!r}")
    return int(v)


@dataclass
class _Meta:
    """A verified dataset: its attributes, shards and the small per-roll fields (lazily)."""

    path: Path
    n_rolls: int
    samples: int
    n_taxels: int
    shard_size: int
    quantum_pa: float
    slope: np.ndarray
    intercept: np.ndarray
    label_names: list[str]
    phase_names: list[str]
    config: dict
    rate_hz: float
    used_channels: np.ndarray
    complete: bool
    missing_rolls: int
    shard_paths: dict[int, Path]  # verified shard files (whole or parts), by shard index
    shard_rows: dict[int, int]  # rows each holds (a part: fewer than the shard size)
    max_open: int
    small: dict[str, np.ndarray] = field(default_factory=dict)
    handles: OrderedDict = field(default_factory=OrderedDict)  # shard index -> h5py.File
    pid: int = field(default_factory=os.getpid)
    closed: bool = False

    def __getstate__(self) -> dict:  # pickled for spawned DataLoader workers: no handles
        state = dict(self.__dict__)
        state["handles"] = OrderedDict()
        state["pid"] = -1
        return state

    def row_shape(self, fld: Field) -> tuple[int, ...]:
        return field_shape(fld, 1, self.samples, self.n_taxels)[1:]

    def shard(self, k: int) -> h5py.File | None:
        """The open shard ``k`` (None: no shard file, its rows are missing), from a cache of
        at most ``max_open`` handles."""
        if self.closed:
            raise ValueError(f"{self.path}: the dataset is closed")
        if self.pid != os.getpid():  # a forked worker: the parent's HDF5 handles are not ours
            self.handles, self.pid = OrderedDict(), os.getpid()
        if k in self.handles:
            self.handles.move_to_end(k)
            return self.handles[k]
        p = self.shard_paths.get(k)
        if p is None:
            return None
        try:
            h = h5py.File(p, "r")
        except OSError as err:
            raise DatasetError(f"{self.path}: shard {p.name} is unreadable "
                               f"({type(err).__name__}: {err})") from None
        self.handles[k] = h
        while len(self.handles) > self.max_open:
            self.handles.popitem(last=False)[1].close()
        return h

    def read(self, k: int, local: np.ndarray, name: str, n_samples: int) -> np.ndarray | None:
        """Stored field ``name`` of shard ``k``'s rows ``local`` (increasing, unique, all below
        ``shard_rows[k]``; the first ``n_samples`` samples of a per-sample field), as stored
        (None: no shard file)."""
        g = self.shard(k)
        if g is None:
            return None
        rows: slice | np.ndarray = local
        if local.size and local[-1] - local[0] + 1 == local.size:
            rows = slice(int(local[0]), int(local[-1]) + 1)  # contiguous: one hyperslab
        try:
            ds = g[name]
            return ds[rows, :n_samples] if _BY_NAME[name].shape[:1] == ("S",) else ds[rows]
        except (OSError, KeyError) as err:
            raise DatasetError(f"{self.path}: shard {Path(g.filename).name} is unreadable "
                               f"({type(err).__name__}: {err})") from None

    def column(self, name: str) -> np.ndarray:
        """A scalar per-roll field for all N rows (fill values for missing shards), read from
        the shards (never the virtual datasets); label, status and length are kept."""
        if name in self.small:
            return self.small[name]
        fld = _BY_NAME[name]
        out = np.full(self.n_rolls, fld.fill, dtype=fld.dtype)
        for k in sorted(self.shard_paths):
            s = k * self.shard_size
            v = self.read(k, np.arange(self.shard_rows[k]), name, 0)
            out[s:s + v.shape[0]] = v
        if name in _SMALL:
            self.small[name] = out
        return out

    def close(self) -> None:
        while self.handles:
            self.handles.popitem()[1].close()
        self.closed = True


class Selection:
    """Rolls of a dataset (its rows, in dataset order, no duplicates), read on demand.

    ``len(sel)`` rolls; ``sel[i]`` is the ``i``-th of them (a position, not a dataset row:
    ``sel.indices[i]`` is its row) as a dict of numpy arrays; :meth:`batches` streams them;
    :meth:`select` narrows further. A :class:`Dataset` is the selection of every row."""

    def __init__(self, meta: _Meta, rows: np.ndarray, fields: tuple[str, ...] = DEFAULT_FIELDS,
                 max_samples: int | None = None) -> None:
        self._meta = meta
        self._rows = rows
        split_fields(fields)  # checks the names
        self._fields = tuple(fields)
        self._max_samples = max_samples

    # ------------------------------------------------------------ description
    @property
    def path(self) -> Path:
        """The master file."""
        return self._meta.path

    @property
    def indices(self) -> np.ndarray:
        """The dataset rows (roll numbers) of this selection, increasing (int64; a copy)."""
        return self._rows.copy()

    @property
    def labels(self) -> np.ndarray:
        """The class of each roll of the selection (int16, index into :attr:`label_names`;
        -1 for a missing roll), from the small per-roll fields only."""
        return self._meta.column("label")[self._rows]

    @property
    def label_names(self) -> list[str]:
        return list(self._meta.label_names)

    @property
    def rate_hz(self) -> float:
        """Sample rate, Hz."""
        return self._meta.rate_hz

    @property
    def used_channels(self) -> np.ndarray:
        """The 0-based taxel channels the paper used."""
        return self._meta.used_channels.copy()

    @property
    def config(self) -> dict:
        """The generator config (``augment.config.AugmentConfig.to_dict``)."""
        return self._meta.config

    @property
    def complete(self) -> bool:
        """Every shard of the dataset is present and the generator finished (as ``load``)."""
        return self._meta.complete

    @property
    def missing_rolls(self) -> int:
        """Rolls of the dataset whose shard file is missing (their rows read as fill values)."""
        return self._meta.missing_rolls

    @property
    def samples(self) -> int:
        """S, the padded samples per roll."""
        return self._meta.samples

    @property
    def phase_names(self) -> list[str]:
        """Names of the Table I steps, indexed by ``phase``."""
        return list(self._meta.phase_names)

    @property
    def fields(self) -> tuple[str, ...]:
        """The fields ``sel[i]`` returns."""
        return self._fields

    def __len__(self) -> int:
        return int(self._rows.size)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({str(self.path)!r}, {len(self)} of "
                f"{self._meta.n_rolls} rolls)")

    def __enter__(self) -> Selection:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the open shard files (of the dataset and every selection of it)."""
        self._meta.close()

    # ------------------------------------------------------------ selecting
    def with_fields(self, fields: Sequence[str] = DEFAULT_FIELDS,
                    max_samples: int | None = None) -> Selection:
        """The same rolls, ``sel[i]`` returning ``fields`` (names as for ``load``, including
        the derived ``raw`` and ``calibrated``), cut to the first ``max_samples`` samples."""
        if isinstance(fields, str):
            fields = (fields,)
        if max_samples is not None:
            max_samples = min(_whole("max_samples", max_samples, 1), self._meta.samples)
        return type(self)(self._meta, self._rows, tuple(fields), max_samples)

    def select(self, classes: Iterable[str | int] | str | int | None = None,
               index: slice | range | Sequence[int] | np.ndarray | None = None,
               status: str | int | Iterable[str | int] | None = None,
               params: Mapping[str, tuple[float | None, float | None]] | None = None
               ) -> Selection:
        """The rolls of this selection that meet every criterion given (AND):

        * ``classes``: class names or label indices (one, or several);
        * ``index``: dataset rows (roll numbers, not positions in this selection): a slice or
          range, an array of ints (negative counts from the end), or a boolean mask of N;
        * ``status``: ``"ok"``, ``"failed"``, ``"truncated"``, ``"missing"`` or their codes
          0, 1, 2, -1 (one, or several), or ``"all"``. Default: ``"ok"`` on a
          :class:`Dataset`; on a selection, its own rows' statuses are kept;
        * ``params``: ``{name: (low, high)}`` on the scalar ``/params`` fields (units as
          stored: ``x0_m`` in m, ``angle0_rad`` in rad, ...), both ends included, ``None``
          for an open end; a roll with NaN there (missing) never matches.

        Reads only label, status and the params asked for, never the traces. ValueError (one
        line) for an unknown class, status or parameter, a bad range, a row out of range."""
        m = self._meta
        keep = np.zeros(m.n_rolls, dtype=bool)
        keep[self._rows] = True
        if index is not None:
            keep &= self._index_mask(index)
        if status is None and type(self) is Dataset:
            status = "ok"
        if status is not None and not (isinstance(status, str) and status == "all"):
            keep &= np.isin(m.column("status"), self._status_codes(status))
        if classes is not None:
            keep &= np.isin(m.column("label"), self._class_codes(classes))
        for name, bounds in (params or {}).items():
            keep &= self._param_mask(name, bounds)
        return Selection(m, np.flatnonzero(keep), self._fields, self._max_samples)

    def _index_mask(self, index: Any) -> np.ndarray:
        n = self._meta.n_rolls
        mask = np.zeros(n, dtype=bool)
        if isinstance(index, slice):
            mask[index] = True
            return mask
        if isinstance(index, range):
            index = np.arange(index.start, index.stop, index.step)
        if _is_int(index):
            index = [index]
        arr = np.asarray(index)
        if arr.ndim != 1:
            raise ValueError(f"index must be a slice, a range, ints or a boolean mask of {n} "
                             f"rows, got an array of shape {arr.shape}")
        if arr.dtype == bool:
            if arr.size != n:
                raise ValueError(f"a boolean index must have one value per roll ({n}), got "
                                 f"{arr.size}")
            return arr.copy()
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"index must hold whole numbers, got {arr.dtype}")
        arr = arr.astype(np.int64)
        bad = arr[(arr < -n) | (arr >= n)]
        if bad.size:
            raise ValueError(f"index {int(bad[0])} out of range for a dataset of {n} rolls")
        mask[arr] = True
        return mask

    @staticmethod
    def _status_codes(status: Any) -> list[int]:
        items = [status] if isinstance(status, str | numbers.Integral) else list(status)
        codes = []
        for s in items:
            if isinstance(s, str) and s in STATUS:
                codes.append(STATUS[s])
            elif _is_int(s) and int(s) in STATUS.values():
                codes.append(int(s))
            else:
                raise ValueError(f"unknown status {s!r}; choose from "
                                 f"{', '.join(STATUS)}, their codes 0, 1, 2, -1, or 'all'")
        return codes

    def _class_codes(self, classes: Any) -> list[int]:
        names = self._meta.label_names
        items = [classes] if isinstance(classes, str | numbers.Integral) else list(classes)
        codes = []
        for c in items:
            if isinstance(c, str) and c in names:
                codes.append(names.index(c))
            elif _is_int(c) and 0 <= c < len(names):
                codes.append(int(c))
            else:
                raise ValueError(f"unknown class {c!r}; this dataset has "
                                 f"{', '.join(f'{i} {n}' for i, n in enumerate(names))}")
        return codes

    def _param_mask(self, name: str, bounds: Any) -> np.ndarray:
        bare = name.removeprefix("params/")
        if bare not in PARAM_SCALARS:
            raise ValueError(f"unknown parameter {name!r} for params=; choose from "
                             f"{', '.join(PARAM_SCALARS)}")
        if not isinstance(bounds, Sequence) or isinstance(bounds, str) or len(bounds) != 2:
            raise ValueError(f"params[{name!r}] must be (low, high), got {bounds!r}")
        lo, hi = (-math.inf if bounds[0] is None else bounds[0],
                  math.inf if bounds[1] is None else bounds[1])
        for b in (lo, hi):
            if isinstance(b, bool) or not isinstance(b, numbers.Real) or math.isnan(b):
                raise ValueError(f"params[{name!r}] bounds must be numbers or None, got "
                                 f"{bounds!r}")
        if lo > hi:
            raise ValueError(f"params[{name!r}]: low {lo} > high {hi}")
        v = self._meta.column(bare)
        return (v >= lo) & (v <= hi)  # NaN (missing) compares False

    # ------------------------------------------------------------ reading
    def __getitem__(self, i: int) -> dict[str, Any]:
        """Roll at position ``i`` of the selection (negative counts from the end): the
        fields of :attr:`fields` (per-roll shapes, as ``load(...)[name][row]``) and ``index``,
        its dataset row; read from its shard file (kept open)."""
        if not _is_int(i):
            raise TypeError(f"a selection is indexed by position (an int), got "
                            f"{type(i).__name__}; use select(index=...) or batches()")
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"roll {i} out of range for a selection of {n} rolls")
        row = self._rows[int(i)]
        b = self._read(np.array([row]), self._fields, self._max_samples or self._meta.samples)
        return {name: v[0] for name, v in b.items()}

    def batches(self, batch_size: int, fields: Sequence[str] = DEFAULT_FIELDS,
                shuffle: bool = False, seed: int | None = None, drop_last: bool = False,
                trim: bool = False, max_samples: int | None = None
                ) -> Iterator[dict[str, np.ndarray]]:
        """Dicts of numpy arrays of at most ``batch_size`` rolls each: the ``fields`` asked for
        (names as for ``load``: stored ones, the derived ``raw`` (Pa, float64) and
        ``calibrated`` (N, float32), packed poses decoded to float32), each with a leading
        roll axis, plus ``index`` (the rolls' dataset rows, int64). Values equal ``load``'s
        rows exactly (missing rolls: fill values).

        Rolls come shard by shard (read once per field per shard per batch), in dataset order;
        ``shuffle``: shards in an order drawn by ``numpy.random.default_rng(seed)``, and each
        shard's rolls in an order drawn by the same generator, so the order follows from
        ``seed`` alone (``seed=None``: fresh entropy). ``drop_last``: no final short batch.
        ``trim``: cut each batch's per-sample fields after its longest roll (only padding is
        cut); ``max_samples``: keep at most that many samples (a roll longer than that is cut).
        """
        batch_size = _whole("batch_size", batch_size, 1)
        if isinstance(fields, str):
            fields = (fields,)
        split_fields(fields)  # checks the names
        if max_samples is not None:
            max_samples = _whole("max_samples", max_samples, 1)
        if seed is not None and not _is_int(seed):
            raise ValueError(f"seed must be a whole number or None, got {seed!r}")
        if self._meta.closed:
            raise ValueError(f"{self.path}: the dataset is closed")
        return self._batches(batch_size, tuple(fields), shuffle, seed, drop_last, trim,
                             max_samples)

    def _batches(self, batch_size: int, fields: tuple[str, ...], shuffle: bool,
                 seed: int | None, drop_last: bool, trim: bool, max_samples: int | None
                 ) -> Iterator[dict[str, np.ndarray]]:
        m = self._meta
        order = self._rows
        if shuffle:
            rng = np.random.default_rng(seed)
            cuts = np.flatnonzero(np.diff(order // m.shard_size)) + 1
            groups = np.split(order, cuts)
            order = np.concatenate([rng.permutation(groups[j])
                                    for j in rng.permutation(len(groups))])
        length = m.column("length") if trim else None
        for at in range(0, order.size, batch_size):
            rows = order[at:at + batch_size]
            if drop_last and rows.size < batch_size:
                return
            n_samples = min(max_samples or m.samples, m.samples)
            if length is not None:
                n_samples = min(n_samples, int(length[rows].max()))
            yield self._read(rows, fields, n_samples)

    def _read(self, rows: np.ndarray, fields: tuple[str, ...], n_samples: int
              ) -> dict[str, np.ndarray]:
        """``fields`` of dataset ``rows`` (any order), read shard by shard into the arrays
        (per-sample fields: the first ``n_samples``), plus ``index``."""
        m = self._meta
        stored, derived = split_fields(fields)
        out: dict[str, np.ndarray] = {}
        for name in stored:
            fld = _BY_NAME[name]
            shape = m.row_shape(fld)
            if fld.shape[:1] == ("S",):
                shape = (n_samples, *shape[1:])
            out[name] = np.full((rows.size, *shape), fld.logical_fill, dtype=fld.logical_dtype)
        shard_of = rows // m.shard_size
        for k in np.unique(shard_of):
            at = np.flatnonzero(shard_of == k)  # where this shard's rolls go in the batch
            order = at[np.argsort(rows[at], kind="stable")]
            local = rows[order] - k * m.shard_size
            held = local < m.shard_rows.get(int(k), 0)  # a part holds its first rows only
            order, local = order[held], local[held]
            if not local.size:
                continue  # no shard file (or past its part): the rows keep their fill values
            for name in stored:
                v = m.read(int(k), local, name, n_samples)
                out[name][order] = unpack(_BY_NAME[name], v) if _BY_NAME[name].packed else v
        if derived:
            out.update(derive(out, derived, m.quantum_pa, m.slope, m.intercept))
            if "raw_counts" not in fields:
                del out["raw_counts"]
        out["index"] = rows.astype(np.int64)
        return out


class Dataset(Selection):
    """An open dataset: every row (``len(ds)`` = N, missing rolls included, as ``load``
    returns them); :meth:`select` to choose rolls (ok ones by default), :meth:`batches` to
    stream them. A context manager: closing releases the shard files."""

    def __enter__(self) -> Dataset:
        return self


def open_dataset(path: str | os.PathLike[str], max_open_shards: int = 8) -> Dataset:
    """Open the dataset whose master file is ``path``, after checking every shard as
    :func:`augment.dataset.load` does (in the master's own directory only; never through the
    virtual datasets): a foreign, incomplete or unreadable shard is a
    :class:`~augment.layout.DatasetError` in one line naming it; a missing one leaves its
    rows missing (status -1, fill values). ``max_open_shards``: shard files kept open at
    once. Reads the master's attributes only; the data are read on demand."""
    max_open_shards = _whole("max_open_shards", max_open_shards, 1)
    with open_master(path) as f:
        sh = scan_shards(f, path)
        refuse_bad(path, sh)
        size = int(f.attrs["shard_size"])
        slope = np.asarray(f["calibration/slope"][()])
        meta = _Meta(
            path=Path(path), n_rolls=int(f.attrs["n_rolls"]), samples=int(f.attrs["samples"]),
            n_taxels=int(slope.size), shard_size=size, quantum_pa=float(f.attrs["quantum_pa"]),
            slope=slope, intercept=np.asarray(f["calibration/intercept"][()]),
            label_names=[n.decode() if isinstance(n, bytes) else str(n)
                         for n in f["label_names"][:]],
            phase_names=json.loads(f.attrs["phase_names"]),
            config=json.loads(f.attrs["config"]), rate_hz=float(f.attrs["rate_hz"]),
            used_channels=np.asarray(f.attrs["used_channels"]),
            complete=bool(f.attrs["complete"]) and not sh.missing,
            missing_rolls=sh.missing_rolls,
            shard_paths={s // size: p for s, _e, p in sh.good},
            shard_rows={s // size: e - s for s, e, _p in sh.good}, max_open=max_open_shards)
    return Dataset(meta, np.arange(meta.n_rolls, dtype=np.int64))


__all__ = ["DEFAULT_FIELDS", "PARAM_SCALARS", "STATUS", "Dataset", "Selection", "open_dataset"]
