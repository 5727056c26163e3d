"""What calibrating the twin buys: Table III models trained on generated data with the default
parameters, with the calibrated ones, and randomised around them, each tested on rolls recorded
from the emulated E-TRoll through the hardware path (`etroll hw run`). The plant stands in for
the real robot: its strip has other per-taxel gains, a 0.9 mm hole offset (the twin's: 0.6 mm),
more noise, less friction and a servo dead time (real/plant.py).

    python benchmarks/collect_emulated_rolls.py --per-class 10 --out-dir emulated_rolls
    python benchmarks/calibration_payoff.py --test-dir emulated_rolls [--per-class 30]

1. Calibration sessions: ``--sessions`` Table I cylinder runs on the same emulated robot (plant
   seed) as the test rolls, each mirrored by the twin (``etroll twin --replay``); the strip is
   fitted on all but the last (``etroll calibrate``, with ``--fit-contact``) and checked on the
   last, held out.
2. Three training sets of ``--per-class`` rolls per object (``etroll augment``, one seed):
   the defaults; ``--params`` (the calibrated strip and contact); ``--params --params-spread K``.
3. Each Table III model (features -> scaler -> PCA 95 % -> model) is trained on each set and
   tested on the test rolls. The test rolls' traces are calibrated as the user of each twin
   would: with the project's unit's calibration for the default twin (what ``etroll hw run``
   stored), with the calibrated strip's (``twin.params.apply_params_to_unit``) otherwise.

Prints two JSON lines: the calibration (fitted against the plant's values, the held-out
normalised RMSE before and after) and the payoff (accuracy per training set and model on the
test rolls); ``--markdown`` adds the table on standard error. ``--work-dir`` keeps the
sessions, params and datasets (a rerun reuses what exists).
``--quick``: a smoke run (one palm-study session, 2 rolls per class, the session's own run as
the only test roll).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

OBJECTS = ("cylinder", "hexagon", "square")


def record_session(work: Path, index: int, plant_seed: int, procedure, name: str,
                   plant_file: str | None = None) -> tuple[Path, Path]:
    """One run on the emulated robot (hardware path) and its mirrored session."""
    from dataclasses import replace

    from real.hardware import HardwareConfig
    from real.plant import EmulatedETroll, PlantParams, load_plant_file
    from real.record import config_dict, run_hardware, save_hardware_record
    from twin.controllers import make_palm_controller
    from twin.io import read_roll_file
    from twinmode.mirror import replay
    from twinmode.session import save_session

    run, session = work / f"calibration_run_{index}.h5", work / f"session_{index}.h5"
    if not run.exists():
        base = load_plant_file(plant_file)[0] if plant_file else PlantParams()
        plant = replace(base, object="cylinder", x0_m=0.0, angle0_rad=0.0, seed=plant_seed)
        with EmulatedETroll(plant, HardwareConfig(), seed=1000 + index) as emu:
            rec, error = run_hardware(emu.host_config(), emu.taxel_port, "cylinder", procedure,
                                      make_palm_controller("dynamic"), procedure_name=name)
        if error is not None:
            raise SystemExit(f"calibration run {index} failed: {error}")
        save_hardware_record(rec, run, config_dict(HardwareConfig(), name, "dynamic",
                                                   emu.taxel_port))
    if not session.exists():
        # calibration sessions: the object placed at the midpoint (a known placement, x0 = 0)
        # and mirrored from there without the observer (etroll twin --x0-mm 0 --no-observer),
        # so the track does not come from the taxels and the hole offset is identified
        # (docs/twin.md)
        save_session(session, replay(read_roll_file(run), observe=False, x0_m=0.0),
                     {"replay": str(run), "x0_known_mm": 0.0})
    return run, session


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--test-dir", help="emulated hardware rolls (collect_emulated_rolls.py)")
    ap.add_argument("--per-class", type=int, default=30, help="training rolls per object")
    ap.add_argument("--sessions", type=int, default=2, help="calibration sessions (>= 2: the "
                    "last is held out)")
    ap.add_argument("--spread", type=float, default=10.0, help="K of --params-spread: the "
                    "Jacobian sds are lower bounds, so the randomised set spreads K of them")
    ap.add_argument("--plant-seed", type=int, default=7, help="the emulated robot (as the "
                    "test rolls')")
    ap.add_argument("--plant", default=None, help="the plant file the test rolls were recorded "
                    "with (collect_emulated_rolls.py --plant)")
    ap.add_argument("--seed", type=int, default=0, help="training sets' seed")
    ap.add_argument("--work-dir", default=None, help="keep sessions, params and datasets here")
    ap.add_argument("--markdown", action="store_true", help="also the table in Markdown, on "
                    "standard error")
    ap.add_argument("--quick", action="store_true", help="smoke run")
    args = ap.parse_args(argv)
    if not args.quick and not args.test_dir:
        ap.error("--test-dir is required (or --quick)")
    if args.sessions < (1 if args.quick else 2):
        ap.error("--sessions must be >= 2 (the last is held out)")
    from learn.data import load_any, load_roll_files
    from learn.features import PeakFeatures
    from learn.models import PAPER_TABLE_III, make_pipelines
    from twin.params import apply_params_to_unit
    from twin.procedure import PALM_STUDY, TABLE_I

    tmp = tempfile.TemporaryDirectory() if args.work_dir is None else None
    work = Path(args.work_dir or tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    procedure, name = (PALM_STUDY, "palm-study") if args.quick else (TABLE_I, "table1")
    n_sessions = 1 if args.quick else args.sessions
    runs, sessions = zip(*[record_session(work, i, args.plant_seed, procedure, name, args.plant)
                           for i in range(n_sessions)], strict=True)
    fit_on = list(sessions) if args.quick else list(sessions[:-1])
    params, report = work / "params.toml", work / "calibration.json"
    if not params.exists() or not report.exists():
        holdout = [] if args.quick else ["--holdout", str(sessions[-1])]
        report.write_text(run_cli(["calibrate", *map(str, fit_on), *holdout, "--out",
                                   str(params), "--fit-contact", "--json", "--force"]))
    cal = json.loads(report.read_text())
    held = cal.get("holdout", {})
    from real.plant import PlantParams, load_plant_file
    from twin.taxels import unit

    plant = load_plant_file(args.plant)[0] if args.plant else PlantParams()
    plant = replace(plant, seed=args.plant_seed)
    twin_unit = unit()[0]
    true_gains = plant.strip()[0].gains / twin_unit.gains
    fitted = np.asarray(cal["gains"])
    used = list(twin_unit.params.used_channels)
    gain_err = float(np.max(np.abs(fitted[used] / true_gains[used] - 1)))
    nb = held.get("before", {}).get("nrmse", cal["before"]["combined"]["nrmse"])
    na = held.get("after", {}).get("nrmse", cal["after"]["combined"]["nrmse"])
    print(json.dumps({
        "figure": "calibration", "sessions_fitted": len(fit_on),
        "hole_offset_mm": cal["hole_offset_mm"], "hole_offset_mm_sd": cal["hole_offset_mm_sd"],
        "plant_hole_offset_mm": plant.hole_offset_m * 1e3,
        "twin_hole_offset_mm": twin_unit.params.layout.hole_offset_m * 1e3,
        "gains": cal["gains"], "plant_gains": [round(float(g), 4) for g in true_gains],
        "gain_error_max_used": round(gain_err, 4),
        "nrmse_before": nb, "nrmse_after": na, "on": "holdout" if held else "fit",
        "contact_identified": cal["contact"]["identified"],
        "target_nrmse_after_over_before": 0.5, "target_met": bool(na <= 0.5 * nb)}))
    t_cal = time.perf_counter() - t0

    per_class = 2 if args.quick else args.per_class
    sets = {"default": [], "calibrated": ["--params", str(params)],
            "randomised": ["--params", str(params), "--params-spread", f"{args.spread:g}"]}
    for key, extra in sets.items():
        out = work / f"train_{key}.h5"
        if out.exists():
            continue
        run_cli(["augment", "--per-class", str(per_class), "--seed", str(args.seed), "--out",
                 str(out), "--no-progress", "--json", *extra])
    t_gen = time.perf_counter() - t0 - t_cal

    if args.quick:
        test_paths = [str(runs[0])]
    else:
        test_paths = sorted(str(p) for p in Path(args.test_dir).glob("*.h5"))
        if not test_paths:
            raise SystemExit(f"{args.test_dir}: no roll files")
    _, calibrated_cal = apply_params_to_unit(params)
    tests = {"default": load_roll_files(test_paths),
             "calibrated": load_roll_files(test_paths, calibration=calibrated_cal)}
    results = {}
    for key in sets:
        train = load_any([work / f"train_{key}.h5"])
        test = tests["default" if key == "default" else "calibrated"]
        names = list(train["label_names"])
        y_test = np.array([names.index(test["label_names"][i]) for i in test["y"]])
        feats = PeakFeatures(fs=train["rate_hz"], channels=train["used_channels"])
        acc = {}
        for model_name, pipe in make_pipelines(args.seed, feats,
                                               n_train=len(train["y"])).items():
            pipe.fit(train["X"], train["y"])
            acc[model_name] = float(np.mean(pipe.predict(test["X"]) == y_test))
        results[key] = acc
    best = "Random Subspace KNN"  # the paper's best
    print(json.dumps({
        "figure": "payoff", "train_rolls_per_set": 3 * per_class, "test_rolls": len(test_paths),
        "test_per_class": {c: sum(Path(p).name.startswith(c) for p in test_paths)
                           for c in OBJECTS},
        "accuracy": results, "spread_k": args.spread,
        "seconds": round(time.perf_counter() - t0, 1), "calibration_s": round(t_cal, 1),
        "generation_s": round(t_gen, 1), "params": str(params),
        "target_calibrated_at_least_default": best,
        "target_met": results["calibrated"][best] >= results["default"][best]}))
    if args.markdown:
        print("| model | paper (3-fold CV) | " + " | ".join(f"trained on {k}" for k in sets)
              + " |", file=sys.stderr)
        print("|" + "---|" * (2 + len(sets)), file=sys.stderr)
        for model_name, paper in PAPER_TABLE_III.items():
            print(f"| {model_name} | {paper:.3f} | " + " | ".join(
                f"{results[k][model_name]:.3f}" for k in sets) + " |", file=sys.stderr)
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
