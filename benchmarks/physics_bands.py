"""Does the faster world still give the paper's study? For each contact-breaking threshold
(PyBullet's default 0.02 m, and the world's 0.002 m), in one run: the palm study (Fig. 2:
rotation and contact arc, fixed and dynamic palm), the Table I roll of each object (duration,
samples, rotation, slip), a Table I dataset (``--per-class`` rolls per object, the generator's
own rolls: augment.simulate.simulate_roll) classified like Table III (3-fold CV repeated over
``--cv-seeds`` fold seeds: mean and sd of each model's accuracy), and the CPU seconds its rolls
cost.

    python benchmarks/physics_bands.py [--per-class 30] [--cv-seeds 5] [--workers 2]

Bands checked on the faster setting (one JSON line each setting, then one line comparing):
the palm study's dynamic rotation within 2 deg of the no-slip prediction (a looser band than
tests/test_roll.py's 0.4 deg for the world's own palm study) and its contact travel within
0.5 mm of the touched arc (tests/test_roll.py's band); Table I durations within the paper's
32.6-33.8 s and samples within 1,500 +- 50; slip no larger than with PyBullet's default; every
Table III model's mean accuracy within 2 sd of the default's; and a dataset roll's CPU seconds
no more than with the default (the change must not cost CPU).

The two settings classify the same rolls (the same configuration and roll indices: the same
objects, poses and sensor draws, only the physics differs) with the same folds and model seeds
(same labels, same CV seed), so their accuracies are paired, not independent samples: the sd of
their difference comes from the per-roll differences of correctness (McNemar-like: only the
discordant rolls, right in one setting and wrong in the other, count), over the rolls and
across the CV seeds (formula in :func:`paired_difference`).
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
    from augment.layout import derive, max_samples, taxel_params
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
    correct: dict[str, list[np.ndarray]] = {}  # per model, per CV seed: each ok roll right?
    for seed in range(cv_seeds):
        res = evaluate(X, y, cv=3, seed=seed, features=feats)
        for name, acc in res["models"].items():
            accs.setdefault(name, []).append(acc)
            correct.setdefault(name, []).append(np.asarray(res["predictions"][name]) == y)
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
        # not printed: for compare()'s paired noise band
        "_paired": {"index": [r[0] for r in ok], "correct": correct},
    }


def paired_difference(base: dict, fast: dict, name: str) -> dict:
    """Accuracy difference fast - default of model ``name`` over the rolls both settings
    classified (a roll failed in either is left out: the folds then differ between the two, and
    the pairing is of rolls only), and its noise, paired.

    d[s, i] = correct_fast[s, i] - correct_default[s, i], in {-1, 0, 1}, for CV seed s = 1..S
    and roll i = 1..n (the same roll, fold and model seed in both settings). The difference is
    D = mean over s and i of d; D_s = mean_i d[s, i] is seed s's difference.
      rolls: var_rolls = (mean_i dbar_i^2 - D^2) / n, dbar_i = mean_s d[s, i] (roll i's
        difference averaged over the seeds): the sampling variance of a mean of n paired
        differences. With one seed it is McNemar's, (b + c)/n^2 - (b - c)^2/n^3, b and c the
        discordant rolls (right only with the default; right only with the fast setting):
        rolls both get right, or both wrong, add nothing.
      folds: var_folds = var_s(D_s) / S (sample variance, ddof 1; 0 with one seed): the fold
        choice's variance of the seeds' mean difference.
      noise_2sd = 2 sqrt(var_rolls + var_folds)."""
    bi, fi = base["_paired"]["index"], fast["_paired"]["index"]
    common = sorted(set(bi) & set(fi))
    bpos, fpos = [bi.index(i) for i in common], [fi.index(i) for i in common]
    d = np.stack([f[fpos].astype(int) - b[bpos].astype(int) for b, f in
                  zip(base["_paired"]["correct"][name], fast["_paired"]["correct"][name],
                      strict=True)])  # (S, n)
    n_seeds, n = d.shape
    diff, per_seed = float(d.mean()), d.mean(axis=1)
    var_rolls = (float(np.mean(d.mean(axis=0) ** 2)) - diff ** 2) / n
    var_folds = float(np.var(per_seed, ddof=1)) / n_seeds if n_seeds > 1 else 0.0
    noise = 2 * math.sqrt(max(var_rolls, 0.0) + var_folds)
    return {"difference": round(diff, 4), "noise_2sd": round(noise, 4),
            "sd_rolls": round(math.sqrt(max(var_rolls, 0.0)), 4),
            "sd_folds": round(math.sqrt(var_folds), 4), "paired_rolls": n,
            "discordant_rolls": [int(np.count_nonzero(row)) for row in d],
            "within": bool(abs(diff) <= noise)}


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
        # paired: the same rolls, folds and seeds in both settings (paired_difference)
        models[name] = {"default": b["mean"], "fast": f["mean"],
                        **paired_difference(base, fast, name)}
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
        shown = {k: v for k, v in res[m].items() if not k.startswith("_")}
        print(json.dumps({**shown, "target_met": res[m]["failed_rolls"] == 0,
                          "target_failed_rolls": 0}))
    print(json.dumps(compare(res[DEFAULT_M], res[FAST_M])))


if __name__ == "__main__":
    main()
