"""Learning from a dataset without loading it: stream batches with ``augment.open_dataset``,
compute Table II peak features per batch (calibrated traces filtered as ``learn.data``
filters them: a moving average of 20 samples), and train scikit-learn's ``SGDClassifier``
incrementally (``partial_fit``), then report its accuracy on held-out rolls. With PyTorch
installed, the same again through a ``torch.utils.data.DataLoader`` over the selection.

Without a dataset it makes a small one first (``--per-class`` rolls of each object, like
``etroll augment --per-class 3``) in a temporary directory. On a handful of rolls the accuracy
says that the pipeline runs, not how well it learns.

    python examples/stream_partial_fit.py [DATASET.h5] [--batch-size 4] [--epochs 5]
                                          [--per-class 3] [--seed 0]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from sklearn.linear_model import SGDClassifier
from sklearn.model_selection import train_test_split
from sklearn.preprocessing import StandardScaler

from augment import open_dataset
from learn.features import PeakFeatures
from twin.sensor import moving_average

FIELDS = ("calibrated", "length", "label")
FILTER_WINDOW = 20  # samples: the paper's moving average (learn.data)


def features(batch: dict, pf: PeakFeatures) -> np.ndarray:
    """Table II features (n, 80) of a batch's calibrated traces (n, L, 12), each filtered over
    its own length (NaN after it), as learn.data.load_traces filters them."""
    x = np.full(batch["calibrated"].shape, np.nan)
    for j, n in enumerate(batch["length"]):
        x[j, :n] = moving_average(batch["calibrated"][j, :n], FILTER_WINDOW)
    return pf.transform(x)


def fit_scaler(batches: Iterable[dict], pf: PeakFeatures) -> StandardScaler:
    scaler = StandardScaler()
    for b in batches:
        scaler.partial_fit(features(b, pf))
    return scaler


def train(clf: SGDClassifier, batches: Iterable[dict], pf: PeakFeatures,
          scaler: StandardScaler, classes: np.ndarray) -> int:
    """One pass of ``partial_fit`` over ``batches``; returns the rolls seen."""
    seen = 0
    for b in batches:
        clf.partial_fit(scaler.transform(features(b, pf)), np.asarray(b["label"]),
                        classes=classes)
        seen += len(b["label"])
    return seen


def accuracy(clf: SGDClassifier, batches: Iterable[dict], pf: PeakFeatures,
             scaler: StandardScaler) -> tuple[int, int]:
    right = total = 0
    for b in batches:
        right += int((clf.predict(scaler.transform(features(b, pf))) == b["label"]).sum())
        total += len(b["label"])
    return right, total


def torch_path(train_sel, test_sel, pf, scaler, classes, args) -> str:
    """The same training through a torch DataLoader (map-style: len + getitem) over the
    selection, if torch is importable."""
    try:
        import torch
        from torch.utils.data import DataLoader
    except ImportError:
        return "torch not installed: the DataLoader path is skipped (pip install torch)"
    loader = DataLoader(train_sel.with_fields(FIELDS), batch_size=args.batch_size,
                        shuffle=True, generator=torch.Generator().manual_seed(args.seed))
    clf = SGDClassifier(loss="log_loss", random_state=args.seed)
    for _ in range(args.epochs):  # default_collate makes tensors; features want numpy
        train(clf, ({k: v.numpy() for k, v in b.items()} for b in loader), pf, scaler, classes)
    right, total = accuracy(clf, test_sel.batches(args.batch_size, fields=FIELDS, trim=True),
                            pf, scaler)
    return f"torch DataLoader path: held-out accuracy {right}/{total} = {right / total:.2f}"


def run(path: Path, args: argparse.Namespace) -> None:
    with open_dataset(path) as ds:
        ok = ds.select()  # finished rolls only; selection reads label and status, no trace
        classes = np.arange(len(ds.label_names))
        test_size = max(0.25, len(classes) / max(len(ok), 1))
        rows_train, rows_test = train_test_split(ok.indices, test_size=test_size,
                                                 stratify=ok.labels, random_state=args.seed)
        train_sel, test_sel = ds.select(index=rows_train), ds.select(index=rows_test)
        pf = PeakFeatures(fs=ds.rate_hz, channels=tuple(int(c) for c in ds.used_channels))
        t0 = time.perf_counter()
        scaler = fit_scaler(train_sel.batches(args.batch_size, fields=FIELDS, trim=True), pf)
        clf = SGDClassifier(loss="log_loss", random_state=args.seed)
        seen = 0
        for epoch in range(args.epochs):  # a new seeded shuffle (shards, then rolls) per pass
            seen += train(clf, train_sel.batches(args.batch_size, fields=FIELDS, shuffle=True,
                                                 seed=args.seed + epoch, trim=True),
                          pf, scaler, classes)
        right, total = accuracy(clf, test_sel.batches(args.batch_size, fields=FIELDS,
                                                      trim=True), pf, scaler)
        dt = time.perf_counter() - t0
        print(f"{path.name}: {len(ds)} rolls ({len(ok)} ok) of {', '.join(ds.label_names)}; "
              f"{len(train_sel)} to train on, {len(test_sel)} held out")
        print(f"sklearn partial_fit: {args.epochs} epochs of batches of {args.batch_size} "
              f"({seen} rolls streamed, {(seen + len(train_sel) + total) / dt:.0f} rolls/s "
              f"with features)")
        print(f"sklearn path: held-out accuracy {right}/{total} = {right / total:.2f}")
        print(torch_path(train_sel, test_sel, pf, scaler, classes, args))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", nargs="?", type=Path,
                    help="a dataset (etroll augment --out); default: make a small one")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--epochs", type=int, default=5)
    ap.add_argument("--per-class", type=int, default=3,
                    help="rolls per object of the dataset made when none is given")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.batch_size < 1 or args.epochs < 1 or args.per_class < 2:
        ap.error("--batch-size and --epochs must be >= 1, --per-class >= 2")
    if args.dataset is not None:
        run(args.dataset, args)
        return 0
    from augment.config import build_config
    from augment.generate import generate

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rolls.h5"
        t0 = time.perf_counter()
        cfg = build_config(per_class=args.per_class, seed=args.seed)
        generate(cfg, out, progress=False, shard_size=2)  # small shards: batches cross them
        print(f"made {cfg.n_rolls} rolls in {time.perf_counter() - t0:.1f} s "
              f"(etroll augment --per-class {args.per_class})")
        run(out, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
