"""The learning commands: ``etroll features`` (Table II features stored beside a dataset),
``etroll classify`` (Table III), ``etroll predict`` and ``etroll compare``."""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from common.cli import (
    CliError,
    clean,
    input_file,
    nonneg_int,
    output_dir,
    output_path,
    plural,
    positive_int,
    warn,
    whole_number,
    wrote,
)
from common.files import open_hdf5

#: What ``classify --out DIR`` writes into DIR.
CLASSIFY_OUTPUTS = ("confusion.png", "peaks.png", "results.json")


def register(sub: argparse._SubParsersAction) -> None:
    _add_features(sub)
    _add_classify(sub)
    _add_predict(sub)


def _add_features(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("features", help="compute a dataset's Table II features once and store "
                       "them beside it",
                       description="Compute the Table II peak features of every roll of a "
                       "dataset, exactly as etroll classify computes them for the same options, "
                       "on all local cores, shard by shard, and store them in DATASET.h5."
                       "features/ (one file per dataset shard, named by the dataset digest, the "
                       "roll range and a digest of the options and the feature code). etroll "
                       "classify then uses them instead of loading the traces. A rerun computes "
                       "only the missing files (resume after an interruption).")
    p.add_argument("dataset", metavar="DATASET.h5", help="a complete etroll augment dataset")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="parallel workers (default: all cores)")
    p.add_argument("--method", choices=["paper", "improved"], default="paper",
                   help="peak detector")
    p.add_argument("--single-roll", action="store_true",
                   help="one rolling motion only (one peak per taxel, 40 features)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_features)


def cmd_features(args: argparse.Namespace) -> int:
    import sys

    from learn.store import FeaturesError, Interrupted, compute_features

    try:
        summary = compute_features(args.dataset, workers=args.workers, method=args.method,
                                   window="single" if args.single_roll else "full",
                                   progress=not args.no_progress)
    except FeaturesError as e:
        raise CliError(str(e)) from None
    except Interrupted as e:  # Ctrl-C or SIGTERM: one line, the finished files kept
        sys.stderr.write(f"etroll features: {e}\n")
        return e.exit_code
    if args.json:
        print(json.dumps(clean(summary), indent=2))
        return 0
    rate = f" ({summary['rolls_per_s']:g} rolls/s)" if summary["rolls_per_s"] else ""
    print(f"{summary['dataset']}: {plural(summary['rolls'], 'roll')}, "
          f"{plural(summary['n_features'], 'feature')} ({summary['method']} detector, "
          f"{summary['window']} window): {summary['computed_rolls']} computed, "
          f"{summary['reused_rolls']} already stored, in {summary['seconds']:g} s with "
          f"{plural(summary['workers'], 'worker')}{rate}")
    wrote(summary["dir"])
    return 0


def _add_classify(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("classify", help="Table III: cross-validate the six classifiers",
                       description="Extract the Table II peak features from a dataset's rolls "
                       "(or read those etroll features stored for the same options: the same "
                       "rows, no trace loaded) and cross-validate the six Table III models "
                       "(features -> PCA 95 % -> model), beside the paper's accuracies.")
    p.add_argument("dataset", nargs="+", metavar="DATA",
                   help="an etroll augment dataset, or roll files (etroll roll --out, etroll hw "
                   "run), each labelled by its object")
    p.add_argument("--cv", type=whole_number(2), default=3, help="folds (>= 2)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="random seed (>= 0)")
    p.add_argument("--method", choices=["paper", "improved"], default="paper",
                   help="peak detector")
    p.add_argument("--single-roll", action="store_true",
                   help="use one rolling motion only (one peak per taxel, 40 features)")
    p.add_argument("--out", default=None,
                   help=f"directory for the figures and results ({', '.join(CLASSIFY_OUTPUTS)})")
    p.add_argument("--save-model", default=None, help="save the best model (skops) here")
    p.add_argument("--force", action="store_true", help="replace existing output files")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=cmd_classify)


def _dataset_status(path: str, used: int, prog: str, status: np.ndarray | None = None) -> None:
    """Warn (stderr) when a dataset's rolls are not all usable: how many are used, and why
    the others are not (``status``: the rolls' statuses if known, e.g. from stored features;
    otherwise read from the dataset)."""
    if status is None:
        from augment.dataset import load

        status = load(path, fields=("status",))["status"]
    if used == status.size:
        return
    why = [f"{int((status == code).sum())} {word}" for code, word in
           ((1, "failed"), (2, "truncated"), (-1, "missing")) if (status == code).any()]
    warn(prog, f"{path}: incomplete dataset, using {used} of {plural(int(status.size), 'roll')}"
         f" ({', '.join(why)})")


def _stored_features(paths: list[str], method: str, window: str) -> tuple[dict | None, str]:
    """The features ``etroll features`` stored for this one dataset and these options, if
    complete (else None and why; a path that is not a dataset is left to the trace loader,
    which says what is wrong with it)."""
    if len(paths) != 1:
        return None, ""
    from learn.store import FeaturesError, load_stored

    try:
        return load_stored(paths[0], method, window)
    except FeaturesError:
        return None, ""


def cmd_classify(args: argparse.Namespace) -> int:
    from pathlib import Path

    from augment.layout import DatasetError
    from learn.data import load_any
    from learn.features import counts_stats, detector_stats
    from learn.models import PAPER_PCA_COMPONENTS, PAPER_TABLE_III, check_folds, evaluate
    from learn.store import peak_features_for, stored_traces

    # every input and output is checked before the work, nothing is created until it is done
    for path in args.dataset:
        if not os.path.isdir(path):  # a directory of roll files is read by load_any
            input_file(path)
    output_dir(args.out, CLASSIFY_OUTPUTS, force=args.force)
    output_path(args.save_model, force=args.force, suffixes=(".skops",))
    window = "single" if args.single_roll else "full"
    # stored features (etroll features) when complete for these options: no trace is loaded
    stored, why_not = _stored_features(args.dataset, args.method, window)
    X = None
    if stored is not None:
        y, names, rate, used = (stored["y"], stored["label_names"], stored["rate_hz"],
                                stored["used_channels"])
        source = "dataset"
    else:
        try:
            data = load_any(args.dataset, window)
        except (DatasetError, ValueError, OSError) as e:
            raise CliError(str(e)) from None
        X, y, names = data["X"], data["y"], data["label_names"]
        rate, used, source = data["rate_hz"], data["used_channels"], data["source"]
    counts = np.bincount(y, minlength=len(names))
    try:
        check_folds(y, args.cv, args.seed)
    except ValueError as e:
        raise CliError(f"--cv {args.cv}: {e} (usable rolls: "
                       f"{', '.join(f'{c} {n}' for n, c in zip(names, counts, strict=True))})"
                       ) from None
    if source == "dataset":
        _dataset_status(args.dataset[0], len(y), "etroll classify",
                        None if stored is None else stored["status"])
    feats = peak_features_for(rate, used, args.method, window)
    if stored is not None:
        res = evaluate(stored["F"], y, cv=args.cv, seed=args.seed, features=feats,
                       precomputed=True)
        detector = counts_stats(stored["peak_counts"])
    else:
        res = evaluate(X, y, cv=args.cv, seed=args.seed, features=feats)
        detector = detector_stats(X, fs=rate, method=args.method, channels=used)

    # the traces the outputs need, read before anything is written: the peaks figure's roll
    # of each class, and one roll to fit the saved model's (stateless) feature step on
    present = [k for k in range(len(names)) if counts[k] > 0]
    firsts = [int(np.flatnonzero(y == k)[0]) for k in present]
    rows = (firsts if args.out is not None else []) + ([0] if args.save_model else [])
    if X is not None:
        needed = X[rows]
    else:  # only these rolls are read, from their shards
        try:
            needed = stored_traces(args.dataset[0], [int(stored["index"][i]) for i in rows],
                                   window) if rows else None
        except DatasetError as e:
            raise CliError(f"{e} (the stored features need the dataset's shards for --out and "
                           "--save-model)") from None

    best = max(res["models"], key=res["models"].get)
    summary = {"models": res["models"],
               "pca_components": res["pca_components"],
               "pca_components_per_fold": res["pca_components_per_fold"],
               "n_features": res["n_features"], "best": best, "rolls": int(len(y)),
               "classes": names, "method": args.method, "window": window,
               "detector": detector,
               "paper": {"models": PAPER_TABLE_III, "pca_components": PAPER_PCA_COMPONENTS},
               "features_source": "traces" if stored is None else "stored"}
    if stored is not None:
        summary["features_dir"] = stored["dir"]
    written: list[str] = []
    if args.out is not None:
        from common.files import write_text_atomically
        from learn.plots import confusion_figure, peaks_figure

        out_dir = Path(args.out)
        out_dir.mkdir(parents=True, exist_ok=True)
        confusion_figure(res["confusion"][best], [names[k] for k in present],
                         f"{best}: {res['models'][best]:.1%} ({args.cv}-fold)",
                         out_dir / "confusion.png", force=args.force)
        peaks_figure(list(needed[: len(firsts)]), [names[y[i]] for i in firsts],
                     out_dir / "peaks.png", method=args.method, force=args.force,
                     fs=rate, used=used)
        summary["confusion_matrix"] = res["confusion"][best].tolist()
        write_text_atomically(out_dir / "results.json", json.dumps(clean(summary), indent=2),
                              force=args.force)
        written += [str(out_dir / name) for name in CLASSIFY_OUTPUTS]
    if args.save_model:
        from learn.models import make_pipelines, save_model, with_features

        if X is not None:
            model = make_pipelines(args.seed, feats, n_train=len(y))[best].fit(X, y)
        else:  # fitted on the stored rows; the (stateless) feature step in front takes traces
            head = make_pipelines(args.seed, "passthrough", n_train=len(y))[best]
            model = with_features(head.fit(stored["F"], y), feats.fit(needed[-1:]))
        try:
            save_model(model, args.save_model, names, force=args.force)
        except OSError as e:  # checked before the work; only a race gets here
            raise CliError(str(e)) from None
        summary["model_file"] = args.save_model
        written.append(args.save_model)
    if args.json:
        print(json.dumps(clean(summary), indent=2))
        return 0
    if stored is not None:
        print(f"features: stored ({Path(stored['dir']).name})")
    else:
        # a features directory without these options' complete set says so
        note = f" ({why_not}: etroll features stores them)" if "holds" in why_not else ""
        print(f"features: computed from the traces{note}")
    print(f"{plural(len(y), 'roll')}, "
          f"{', '.join(f'{c} {n}' for n, c in zip(names, counts, strict=True))}; "
          f"{plural(res['n_features'], 'feature')}, PCA kept "
          f"{plural(res['pca_components'], 'component')} (paper {PAPER_PCA_COMPONENTS})")
    print(f"{'model':24} {'ours':>8} {'paper':>8}")
    for name, acc in res["models"].items():
        print(f"{name:24} {acc:>8.1%} {PAPER_TABLE_III[name]:>8.1%}")
    print(f"best: {best}")
    for path in written:
        wrote(path)
    return 0


def _add_predict(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("predict", help="apply a saved model to rolls",
                       description="Classify the rolls of a dataset, or one roll file written "
                       "by `etroll roll --out`, with a model saved by `etroll classify "
                       "--save-model`.")
    p.add_argument("--model", required=True, help="skops model file")
    p.add_argument("input", help="dataset or roll file (HDF5)")
    p.add_argument("--json", action="store_true", help="print the predictions as JSON")
    p.set_defaults(func=cmd_predict)


def cmd_predict(args: argparse.Namespace) -> int:

    from augment.layout import DATASET_FORMAT, DatasetError
    from learn.data import load_roll_trace, load_traces
    from learn.models import ModelFileError, load_model

    prog = "etroll predict"
    input_file(args.model, "model")
    input_file(args.input)
    try:
        model, names = load_model(args.model)
        with open_hdf5(args.input, CliError) as f:
            kind = f.attrs.get("format")
        if kind == DATASET_FORMAT:
            data = load_traces(args.input)
            X = data["X"]
            truth = [data["label_names"][int(k)] for k in data["y"]]
        else:
            from twin.io import roll_file_info

            procedure = roll_file_info(args.input)["procedure"]
            if procedure != "table1":  # the models learn Table I rolls only
                warn(prog, f"{args.input} is a {procedure} run, not a Table I roll: the model "
                     "was trained on Table I rolls, so its label is no classification")
            X, truth = load_roll_trace(args.input), None
        pred = model.predict(X)
    except (ModelFileError, DatasetError, ValueError, OSError) as e:
        raise CliError(str(e)) from None
    predicted = [names[int(k)] for k in pred]
    out: dict = {"predictions": predicted}
    if truth is not None:
        _dataset_status(args.input, len(truth), prog)
        unseen = sorted(set(truth) - set(names))
        if unseen:
            n_unseen = sum(t in unseen for t in truth)
            warn(prog, f"{args.input}: the model never saw the "
                 f"{'class' if len(unseen) == 1 else 'classes'} {', '.join(unseen)} "
                 f"({plural(n_unseen, 'roll')}); it knows {', '.join(names)}, so those rolls "
                 "count as wrong")
            out["unseen_classes"] = unseen
        hits = [p == t for p, t in zip(predicted, truth, strict=True)]
        out["accuracy"] = float(np.mean(hits))
        if unseen:
            known = [h for h, t in zip(hits, truth, strict=True) if t not in unseen]
            out["accuracy_known_classes"] = float(np.mean(known)) if known else None
    out = clean(out)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(", ".join(out["predictions"]))
    if "accuracy" in out:
        print(f"accuracy: {out['accuracy']:.1%} over {plural(len(truth), 'roll')}")
    if out.get("accuracy_known_classes") is not None:
        print(f"accuracy on the classes the model knows: {out['accuracy_known_classes']:.1%}")
    return 0
