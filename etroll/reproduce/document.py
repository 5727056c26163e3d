"""The report as a document: one writer per part's section, each from the part's result (the
manifest's) and the sentences of :mod:`etroll.reproduce.sentences`, written as HTML
(self-contained: inline CSS, no script, images beside it referenced relatively) and Markdown at
once."""

from __future__ import annotations

import html

from etroll.reproduce.parts import OBJECTS, PAPER_MODEL
from etroll.reproduce.sentences import (
    PAPER_FIG13,
    dash_if_none,
    dataset_rows,
    misclassified,
    not_loaded_sentence,
    overlay_sentence,
    palm_rows,
    pca_sentence,
    roll_rows,
    roll_sentences,
    table3_rows,
)


def _inline(text: str) -> str:
    """Escaped HTML of a line of text, `code` spans as <code>."""
    import re

    return re.sub(r"`([^`]+)`", r"<code>\1</code>", html.escape(str(text)))


class _Doc:
    """The report as HTML and Markdown at once (`code` spans in either)."""

    def __init__(self) -> None:
        self.html: list[str] = []
        self.md: list[str] = []

    def heading(self, level: int, text: str, anchor: str | None = None) -> None:
        a = f' id="{anchor}"' if anchor else ""
        self.html.append(f"<h{level}{a}>{html.escape(text)}</h{level}>")
        self.md.append(f"{'#' * level} {text}\n")

    def para(self, text: str, cls: str | None = None) -> None:
        c = f' class="{cls}"' if cls else ""
        self.html.append(f"<p{c}>{_inline(text)}</p>")
        self.md.append(f"{text}\n")

    def code(self, text: str) -> None:
        self.html.append(f"<pre><code>{html.escape(text)}</code></pre>")
        self.md.append(f"```\n{text}\n```\n")

    def table(self, header: list[str], rows: list[list[str]], cls: str = "") -> None:
        h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
        body = "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in row)
                       + "</tr>" for row in rows)
        self.html.append(f'<table class="{cls}"><thead><tr>{h}</tr></thead><tbody>{body}'
                         "</tbody></table>")

        def cell(c: object) -> str:
            return str(c).replace("|", "\\|").replace("\n", " ")

        self.md.append("| " + " | ".join(map(cell, header)) + " |")
        self.md.append("|" + " --- |" * len(header))
        self.md.extend("| " + " | ".join(map(cell, row)) + " |" for row in rows)
        self.md.append("")

    def figure(self, src: str, alt: str, caption: str) -> None:
        src = html.escape(src)
        self.html.append(f'<figure><a href="{src}"><img src="{src}" alt="{html.escape(alt)}">'
                         f"</a><figcaption>{_inline(caption)}</figcaption></figure>")
        self.md.append(f"![{alt}]({src})\n\n*{caption}*\n")

    def row_start(self) -> None:
        """Figures side by side (HTML; Markdown puts them one after the other)."""
        self.html.append('<div class="figrow">')

    def row_end(self) -> None:
        self.html.append("</div>")


CSS = """
body { font-family: system-ui, -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif;
       max-width: 1180px; margin: 1.5em auto; padding: 0 1.2em; color: #1d1d1f;
       line-height: 1.45; background: #fff; }
h1 { font-size: 1.7em; border-bottom: 3px solid #2e6fb5; padding-bottom: .25em; }
h2 { font-size: 1.3em; margin-top: 1.8em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: .8em 0; font-size: .9em; width: 100%; }
th, td { border: 1px solid #c9cdd3; padding: .3em .55em; text-align: left;
         vertical-align: top; }
th { background: #eef2f7; }
tbody tr:nth-child(even) { background: #fafbfc; }
table.numbers td:nth-child(2), table.numbers td:nth-child(3) { white-space: nowrap;
         font-variant-numeric: tabular-nums; }
figure { margin: 1em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { font-size: .85em; color: #555; margin-top: .3em; }
pre { background: #f4f5f7; padding: .6em; overflow-x: auto; font-size: .85em; }
p.note { font-size: .9em; color: #444; }
div.figrow { display: flex; gap: 1em; flex-wrap: wrap; }
div.figrow figure { flex: 1 1 300px; min-width: 0; }
code { background: #f4f5f7; padding: 0 .25em; border-radius: 3px; font-size: .92em; }
"""

NUMBERS_HEADER = ["quantity", "ours", "paper", "the difference"]


def _sec_palm(doc: _Doc, pr: dict, s: dict) -> None:
    doc.para("A 30 mm cylinder rolled with the right finger from perpendicular to 44 deg, once "
             "with a fixed 68.5 mm palm and once with the eq. (5) palm controller keeping the "
             "fingers parallel (twin.studies.palm_study, as `etroll palm-study`).")
    doc.figure("palm_study.png", "palm study: fixed against dynamic palm",
               "Left and middle: the hand at the start (dashed) and at the end; the white radius "
               "marks the object's rotation. Right: object rotation and palm width against the "
               "pulling finger's turn; crosses: the paper's values.")
    doc.table(NUMBERS_HEADER, palm_rows(pr), "numbers")
    doc.para(pr["explanation"], "note")


