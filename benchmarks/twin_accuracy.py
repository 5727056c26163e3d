"""How closely the twin's object follows the real one: twin mode's observer against the plant's
ground truth, on every object and plant, over whole Table I sessions.

Each session is the emulated robot stepped in lockstep with its host
(:func:`real.plant.lockstep_run`: the plant's own friction, strip, noise and placement, the
joints at the XM430's resolution), so the figures do not depend on how busy the machine is.
It is mirrored twice by :func:`twinmode.mirror.replay` with the twin's default parameters: with the
observer (the default of ``etroll twin``) and without it (``--no-observer``: the object moves by
the twin's physics alone). Per session:

- position error: the distance in the hand's plane (x, z) between the twin's object and the
  plant's, at every tick, mm (p50, p95, max);
- angle error: the rotation about the prism axis, deg, modulo the object's symmetry (a
  hexagon turned by 60 deg is the same hexagon); for the cylinder, whose angle nothing
  measures, the error of its rotation since the start;
- the observer's own compute per tick (the replay's wall time with the observer less
  without, over the ticks), ms.

Per cell, what a researcher's loop gives (``etroll compare``'s figures, on session files written
as ``etroll twin --replay`` writes them):

- the default twin's median r and NRMSE on each session (observer on);
- the noise floor: two sessions of the same placement (a jig at the midpoint, two plant seeds:
  their noise and drift differ) compared real stream against real stream
  (:func:`twinmode.compare.noise_floor`, ``etroll compare --floor``); and, apart, the spread
  between the cell's sessions, whose placements differ (what a twin that did not know the
  placement would be up against);
- calibration, as docs/twin.md says to do it: a calibration session with the cylinder placed
  by a jig at the array midpoint (the plant's x0 = 0), mirrored from that known placement
  without the observer (``etroll twin --x0-mm 0 --no-observer``: only then is the hole offset
  identified; the cylinder, because the twin's physics alone follows it to 0.1 mm from a known
  start, where a prism's faces drift apart). The strip is the hand's, not the object's: one
  calibration per plant serves every object. ``etroll calibrate``'s fit on it
  (:func:`twinmode.calibrate.fit_sensor`), whether its own check would refuse it
  (:func:`twinmode.calibrate.validate_fit`), what it recovered against the plant's true
  gains and hole offset, and the calibrated twin (every session mirrored again with the fitted
  strip, observer on) beside the default twin on the same sessions: NRMSE, r, and the object's
  position error.

The sessions of a cell share one strip (the plant's gains drawn from ``--strip-seed``), as the
sessions of one hand do; the plant seed moves the placement, the noise and the drift.

Plants: ``default`` (the emulator's default plant file), ``far`` (examples/far_plant.toml:
30 % gain spread, 2 mm hole offset) and two whose physics differ in kind from the twin's:
``soft`` (examples/soft_plant.toml: softer rubber, a heavier object with rounded edges; the
observer is told the edges' radius, as docs/twin.md tells a researcher to measure and give it:
``etroll twin --object-edge-mm``; the rubber, mass and friction it is not told) and
``sloppy`` (examples/sloppy_plant.toml: servo backlash and compliance). Plant seeds 301,
302, 303 by default: the observer's noise model was set looking at seeds 11-14, 101-103 and
201-203, never at these.
Targets (issue 18): p95 position error <= 1 mm and angle error <= 3 deg on every object and
plant; on the plants whose differences the twin can represent (``default``: gains, a hole inside
its package), calibrated held-out NRMSE at most half the default's, gains within 5 % and the
hole offset within 0.2 mm; on every plant the calibrated twin no worse than the default; the
calibrated twin's sessions within 0.02 NRMSE of each other.

    python benchmarks/twin_accuracy.py [--sessions 3] [--objects cylinder,hexagon,square]
                                       [--plants default,far,soft,sloppy] [--json-out FILE]
                                       [--markdown-out FILE] [--from-json FILE]

One JSON line per cell (object x plant) with its target and ``target_met``, then a summary.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from real.plant import lockstep_run  # noqa: E402
from real.plant_params import load_plant_file  # noqa: E402
from twinmode.mirror import replay  # noqa: E402
from urdf.spec import resolve_object  # noqa: E402

PLANTS = {"default": None, "far": ROOT / "examples" / "far_plant.toml",
          "soft": ROOT / "examples" / "soft_plant.toml",
          "sloppy": ROOT / "examples" / "sloppy_plant.toml"}
#: Plants whose differences from the twin a sensor calibration can represent: ``far``'s holes
#: sit 2 mm off their packages' centres, outside a BMP280's 2.5 mm package (the fit's bound);
#: ``soft`` and ``sloppy`` differ in physics no sensor parameter holds.
REPRESENTABLE = {"default": True, "far": False, "soft": False, "sloppy": False}
TARGET_P95_MM = 1.0
TARGET_ANGLE_DEG = 3.0
TARGET_CAL_RATIO = 0.5  # calibrated held-out NRMSE / default's, representable plants
TARGET_GAIN_REL = 0.05
TARGET_HOLE_MM = 0.2
TARGET_SPREAD = 0.02  # NRMSE between the calibrated twin's sessions


def angle_about_y(quat: np.ndarray) -> np.ndarray:
    """Unwrapped rotation about +y (rad) of quaternions (T, 4) x, y, z, w."""
    x, y, z, w = np.asarray(quat, dtype=float).T
    return np.unwrap(np.arctan2(2 * (x * z + y * w), 1 - 2 * (y * y + z * z)))


def errors(out: dict, truth: dict, object_name: str) -> tuple[np.ndarray, np.ndarray]:
    """Position error (T,) mm in the hand's plane and angle error (T,) deg."""
    d = (np.asarray(out["object_pos"]) - truth["object_pos"])[:, [0, 2]]
    pos = np.hypot(d[:, 0], d[:, 1]) * 1e3
    obj = resolve_object(object_name)
    twin, real = angle_about_y(out["object_quat"]), angle_about_y(truth["object_quat"])
    if obj.is_cylinder:
        da, sym = (twin - twin[0]) - (real - real[0]), 2 * math.pi
    else:
        da, sym = twin - real, 2 * math.pi / obj.sides
    return pos, np.degrees(np.abs((da + sym / 2) % sym - sym / 2))


