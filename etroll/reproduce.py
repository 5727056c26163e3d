"""``etroll reproduce --out DIR``: the paper end to end on the embedded default, as one report.

Parts, each run by the project's own commands or library functions, in this order:

    palm      the palm study (Fig. 2): twin.studies.palm_study and its two rolls drawn
    snapshot  a snapshot strip of a cylinder roll (Fig. 5): ``etroll snapshot``
    rolls     a Table I roll of the cylinder, hexagon and square with its Fig. 10: ``etroll roll``
    dataset   the paper's 90 rolls, 30 per class (``--quick``: 3 per class): ``etroll augment``
    table3    Table III beside the paper's, PCA, the confusion matrix (Fig. 13) and the peaks
              (Fig. 12): learn.models.evaluate and learn.plots, as ``etroll classify --out``
    overlay   a palm study recorded on the in-process emulated E-TRoll through the hardware path
              (real.record), mirrored by the twin (twinmode.mirror.replay) and compared
              (``etroll compare --plot``)

DIR receives ``report.html`` (self-contained: inline CSS, no script, images as files beside it,
referenced relatively), ``report.md`` (the same content), every figure and data file, and
``manifest.json``: each part's settings, their digest, its outputs and results. A rerun reuses a
part whose digest is unchanged and whose outputs are all there; ``--force`` redoes every part.
Numbers in the report are computed from the run, every one beside the paper's with its
difference said in a sentence.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import html
import io
import json
import math
import shutil
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.cli import (
    CliError,
    nonneg_int,
    output_dir,
    plural,
    positive_int,
    whole_number,
    wrote,
)

MANIFEST_FORMAT = "etroll-reproduce"
MANIFEST_VERSION = 1
OBJECTS = ("cylinder", "hexagon", "square")
REPORT_FILES = ("report.html", "report.md", "manifest.json")
#: The emulated robot of the overlay: the plant seed (its strip's gains) and the emulator seed,
#: as benchmarks/calibration_payoff.py records its sessions.
PLANT_SEED = 7
EMULATOR_SEED = 1000
#: Paper III-C: "varying from 32.6 seconds to 33.8 seconds", "1500 +- 50 data samples".
PAPER_DURATION_S = (32.6, 33.8)
PAPER_SAMPLES = (1450, 1550)
#: Paper Fig. 13 (Subspace KNN, three-fold): "Three squares and one hexagon were wrongly
#: predicted to be hexagons and a circle respectively" (30 rolls per class); rows true,
#: columns predicted, in OBJECTS order (the paper's "circle" is the cylinder).
PAPER_FIG13 = [[30, 0, 0], [1, 29, 0], [0, 3, 27]]
PAPER_MODEL = "Random Subspace KNN"  # the paper's model of choice (Fig. 13)


class PartError(RuntimeError):
    """A part that could not finish (the command it ran has said why on stderr)."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="the paper end to end, as one HTML and Markdown report",
                       description="Run the paper end to end on the embedded default: the palm "
                       "study (Fig. 2), a snapshot strip (Fig. 5), a Table I roll of each object "
                       "with its Fig. 10, the 90-roll dataset, Table III with the confusion "
                       "matrix (Figs. 12, 13), and the twin against the emulated E-TRoll; write "
                       "DIR/report.html and DIR/report.md with every number beside the paper's. "
                       "A rerun reuses the parts whose settings did not change.")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for the report")
    p.add_argument("--quick", action="store_true",
                   help="a small run (3 rolls per class instead of 30) for checks")
    p.add_argument("--seed", type=nonneg_int, default=0,
                   help="seed of the rolls, the dataset and the cross-validation folds "
                   "(default 0)")
    p.add_argument("--cv", type=whole_number(2), default=3,
                   help="cross-validation folds of Table III (default 3, the paper's)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="parallel workers for the dataset (default: all cores); the rolls do "
                   "not depend on it")
    p.add_argument("--force", action="store_true",
                   help="redo every part, replacing what DIR holds")
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=cmd_reproduce)


# ------------------------------------------------------------------------------ parts
@dataclass
class Context:
    out: Path
    seed: int
    cv: int
    per_class: int
    quick: bool
    workers: int | None
    progress: bool
    force: bool
    previous: dict  # the manifest's entries from the last run, by part
    digest: str = ""  # the digest of the part being run


