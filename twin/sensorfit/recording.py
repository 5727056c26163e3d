"""A probe recording: reading and validating it (CSV or HDF5), and writing one as CSV.

The columns (``docs/sensor_fit.md``): ``t_s``, ``x_m``, ``force_n`` and/or ``depth_m``,
``p0_pa .. pN_pa``; SI units (s, m, N, Pa), any number of taxels, any pitch.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

#: The columns a recording has (units in the names).
COLUMNS_DOC = "t_s, x_m, force_n and/or depth_m, p0_pa .. pN_pa"
#: Metadata a recording may carry (CSV ``# key = value`` lines before the header, HDF5 root
#: attributes): the package centres in the recording's x frame, mm (one value: taxel 0's, the
#: others at the fitted pitch), which locate the hole offset.
META_KEYS = ("packages_mm",)
_P_COLUMN = re.compile(r"p(\d+)_pa")


@dataclass
class Recording:
    """A probe recording: ``p_pa`` (T, N) absolute Pa, one column per taxel in order along the
    strip; ``force_n`` and/or ``depth_m`` (T,) (None when absent); ``meta`` from the file."""

    name: str
    t_s: np.ndarray
    x_m: np.ndarray
    p_pa: np.ndarray
    force_n: np.ndarray | None = None
    depth_m: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def n_taxels(self) -> int:
        return self.p_pa.shape[1]

    @property
    def load_kind(self) -> str:
        """"force" when the recording has force (used even with depth), else "depth"."""
        return "force" if self.force_n is not None else "depth"

    @property
    def load(self) -> np.ndarray:
        return self.force_n if self.force_n is not None else self.depth_m

    @property
    def gain_unit(self) -> str:
        return "Pa/N" if self.load_kind == "force" else "Pa/m"


def _hint(name: str) -> str:
    low = name.lower()
    if re.fullmatch(r"(p|pressure|taxel|baro)?_?\d+(_(pa|kpa|hpa|mbar))?", low) and \
            not _P_COLUMN.fullmatch(low):
        return "; taxel columns are named p0_pa, p1_pa, ... (Pa)"
    for suffix, unit in (("_mm", "m"), ("_um", "m"), ("_kpa", "Pa"), ("_hpa", "Pa"),
                         ("_mbar", "Pa"), ("_g", "N"), ("_kg", "N"), ("_ms", "s"), ("_mn", "N")):
        if low.endswith(suffix):
            return f"; give SI units ({unit}): e.g. {low[:-len(suffix)]}_{unit.lower()}"
    return ""


def _columns(names: list[str], where: str) -> tuple[list[int], dict[str, int]]:
    """Column indices of the taxels (in order) and of the named columns; ValueError naming the
    problem otherwise."""
    seen: dict[str, int] = {}
    for i, raw in enumerate(names):
        n = raw.strip()
        if n in seen:
            raise ValueError(f"{where}: column {n!r} appears twice")
        seen[n] = i
    taxels: dict[int, int] = {}
    named: dict[str, int] = {}
    for n, i in seen.items():
        m = _P_COLUMN.fullmatch(n)
        if m:
            taxels[int(m.group(1))] = i
        elif n in ("t_s", "x_m", "force_n", "depth_m"):
            named[n] = i
        else:
            raise ValueError(f"{where}: unknown column {n!r}; expected {COLUMNS_DOC}"
                             + _hint(n))
    for n in ("t_s", "x_m"):
        if n not in named:
            raise ValueError(f"{where}: missing column {n}; expected {COLUMNS_DOC}")
    if "force_n" not in named and "depth_m" not in named:
        raise ValueError(f"{where}: missing column force_n or depth_m (the probe's load: "
                         "either or both)")
    if not taxels:
        raise ValueError(f"{where}: no taxel columns (p0_pa, p1_pa, ... in Pa)")
    missing = [k for k in range(max(taxels) + 1) if k not in taxels]
    if missing:
        raise ValueError(f"{where}: taxel columns must run p0_pa .. p{max(taxels)}_pa without "
                         f"gaps: p{missing[0]}_pa is missing")
    if len(taxels) < 2:
        raise ValueError(f"{where}: one taxel column (p0_pa): the fit needs at least two "
                         "taxels (the pitch, and neighbours to share the load)")
    return [taxels[k] for k in sorted(taxels)], named


def _parse_meta(text: str, where: str) -> dict:
    """A ``key = value`` (or ``key: value``) metadata line's known keys."""
    out = {}
    m = re.fullmatch(r"\s*([A-Za-z_]\w*)\s*[=:]\s*(.*?)\s*", text)
    if not m or m.group(1) not in META_KEYS:
        return out
    key, value = m.group(1), m.group(2).strip("[]() ")
    try:
        nums = [float(v) for v in re.split(r"[,\s]+", value) if v]
    except ValueError:
        raise ValueError(f"{where}: metadata {key} must be numbers, got {value!r}") from None
    if not nums or not all(math.isfinite(v) for v in nums):
        raise ValueError(f"{where}: metadata {key} must be finite numbers, got {value!r}")
    out[key] = nums
    return out