def plant_params(object_name: str, plant_name: str, seed: int, strip_seed: int):
    """The plant of a cell's session: its file's parameters, the object, the session's seed,
    and the cell's one strip (gains drawn with ``strip_seed``)."""
    from twin.taxels import unit

    params, _ = load_plant_file(PLANTS[plant_name])
    strip, _ = dataclasses.replace(params, seed=strip_seed).strip()
    gains = tuple(float(g) for g in strip.gains / unit()[0].gains)
    return dataclasses.replace(params, object=object_name, seed=seed, taxel_gains=gains)


def observer_params(plant_name: str):
    """The observer as a researcher runs it on the plant's object: told the prism's edge
    radius when the object's edges are rounded (measured with calipers; ``etroll twin
    --object-edge-mm``, docs/twin.md), the twin's defaults otherwise."""
    from twinmode.observer import ObserverParams

    params, _ = load_plant_file(PLANTS[plant_name])
    return ObserverParams(edge_radius_m=params.edge_radius_m)


def session(object_name: str, plant_name: str, seed: int, strip_seed: int) -> tuple[dict, dict]:
    params = plant_params(object_name, plant_name, seed, strip_seed)
    rec = lockstep_run(params, seed=seed)
    observer = observer_params(plant_name)
    row: dict = {"object": object_name, "plant": plant_name, "seed": seed,
                 "observer_edge_radius_mm": round(observer.edge_radius_m * 1e3, 3),
                 "x0_mm": rec["config"]["x0_m"] * 1e3,
                 "angle0_deg": math.degrees(rec["config"]["angle0_rad"])}
    walls = {}
    for observe in (True, False):
        t0 = time.perf_counter()
        out = replay(rec, observe=observe, observer=observer)
        walls[observe] = time.perf_counter() - t0
        pos, ang = errors(out, rec["truth"], object_name)
        key = "observer" if observe else "physics_only"
        row[key] = {"pos_p50_mm": float(np.percentile(pos, 50)),
                    "pos_p95_mm": float(np.percentile(pos, 95)),
                    "pos_max_mm": float(pos.max()),
                    "angle_p50_deg": float(np.percentile(ang, 50)),
                    "angle_p95_deg": float(np.percentile(ang, 95))}
        if observe:
            row[key]["reacquired"] = int(out["reacquired"])
            # times the twin's object dropped out of a grasp the plant's held and was put back
            row[key]["regrasps"] = int(len(out["regrasps"]))
        row["_" + key] = out
    row["observer_ms_per_tick"] = (walls[True] - walls[False]) / len(rec["t"]) * 1e3
    return row, rec


