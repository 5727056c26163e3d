"""Reading, summarising and checking whole datasets: :func:`load` (every array at once),
:func:`stored_roll` (one roll), :func:`info` (a summary) and :func:`check` (everything wrong),
each verifying the shards first (:func:`scan_shards`: in the master's own directory only, each
one's identity checked). The layout they read, and the generator writes, is
:mod:`augment.layout`; streaming at scale is :mod:`augment.reader`.
"""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from augment.layout import (
    COUNT_FILL,
    DATASET_FORMAT,
    DATASET_VERSION,
    DERIVED,
    ROLL_FIELDS,
    DatasetError,
    derive,
    kept_spans,
    n_shards,
    shard_name,
    shard_span,
    split_fields,
    unpack,
    verify_shard,
)
from common.files import open_hdf5


def open_master(path: str | os.PathLike[str]) -> h5py.File:
    p = Path(path)
    f = open_hdf5(p, DatasetError)
    if f.attrs.get("format") != DATASET_FORMAT:
        f.close()
        raise DatasetError(f"{p}: an HDF5 file but not an E-TRoll dataset (no format attribute "
                           f"{DATASET_FORMAT!r})")
    version = int(f.attrs.get("version", -1))
    if version != DATASET_VERSION:
        f.close()
        raise DatasetError(f"{p}: dataset format version {version}, this etroll reads version "
                           f"{DATASET_VERSION}; regenerate it with etroll augment")
    return f


@dataclass
class Shards:
    """What a master file's shard directory holds, verified."""

    good: list[tuple[int, int, Path]]  # (start, stop, path), by start; parts included
    bad: list[str]  # one line per shard present but foreign, incomplete or unreadable
    missing: list[tuple[int, int]]  # roll ranges [start, stop) with no shard file
    missing_shards: int

    @property
    def missing_rolls(self) -> int:
        return sum(e - s for s, e in self.missing)



def scan_shards(f: h5py.File, path: str | os.PathLike[str]) -> Shards:
    """The shards of the master ``f`` at ``path``, looked for in the master's own directory only
    (never relative to the current directory, nor HDF5_VDS_PREFIX), each one's identity checked."""
    n, size, digest = int(f.attrs["n_rolls"]), int(f.attrs["shard_size"]), str(f.attrs["digest"])
    sdir = Path(path).parent / str(f.attrs["shards"])
    whole, parts = kept_spans(sdir, digest, n, size, check=False)
    files = {k: (*shard_span(k, n, size), p) for k, p in whole.items()}
    files.update((k, (k * size, e, p)) for k, (e, p) in parts.items())
    good, bad = [], []
    for k in sorted(files):
        s, e, p = files[k]
        why = verify_shard(p, digest, s, e)
        if why is None:
            good.append((s, e, p))
        else:
            bad.append(f"shard {p.name} (rolls {s}-{e - 1}) {why}")
    missing, at = [], 0
    for k in sorted(files):
        s, e, _p = files[k]
        if s > at:
            missing.append((at, s))
        at = e
    if at < n:
        missing.append((at, n))
    return Shards(good, bad, missing, n_shards(n, size) - len(whole))


def _ranges(spans: list[tuple[int, int]], most: int = 6) -> str:
    text = ", ".join(f"{s}-{e - 1}" if e - s > 1 else f"{s}" for s, e in spans[:most])
    if len(spans) > most:
        text += f", ... ({len(spans) - most} more ranges)"
    return text


def _missing_line(sh: Shards) -> str:
    return (f"{sh.missing_rolls} rolls missing in {sh.missing_shards} shards "
            f"(rolls {_ranges(sh.missing)})")


def refuse_bad(path: str | os.PathLike[str], sh: Shards) -> None:
    if sh.bad:
        more = f"; and {len(sh.bad) - 1} more (etroll dataset check)" if len(sh.bad) > 1 else ""
        raise DatasetError(f"{path}: {sh.bad[0]}{more}")


def _read_shard(path: str | os.PathLike[str], shard: Path, names: list[str]) -> dict:
    try:
        with h5py.File(shard, "r") as g:
            return {name: g[name][...] for name in names}
    except (OSError, KeyError) as err:
        raise DatasetError(f"{path}: shard {shard.name} is unreadable "
                           f"({type(err).__name__}: {err})") from None


