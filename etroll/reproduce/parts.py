"""The parts of ``etroll reproduce``: what each runs (the project's own commands or library
functions), the settings and code whose digest decides whether an earlier run's result is
reused, and the figures the parts draw themselves. :mod:`etroll.reproduce.command` runs them in
order and keeps the manifest; :mod:`etroll.reproduce.document` turns their results into the
report."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import re
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

OBJECTS = ("cylinder", "hexagon", "square")
#: The emulated robot of the overlay: the plant seed (its strip's gains) and the emulator seed,
#: as benchmarks/calibration_payoff.py records its sessions.
PLANT_SEED = 7
EMULATOR_SEED = 1000
PAPER_MODEL = "Random Subspace KNN"  # the paper's model of choice (Fig. 13)
#: Fig. 5's frames a row: the five in one row that ``etroll snapshot`` lays out are 2400 px
#: wide, and their text a third of its size at the report's page width.
SNAPSHOT_COLUMNS = 3


class PartError(RuntimeError):
    """A part that could not finish (the command it ran has said why on stderr)."""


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


def parts_of(ctx: Context) -> list[Part]:
    """The parts, in the order they run (the report's order)."""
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


class _Stderr(io.TextIOBase):
    """A part's command's stderr: every line passes but its own on being stopped (Ctrl-C or
    SIGTERM); ``etroll reproduce`` says that once, with the command that resumes."""

    STOPPED = re.compile(r"etroll( [\w-]+)?: (interrupted|terminated \(SIGTERM\))")

    def __init__(self, to: Any) -> None:
        super().__init__()
        self.to = to

    def write(self, text: str) -> int:
        if not self.STOPPED.match(text):
            self.to.write(text)
        return len(text)

    def flush(self) -> None:
        self.to.flush()

    def isatty(self) -> bool:
        return self.to.isatty()


def run_cli(argv: list[str]) -> str:
    """An etroll command in-process; its standard output returned (its stderr passes, but for
    its line on being stopped: the stop is raised here, KeyboardInterrupt or SigTerm)."""
    from common.jobs import SigTerm
    from etroll.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(_Stderr(sys.stderr)):
        code = main(argv)
    if code == 130:
        raise KeyboardInterrupt
    if code == 143:
        raise SigTerm
    if code != 0:
        raise PartError(f"etroll {' '.join(argv)} exited with status {code}")
    return out.getvalue()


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
    """The frames of ``etroll snapshot`` (the same roll, frames and annotations), laid out
    SNAPSHOT_COLUMNS a row instead of the command's one row."""
    from twin.plots import frames_figure
    from twin.roll import RollConfig, initial_pose
    from twin.snapshots import annotate, colour_lut, colour_scale_n, roll_title, snapshot_roll
    from twin.strip import strip_caption

    x0, angle0 = initial_pose("cylinder", ctx.seed, 0)
    config = RollConfig("cylinder", seed=ctx.seed, index=0, x0_m=x0, angle0_rad=angle0)
    res = snapshot_roll(config)
    frames, cal = res.recorder.frames, res.traces.calibrated_n
    vmax, lut = colour_scale_n(cal), colour_lut()
    images = [(f"({chr(ord('a') + i)}) {f.event}",
               annotate(f, cal[min(f.k, len(cal) - 1)], vmax, lut=lut))
              for i, f in enumerate(frames)]
    frames_figure(images, ctx.out / "snapshot.png", columns=SNAPSHOT_COLUMNS,
                  caption=strip_caption(frames, vmax, roll_title(config)),
                  metadata={"Renderer": frames[0].renderer})
    return {"frames": len(frames), "columns": SNAPSHOT_COLUMNS, "renderer": frames[0].renderer,
            "command": f"etroll snapshot --object cylinder --seed {ctx.seed} --index 0 --out "
                       "snapshot.png"}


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
    from augment.dataset import load
    from augment.layout import shard_dir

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
    from real.plant import EmulatedETroll
    from real.plant_params import PlantParams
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
    rows = [{k: row.get(k) for k in ("channel", "taxel", "loaded", "r", "nrmse",
                                     "amplitude_ratio", "peak_time_error_s", "width_ratio")}
            for row in cmp["per_channel"]]
    return {"ticks": rec.ticks, "ended": rec.ended, "missed_deadlines": rec.missed_deadlines,
            "hardware_s": hw_s, "offset": cmp["offset"], "median": cmp["median"],
            "per_channel": rows, "loaded_channels": cmp["loaded_channels"],
            "not_loaded": cmp["not_loaded"], "samples": cmp["samples"], "gain_ratio": gain_ratio,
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


