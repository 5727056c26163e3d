"""Which HDF5 filter stores a dataset's arrays best: the generator's gzip 4 + shuffle (HDF5's
built-in deflate, read by plain h5py, h5dump and MATLAB without plugins) against gzip 9, and,
when hdf5plugin is installed (it is not a dependency), Blosc with bitshuffle + zstd and Blosc2
with a delta filter; and for the raw counts, delta coding before gzip. Generates
``--per-class`` rolls per object, then rewrites each stored roll array of its shards with each
filter (chunked by roll, as the generator does) and reports KB a roll, best first.

    python benchmarks/compression_filters.py [--per-class 4]

Target: the generator's filter is within 5 % of the smallest on every array (a plugin must earn
its dependency).
"""

from __future__ import annotations

import argparse
import io
import json
import tempfile
from pathlib import Path

import h5py
import numpy as np

ARRAYS = ("raw_counts", "object_quat", "object_pos", "theta", "palm_width")
#: Target: the generator's filter's size / the smallest measured, every array
TARGET_RATIO = 1.05


def kb_per_roll(arr: np.ndarray, **filters) -> float:
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        f.create_dataset("x", data=arr, chunks=(1, *arr.shape[1:]), **filters)
    buf.seek(0)
    with h5py.File(buf, "r") as f:
        return f["x"].id.get_storage_size() / arr.shape[0] / 1024


def filters() -> dict[str, dict]:
    out = {"gzip4+shuffle (generator)": dict(compression="gzip", compression_opts=4,
                                              shuffle=True),
           "gzip9+shuffle": dict(compression="gzip", compression_opts=9, shuffle=True)}
    try:
        import hdf5plugin
    except ImportError:
        return out
    out["blosc zstd5+bitshuffle"] = dict(hdf5plugin.Blosc(
        cname="zstd", clevel=5, shuffle=hdf5plugin.Blosc.BITSHUFFLE))
    out["blosc2 zstd5+bitshuffle"] = dict(hdf5plugin.Blosc2(
        cname="zstd", clevel=5, filters=hdf5plugin.Blosc2.BITSHUFFLE))
    out["blosc2 zstd5+delta"] = dict(hdf5plugin.Blosc2(
        cname="zstd", clevel=5, filters=hdf5plugin.Blosc2.DELTA))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--per-class", type=int, default=4)
    args = ap.parse_args()
    from augment.config import build_config
    from augment.generate import generate

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "d.h5"
        generate(build_config(per_class=args.per_class), out, progress=False)
        shards = sorted(out.with_name(out.name + ".shards").glob("*.h5"))
        data = {}
        for name in ARRAYS:
            parts = []
            for p in shards:
                with h5py.File(p) as f:
                    parts.append(f[name][()])
            data[name] = np.concatenate(parts)
    try:
        import hdf5plugin  # noqa: F401
        plugin = True
    except ImportError:
        plugin = False
    for name, arr in data.items():
        sizes = {label: round(kb_per_roll(arr, **kw), 2) for label, kw in filters().items()}
        if name == "raw_counts":  # delta along time before gzip (no HDF5 filter does it)
            d = np.diff(np.where(arr < 0, 0, arr), axis=1, prepend=0).astype(np.int32)
            sizes["delta then gzip4+shuffle"] = round(kb_per_roll(
                d, compression="gzip", compression_opts=4, shuffle=True), 2)
        ours = sizes["gzip4+shuffle (generator)"]
        ratio = ours / min(sizes.values())
        print(json.dumps({"array": name, "rolls": int(arr.shape[0]), "dtype": str(arr.dtype),
                          "kb_per_roll": dict(sorted(sizes.items(), key=lambda kv: kv[1])),
                          "hdf5plugin": plugin, "generator_vs_smallest": round(ratio, 3),
                          "target_ratio": TARGET_RATIO, "target_met": bool(ratio <= TARGET_RATIO)}))


if __name__ == "__main__":
    main()