def info(path: str | os.PathLike[str]) -> dict:
    """A summary of a dataset: size, classes, completeness (which rolls are missing), lengths,
    parameters. Raises :class:`DatasetError` (one line, naming the shard) for a foreign,
    incomplete or unreadable shard."""
    with open_master(path) as f:
        cfg = json.loads(f.attrs["config"])
        sh = scan_shards(f, path)
        refuse_bad(path, sh)
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["label_names"][:]]
        rate = float(f.attrs["rate_hz"])
        scalars = [fld.name for fld in ROLL_FIELDS if fld.group == "params" and fld.shape == ()]
        counts = {"done": 0, "failed": 0, "truncated": 0}
        per_class = np.zeros(len(names), dtype=np.int64)
        lengths = [np.iinfo(np.int64).max, -1]
        lo = dict.fromkeys(scalars, np.inf)
        hi = dict.fromkeys(scalars, -np.inf)
        for _s, _e, shard in sh.good:
            d = _read_shard(path, shard, ["status", "length", "label", *scalars])
            status, ok = d["status"], d["status"] == 0
            counts["done"] += int((status >= 0).sum())
            counts["failed"] += int((status == 1).sum())
            counts["truncated"] += int((status == 2).sum())
            per_class += np.bincount(d["label"][ok].astype(np.int64), minlength=len(names))[
                : len(names)]
            if ok.any():
                lengths = [min(lengths[0], int(d["length"][ok].min())),
                           max(lengths[1], int(d["length"][ok].max()))]
            for name in scalars:
                v = d[name][ok]
                if v.size and not np.isnan(v).all():
                    lo[name], hi[name] = min(lo[name], np.nanmin(v)), max(hi[name], np.nanmax(v))
        n = int(f.attrs["n_rolls"])
        complete = bool(f.attrs["complete"]) and not sh.missing and counts["done"] == n
        out = {
            "file": str(path), "rolls": n, "complete": complete, **counts,
            "classes": {name: int(c) for name, c in zip(names, per_class, strict=True)},
            "samples_padded": int(f.attrs["samples"]), "rate_hz": rate,
            "shards": int(f.attrs["n_shards"]), "seed": cfg["seed"],
            "package_version": str(f.attrs["package_version"]), "digest": str(f.attrs["digest"]),
        }
        if cfg.get("params") is not None:  # made with calibrated parameters (etroll calibrate)
            prm = cfg["params"]
            out["params"] = {"source": prm.get("source"), "fitted_on": prm.get("fitted_on", []),
                             "file": prm.get("file"), "spread": cfg.get("params_spread", 0.0),
                             "contact": sorted(prm.get("contact", {}))}
        if sh.missing:
            out["missing"] = _missing_line(sh) + "; rerun the same etroll augment command to " \
                "resume"
        elif not complete:
            out["missing"] = "the generator did not finish: rerun the same command to resume"
        if lengths[1] >= 0:
            out["length_samples"] = lengths
            out["duration_s"] = [round(lengths[0] / rate, 2), round(lengths[1] / rate, 2)]
        out["varied"] = {name: [float(lo[name]), float(hi[name])] for name in scalars
                         if hi[name] > lo[name]}
    return out