def _read_csv(path: Path) -> tuple[list[str], np.ndarray, list[int], dict]:
    import csv

    meta: dict = {}
    header: list[str] | None = None
    rows: list[list[str]] = []
    lines: list[int] = []
    try:
        with open(path, newline="") as fh:
            for lineno, line in enumerate(fh, start=1):
                s = line.strip()
                if not s:
                    continue
                if s.startswith("#"):
                    if header is None:
                        meta.update(_parse_meta(s[1:], f"{path} line {lineno}"))
                    continue
                cells = next(csv.reader([s]))
                if header is None:
                    header = cells
                    continue
                rows.append(cells)
                lines.append(lineno)
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text CSV file") from None
    if header is None:
        raise ValueError(f"{path}: empty recording (no header line)")
    width = len(header)
    for cells, lineno in zip(rows, lines, strict=True):
        if len(cells) != width:
            raise ValueError(f"{path} line {lineno}: {len(cells)} values, the header has "
                             f"{width} columns")
    try:
        data = np.array(rows, dtype=float).reshape(len(rows), width)
    except ValueError:
        for cells, lineno in zip(rows, lines, strict=True):
            for name, cell in zip(header, cells, strict=True):
                try:
                    float(cell)
                except ValueError:
                    raise ValueError(f"{path} line {lineno}: {name.strip()} = {cell!r} is not "
                                     "a number") from None
        raise
    return [h.strip() for h in header], data, lines, meta


def _read_hdf5(path: Path) -> tuple[list[str], np.ndarray, list[int], dict]:
    import h5py

    from common.files import open_hdf5

    with open_hdf5(path) as f:
        names = [k for k in f.keys() if isinstance(f[k], h5py.Dataset)]
        if not names:
            raise ValueError(f"{path}: no datasets at the root (expected {COLUMNS_DOC})")
        cols = []
        for n in names:
            v = np.asarray(f[n][()])
            if v.ndim != 1 or not np.issubdtype(v.dtype, np.number):
                raise ValueError(f"{path}: dataset {n} must be a 1-D numeric column, got "
                                 f"shape {v.shape} {v.dtype}")
            cols.append(v.astype(float))
        lengths = {c.size for c in cols}
        if len(lengths) != 1:
            raise ValueError(f"{path}: columns of different lengths {sorted(lengths)}")
        meta = {}
        for key in META_KEYS:
            if key in f.attrs:
                meta.update(_parse_meta(f"{key} = {' '.join(map(str, np.ravel(f.attrs[key])))}",
                                        str(path)))
    data = np.column_stack(cols)
    return names, data, list(range(1, data.shape[0] + 1)), meta