def _sec_snapshot(doc: _Doc, r: dict, s: dict) -> None:
    doc.para("Frames of a Table I cylinder roll rendered headless (PyBullet DIRECT mode), as the "
             "paper's Fig. 5 shows the palm width changing while the fingers stay parallel: "
             f"`{r['command']}` gives the same frames in one row.")
    doc.figure("snapshot.png", "snapshot strip of a cylinder roll",
               "A cylinder roll seen from -y (the rolling plane), the sensing finger on the "
               "left; the frames read left to right, then down.")


def _sec_rolls(doc: _Doc, rolls: dict, s: dict) -> None:
    doc.para(f"One roll of each object, seed {s['seed']}, index 0 (the initial pose drawn as the "
             "paper's: within 10 mm of the array midpoint, any angle), dynamic palm.")
    doc.table(["object", "duration", "samples", "rotation range", "contact span on strip",
               "max slip", "max penetration", "palm width"], roll_rows(rolls))
    doc.table(NUMBERS_HEADER, roll_sentences(rolls), "numbers")
    doc.row_start()
    for obj in rolls:
        doc.figure(f"fig10_{obj}.png", f"Fig. 10 for the {obj}",
                   f"Fig. 10, {obj}: the ten used taxels' calibrated, filtered readings as a "
                   f"heatmap and two taxels as lines: `{rolls[obj]['command']}`.")
    doc.row_end()


def _sec_dataset(doc: _Doc, d: dict, s: dict) -> None:
    doc.para(f"{d['rolls']} rolls, {d['rolls'] // len(OBJECTS)} per class, initial position "
             "uniform within 20 mm of the array midpoint and a random angle (paper III-C), "
             f"each sensed by the taxel model: `{d['command']}` ({d['generated']} rolls "
             f"generated, {d['resumed']} already there, {d['seconds']} s with "
             f"{d['workers']} workers).")
    doc.table(NUMBERS_HEADER, dataset_rows(d), "numbers")
    doc.table(["class", "rolls", "duration", "mean duration", "samples"],
              [[k, v["rolls"], f"{v['duration_s'][0]:.2f}-{v['duration_s'][1]:.2f} s",
                f"{v['mean_duration_s']:.2f} s", f"{v['samples'][0]}-{v['samples'][1]}"]
               for k, v in d["per_class"].items()])


def _sec_table3(doc: _Doc, t: dict, s: dict) -> None:
    doc.para(f"Table II peak features (two peaks per taxel, {t['n_features']} features) -> "
             f"standardised -> PCA keeping 95 % of the variance -> each model, stratified "
             f"{t['cv']}-fold cross-validation over {t['rolls']} rolls "
             f"(learn.models.evaluate; `{t['command']}` gives the same).")
    doc.table(["model", "ours", "paper", "the difference"], table3_rows(t), "numbers table3")
    doc.table(NUMBERS_HEADER, [[
        "PCA components for 95 % of the variance", str(t["pca_components"]),
        str(t["paper_pca_components"]), pca_sentence(t)]], "numbers")
    det = t["detector"]
    doc.para(f"Best model here: {t['best']} ({t['models'][t['best']]:.1%}); the paper's: "
             f"{PAPER_MODEL} ({t['paper'][PAPER_MODEL]:.1%}). The peak detector found "
             f"{det['peaks_per_channel']:.2f} peaks per taxel on average (the procedure rolls "
             f"the object over each taxel twice); {det['channels_over_2_peaks']:.1%} of the "
             f"taxels had more than two (the 2-peak vector drops the rest) and "
             f"{det['channels_without_peak']:.1%} none. PCA kept "
             f"{', '.join(map(str, t['pca_components_per_fold']))} components in the "
             "training folds.", "note")
    cm = t["confusion"][t["shown"]]
    classes = t["classes"]
    paper_cm = PAPER_FIG13 if classes == list(OBJECTS) and t["shown"] == PAPER_MODEL else None
    header = ["true class / predicted"] + classes
    rows = [[c] + [str(cm[i][j]) + (f" (paper {paper_cm[i][j]})" if paper_cm else "")
                   for j in range(len(classes))] for i, c in enumerate(classes)]
    doc.table(header, rows)
    doc.para(f"{t['shown']}, ours: {misclassified(cm, classes)}. The paper's Fig. 13: "
             f"{misclassified(PAPER_FIG13, list(OBJECTS))} (its cylinder is the 'circle').", "note")
    doc.figure("confusion.png", f"confusion matrix, {t['shown']}",
               f"Fig. 13: the cross-validated confusion matrix of {t['shown']}.")
    doc.figure("peaks.png", "peak features of one roll per class",
               "Fig. 12: the Table II features on the strongest taxels of the first roll of "
               "each class: start (green), end (red), time-to-peak and amplitude (purple), "
               "temporal mid-point (black), threshold (dashed).")


