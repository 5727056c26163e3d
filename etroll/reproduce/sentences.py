"""The report's sentences: each number of a run beside the paper's, its difference said in
words, computed from the parts' results (the manifest's) alone."""

from __future__ import annotations

import math

import numpy as np

from etroll.reproduce.parts import OBJECTS

#: Paper III-C: "varying from 32.6 seconds to 33.8 seconds", "1500 +- 50 data samples".
PAPER_DURATION_S = (32.6, 33.8)
PAPER_SAMPLES = (1450, 1550)
#: Paper Fig. 13 (Subspace KNN, three-fold): "Three squares and one hexagon were wrongly
#: predicted to be hexagons and a circle respectively" (30 rolls per class); rows true,
#: columns predicted, in OBJECTS order (the paper's "circle" is the cylinder).
PAPER_FIG13 = [[30, 0, 0], [1, 29, 0], [0, 3, 27]]


def _more(d: float, unit: str, digits: int = 1, more: str = "more", less: str = "less") -> str:
    """'3.9 deg less' / 'the same' for a difference ours - paper."""
    if round(abs(d), digits) == 0:
        return "the same"
    return f"{abs(d):.{digits}f}{unit} {more if d > 0 else less}"


def _range_sentence(lo: float, hi: float, ref: tuple[float, float], unit: str, digits: int = 1
                    ) -> str:
    if lo >= ref[0] and hi <= ref[1]:
        return f"inside the paper's {ref[0]:g}-{ref[1]:g}{unit}"
    parts = []
    if lo < ref[0]:
        parts.append(f"{ref[0] - lo:.{digits}f}{unit} below")
    if hi > ref[1]:
        parts.append(f"{hi - ref[1]:.{digits}f}{unit} above")
    return f"{' and '.join(parts)} the paper's {ref[0]:g}-{ref[1]:g}{unit}"


def misclassified(cm: list[list[int]], classes: list[str]) -> str:
    """'4 of 90 rolls misclassified (3 squares as hexagon, ...)' from a confusion matrix
    (rows true, columns predicted)."""
    wrong = [(int(cm[i][j]), classes[i], classes[j]) for i in range(len(classes))
             for j in range(len(classes)) if i != j and cm[i][j]]
    if not wrong:
        return "no roll misclassified"
    n = sum(w[0] for w in wrong)
    total = int(np.sum(cm))
    return (f"{n} of {total} rolls misclassified (" + ", ".join(
        f"{c} {t}{'s' if c > 1 else ''} as {p}" for c, t, p in sorted(wrong, reverse=True))
        + ")")


