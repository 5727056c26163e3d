"""Does the faster world still give the paper's study? For each contact-breaking threshold
(PyBullet's default 0.02 m, and the world's 0.002 m), in one run: the palm study (Fig. 2:
rotation and contact arc, fixed and dynamic palm), the Table I roll of each object (duration,
samples, rotation, slip), a Table I dataset (``--per-class`` rolls per object, the generator's
own rolls: augment.simulate.simulate_roll) classified like Table III (3-fold CV repeated over
``--cv-seeds`` fold seeds: mean and sd of each model's accuracy), and the CPU seconds its rolls
cost.

    python benchmarks/physics_bands.py [--per-class 30] [--cv-seeds 5] [--workers 2]

Bands checked on the faster setting (one JSON line each setting, then one line comparing):
the palm study's dynamic rotation within 2 deg of the no-slip prediction and its contact
travel within 0.5 mm of the touched arc (tests/test_roll.py's bands); Table I durations within
the paper's 32.6-33.8 s and samples within 1,500 +- 50; slip no larger than with PyBullet's
default; every Table III model's mean accuracy within 2 sd of the default's, the sd of a
difference of two accuracies from the fold choice (the CV seeds' pooled sd) and from the rolls
(binomial, n rolls each).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import multiprocessing as mp
import time

import numpy as np

DEFAULT_M, FAST_M = 0.02, 0.002
PAPER_DURATION_S = (32.6, 33.8)
PAPER_SAMPLES, SAMPLES_TOL = 1500, 50


def _use_threshold(breaking_m: float) -> None:
    """Worker initializer: every world this process builds uses ``breaking_m``."""
    import twin.world

    twin.world.PhysicsParams = functools.partial(twin.world.PhysicsParams,
                                                 contact_breaking_threshold_m=breaking_m)


def _physics():
    import twin.world

    return twin.world.PhysicsParams()


def _palm(mode: str) -> dict:
    """The palm study's roll (twin.studies.palm_study's, with this process's physics), and the
    no-slip rotation from its starting width."""
    from twin.procedure import PALM_STUDY
    from twin.roll import RollConfig, run_roll
    from twin.studies import no_slip_rotation_deg

    roll = run_roll(RollConfig("cylinder", palm=mode, physics=_physics()), PALM_STUDY)
    theta_deg = math.degrees(abs(PALM_STUDY.phases[-1].target_theta_rad - math.pi / 2))
    return {**roll.summary(), "no_slip_rotation_deg": no_slip_rotation_deg(
        float(roll.palm_width_m[0]), roll.config.prism.inscribed_diameter_m / 2, theta_deg)}


def _table_i(obj: str) -> dict:
    from twin.roll import RollConfig, run_roll

    return run_roll(RollConfig(obj, physics=_physics())).summary()


def _dataset_roll(args: tuple) -> tuple:
    from augment.config import AugmentConfig
    from augment.simulate import simulate_roll

    cfg_dict, index, samples = args
    t0 = time.process_time()
    row = simulate_roll(AugmentConfig.from_dict(cfg_dict), index, samples)
    return (index, time.process_time() - t0, row["raw_counts"], int(row["length"]),
            int(row["label"]), int(row["status"]))


def run_setting(breaking_m: float, per_class: int, cv_seeds: int, workers: int) -> dict:
    from augment.config import build_config
    from augment.dataset import derive, max_samples, taxel_params
    from learn.data import _filtered
    from learn.features import PeakFeatures
    from learn.models import evaluate
    from twin.procedure import TABLE_I

    cfg = build_config(per_class=per_class)
    samples = max_samples()
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, initializer=_use_threshold, initargs=(breaking_m,)) as pool:
        palm = dict(zip(("fixed", "dynamic"), pool.map(_palm, ["fixed", "dynamic"]),
                        strict=True))
        rolls = dict(zip(("cylinder", "hexagon", "square"),
                         pool.map(_table_i, ["cylinder", "hexagon", "square"]), strict=True))
        out = pool.map(_dataset_roll, [(cfg.to_dict(), i, samples) for i in range(cfg.n_rolls)])
    sensor = taxel_params()
    _, cal = cfg.sensor()
    ok = [r for r in out if r[5] == 0]
    counts = np.stack([r[2] for r in ok])
    cal_traces = derive({"raw_counts": counts}, ["calibrated"], sensor.quantum_pa,
                        cal.slope_pa_per_n, cal.intercept_pa)["calibrated"]
    X = np.stack([_filtered(c, n) for c, (_, _, _, n, _, _) in zip(cal_traces, ok, strict=True)])
    y = np.array([r[4] for r in ok])
    feats = PeakFeatures(fs=TABLE_I.rate_hz, channels=sensor.used_channels, method="paper")
    accs: dict[str, list[float]] = {}
    for seed in range(cv_seeds):
        for name, acc in evaluate(X, y, cv=3, seed=seed, features=feats)["models"].items():
            accs.setdefault(name, []).append(acc)
    return {
        "contact_breaking_m": breaking_m,
        "cpu_s_per_roll": round(float(np.mean([r[1] for r in out])), 3),
        "failed_rolls": len(out) - len(ok),
        "palm": {m: {k: palm[m][k] for k in ("rotation_deg", "contact_arc_mm",
                                             "contact_span_mm", "max_slip_mm")}
                 for m in palm},
        "palm_no_slip_rotation_deg": round(palm["dynamic"]["no_slip_rotation_deg"], 2),
        "table_i": {o: {k: s[k] for k in ("duration_s", "samples", "rotation_deg",
                                          "max_slip_mm")} for o, s in rolls.items()},
        "table_iii": {n: {"mean": round(float(np.mean(a)), 4), "sd": round(float(np.std(a)), 4)}
                      for n, a in accs.items()},
        "rolls": len(out),
    }


def compare(base: dict, fast: dict) -> dict:
    dyn = fast["palm"]["dynamic"]
    bands = {
        "palm_dynamic_rotation_vs_no_slip_deg": round(
            abs(dyn["rotation_deg"] - fast["palm_no_slip_rotation_deg"]), 2),
        "palm_travel_vs_arc_mm": round(max(abs(p["contact_span_mm"] - p["contact_arc_mm"])
                                           for p in fast["palm"].values()), 2),
    }
    durations = [s["duration_s"] for s in fast["table_i"].values()]
    samples = [s["samples"] for s in fast["table_i"].values()]
    slip_fast = max(s["max_slip_mm"] for s in fast["table_i"].values())
    slip_base = max(s["max_slip_mm"] for s in base["table_i"].values())
    models = {}
    for name, f in fast["table_iii"].items():
        b = base["table_iii"][name]
        # noise of a difference of two accuracies: the fold choice (the CV seeds' pooled sd) and
        # the rolls themselves (binomial: each setting's rolls are a sample of n)
        p = (f["mean"] + b["mean"]) / 2
        noise = 2 * math.sqrt((f["sd"] ** 2 + b["sd"] ** 2) / 2 + 2 * p * (1 - p) / fast["rolls"])
        models[name] = {"default": b["mean"], "fast": f["mean"],
                        "difference": round(f["mean"] - b["mean"], 4),
                        "noise_2sd": round(noise, 4),
                        "within": bool(abs(f["mean"] - b["mean"]) <= noise)}
    checks = {
        "palm_rotation_within_2_deg": bands["palm_dynamic_rotation_vs_no_slip_deg"] <= 2.0,
        "palm_travel_within_0.5_mm": bands["palm_travel_vs_arc_mm"] <= 0.5,
        "durations_in_paper_range": all(PAPER_DURATION_S[0] <= d <= PAPER_DURATION_S[1]
                                        for d in durations),
        "samples_in_paper_range": all(abs(s - PAPER_SAMPLES) <= SAMPLES_TOL for s in samples),
        "slip_no_larger": slip_fast <= slip_base,
        "table_iii_within_cv_noise": all(m["within"] for m in models.values()),
    }
    cpu_ratio = round(fast["cpu_s_per_roll"] / base["cpu_s_per_roll"], 3)
    checks["cpu_ratio_at_most_1"] = cpu_ratio <= 1.0  # the change must not cost CPU
    return {"compare": f"{FAST_M} m against {DEFAULT_M} m", **bands,
            "table_i_slip_mm": [slip_base, slip_fast], "table_iii": models,
            "cpu_ratio": cpu_ratio, "checks": checks, "target_cpu_ratio": 1.0,
            "target_met": all(checks.values())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--per-class", type=int, default=30)
    ap.add_argument("--cv-seeds", type=int, default=5)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    res = {}
    for m in (DEFAULT_M, FAST_M):
        res[m] = run_setting(m, args.per_class, args.cv_seeds, args.workers)
        print(json.dumps({**res[m], "target_met": res[m]["failed_rolls"] == 0,
                          "target_failed_rolls": 0}))
    print(json.dumps(compare(res[DEFAULT_M], res[FAST_M])))


if __name__ == "__main__":
    main()