@dataclass
class Part:
    key: str
    title: str
    settings: dict
    outputs: tuple[str, ...]
    run: Callable[[Context], dict]
    helpers: tuple[Callable, ...] = ()  # code besides run whose change redoes the part
    packages: tuple[str, ...] = ("twin", "urdf")  # whose sources' change redoes the part

    @property
    def digest(self) -> str:
        return _digest(self.settings, (self.run, *self.helpers), self.packages)


def _digest(obj: Any, code: tuple[Callable, ...] = (), packages: tuple[str, ...] = ()) -> str:
    """The digest of a part's settings, the package version, the part's own code and the
    sources of the packages it runs: a part computed by other code is redone, not reused."""
    import inspect

    from common import __version__
    from common.code import package_digest

    text = json.dumps({"settings": obj, "version": __version__,
                       "code": [inspect.getsource(f) for f in code],
                       "packages": {p: package_digest(p) for p in packages}}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _parts(ctx: Context) -> list[Part]:
    dataset = Part("dataset", f"dataset ({len(OBJECTS) * ctx.per_class} rolls)",
                   {"per_class": ctx.per_class, "seed": ctx.seed, "objects": list(OBJECTS)},
                   ("dataset.h5",), _run_dataset, packages=("augment", "twin", "urdf"))
    return [
        Part("palm", "palm study (Fig. 2)", {"seed": ctx.seed, "object": "cylinder"},
             ("palm_study.png",), _run_palm, (_palm_figure, _finger_surface)),
        Part("snapshot", "snapshot strip (Fig. 5)", {"seed": ctx.seed, "index": 0,
                                                     "object": "cylinder"},
             ("snapshot.png",), _run_snapshot),
        Part("rolls", "Table I rolls and Fig. 10", {"seed": ctx.seed, "index": 0,
                                                    "objects": list(OBJECTS)},
             tuple(f"{kind}_{o}.{ext}" for o in OBJECTS
                   for kind, ext in (("roll", "h5"), ("fig10", "png"))), _run_rolls),
        dataset,
        Part("table3", "Table III, Figs. 12 and 13",
             {"dataset": dataset.digest, "cv": ctx.cv, "seed": ctx.seed, "method": "paper"},
             ("confusion.png", "peaks.png"), _run_table3, packages=("learn",)),
        Part("overlay", "twin against the emulated E-TRoll",
             {"object": "cylinder", "procedure": "palm-study", "plant_seed": PLANT_SEED,
              "emulator_seed": EMULATOR_SEED},
             ("emulated_run.h5", "session.h5", "compare.png"), _run_overlay,
             packages=("real", "twin", "learn", "urdf")),
    ]


def run_cli(argv: list[str]) -> str:
    """An etroll command in-process; its standard output returned (its stderr passes)."""
    from etroll.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(argv)
    if code in (130, 143):
        raise KeyboardInterrupt
    if code != 0:
        raise PartError(f"etroll {' '.join(argv)} exited with status {code}")
    return out.getvalue()


def _json(value: Any) -> Any:
    """JSON-ready: numpy to Python, NaN and inf to None, rounded (common.cli.clean)."""
    from common.cli import clean

    if isinstance(value, dict):
        return {str(k): _json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json(value.tolist())
    value = clean(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return value.item()
    return value


def _save_fig(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    from common.files import write_atomically

    try:
        write_atomically(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    finally:
        plt.close(fig)


# ------------------------------------------------------------------------------ palm study
def _finger_surface(width_m: float, theta: float, finger: int) -> np.ndarray:
    """The contact surface of a finger (2 points, x-z, m) at palm width and angle from +x."""
    from urdf.spec import DEFAULT_GRIPPER as g

    sign = -1.0 if finger == 0 else 1.0
    joint = np.array([sign * width_m / 2, g.palm_height_m])
    d = np.array([math.cos(theta), math.sin(theta)])
    n = -sign * np.array([math.sin(theta), -math.cos(theta)])  # towards the other finger
    base = joint + n * g.surface_offset_m
    return np.stack([base + d * g.finger_plate_start_m, base + d * g.finger_length_m])


def _palm_figure(rolls: dict, paper: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from urdf.spec import DEFAULT_GRIPPER as g

    fig = plt.figure(figsize=(12.5, 4.6), layout="constrained")
    grid = fig.add_gridspec(2, 3, width_ratios=[1, 1, 1.25])
    colours = {0: "#333333", 1: "#c0392b"}
    for col, mode in enumerate(("fixed", "dynamic")):
        ax = fig.add_subplot(grid[:, col])
        r = rolls[mode]
        radius = r.config.prism.inscribed_diameter_m / 2
        ang = r.object_angle_rad()
        for k, alpha, ls in ((0, 0.35, "--"), (-1, 1.0, "-")):
            w = float(r.palm_width_m[k])
            ax.plot([-w / 2 * 1e3, w / 2 * 1e3], [0, 0], color="0.5", lw=3, alpha=alpha)
            for f in (0, 1):
                s = _finger_surface(w, float(r.theta_rad[k, f]), f) * 1e3
                ax.plot(s[:, 0], s[:, 1], color=colours[f], lw=3 if k else 2, alpha=alpha,
                        ls=ls, solid_capstyle="butt")
                ax.plot([np.sign(f - 0.5) * w / 2 * 1e3], [0], "o", color=colours[f],
                        alpha=alpha, ms=5)
            c = r.object_pos_m[k][[0, 2]] * 1e3
            ax.add_patch(plt.Circle(c, radius * 1e3, fill=k != 0, fc="#2e6fb5", ec="#2e6fb5",
                                    alpha=0.85 if k else 0.5, ls=ls, lw=1.5))
            tip = c + radius * 1e3 * np.array([math.sin(ang[k]), math.cos(ang[k])])
            ax.plot([c[0], tip[0]], [c[1], tip[1]], color="white" if k else "#2e6fb5", lw=2)
        rot = math.degrees(float(ang.max() - ang.min()))
        ax.set_title(f"{mode} palm: object turned {rot:.1f} deg\n(paper "
                     f"{paper[mode]['rotation_deg']} deg); dashed: start", fontsize=10)
        ax.set_aspect("equal")
        lim = g.finger_length_m * 1e3
        ax.set_xlim(-lim * 0.62, lim * 1.02)
        ax.set_ylim(-8, lim + 6)
        ax.set_xlabel("x along the palm (mm)")
        if col == 0:
            ax.set_ylabel("z (mm)")
        ax.text(0.02, 0.98, "dark: sensing finger (taxels)\nred: rubber finger",
                transform=ax.transAxes, fontsize=8, va="top")
    ax_r = fig.add_subplot(grid[0, 2])
    ax_w = fig.add_subplot(grid[1, 2], sharex=ax_r)
    styles = {"fixed": ("tab:orange", "--"), "dynamic": ("tab:blue", "-")}
    for mode, r in rolls.items():
        colour, ls = styles[mode]
        turn = 90.0 - np.degrees(r.theta_rad[:, 1])  # the pulling (right) finger's turn
        rot = np.degrees(np.abs(r.object_angle_rad() - r.object_angle_rad()[0]))
        ax_r.plot(turn, rot, color=colour, ls=ls, label=f"{mode}, ours")
        ax_r.plot([44], [paper[mode]["rotation_deg"]], marker="x", ms=9, mew=2, color=colour,
                  ls="none", label=f"{mode}, paper")
        ax_w.plot(turn, r.palm_width_m * 1e3, color=colour, ls=ls, label=mode)
    ax_r.set_ylabel("object rotation (deg)", fontsize=9)
    ax_r.legend(fontsize=7.5, loc="upper left", ncols=2)
    ax_r.grid(alpha=0.3)
    ax_w.set_ylabel("palm width (mm)", fontsize=9)
    ax_w.set_xlabel("right (pulling) finger's turn from perpendicular (deg)", fontsize=9)
    ax_w.legend(fontsize=7.5, loc="upper left")
    ax_w.grid(alpha=0.3)
    fig.suptitle("Palm study (paper Fig. 2): 30 mm cylinder, the right finger from perpendicular "
                 "to 44 deg, seen from -y", fontsize=11)
    _save_fig(fig, path)


def _run_palm(ctx: Context) -> dict:
    from twin.procedure import PALM_STUDY
    from twin.roll import RollConfig, run_roll
    from twin.studies import palm_study

    res = palm_study(seed=ctx.seed)
    rolls = {mode: run_roll(RollConfig("cylinder", palm=mode, seed=ctx.seed), PALM_STUDY)
             for mode in ("fixed", "dynamic")}
    _palm_figure(rolls, res["paper"], ctx.out / "palm_study.png")
    d, f = rolls["dynamic"], rolls["fixed"]
    radius = d.config.prism.inscribed_diameter_m / 2
    end = np.degrees(d.theta_rad[-1])  # (sensing, rubber) from +x
    res["geometry"] = {
        "radius_mm": radius * 1e3,
        "dynamic_width_start_mm": float(d.palm_width_m[0]) * 1e3,
        "dynamic_width_end_mm": float(d.palm_width_m[-1]) * 1e3,
        "dynamic_theta_end_deg": end.tolist(),
        # parallel fingers a constant distance apart: W sin(theta) stays W0
        "dynamic_width_parallel_mm": float(d.palm_width_m[0]) * 1e3
        / math.sin(math.radians(float(end[1]))),
        "fixed_theta_end_deg": np.degrees(f.theta_rad[-1]).tolist(),
    }
    return res


def _run_snapshot(ctx: Context) -> dict:
    argv = ["snapshot", "--object", "cylinder", "--seed", str(ctx.seed), "--index", "0",
            "--out", str(ctx.out / "snapshot.png"), "--force"]
    run_cli(argv)
    return {"command": "etroll " + " ".join(argv[:-3] + ["--out", "snapshot.png"])}


def _run_rolls(ctx: Context) -> dict:
    out: dict = {}
    for obj in OBJECTS:
        argv = ["roll", "--object", obj, "--seed", str(ctx.seed), "--index", "0",
                "--out", str(ctx.out / f"roll_{obj}.h5"),
                "--plot", str(ctx.out / f"fig10_{obj}.png"), "--force", "--json"]
        out[obj] = json.loads(run_cli(argv))
        out[obj]["command"] = (f"etroll roll --object {obj} --seed {ctx.seed} --plot "
                               f"fig10_{obj}.png")
    return out


def _dataset_digest(path: Path) -> str | None:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return str(f.attrs.get("digest"))
    except OSError:
        return None


def _run_dataset(ctx: Context) -> dict:
    from augment.config import build_config
    from augment.dataset import load, shard_dir

    path = ctx.out / "dataset.h5"
    before = ctx.previous.get("dataset")
    stale = (ctx.force or (before is not None and before.get("digest") != ctx.digest)
             or _dataset_digest(path) != build_config(
                 None, per_class=ctx.per_class, seed=ctx.seed, objects=OBJECTS).digest())
    if stale:  # an earlier run's dataset, made with other settings or code (or --force)
        path.unlink(missing_ok=True)
        if shard_dir(path).is_dir():
            shutil.rmtree(shard_dir(path))
    # else: the same settings and code resume an interrupted generation (etroll augment)
    argv = ["augment", "--per-class", str(ctx.per_class), "--seed", str(ctx.seed),
            "--objects", *OBJECTS, "--out", str(path), "--json"]
    if ctx.workers:
        argv += ["--workers", str(ctx.workers)]
    if not ctx.progress:
        argv.append("--no-progress")
    summary = json.loads(run_cli(argv))
    d = load(path, fields=("length", "label", "status"))
    ok = d["status"] == 0
    rate = d["rate_hz"]
    length = d["length"].astype(int)
    dur = (length - 1) / rate  # a roll's duration: first to last sample
    per_class = {}
    for k, name in enumerate(d["label_names"]):
        sel = ok & (d["label"] == k)
        if sel.any():
            per_class[name] = {"rolls": int(sel.sum()),
                               "duration_s": [float(dur[sel].min()), float(dur[sel].max())],
                               "mean_duration_s": float(dur[sel].mean()),
                               "samples": [int(length[sel].min()), int(length[sel].max())]}
    return {"rolls": int(len(ok)), "ok": int(ok.sum()), "failed": int((d["status"] == 1).sum()),
            "truncated": int((d["status"] == 2).sum()),
            "duration_s": [float(dur[ok].min()), float(dur[ok].max())],
            "samples": [int(length[ok].min()), int(length[ok].max())],
            "per_class": per_class, "rate_hz": rate,
            "channels": int(len(d["used_channels"])), "seconds": summary.get("seconds"),
            "generated": summary.get("generated"), "resumed": summary.get("resumed"),
            "workers": summary.get("workers"),
            "command": f"etroll augment --per-class {ctx.per_class} --seed {ctx.seed} "
                       "--out dataset.h5"}


def _run_table3(ctx: Context) -> dict:
    from sklearn.decomposition import PCA
    from sklearn.preprocessing import StandardScaler

    from learn.data import load_any
    from learn.features import PeakFeatures, detector_stats
    from learn.models import PAPER_PCA_COMPONENTS, PAPER_TABLE_III, evaluate
    from learn.plots import confusion_figure, peaks_figure

    data = load_any([ctx.out / "dataset.h5"])
    X, y, names = data["X"], data["y"], list(data["label_names"])
    feats = PeakFeatures(fs=data["rate_hz"], channels=data["used_channels"], method="paper")
    res = evaluate(X, y, cv=ctx.cv, seed=ctx.seed, features=feats)
    best = max(res["models"], key=res["models"].get)
    present = [k for k in range(len(names)) if (y == k).any()]
    shown = PAPER_MODEL if PAPER_MODEL in res["confusion"] else best
    confusion_figure(res["confusion"][shown], [names[k] for k in present],
                     f"{shown}: {res['models'][shown]:.1%} ({ctx.cv}-fold)",
                     ctx.out / "confusion.png")
    firsts = [int(np.flatnonzero(y == k)[0]) for k in present]
    peaks_figure([X[i] for i in firsts], [names[y[i]] for i in firsts], ctx.out / "peaks.png",
                 method="paper", fs=data["rate_hz"], used=data["used_channels"])
    scaled = StandardScaler().fit_transform(res["features"])
    cum = np.cumsum(PCA(svd_solver="full").fit(scaled).explained_variance_ratio_)
    k22 = min(PAPER_PCA_COMPONENTS, cum.size)
    return {"models": res["models"], "paper": PAPER_TABLE_III, "best": best, "shown": shown,
            "confusion": {m: c.tolist() for m, c in res["confusion"].items()},
            "classes": [names[k] for k in present], "rolls": int(len(y)), "cv": ctx.cv,
            "pca_components": res["pca_components"],
            "pca_components_per_fold": res["pca_components_per_fold"],
            "pca_max_components": int(min(scaled.shape[0] - 1, scaled.shape[1])),
            "variance_at_paper_components": float(cum[k22 - 1]), "paper_components_kept": k22,
            "paper_pca_components": PAPER_PCA_COMPONENTS, "n_features": res["n_features"],
            "detector": detector_stats(X, fs=data["rate_hz"], method="paper",
                                       channels=data["used_channels"]),
            "command": f"etroll classify dataset.h5 --cv {ctx.cv} --seed {ctx.seed} "
                       "--out classify"}


def _run_overlay(ctx: Context) -> dict:
    from dataclasses import replace

    from real.hardware import HardwareConfig
    from real.plant import EmulatedETroll, PlantParams
    from real.record import config_dict, run_hardware, save_hardware_record
    from twin.controllers import make_palm_controller
    from twin.io import read_roll_file
    from twin.procedure import PALM_STUDY
    from twin.taxels import unit
    from twin.world import PhysicsParams
    from twinmode.mirror import replay
    from twinmode.session import save_session
    from urdf.spec import DEFAULT_GRIPPER

    run, session = ctx.out / "emulated_run.h5", ctx.out / "session.h5"
    plant = replace(PlantParams(), object="cylinder", x0_m=0.0, angle0_rad=0.0, seed=PLANT_SEED)
    t0 = time.perf_counter()
    with EmulatedETroll(plant, HardwareConfig(), seed=EMULATOR_SEED) as emu:
        rec, error = run_hardware(emu.host_config(), emu.taxel_port, "cylinder", PALM_STUDY,
                                  make_palm_controller("dynamic"), procedure_name="palm-study")
        port = emu.taxel_port
    if error is not None:
        raise PartError(f"the emulated run ended: {rec.ended}")
    hw_s = time.perf_counter() - t0
    save_hardware_record(rec, run, config_dict(HardwareConfig(), "palm-study", "dynamic", port))
    save_session(session, replay(read_roll_file(run)), {"replay": run.name})
    cmp = json.loads(run_cli(["compare", str(session), "--plot", str(ctx.out / "compare.png"),
                              "--json", "--force", "--no-object-check"]))
    twin_array, _ = unit()
    plant_array, _ = plant.strip()
    gain_ratio = (plant_array.gains / twin_array.gains).tolist()
    twin_physics = PhysicsParams()
    twin_strip = twin_physics.strip_friction or DEFAULT_GRIPPER.strip_friction
    twin_rubber = twin_physics.rubber_friction or DEFAULT_GRIPPER.rubber_friction
    rows = [{k: row.get(k) for k in ("channel", "taxel", "r", "nrmse", "amplitude_ratio",
                                     "peak_time_error_s", "width_ratio")}
            for row in cmp["per_channel"]]
    return {"ticks": rec.ticks, "ended": rec.ended, "missed_deadlines": rec.missed_deadlines,
            "hardware_s": hw_s, "offset": cmp["offset"], "median": cmp["median"],
            "per_channel": rows, "samples": cmp["samples"], "gain_ratio": gain_ratio,
            "plant": {"strip_friction": plant.strip_friction,
                      "rubber_friction": plant.rubber_friction,
                      "hole_offset_mm": plant.hole_offset_m * 1e3, "noise_pa": plant.noise_pa,
                      "dead_time_ms": plant.dead_time_s * 1e3,
                      "gain_spread": plant.taxel_gain_spread},
            "twin": {"strip_friction": twin_strip, "rubber_friction": twin_rubber,
                     "hole_offset_mm": twin_array.params.layout.hole_offset_m * 1e3,
                     "noise_pa": twin_array.params.noise_pa, "dead_time_ms": 0.0,
                     "gain_spread": 0.0},
            "command": "etroll compare session.h5 --plot compare.png"}


# ------------------------------------------------------------------------------ sentences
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


def _errors(cm: list[list[int]], classes: list[str]) -> str:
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
                     f"{_errors(t['confusion'][name], classes)}; the paper's "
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
             if row.get("amplitude_ratio") is not None]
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
        s += (f", and across the {len(pairs)} taxels with a peak the amplitude ratio follows the "
              f"plant's gain ratio with r = {r:.2f}" if math.isfinite(r) else "")
    return s + " (an uncalibrated twin: etroll calibrate fits these gains)."


# ------------------------------------------------------------------------------ the document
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
             f"`{r['command']}`.")
    doc.figure("snapshot.png", "snapshot strip of a cylinder roll",
               "A cylinder roll seen from -y (the rolling plane), the sensing finger on the "
               "left.")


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
    doc.para(f"{t['shown']}, ours: {_errors(cm, classes)}. The paper's Fig. 13: "
             f"{_errors(PAPER_FIG13, list(OBJECTS))} (its cylinder is the 'circle').", "note")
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

    def num(x: float | None, spec: str) -> str:
        return "-" if x is None else format(x, spec)

    doc.table(["metric (median over the taxels)", "value"], [
        ["time offset (positive: real lags)",
         f"{off['s']:+.3f} s ({off['samples']:+d} samples)"],
        ["Pearson r", num(m["r"], ".3f")],
        ["RMSE / range of the real trace", num(m["nrmse"], ".3f")],
        ["peak amplitude, real / predicted", num(m["amplitude_ratio"], ".3f")],
        ["peak time error", num(m["peak_time_error_s"], "+.3f") + " s"]])
    doc.para(overlay_sentence(o), "note")
    labels = {"strip_friction": "strip friction", "rubber_friction": "rubber friction",
              "hole_offset_mm": "vent hole offset (mm)", "noise_pa": "taxel noise (Pa)",
              "dead_time_ms": "servo dead time (ms)",
              "gain_spread": "per-taxel gains about the twin's (sd, relative)"}
    doc.table(["parameter", "emulated robot (plant)", "twin"],
              [[labels.get(k, k), f"{o['plant'][k]:g}", f"{o['twin'][k]:g}"]
               for k in o["plant"]])
    doc.figure("compare.png", "real against predicted taxel traces",
               "Real (emulated robot) and predicted (twin) calibrated traces per taxel, and "
               "the two heatmaps on one colour scale.")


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


# ------------------------------------------------------------------------------ the command
def _read_manifest(out: Path) -> dict | None:
    """The previous run's manifest, or None when DIR holds none of ours."""
    path = out / "manifest.json"
    if not path.is_file():
        return None
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(m, dict) or m.get("format") != MANIFEST_FORMAT \
            or not isinstance(m.get("parts"), dict):
        return None
    return m


def _outputs_there(out: Path, names: tuple[str, ...]) -> bool:
    return all((out / n).is_file() and (out / n).stat().st_size > 0 for n in names)


def _say(ctx: Context, text: str) -> None:
    if ctx.progress:
        sys.stderr.write(f"etroll reproduce: {text}\n")
        sys.stderr.flush()


def _all_names(parts: list[Part]) -> tuple[str, ...]:
    return REPORT_FILES + tuple(n for p in parts for n in p.outputs)


def cmd_reproduce(args: argparse.Namespace) -> int:
    from datetime import UTC, datetime

    from common.files import write_text_atomically
    from learn.models import check_folds

    t_start = time.perf_counter()
    out = Path(args.out)
    if not out.parent.is_dir():  # as every other command: the report's folder, not its parents
        raise CliError(f"{out.parent}: no such directory (create it first, or give --out in an "
                       "existing one)")
    per_class = 3 if args.quick else 30
    try:  # the folds must train every model on the rolls this run will make
        check_folds(np.repeat(np.arange(len(OBJECTS)), per_class), args.cv, args.seed)
    except ValueError as e:
        raise CliError(f"--cv {args.cv}: {e} ({per_class} rolls per class"
                       f"{' with --quick' if args.quick else ''})") from None
    previous = _read_manifest(out) if out.is_dir() else None
    ctx = Context(out=out, seed=args.seed, cv=args.cv, per_class=per_class, quick=args.quick,
                  workers=args.workers, progress=not args.no_progress, force=args.force,
                  previous={} if previous is None or args.force else previous["parts"])
    parts = _parts(ctx)
    # before any work: DIR and every file it will receive; files of an earlier report are ours
    output_dir(args.out, _all_names(parts), force=args.force or previous is not None)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"quick": args.quick, "seed": args.seed, "cv": args.cv, "per_class": per_class,
                "objects": list(OBJECTS)}
    old = ctx.previous
    # the earlier run's entries stay until their part is reached (an interrupted run keeps them)
    manifest = {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "settings": settings,
                "parts": {k: old[k] for k in (p.key for p in parts) if k in old}}
    failed: list[str] = []

    def save_manifest() -> None:
        write_text_atomically(out / "manifest.json", json.dumps(_json(manifest), indent=2))

    for i, part in enumerate(parts, 1):
        digest = part.digest
        before = old.get(part.key)
        label = f"[{i}/{len(parts)}] {part.title}"
        if (before and before.get("digest") == digest and before.get("result") is not None
                and _outputs_there(out, part.outputs)):
            manifest["parts"][part.key] = {**before, "status": "reused"}
            _say(ctx, f"{label}: reused")
            continue
        t0 = time.perf_counter()
        entry = {"title": part.title, "settings": part.settings, "digest": digest,
                 "outputs": list(part.outputs)}
        # until it finishes, the part's outputs are not to be reused (an interrupted run)
        manifest["parts"][part.key] = {**entry, "status": "running", "seconds": 0.0,
                                       "result": None}
        save_manifest()
        ctx.digest = digest
        try:
            result = part.run(ctx)
        except Exception as e:  # the other parts still run; the report says what failed
            where = traceback.extract_tb(e.__traceback__)[-1]
            error = (f"{type(e).__name__}: {e}" if not isinstance(e, PartError) else str(e))
            manifest["parts"][part.key] = {
                **entry, "status": "failed", "seconds": time.perf_counter() - t0,
                "error": f"{error} ({Path(where.filename).name}:{where.lineno})",
                "result": None}
            failed.append(part.title)
            save_manifest()
            sys.stderr.write(f"etroll reproduce: error: {part.title}: {error}\n")
            continue
        seconds = time.perf_counter() - t0
        manifest["parts"][part.key] = {
            **entry, "status": "done", "seconds": seconds,
            "finished": datetime.now(UTC).isoformat(timespec="seconds"),
            "result": _json(result)}
        save_manifest()  # a finished part survives an interrupted run
        _say(ctx, f"{label}: done in {seconds:.1f} s")
    manifest["finished"] = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    manifest["seconds"] = time.perf_counter() - t_start
    page, md = build_report(_json(manifest))
    write_text_atomically(out / "report.html", page)
    write_text_atomically(out / "report.md", md)
    save_manifest()
    _say(ctx, f"report in {manifest['seconds']:.1f} s")
    wrote(out / "report.html")
    wrote(out / "report.md")
    if failed:
        sys.stderr.write(f"etroll reproduce: error: {plural(len(failed), 'part')} failed "
                         f"({', '.join(failed)}); the report says so, rerun to retry\n")
        return 1
    return 0
