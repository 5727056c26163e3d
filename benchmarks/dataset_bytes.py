"""Bytes a dataset takes per roll on disk (issue: datasets at scale; target <= 40 KB a Table I
roll): generates ``--per-class`` rolls per object with ``etroll augment`` in a temporary
directory and reports the master plus its shards per roll, and each stored dataset's share
(HDF5 storage size, compressed).

    python benchmarks/dataset_bytes.py [--per-class 30] [--shard-size 256]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import h5py


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--per-class", type=int, default=30)
    ap.add_argument("--shard-size", type=int, default=None,
                    help="rolls per shard (default: the generator's own choice)")
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args(argv)
    from augment.config import build_config
    from augment.generate import generate

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "d.h5"
        cfg = build_config(per_class=args.per_class)
        generate(cfg, out, workers=args.workers, progress=False, shard_size=args.shard_size)
        shards = sorted(out.with_name(out.name + ".shards").glob("*.h5"))
        total = out.stat().st_size + sum(p.stat().st_size for p in shards)
        n = cfg.n_rolls
        parts: dict[str, int] = {}
        for p in shards:
            with h5py.File(p) as f:
                for name, ds in f.items():
                    parts[name] = parts.get(name, 0) + ds.id.get_storage_size()
    per = {k: round(v / n / 1024, 1) for k, v in sorted(parts.items(), key=lambda x: -x[1])
           if v / n >= 512}
    kb = total / n / 1024
    print(json.dumps({"rolls": n, "shards": len(shards), "kb_per_roll": round(kb, 1),
                      "kb_per_roll_by_dataset": per, "target_kb_per_roll": 40.0,
                      "target_met": kb <= 40.0}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