def read_recording(path: str | os.PathLike[str]) -> Recording:
    """A probe recording (CSV or HDF5, ``docs/sensor_fit.md``), validated; ValueError with one
    line naming the file and the problem (missing or unknown columns, non-numbers, NaN,
    non-increasing time, one taxel, a probe that never touches or never moves)."""
    from common.files import input_problem

    p = Path(path)
    why = input_problem(p)
    if why is not None:
        raise ValueError(f"{path}: {why}")
    try:
        with open(p, "rb") as fh:
            magic = fh.read(8)
    except OSError as e:
        raise ValueError(f"{path}: {e.strerror.lower() if e.strerror else e}") from None
    is_h5 = magic.startswith(b"\x89HDF") or p.suffix.lower() in (".h5", ".hdf5")
    names, data, lines, meta = _read_hdf5(p) if is_h5 else _read_csv(p)
    where = "row" if is_h5 else "line"
    taxel_cols, named = _columns(names, str(path))
    if data.shape[0] < 20:
        raise ValueError(f"{path}: {data.shape[0]} samples; a recording needs at least 20")
    bad = ~np.isfinite(data)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise ValueError(f"{path} {where} {lines[r]}: {names[c]} is {data[r, c]} (every value "
                         "must be a finite number)")
    t = data[:, named["t_s"]]
    dt = np.diff(t)
    if (dt <= 0).any():
        k = int(np.flatnonzero(dt <= 0)[0]) + 1
        raise ValueError(f"{path} {where} {lines[k]}: t_s = {t[k]:g} s after {t[k - 1]:g} s; "
                         "time must increase from sample to sample")
    x = data[:, named["x_m"]]
    force = data[:, named["force_n"]] if "force_n" in named else None
    depth = data[:, named["depth_m"]] if "depth_m" in named else None
    if np.ptp(x) <= 0:
        raise ValueError(f"{path}: x_m never changes: the probe must visit several positions "
                         "along the strip")
    if np.ptp(x) > 2.0:
        raise ValueError(f"{path}: x_m spans {np.ptp(x):g} m; positions are in metres "
                         "(x_mm / 1000)")
    load, lname = (force, "force_n") if force is not None else (depth, "depth_m")
    if not (load > 0).any():
        raise ValueError(f"{path}: the probe never touches the strip ({lname} is never > 0)")
    if force is not None and force.min() < -0.2 * force.max():
        raise ValueError(f"{path}: force_n goes down to {force.min():g} N against a largest "
                         f"{force.max():g} N: a press is positive (into the strip)")
    return Recording(name=str(path), t_s=t, x_m=x, p_pa=data[:, taxel_cols], force_n=force,
                     depth_m=depth, meta=meta)


def write_recording(path: str | os.PathLike[str], t_s: ArrayLike, x_m: ArrayLike,
                    p_pa: ArrayLike, force_n: ArrayLike | None = None,
                    depth_m: ArrayLike | None = None, meta: dict | None = None,
                    comment: str | None = None, force: bool = True) -> Path:
    """Write a recording as CSV (the format :func:`read_recording` reads), atomically:
    ``meta`` as ``# key = value`` lines (e.g. ``packages_mm``), ``comment`` as ``#`` lines."""
    from common.files import write_text_atomically

    p = np.atleast_2d(np.asarray(p_pa, dtype=float))
    cols = [("t_s", np.asarray(t_s, float), "{:.4f}"), ("x_m", np.asarray(x_m, float), "{:.7f}")]
    if force_n is not None:
        cols.append(("force_n", np.asarray(force_n, float), "{:.5f}"))
    if depth_m is not None:
        cols.append(("depth_m", np.asarray(depth_m, float), "{:.8f}"))
    cols += [(f"p{i}_pa", p[:, i], "{:.2f}") for i in range(p.shape[1])]
    out = []
    for line in (comment or "").splitlines():
        out.append(f"# {line}".rstrip())
    for k, v in (meta or {}).items():
        vals = np.ravel(v)
        out.append(f"# {k} = " + ", ".join(f"{float(x):.4f}" for x in vals))
    out.append(",".join(c[0] for c in cols))
    fmts = [c[2] for c in cols]
    arr = np.column_stack([c[1] for c in cols])
    for row in arr:
        out.append(",".join(f.format(v) for f, v in zip(fmts, row, strict=True)))
    return write_text_atomically(path, "\n".join(out) + "\n", force=force)