def palm_rows(r: dict) -> list[list[str]]:
    p, g = r["paper"], r["geometry"]
    R = g["radius_mm"]
    fx, dy = r["fixed"], r["dynamic"]
    rows = []
    d = fx["rotation_deg"] - p["fixed"]["rotation_deg"]
    sens, pull = g["fixed_theta_end_deg"]
    rows.append(["object rotation, fixed 68.5 mm palm", f"{fx['rotation_deg']:.1f} deg",
                 f"{p['fixed']['rotation_deg']} deg",
                 f"{_more(d, ' deg')}: a rigid cylinder cannot stay between parallel fingers at "
                 f"a fixed width, so the pushing (sensing) finger stays more upright "
                 f"({sens:.0f} deg from the palm when the pulling finger ends at {pull:.0f} deg) "
                 "and the object turns with it."])
    d = dy["rotation_deg"] - p["dynamic"]["rotation_deg"]
    rows.append(["object rotation, dynamic palm (eq. 5)", f"{dy['rotation_deg']:.1f} deg",
                 f"{p['dynamic']['rotation_deg']} deg",
                 f"{_more(d, ' deg')}: rolling without slip between parallel fingers predicts "
                 f"{r['no_slip_rotation_deg']:.1f} deg from this run's starting width "
                 f"{g['dynamic_width_start_mm']:.1f} mm, which the simulation meets to "
                 f"{abs(dy['rotation_deg'] - r['no_slip_rotation_deg']):.1f} deg; the paper's "
                 f"value lies {abs(p['dynamic']['rotation_deg'] - r['no_slip_rotation_deg']):.1f}"
                 f" deg {'above' if p['dynamic']['rotation_deg'] > r['no_slip_rotation_deg'] else 'below'}"  # noqa: E501
                 " it, which this rigid-body model does not explain."])
    for mode, label in (("fixed", "contact arc on the strip, fixed palm"),
                        ("dynamic", "contact arc on the strip, dynamic palm")):
        ours, paper = r[mode]["contact_arc_mm"], p[mode]["contact_arc_mm"]
        rows.append([label, f"{ours:.1f} mm", f"{paper} mm",
                     f"{_more(ours - paper, ' mm', more='longer', less='shorter')} "
                     f"({100 * (ours / paper - 1):+.1f} %): the cylinder rolled "
                     f"{math.degrees(ours / R):.0f} deg over the sensing finger against the "
                     f"paper's {math.degrees(paper / R):.0f} deg (arc / radius), with "
                     f"{r[mode]['max_slip_mm']:.2f} mm of slip at most."])
    d = r["arc_increase_pct"] - p["arc_increase_pct"]
    sf = 100 * (1 - fx["contact_arc_mm"] / p["fixed"]["contact_arc_mm"])
    sd = 100 * (1 - dy["contact_arc_mm"] / p["dynamic"]["contact_arc_mm"])
    rows.append(["contact arc increase, dynamic over fixed", f"{r['arc_increase_pct']:+.1f} %",
                 f"{p['arc_increase_pct']:+.1f} %",
                 f"{_more(d, ' points', more='higher', less='lower')}: our fixed-palm arc is "
                 f"{sf:.1f} % {'shorter' if sf >= 0 else 'longer'} than the paper's and our "
                 f"dynamic one {sd:.1f} % {'shorter' if sd >= 0 else 'longer'}."])
    d = r["rotation_increase_pct"] - p["rotation_increase_pct"]
    with_paper_fixed = 100 * (dy["rotation_deg"] / p["fixed"]["rotation_deg"] - 1)
    with_paper_dynamic = 100 * (p["dynamic"]["rotation_deg"] / fx["rotation_deg"] - 1)
    mostly = ("fixed" if abs(with_paper_dynamic - p["rotation_increase_pct"])
              > abs(with_paper_fixed - p["rotation_increase_pct"]) else "dynamic")
    rows.append(["object rotation increase (Fig. 2 caption)",
                 f"{r['rotation_increase_pct']:+.1f} %", f"{p['rotation_increase_pct']:+.1f} %",
                 f"{_more(d, ' points', more='higher', less='lower')}, mostly from the {mostly} "
                 f"palm: our dynamic rotation over the paper's fixed one gives "
                 f"{with_paper_fixed:+.1f} %, the paper's dynamic over our fixed one "
                 f"{with_paper_dynamic:+.1f} %."])
    w0, w1, wp = (g["dynamic_width_start_mm"], g["dynamic_width_end_mm"],
                  g["dynamic_width_parallel_mm"])
    s_end, r_end = g["dynamic_theta_end_deg"]
    rows.append(["palm width, dynamic palm", f"{w0:.1f} to {w1:.1f} mm",
                 "68.5 mm fixed; 50-150 mm range (II-A)",
                 f"fingers kept parallel ({abs(s_end - r_end):.1f} deg apart at the end) hold "
                 f"the cylinder at a constant distance W sin(theta), so the palm must open to "
                 f"W0 / sin({r_end:.1f} deg) = {wp:.1f} mm; ours ends "
                 f"{_more(w1 - wp, ' mm', more='wider', less='narrower')}, within the hand's "
                 "50-150 mm; the paper states no end width."])
    return rows


def roll_rows(rolls: dict) -> list[list[str]]:
    rows = []
    for obj, s in rolls.items():
        rows.append([obj, f"{s['duration_s']:.1f} s", f"{s['samples']}",
                     f"{s['rotation_deg']:.1f} deg", f"{s['contact_span_mm']:.1f} mm",
                     f"{s['max_slip_mm']:.2f} mm", f"{s['max_penetration_mm']:.2f} mm",
                     f"{s['palm_width_mm'][0]:.1f}-{s['palm_width_mm'][1]:.1f} mm"])
    return rows


def roll_sentences(rolls: dict) -> list[list[str]]:
    durs = [s["duration_s"] for s in rolls.values()]
    samples = [s["samples"] for s in rolls.values()]
    slip = max(rolls.values(), key=lambda s: s["max_slip_mm"])
    return [
        ["roll duration (one roll per object)", f"{min(durs):.1f}-{max(durs):.1f} s",
         f"{PAPER_DURATION_S[0]}-{PAPER_DURATION_S[1]} s",
         f"{_range_sentence(min(durs), max(durs), PAPER_DURATION_S, ' s')}; the three objects' "
         f"rolls differ by {max(durs) - min(durs):.2f} s (the dataset below has the spread)."],
        ["samples per roll at 45 Hz", f"{min(samples)}-{max(samples)}", "1500 +- 50",
         f"{_range_sentence(min(samples), max(samples), PAPER_SAMPLES, ' samples', 0)}."],
        ["object sliding", f"max slip {slip['max_slip_mm']:.2f} mm ({slip['object']})",
         "none noticeable",
         f"the paper saw no sliding but did not measure it; ours slides at most "
         f"{slip['max_slip_mm']:.2f} mm ({slip['object']}), "
         f"{'under' if slip['max_slip_mm'] < 0.5 else 'over'} half a millimetre over a "
         f"{max(s['contact_span_mm'] for s in rolls.values()):.0f} mm travel on the strip."],
    ]