def compared(out: dict, path: Path) -> dict:
    """``etroll compare``'s medians (over loaded taxels) of a mirrored session, written as
    ``etroll twin --replay`` writes it."""
    from twinmode.compare import compare_session
    from twinmode.session import save_session

    save_session(path, out, {"benchmark": "twin_accuracy"}, force=True)
    m = compare_session(path)["median"]
    return {"r": float(m["r"]), "nrmse": float(m["nrmse"])}


_CALIBRATIONS: dict = {}


def plant_calibration(plant_name: str, strip_seed: int, calibration_seed: int):
    """The plant's calibration (one per plant, kept for its other objects): ``fit_sensor`` on a
    cylinder session placed by a jig and mirrored from there without the observer, and
    ``validate_fit``'s check of it (would ``etroll calibrate`` refuse it?)."""
    from twinmode.calibrate import fit_sensor, validate_fit

    key = (plant_name, strip_seed, calibration_seed)
    if key not in _CALIBRATIONS:
        jig = lockstep_run(plant_params("cylinder", plant_name, calibration_seed, strip_seed),
                           seed=calibration_seed, x0_m=0.0, angle0_rad=0.0)
        fit_on = dict(replay(jig, observe=False, x0_m=0.0), name="calibration session")
        _CALIBRATIONS[key] = (fit_sensor([fit_on]), validate_fit([fit_on]))
    return _CALIBRATIONS[key]