def _sec_overlay(doc: _Doc, o: dict, s: dict) -> None:
    doc.para(f"The paper has no digital twin; this part runs its palm study on the emulated "
             f"E-TRoll (three emulated XM430 servos and the taxel stream on pseudo-terminals, "
             f"the simulation with its own robot's parameters as the plant) through the hardware "
             f"path in real time ({o['ticks']} ticks in {o['hardware_s']:.1f} s, "
             f"{o['missed_deadlines']} missed deadlines, ended {o['ended']}), mirrors the "
             f"recording with the twin and compares the real and predicted traces: "
             f"`{o['command']}`.")
    m, off = o["median"], o["offset"]

    loaded = len(o["loaded_channels"])
    doc.table([f"metric (median over the {loaded} loaded taxel{'s' if loaded != 1 else ''})",
               "value"], [
        ["time offset (positive: real lags)",
         f"{off['s']:+.3f} s ({off['samples']:+d} samples)"],
        ["Pearson r", dash_if_none(m["r"], ".3f")],
        ["RMSE / range of the real trace", dash_if_none(m["nrmse"], ".3f")],
        ["peak amplitude, real / predicted", dash_if_none(m["amplitude_ratio"], ".3f")],
        ["peak time error", dash_if_none(m["peak_time_error_s"], "+.3f") + " s"]])
    doc.para(not_loaded_sentence(o), "note")
    doc.para(overlay_sentence(o), "note")
    labels = {"strip_friction": "strip friction", "rubber_friction": "rubber friction",
              "hole_offset_mm": "vent hole offset (mm)", "noise_pa": "taxel noise (Pa)",
              "dead_time_ms": "servo dead time (ms)",
              "gain_spread": "per-taxel gains about the twin's (sd, relative)"}
    doc.table(["parameter", "emulated robot (plant)", "twin"],
              [[labels.get(k, k), f"{o['plant'][k]:g}", f"{o['twin'][k]:g}"]
               for k in o["plant"]])
    doc.figure("compare.png", "real against predicted taxel traces",
               "Real (emulated robot) and predicted (twin) calibrated traces per taxel (the "
               "taxels marked 'not loaded' are out of the medians), and the two heatmaps on one "
               "colour scale.")


#: The report's sections: part, heading, anchor, writer.
SECTIONS = (
    ("palm", "1. The palm study (paper Fig. 2)", _sec_palm),
    ("snapshot", "2. A roll in frames (paper Fig. 5)", _sec_snapshot),
    ("rolls", "3. Table I rolls and Fig. 10", _sec_rolls),
    ("dataset", "4. The dataset", _sec_dataset),
    ("table3", "5. Table III, Figs. 12 and 13", _sec_table3),
    ("overlay", "6. The twin against the emulated E-TRoll", _sec_overlay),
)


def build_report(manifest: dict) -> tuple[str, str]:
    """The report (HTML, Markdown) from a manifest's results; a part without a result says
    why."""
    from common import __version__

    parts = manifest["parts"]
    s = manifest["settings"]
    doc = _Doc()
    doc.heading(1, "E-TRoll Twin: the paper reproduced")
    mode = "quick run (--quick)" if s["quick"] else "full run"
    reused = sum(1 for p in parts.values() if p["status"] == "reused")
    doc.para(f"Zhou and Spiers, E-TRoll: Tactile Sensing and Classification via A Simple Robotic "
             f"Gripper for Extended Rolling Manipulations, run end to end on the twin's "
             f"embedded default: {mode}, seed {s['seed']}, {s['cv']}-fold cross-validation, "
             f"{s['per_class']} rolls per class; etroll {__version__}; "
             f"{manifest['finished']}; {manifest['seconds']:.0f} s "
             f"({reused} of {len(parts)} parts reused from an earlier run).")
    doc.table(["part", "status", "compute time", "outputs"],
              [[p["title"], p["status"], f"{p['seconds']:.1f} s", ", ".join(p["outputs"])]
               for p in parts.values()])
    for key, heading, write in SECTIONS:
        doc.heading(2, heading, key)
        p = parts.get(key, {})
        if p.get("result") is None:
            doc.para(f"Not done: {p.get('error', 'the part did not run')}.", "note")
            continue
        write(doc, p["result"], s)
    doc.heading(2, "Redo it", "redo")
    doc.para("Rerun the same command to reuse every finished part (a part is redone when its "
             "settings change or an output is missing; --force redoes all); manifest.json "
             "holds each part's settings, digest, outputs and results.")
    doc.code(f"etroll reproduce --out DIR{' --quick' if s['quick'] else ''} --seed {s['seed']} "
             f"--cv {s['cv']}")
    body = "\n".join(doc.html)
    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>E-TRoll Twin: the paper reproduced</title><style>{CSS}</style></head>"
            f"<body>\n{body}\n</body></html>\n")
    return page, "\n".join(doc.md) + "\n"


