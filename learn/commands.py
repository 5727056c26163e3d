"""The learning commands: ``etroll classify`` (Table III) and ``etroll predict``."""

from __future__ import annotations

import argparse
import json

import numpy as np

from common.cli import CliError, nonneg_int, positive_int


def register(sub: argparse._SubParsersAction) -> None:
    _add_classify(sub)
    _add_predict(sub)


def _add_classify(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("classify", help="Table III: cross-validate the six classifiers",
                       description="Extract the Table II peak features from a dataset's rolls "
                       "and cross-validate the six Table III models (features -> PCA 95 % -> "
                       "model), beside the paper's accuracies.")
    p.add_argument("dataset", help="an etroll augment dataset")
    p.add_argument("--cv", type=positive_int, default=3, help="folds (default 3)")
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--method", choices=["paper", "improved"], default="paper",
                   help="peak detector (default: the paper's)")
    p.add_argument("--single-roll", action="store_true",
                   help="use one rolling motion only (one peak per taxel, 40 features)")
    p.add_argument("--out", default=None, help="directory for the figures and results.json")
    p.add_argument("--save-model", default=None, help="save the best model (skops) here")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_classify)


def cmd_classify(args: argparse.Namespace) -> int:
    from pathlib import Path

    from augment.dataset import DatasetError
    from learn.data import load_traces
    from learn.features import PeakFeatures, detector_stats
    from learn.models import PAPER_PCA_COMPONENTS, PAPER_TABLE_III, evaluate

    out_dir = Path(args.out) if args.out else None
    try:
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
        if args.save_model:
            from common.files import check_output

            check_output(args.save_model)
        data = load_traces(args.dataset, "single" if args.single_roll else "full")
    except (DatasetError, ValueError, OSError) as e:
        raise CliError(str(e)) from None
    X, y, names = data["X"], data["y"], data["label_names"]
    counts = np.bincount(y, minlength=len(names))
    if counts.min() < args.cv:
        raise CliError(f"each class needs at least --cv {args.cv} rolls; got "
                       f"{dict(zip(names, counts.tolist(), strict=True))}")
    feats = PeakFeatures(method=args.method, n_peaks=1 if args.single_roll else 2)
    res = evaluate(X, y, cv=args.cv, seed=args.seed, features=feats)
    best = max(res["models"], key=res["models"].get)
    summary = {"models": {k: round(v, 4) for k, v in res["models"].items()},
               "pca_components": res["pca_components"],
               "pca_components_per_fold": res["pca_components_per_fold"],
               "n_features": res["n_features"], "best": best, "rolls": int(len(y)),
               "classes": names, "method": args.method,
               "window": "single" if args.single_roll else "full",
               "detector": detector_stats(X, method=args.method),
               "paper": {"models": PAPER_TABLE_III, "pca_components": PAPER_PCA_COMPONENTS}}
    if out_dir is not None:
        from learn.plots import confusion_figure, peaks_figure

        confusion_figure(res["confusion"][best], names,
                         f"{best}: {res['models'][best]:.1%} ({args.cv}-fold)",
                         out_dir / "confusion.png")
        firsts = [int(np.flatnonzero(y == k)[0]) for k in range(len(names))]
        peaks_figure([X[i] for i in firsts], [names[y[i]] for i in firsts],
                     out_dir / "peaks.png", method=args.method)
        summary["confusion_matrix"] = res["confusion"][best].tolist()
        (out_dir / "results.json").write_text(json.dumps(summary, indent=2))
    if args.save_model:
        from learn.models import make_pipelines, save_model

        model = make_pipelines(args.seed, feats, n_train=len(y))[best].fit(X, y)
        save_model(model, args.save_model, names)
        summary["model_file"] = args.save_model
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"{len(y)} rolls, {', '.join(f'{n} {c}' for n, c in zip(names, counts, strict=True))};"
          f" {res['n_features']} features, PCA kept {res['pca_components']} components "
          f"(paper {PAPER_PCA_COMPONENTS})")
    print(f"{'model':24} {'ours':>8} {'paper':>8}")
    for name, acc in res["models"].items():
        print(f"{name:24} {acc:>8.1%} {PAPER_TABLE_III[name]:>8.1%}")
    return 0


def _add_predict(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("predict", help="apply a saved model to rolls",
                       description="Classify the rolls of a dataset, or one roll file written "
                       "by `etroll roll --out`, with a model saved by `etroll classify "
                       "--save-model`.")
    p.add_argument("--model", required=True, help="skops model file")
    p.add_argument("input", help="dataset or roll file (HDF5)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_predict)


def cmd_predict(args: argparse.Namespace) -> int:
    import h5py

    from augment.dataset import DATASET_FORMAT, DatasetError
    from learn.data import load_roll_trace, load_traces
    from learn.models import ModelFileError, load_model

    try:
        model, names = load_model(args.model)
        try:
            with h5py.File(args.input, "r") as f:
                kind = f.attrs.get("format")
        except OSError:
            raise CliError(f"{args.input}: not an HDF5 file") from None
        if kind == DATASET_FORMAT:
            data = load_traces(args.input)
            X, truth = data["X"], data["y"]
        else:
            X, truth = load_roll_trace(args.input), None
    except (ModelFileError, DatasetError, ValueError, OSError) as e:
        raise CliError(str(e)) from None
    pred = model.predict(X)
    out = {"predictions": [names[int(k)] for k in pred]}
    if truth is not None:
        out["accuracy"] = round(float((pred == truth).mean()), 4)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(", ".join(out["predictions"]))
        if "accuracy" in out:
            print(f"accuracy: {out['accuracy']:.1%}")
    return 0
