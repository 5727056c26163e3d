"""Bytes a dataset takes per roll on disk (issue: datasets at scale; target <= 40 KB a Table I
roll, so 1,000 rolls in at most 40 MB): generates ``--per-class`` rolls per object with
``etroll augment`` in a temporary directory (the generator's own shard size unless
``--shard-size``), or measures an existing ``--dataset``, and reports the master plus its shards
per roll, and each stored dataset's share (HDF5 storage size, compressed).

    python benchmarks/dataset_bytes.py [--per-class 334] [--shard-size N] [--dataset D.h5]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import h5py

#: Target, KB (1,024 bytes) a Table I roll, master and shards together.
TARGET_KB_PER_ROLL = 40.0


def measure(out: Path, n: int) -> dict:
    shards = sorted(out.with_name(out.name + ".shards").glob("*.h5"))
    total = out.stat().st_size + sum(p.stat().st_size for p in shards)
    parts: dict[str, int] = {}
    for p in shards:
        with h5py.File(p) as f:
            def add(name, obj):
                if isinstance(obj, h5py.Dataset):
                    parts[name] = parts.get(name, 0) + obj.id.get_storage_size()
            f.visititems(add)
    per = {k: round(v / n / 1024, 2) for k, v in sorted(parts.items(), key=lambda x: -x[1])
           if v / n >= 256}
    kb = total / n / 1024
    return {"rolls": n, "shards": len(shards), "master_kb": round(out.stat().st_size / 1024, 1),
            "total_mb": round(total / 1024**2, 2), "kb_per_roll": round(kb, 2),
            "kb_per_roll_by_dataset": per,
            "kb_per_roll_metadata_and_small": round(kb - sum(per.values()), 2),
            "target_kb_per_roll": TARGET_KB_PER_ROLL, "target_met": kb <= TARGET_KB_PER_ROLL}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--per-class", type=int, default=334)
    ap.add_argument("--shard-size", type=int, default=None,
                    help="rolls per shard (default: the generator's own choice)")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--dataset", default=None, help="measure this dataset instead")
    args = ap.parse_args(argv)
    if args.dataset:
        with h5py.File(args.dataset) as f:
            n = int(f.attrs["n_rolls"])
        print(json.dumps(measure(Path(args.dataset), n)))
        return 0
    from augment.config import build_config
    from augment.generate import generate

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "d.h5"
        cfg = build_config(per_class=args.per_class)
        generate(cfg, out, workers=args.workers, progress=False, shard_size=args.shard_size)
        print(json.dumps(measure(out, cfg.n_rolls)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