def check(path: str | os.PathLike[str]) -> list[str]:
    """Everything wrong with a dataset, one line each (empty: it is complete and intact). A
    roll file (``etroll roll --out``, ``etroll hw run``) is checked as a roll file."""
    from twin.io import ROLL_FORMAT, check_roll_file

    try:
        with h5py.File(path, "r") as peek:
            if peek.attrs.get("format") == ROLL_FORMAT:
                return check_roll_file(path)
    except OSError:
        pass  # _open says what is wrong
    problems: list[str] = []
    try:
        f = open_master(path)
    except DatasetError as e:
        return [str(e)]
    with f:
        sh = scan_shards(f, path)
        problems += sh.bad
        if sh.missing:
            n, size = int(f.attrs["n_rolls"]), int(f.attrs["shard_size"])
            digest = str(f.attrs["digest"])
            first = (k for s0, e0 in sh.missing for k in range(s0 // size, n_shards(e0, size)))
            have = {s: e for s, e, _p in sh.good}
            for k in itertools.islice(first, 8):  # the first few by name, then the count
                s, e = shard_span(k, n, size)
                if s in have and have[s] < e:
                    problems.append(f"shard {shard_name(digest, s, e)} (rolls {s}-{e - 1}) is "
                                    f"unfinished: a part holds rolls {s}-{have[s] - 1}")
                else:
                    problems.append(f"shard {shard_name(digest, s, e)} (rolls {s}-{e - 1}) is "
                                    "missing")
            problems.append(_missing_line(sh))
        for start, _stop, shard in sh.good:
            try:
                with h5py.File(shard, "r") as g:
                    for fld in ROLL_FIELDS:
                        g[fld.name][...]  # reads every chunk: catches truncation/corruption
                    status, length, raw = g["status"][:], g["length"][:], g["raw_counts"]
                    for i in np.flatnonzero(status == 0)[:4]:  # spot check rows
                        row = raw[i, : length[i] + 1]
                        empty = row == COUNT_FILL
                        if empty[: length[i]].any() or (
                                length[i] < row.shape[0] and not empty[length[i]].all()):
                            problems.append(f"shard {shard.name}: roll {start + i}: raw trace does "
                                            "not match its length")
                            break
            except (OSError, KeyError) as err:
                problems.append(f"shard {shard.name} is unreadable ({type(err).__name__}: {err})")
        if not problems and not f.attrs["complete"]:
            problems.append("the generator did not finish: rerun the same command to resume")
    return problems


def load(path: str | os.PathLike[str], fields: tuple[str, ...] = ("calibrated", "length",
                                                                  "label", "status")) -> dict:
    """Arrays of a dataset as numpy (rows of missing shards: fill values, status -1; the
    :data:`DERIVED` ``raw`` and ``calibrated`` computed from ``raw_counts``), plus label
    names, the config, ``complete`` and ``missing_rolls``. Reads the verified shards directly;
    raises :class:`DatasetError` for a foreign, incomplete or unreadable shard."""
    by_name = {fl.name: fl for fl in ROLL_FIELDS}
    stored, derived = split_fields(fields)
    with open_master(path) as f:
        sh = scan_shards(f, path)
        refuse_bad(path, sh)
        out: dict[str, Any] = {}
        for name in stored:
            fld = by_name[name]
            out[name] = np.full(f[fld.path].shape, fld.logical_fill, dtype=fld.logical_dtype)
        for s, e, shard in sh.good:
            for name, v in _read_shard(path, shard, stored).items():
                out[name][s:e] = unpack(by_name[name], v) if by_name[name].packed else v
        if derived:
            out.update(derive(out, derived, float(f.attrs["quantum_pa"]),
                              f["calibration/slope"][()], f["calibration/intercept"][()]))
            if "raw_counts" not in fields:
                del out["raw_counts"]
        out["label_names"] = [n.decode() if isinstance(n, bytes) else str(n)
                              for n in f["label_names"][:]]
        out["config"] = json.loads(f.attrs["config"])
        out["rate_hz"] = float(f.attrs["rate_hz"])
        out["used_channels"] = np.asarray(f.attrs["used_channels"])
        out["missing_rolls"] = sh.missing_rolls
        out["complete"] = bool(f.attrs["complete"]) and not sh.missing
    return out


def stored_roll(path: str | os.PathLike[str], index: int,
                fields: Iterable[str] | None = None) -> dict:
    """Roll ``index`` as the dataset at ``path`` stores it (the fields of
    augment.layout.ROLL_FIELDS, default all), read from its verified shard, with the
    dataset's ``config``, ``rate_hz``, ``used_channels``, ``phase_names`` and
    ``label_names``. Raises augment.layout.DatasetError (one line)."""
    names = [*(f.name for f in ROLL_FIELDS), *DERIVED] if fields is None else list(fields)
    stored, derived = split_fields(names)
    with open_master(path) as f:
        n = int(f.attrs["n_rolls"])
        if not 0 <= index < n:
            raise DatasetError(f"{path}: no roll {index}; the dataset has rolls 0-{n - 1}")
        sh = scan_shards(f, path)
        refuse_bad(path, sh)
        shard = next(((s, p) for s, e, p in sh.good if s <= index < e), None)
        if shard is None:
            raise DatasetError(f"{path}: roll {index} is in a shard that is not finished; "
                               "rerun the same etroll augment command to resume")
        try:
            with h5py.File(shard[1], "r") as g:
                out = {name: g[name][index - shard[0]] for name in stored}
            for fld in ROLL_FIELDS:
                if fld.packed and fld.name in out:
                    out[fld.name] = unpack(fld, out[fld.name])
        except (OSError, KeyError) as err:
            raise DatasetError(f"{path}: shard {shard[1].name} is unreadable "
                               f"({type(err).__name__}: {err})") from None
        if derived:
            out.update(derive(out, derived, float(f.attrs["quantum_pa"]),
                              f["calibration/slope"][()], f["calibration/intercept"][()]))
            if "raw_counts" not in names:
                del out["raw_counts"]
        out.update(config=json.loads(f.attrs["config"]), rate_hz=float(f.attrs["rate_hz"]),
                   used_channels=tuple(int(c) for c in f.attrs["used_channels"]),
                   phase_names=tuple(json.loads(f.attrs["phase_names"])),
                   label_names=[x.decode() if isinstance(x, bytes) else str(x)
                                for x in f["label_names"][:]],
                   samples=int(f.attrs["samples"]))
    return out