def calibration_figures(object_name: str, plant_name: str, rows: list[dict], recs: list[dict],
                        strip_seed: int, work: Path, calibration_seed: int) -> dict:
    """The researcher's loop on a cell: default figures, noise floor, calibrate on a session of
    known placement, the calibrated twin on the cell's sessions, and what the fit recovered."""
    from twin.sensor import calibrate
    from twin.taxels import UNIT_SEED, StreamingSensor
    from twinmode.compare import noise_floor
    from twinmode.compare_io import load_session

    paths = [work / f"default_{i}.h5" for i in range(len(rows))]
    default = [compared(r["_observer"], p) for r, p in zip(rows, paths, strict=True)]
    spread = []
    for i in range(len(paths)):
        for j in range(i + 1, len(paths)):
            fl = noise_floor(load_session(paths[i]), load_session(paths[j]))
            spread.append(float(fl["median"]["nrmse"]))
    # the noise floor: two sessions of this object at the same (jig) placement
    from twin.procedure import ProcedureError

    jig_paths = [work / f"jig_{i}.h5" for i in range(2)]
    floor, floor_failed = None, None
    try:
        for seed, path in zip((calibration_seed, calibration_seed + 1), jig_paths,
                              strict=True):
            jig = lockstep_run(plant_params(object_name, plant_name, seed, strip_seed),
                               seed=seed, x0_m=0.0, angle0_rad=0.0)
            compared(replay(jig, observe=False, x0_m=0.0), path)
        floor = noise_floor(load_session(jig_paths[0]), load_session(jig_paths[1]))
    except ProcedureError as e:  # the plant itself failed the procedure from the jig's pose
        floor_failed = f"the jig session (plant seed {seed}) failed: {e}"
    fit, check = plant_calibration(plant_name, strip_seed, calibration_seed)
    array = fit.array()
    cal = calibrate(array, np.random.default_rng([UNIT_SEED, 1]))
    calibrated, tracked = [], []
    for i, rec in enumerate(recs):
        sensor = StreamingSensor(object_name, array, cal, None, with_drift=False,
                                 rate_hz=float(rec["rate_hz"]))
        out = replay(rec, sensor=sensor, observer=observer_params(plant_name))
        calibrated.append(compared(out, work / f"calibrated_{i}.h5"))
        pos, ang = errors(out, rec["truth"], object_name)
        tracked.append((float(np.percentile(pos, 95)), float(np.percentile(ang, 95))))
    truth = plant_params(object_name, plant_name, 0, strip_seed)
    true_gains = np.asarray(truth.taxel_gains)
    # the gains the fit says the data identify (the others it reports as not identified)
    idx = [c for c in fit.channels if fit.gains_identified[c]]
    gain_err = [abs(fit.gains[c] / true_gains[c] - 1) for c in idx]
    unidentified = [c for c in fit.channels if fit.loaded[c] and not fit.gains_identified[c]]
    held = default
    out = {
        "default_r": [round(d["r"], 3) for d in default],
        "default_nrmse": [round(d["nrmse"], 4) for d in default],
        "floor_nrmse": None if floor is None else round(float(floor["median"]["nrmse"]), 4),
        "floor_r": None if floor is None else round(float(floor["median"]["r"]), 4),
        **({"floor_failed": floor_failed} if floor_failed else {}),
        "placement_spread_nrmse": [round(f, 4) for f in spread],
        "fit_refused": not bool(check["improved"]),
        "fit_check_nrmse": [round(check["before"], 4), round(check["after"], 4)],
        "identified": fit.identified(),
        "hole_true_mm": truth.hole_offset_m * 1e3,
        "hole_fitted_mm": round(fit.hole_offset_m * 1e3, 3),
        "hole_error_mm": round(abs(fit.hole_offset_m - truth.hole_offset_m) * 1e3, 3),
        "gain_error_max": round(float(max(gain_err)), 4) if gain_err else None,
        "gain_taxels": [c + 1 for c in idx],
        "gain_taxels_not_identified": [c + 1 for c in unidentified],
        "gain_error_not_identified": [round(float(abs(fit.gains[c] / true_gains[c] - 1)), 4)
                                      for c in unidentified],
        "heldout_default_nrmse": [round(d["nrmse"], 4) for d in held],
        "heldout_calibrated_nrmse": [round(c["nrmse"], 4) for c in calibrated],
        "heldout_default_r": [round(d["r"], 3) for d in held],
        "heldout_calibrated_r": [round(c["r"], 3) for c in calibrated],
        "representable": REPRESENTABLE[plant_name],
        "calibrated_observer_pos_p95_mm": [round(p, 3) for p, _ in tracked],
        "calibrated_observer_angle_p95_deg": [round(a, 2) for _, a in tracked],
        "calibration_seed": calibration_seed,
    }
    if calibrated:
        d = float(np.median([x["nrmse"] for x in held]))
        c = float(np.median([x["nrmse"] for x in calibrated]))
        spread = float(np.ptp([x["nrmse"] for x in calibrated]))
        out["calibrated_over_default"] = round(c / d, 3) if d > 0 else None
        out["calibrated_spread_nrmse"] = round(spread, 4)
        met = {"never_worse": all(x["nrmse"] <= y["nrmse"] for x, y in
                                  zip(calibrated, held, strict=True)),
               "spread": spread <= TARGET_SPREAD}
        if REPRESENTABLE[plant_name]:
            met.update({"halved": c <= TARGET_CAL_RATIO * d,
                        "gains": bool(gain_err) and max(gain_err) <= TARGET_GAIN_REL,
                        "hole": out["hole_error_mm"] <= TARGET_HOLE_MM})
        met = {k: bool(v) for k, v in met.items()}
        out["calibration_targets_met"] = met
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=301)
    ap.add_argument("--strip-seed", type=int, default=300,
                    help="the seed of the cell's one strip (the plant's gains)")
    ap.add_argument("--calibration-seed", type=int, default=400,
                    help="the plant seed of each cell's calibration session (placed by a jig)")
    ap.add_argument("--no-calibration", action="store_true",
                    help="the object's tracking only (no compare, floor or calibration)")
    ap.add_argument("--objects", default="cylinder,hexagon,square")
    ap.add_argument("--plants", default="default,far,soft,sloppy")
    ap.add_argument("--json-out", default=None, help="also write every line to this file")
    ap.add_argument("--markdown-out", default=None,
                    help="also write docs/twin.md's table (markdown) to this file")
    ap.add_argument("--from-json", default=None, metavar="FILE",
                    help="only render --markdown-out from a --json-out file of an earlier run")
    args = ap.parse_args(argv)
    if args.from_json:
        if not args.markdown_out:
            ap.error("--from-json renders --markdown-out: give it")
        done = [json.loads(x) for x in Path(args.from_json).read_text().splitlines() if x]
        Path(args.markdown_out).write_text(markdown(done))
        return 0
    if args.sessions < 1:
        ap.error("--sessions must be >= 1")
    objects = args.objects.split(",")
    plants = args.plants.split(",")
    for p in plants:
        if p not in PLANTS:
            ap.error(f"unknown plant {p!r}: choose from {', '.join(PLANTS)}")
    for o in objects:
        try:
            resolve_object(o)
        except (KeyError, ValueError):
            ap.error(f"unknown object {o!r}")
    from common.files import OutputError, check_output

    for out in (args.json_out, args.markdown_out):  # before the work
        if out:
            try:
                check_output(out)
            except OutputError as e:
                ap.error(str(e))
    if args.json_out:
        Path(args.json_out).write_text("")
    lines = []
    started = time.strftime("%Y-%m-%d")
    import shutil
    import tempfile

    work = Path(tempfile.mkdtemp(prefix="twin_accuracy_"))
    try:
        run_cells(args, objects, plants, lines, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    summary = {"figure": "twin object error, all cells", "date": started,
               "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
               "cells": len(lines), "cells_met": sum(c["target_met"] for c in lines),
               "target_cells_met": "all",
               "target_met": all(c["target_met"] for c in lines),
               "command": "python benchmarks/twin_accuracy.py " + " ".join(argv or sys.argv[1:])}
    lines.append(summary)
    print(json.dumps(summary), flush=True)
    if args.json_out:
        Path(args.json_out).write_text("".join(json.dumps(x) + "\n" for x in lines))
    if args.markdown_out:
        Path(args.markdown_out).write_text(markdown(lines))
    return 0


def run_cells(args: argparse.Namespace, objects: list[str], plants: list[str], lines: list,
              work: Path) -> None:
    """Every cell (object x plant), printed as its JSON line and appended to ``lines``."""
    for obj in objects:
        for plant in plants:
            done = [session(obj, plant, args.first_seed + i, args.strip_seed)
                    for i in range(args.sessions)]
            rows, recs = [d[0] for d in done], [d[1] for d in done]
            worst_p95 = max(r["observer"]["pos_p95_mm"] for r in rows)
            worst_ang = max(r["observer"]["angle_p95_deg"] for r in rows)
            cell = {
                "figure": "twin object error", "object": obj, "plant": plant,
                "sessions": len(rows), "seeds": [r["seed"] for r in rows],
                "observer_edge_radius_mm": rows[0]["observer_edge_radius_mm"],
                "observer_pos_p50_mm": [round(r["observer"]["pos_p50_mm"], 3) for r in rows],
                "observer_pos_p95_mm": [round(r["observer"]["pos_p95_mm"], 3) for r in rows],
                "observer_angle_p95_deg": [round(r["observer"]["angle_p95_deg"], 2)
                                           for r in rows],
                "physics_only_pos_p50_mm": [round(r["physics_only"]["pos_p50_mm"], 3)
                                            for r in rows],
                "physics_only_pos_p95_mm": [round(r["physics_only"]["pos_p95_mm"], 3)
                                            for r in rows],
                "physics_only_angle_p95_deg": [round(r["physics_only"]["angle_p95_deg"], 2)
                                               for r in rows],
                "reacquired": [r["observer"]["reacquired"] for r in rows],
                "regrasps": [r["observer"]["regrasps"] for r in rows],
                "observer_ms_per_tick": round(float(np.mean([r["observer_ms_per_tick"]
                                                             for r in rows])), 3),
                "target_pos_p95_mm": TARGET_P95_MM, "target_angle_p95_deg": TARGET_ANGLE_DEG,
                "target_met": bool(worst_p95 <= TARGET_P95_MM
                                   and worst_ang <= TARGET_ANGLE_DEG),
            }
            if not args.no_calibration:
                cell["calibration"] = calibration_figures(obj, plant, rows, recs,
                                                          args.strip_seed, work,
                                                          args.calibration_seed)
            lines.append(cell)
            print(json.dumps(cell), flush=True)
            if args.json_out:  # as it goes: a crash keeps the cells done
                with open(args.json_out, "a") as f:
                    f.write(json.dumps(cell) + "\n")


def markdown(lines: list[dict]) -> str:
    """The cells as docs/twin.md's table: the worst session of each cell, observer on/off."""
    def worst(c: dict, key: str) -> str:
        return f"{max(c[key]):.2f}"

    out = ["| object | plant | sessions | position p50, mm (on / off) | p95, mm (on / off) | "
           "angle p95, deg (on / off) | calibrated: p95 mm, angle p95 deg | observer ms a tick "
           "| target met (default / calibrated) |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    cal_met = 0
    for c in lines:
        if "object" not in c:
            continue
        k = c.get("calibration")
        if k:
            p95, ang = max(k["calibrated_observer_pos_p95_mm"]), \
                max(k["calibrated_observer_angle_p95_deg"])
            met = p95 <= TARGET_P95_MM and ang <= TARGET_ANGLE_DEG
            cal_met += met
            cal = f"{p95:.2f}, {ang:.2f}"
        else:
            cal, met = "-", None
        out.append(f"| {c['object']} | {c['plant']} | {c['sessions']} | "
                   f"{worst(c, 'observer_pos_p50_mm')} / {worst(c, 'physics_only_pos_p50_mm')} | "
                   f"{worst(c, 'observer_pos_p95_mm')} / {worst(c, 'physics_only_pos_p95_mm')} | "
                   f"{worst(c, 'observer_angle_p95_deg')} / "
                   f"{worst(c, 'physics_only_angle_p95_deg')} | {cal} | "
                   f"{c['observer_ms_per_tick']:.1f} | {'yes' if c['target_met'] else 'no'} / "
                   f"{'-' if met is None else 'yes' if met else 'no'} |")
    s = lines[-1]
    out.append("")
    out.append(f"Worst session of each cell; {s['cells_met']} of {s['cells']} cells meet the "
               f"target with the default twin, {cal_met} with the calibrated twin (p95 "
               f"<= {TARGET_P95_MM:g} mm and <= {TARGET_ANGLE_DEG:g} deg; {s['date']}, "
               f"{s['machine']}: `{s['command'].strip()}`).")
    cal = [c for c in lines if "calibration" in c]
    if cal:
        out += ["", markdown_calibration(cal, s)]
    return "\n".join(out) + "\n"


def markdown_calibration(cells: list[dict], summary: dict) -> str:
    """The researcher's loop per cell: held-out NRMSE default / calibrated (medians over the
    held-out sessions), the noise floor, what the fit recovered, and which targets hold."""
    def med(v: list) -> str:
        return f"{float(np.median(v)):.3f}" if v else "-"

    out = ["| object | plant | NRMSE default | NRMSE calibrated | calibrated / default | "
           "noise floor | calibrated spread | hole error, mm | worst identified gain error | "
           "position p95 calibrated, mm | fit refused | targets met |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for c in cells:
        k = c["calibration"]
        met = k.get("calibration_targets_met", {})
        missed = [name for name, ok in met.items() if not ok]
        gain = "-" if k["gain_error_max"] is None else f"{100 * k['gain_error_max']:.1f} %"
        out.append(
            f"| {c['object']} | {c['plant']}{'' if k['representable'] else ' (not representable)'}"
            f" | {med(k['heldout_default_nrmse'])} | {med(k['heldout_calibrated_nrmse'])} | "
            f"{k.get('calibrated_over_default', '-')} | "
            f"{'-' if k['floor_nrmse'] is None else format(k['floor_nrmse'], '.3f')} | "
            f"{k.get('calibrated_spread_nrmse', '-')} | {k['hole_error_mm']:.2f} "
            f"(true {k['hole_true_mm']:.1f}) | {gain} | "
            f"{max(k['calibrated_observer_pos_p95_mm']):.2f} | "
            f"{'yes' if k['fit_refused'] else 'no'} | "
            + ("all" if met and not missed else "not: " + ", ".join(missed) if met else "-")
            + " |")
    out.append("")
    out.append("NRMSE: `etroll compare`'s median over loaded taxels, on the cell's sessions (the "
               "fit saw only its own calibration session, placed by a jig); noise floor: two jig "
               "sessions' real streams against each other (`etroll compare --floor`); position "
               "p95: the worst session's, the calibrated twin with its observer; targets: "
               "halved, identified gains within 5 % and hole within 0.2 mm on representable "
               "plants, never worse and spread <= 0.02 everywhere "
               f"({summary['date']}, {summary['machine']}).")
    return "\n".join(out)


if __name__ == "__main__":
    raise SystemExit(main())
