"""What calibrating the twin buys a classifier: Table III models trained on generated data with
the default parameters, with each plant's calibrated ones, and randomised around them, each
tested on rolls of every emulated plant.

The plants stand in for real robots (benchmarks/twin_accuracy.py's: ``default``, ``far``,
``soft``, ``sloppy``); their rolls are the emulated robot stepped in lockstep with its host
(:func:`real.plant.lockstep_run`: the plant's own physics, strip, noise and placement, the joints
at the XM430's resolution), so the figures do not depend on how busy the machine is.

1. Each plant is calibrated as docs/twin.md says: a cylinder placed by a jig at the array
   midpoint, mirrored from there without the observer, ``etroll calibrate``'s fit
   (:func:`benchmarks.twin_accuracy.plant_calibration`), written as a params file.
2. Training sets of ``--per-class`` rolls per object (``etroll augment``, one seed): the
   defaults; ``--params`` (the plant's calibrated strip); ``--params --params-spread K``.
3. Test rolls: ``--test-per-class`` Table I rolls per object of each plant, the object placed
   by the paper's rule (its own seeds). Their raw streams are calibrated as the user of each
   twin would: with the project's unit's calibration for the default twin (what ``etroll hw
   run`` stores), with the calibrated strip's (``twin.params.apply_params_to_unit``) otherwise.
4. Each Table III model (features -> scaler -> PCA 95 % -> model) is trained on each set and
   tested on each plant's rolls.

    python benchmarks/calibration_payoff.py [--per-class 30] [--test-per-class 10]
        [--plants default,far,soft,sloppy] [--spread 10] [--markdown-out FILE] [--quick]

Prints one JSON line per plant (the calibration against the plant's values, and the accuracy
per training set and model), then a summary. Target (issue 18): on every plant, the calibrated
twin's Random Subspace KNN at least as accurate as the default twin's. ``--quick``: a smoke run
(the default plant, 2 training and 1 test roll per class).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

OBJECTS = ("cylinder", "hexagon", "square")
BEST = "Random Subspace KNN"  # the paper's best model


def run_cli(argv: list[str]) -> str:
    """An etroll command in-process; its standard output returned, not printed."""
    import contextlib
    import io

    from etroll.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(argv)
    if code != 0:
        raise SystemExit(f"etroll {' '.join(argv)}: exit {code}")
    return out.getvalue()


def test_rolls(plant: str, per_class: int, strip_seed: int, first_seed: int
               ) -> tuple[list, list, list]:
    """(raw streams, object names, failed runs) of ``per_class`` Table I rolls per object of the
    plant. A run the plant itself cannot finish (the object jammed or lost: its phase timed
    out) is left out and listed, as ``etroll hw run`` would have failed it."""
    from twin_accuracy import plant_params

    from real.plant import lockstep_run
    from twin.procedure import ProcedureError

    raws, names, failed = [], [], []
    for k, obj in enumerate(OBJECTS):
        for i in range(per_class):
            seed = first_seed + 100 * k + i
            try:
                rec = lockstep_run(plant_params(obj, plant, seed, strip_seed), seed=seed,
                                   index=i)
            except ProcedureError as e:
                failed.append(f"{obj} seed {seed}: {e}")
                continue
            raws.append(np.asarray(rec["taxels"]["raw"], dtype=float))
            names.append(obj)
    return raws, names, failed


def accuracy(train_path: Path, raws: list, names: list, calibration, seed: int) -> dict:
    """Each Table III model trained on a dataset, its accuracy on the test streams."""
    from learn.data import load_any, raw_trace
    from learn.features import PeakFeatures
    from learn.models import make_pipelines

    train = load_any([train_path])
    labels = list(train["label_names"])
    traces = [raw_trace(r, calibration)[0] for r in raws]
    n = max(t.shape[0] for t in traces)
    x_test = np.full((len(traces), n, traces[0].shape[1]), np.nan)
    for i, t in enumerate(traces):
        x_test[i, : t.shape[0]] = t
    y_test = np.array([labels.index(o) for o in names])
    feats = PeakFeatures(fs=train["rate_hz"], channels=train["used_channels"])
    out = {}
    for model, pipe in make_pipelines(seed, feats, n_train=len(train["y"])).items():
        pipe.fit(train["X"], train["y"])
        out[model] = round(float(np.mean(pipe.predict(x_test) == y_test)), 4)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-class", type=int, default=30, help="training rolls per object")
    ap.add_argument("--test-per-class", type=int, default=10, help="test rolls per object and "
                    "plant")
    ap.add_argument("--plants", default="default,far,soft,sloppy")
    ap.add_argument("--spread", type=float, default=10.0, help="K of --params-spread: the "
                    "randomised set spreads K of the fit's sds")
    ap.add_argument("--strip-seed", type=int, default=300, help="the plants' strips "
                    "(twin_accuracy.py's)")
    ap.add_argument("--calibration-seed", type=int, default=400)
    ap.add_argument("--test-seed", type=int, default=5000, help="the test rolls' first seed")
    ap.add_argument("--seed", type=int, default=0, help="training sets' seed")
    ap.add_argument("--work-dir", default=None, help="keep params and datasets here (a rerun "
                    "reuses what exists)")
    ap.add_argument("--markdown-out", default=None, help="also write the table (markdown)")
    ap.add_argument("--quick", action="store_true", help="smoke run")
    args = ap.parse_args(argv)
    from twin_accuracy import PLANTS, plant_calibration, plant_params

    plants = ["default"] if args.quick else args.plants.split(",")
    for p in plants:
        if p not in PLANTS:
            ap.error(f"unknown plant {p!r}: choose from {', '.join(PLANTS)}")
    per_class = 2 if args.quick else args.per_class
    test_per_class = 1 if args.quick else args.test_per_class
    if per_class < 2 or test_per_class < 1:
        ap.error("--per-class must be >= 2 and --test-per-class >= 1")
    from twin.params import apply_params_to_unit
    from twin.taxels import unit

    tmp = tempfile.TemporaryDirectory() if args.work_dir is None else None
    work = Path(args.work_dir or tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def dataset(name: str, extra: list[str], params: Path | None = None) -> Path:
        """A training set, reused from --work-dir only when it was made from the same
        arguments and the same params file (its digest is kept beside it)."""
        import hashlib

        out = work / f"train_{name}.h5"
        key = json.dumps({"per_class": per_class, "seed": args.seed, "extra": extra,
                          "params": params.read_text() if params else None})
        digest = hashlib.sha256(key.encode()).hexdigest()
        stamp = out.with_suffix(".key")
        if not (out.exists() and stamp.exists() and stamp.read_text() == digest):
            if out.is_file():  # made from other parameters: this benchmark's own, stale
                import shutil

                out.unlink()
                shards = out.with_name(out.name + ".shards")
                if shards.is_dir() and not shards.is_symlink():
                    shutil.rmtree(shards)
            run_cli(["augment", "--per-class", str(per_class), "--seed", str(args.seed),
                     "--out", str(out), "--no-progress", "--json", *extra])
            stamp.write_text(digest)
        return out

    default_set = dataset("default", [])
    lines = []
    for plant in plants:
        fit, check = plant_calibration(plant, args.strip_seed, args.calibration_seed)
        params = work / f"params_{plant}.toml"
        fit.save_params(params, source="benchmarks/calibration_payoff.py")
        truth = plant_params("cylinder", plant, 0, args.strip_seed)
        true_gains = np.asarray(truth.taxel_gains)
        ident = [c for c in fit.channels if fit.gains_identified[c]]
        sets = {"default": default_set,
                "calibrated": dataset(f"calibrated_{plant}", ["--params", str(params)],
                                      params),
                "randomised": dataset(f"randomised_{plant}", ["--params", str(params),
                                                              "--params-spread",
                                                              f"{args.spread:g}"], params)}
        raws, names, failed = test_rolls(plant, test_per_class, args.strip_seed, args.test_seed)
        calibrations = {"default": unit()[1], "calibrated": apply_params_to_unit(params)[1]}
        acc = {name: accuracy(path, raws, names,
                              calibrations["default" if name == "default" else "calibrated"],
                              args.seed)
               for name, path in sets.items()}
        line = {
            "figure": "calibration payoff", "plant": plant,
            "hole_offset_mm": round(fit.hole_offset_m * 1e3, 3),
            "plant_hole_offset_mm": truth.hole_offset_m * 1e3,
            "gain_error_max_identified": round(float(max(
                abs(fit.gains[c] / true_gains[c] - 1) for c in ident)), 4) if ident else None,
            "fit_refused": not bool(check["improved"]), "identified": fit.identified(),
            "train_rolls_per_set": 3 * per_class, "test_rolls": len(names),
            "test_rolls_failed": failed,
            "accuracy": acc, "spread_k": args.spread,
            "target_calibrated_at_least_default": BEST,
            "target_met": bool(acc["calibrated"][BEST] >= acc["default"][BEST]),
        }
        lines.append(line)
        print(json.dumps(line), flush=True)
    summary = {"figure": "calibration payoff, all plants", "date": time.strftime("%Y-%m-%d"),
               "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
               "plants": len(lines), "plants_met": sum(x["target_met"] for x in lines),
               "target_plants_met": "all",
               "target_met": all(x["target_met"] for x in lines),
               "seconds": round(time.perf_counter() - t0, 1),
               "command": "python benchmarks/calibration_payoff.py "
               + " ".join(argv if argv is not None else sys.argv[1:])}
    print(json.dumps(summary), flush=True)
    if args.markdown_out:
        Path(args.markdown_out).write_text(markdown(lines, summary))
    if tmp is not None:
        tmp.cleanup()
    return 0


def markdown(lines: list[dict], summary: dict) -> str:
    from learn.models import PAPER_TABLE_III

    sets = ("default", "calibrated", "randomised")
    out = ["| plant | model | paper (3-fold CV) | " + " | ".join(f"trained {s}" for s in sets)
           + " |", "| --- | --- | --- | " + " | ".join("---" for _ in sets) + " |"]
    for line in lines:
        for model, paper in PAPER_TABLE_III.items():
            out.append(f"| {line['plant']} | {model} | {paper:.3f} | " + " | ".join(
                f"{line['accuracy'][s][model]:.3f}" for s in sets) + " |")
    out.append("")
    failed = sum(len(x["test_rolls_failed"]) for x in lines)
    out.append(f"Test rolls per plant: {lines[0]['test_rolls']} (lockstep, placed by the "
               f"paper's rule); training sets of {lines[0]['train_rolls_per_set']} rolls; "
               f"{failed} test runs the plants could not finish left out; "
               f"{summary['plants_met']} of {summary['plants']} plants meet the target "
               f"({summary['date']}, {summary['machine']}: `{summary['command'].strip()}`).")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