def dataset_rows(d: dict) -> list[list[str]]:
    lo, hi = d["duration_s"]
    means = {k: v["mean_duration_s"] for k, v in d["per_class"].items()}
    spread_in = max(v["duration_s"][1] - v["duration_s"][0] for v in d["per_class"].values())
    long_c, short_c = max(means, key=means.get), min(means, key=means.get)
    paper_span = PAPER_DURATION_S[1] - PAPER_DURATION_S[0]
    rows = [
        ["rolls", f"{d['ok']} of {d['rolls']} ok ({d['failed']} failed, {d['truncated']} "
         "truncated)", "90 (30 per class)",
         "the same count" if d["rolls"] == 90 else
         f"{d['rolls']} rolls ({d['rolls'] // len(OBJECTS)} per class): a --quick run."],
        ["roll duration over the dataset", f"{lo:.1f}-{hi:.1f} s",
         f"{PAPER_DURATION_S[0]}-{PAPER_DURATION_S[1]} s",
         f"{_range_sentence(lo, hi, PAPER_DURATION_S, ' s')}, a spread of {hi - lo:.2f} s "
         f"against the paper's {paper_span:.1f} s: the class means differ by "
         f"{means[long_c] - means[short_c]:.2f} s ({long_c} longest, {short_c} shortest) and "
         f"rolls within a class by up to {spread_in:.2f} s."],
        ["samples per roll", f"{d['samples'][0]}-{d['samples'][1]}", "1500 +- 50",
         f"{_range_sentence(d['samples'][0], d['samples'][1], PAPER_SAMPLES, ' samples', 0)}."],
        ["dataset dimensions", f"{d['ok']} x {d['channels']} x {d['samples'][0]}-"
         f"{d['samples'][1]}", "90 x 10 x 1500 +- 50",
         "the same ten middle taxels (taxel 1 was faulty in the paper, taxel 12 is unused)."],
    ]
    return rows


def table3_rows(t: dict) -> list[list[str]]:
    rows = []
    classes = t["classes"]
    for name, acc in t["models"].items():
        paper = t["paper"][name]
        d = 100 * (acc - paper)
        rows.append([name, f"{acc:.1%}", f"{paper:.1%}",
                     f"{_more(d, ' points', more='higher', less='lower')}: ours "
                     f"{misclassified(t['confusion'][name], classes)}; the paper's "
                     f"{round((1 - paper) * 90)} of 90."])
    return rows


def pca_sentence(t: dict) -> str:
    n, paper = t["pca_components"], t["paper_pca_components"]
    diff = ("the same count" if n == paper else
            f"{_more(n - paper, '', 0, more=' more', less=' fewer')} components")
    s = (f"{diff}: the first "
         f"{t['paper_components_kept']} components hold {t['variance_at_paper_components']:.1%} "
         f"of the variance of our {t['n_features']} standardised features")
    if n >= t["pca_max_components"]:
        s += (f", and {t['rolls']} rolls allow at most {t['pca_max_components']} components, "
              "so the roll count caps it")
    return s + "."


def overlay_sentence(o: dict) -> str:
    gains = np.asarray(o["gain_ratio"])
    pairs = [(gains[row["channel"]], row["amplitude_ratio"]) for row in o["per_channel"]
             if row["loaded"] and row.get("amplitude_ratio") is not None]
    m = o["median"]
    s = (f"The emulated robot differs from the twin as a real one would (strip friction "
         f"{o['plant']['strip_friction']} against {o['twin']['strip_friction']}, hole offset "
         f"{o['plant']['hole_offset_mm']:.1f} against {o['twin']['hole_offset_mm']:.1f} mm, "
         f"noise {o['plant']['noise_pa']:g} against {o['twin']['noise_pa']:g} Pa, per-taxel "
         f"gains {gains.min():.2f}-{gains.max():.2f} of the twin's, a "
         f"{o['plant']['dead_time_ms']:g} ms servo dead time); the twin's median real/predicted "
         f"peak amplitude ratio is {m['amplitude_ratio']:.2f}")
    if len(pairs) >= 3:
        a, b = np.array(pairs).T
        r = float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 and b.std() > 0 else float("nan")
        s += (f", and across the {len(pairs)} loaded taxels with a peak the amplitude ratio "
              f"follows the plant's gain ratio with r = {r:.2f}" if math.isfinite(r) else "")
    return s + " (an uncalibrated twin: etroll calibrate fits these gains)."


def dash_if_none(x: float | None, spec: str) -> str:
    """A number formatted with ``spec``; '-' for None (a NaN in the manifest)."""
    return "-" if x is None else format(x, spec)


def not_loaded_sentence(o: dict) -> str:
    """The taxels left out of the twin's medians, with their r and NRMSE: those whose real
    trace never spans LOADED_N (twinmode.trace_metrics.loaded, as etroll compare decides)."""
    from twinmode.trace_metrics import LOADED_N

    silent = [row for row in o["per_channel"] if not row["loaded"]]
    if not silent:
        return (f"Every compared taxel was loaded (its real trace spans at least {LOADED_N:g} N): "
                "the medians are over all of them.")
    listed = ", ".join(f"taxel {row['taxel']} (r {dash_if_none(row['r'], '.3f')}, NRMSE "
                       f"{dash_if_none(row['nrmse'], '.3f')})" for row in silent)
    return (f"Not loaded, so not in the medians: {listed}. Their real trace spans less than "
            f"{LOADED_N:g} N (twinmode.trace_metrics.LOADED_N, as etroll compare decides): an r "
            "or NRMSE there compares noise with noise.")
