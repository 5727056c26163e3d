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

Plants: ``default`` (the emulator's default plant file), ``far`` (examples/far_plant.toml:
30 % gain spread, 2 mm hole offset) and two whose physics differ in kind from the twin's:
``soft`` (examples/soft_plant.toml: softer rubber, a heavier object with rounded edges) and
``sloppy`` (examples/sloppy_plant.toml: servo backlash and compliance). Plant seeds 301,
302, 303 by default: the observer's noise model was set looking at seeds 11-14, 101-103 and
201-203, never at these.
Targets (issue 18): p95 position error <= 1 mm and angle error <= 3 deg on every object and
plant.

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

from real.plant import load_plant_file, lockstep_run  # noqa: E402
from twinmode.mirror import replay  # noqa: E402
from urdf.spec import resolve_object  # noqa: E402

PLANTS = {"default": None, "far": ROOT / "examples" / "far_plant.toml",
          "soft": ROOT / "examples" / "soft_plant.toml",
          "sloppy": ROOT / "examples" / "sloppy_plant.toml"}
TARGET_P95_MM = 1.0
TARGET_ANGLE_DEG = 3.0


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


def session(object_name: str, plant_name: str, seed: int) -> dict:
    params, _ = load_plant_file(PLANTS[plant_name])
    params = dataclasses.replace(params, object=object_name)
    rec = lockstep_run(params, seed=seed)
    row: dict = {"object": object_name, "plant": plant_name, "seed": seed,
                 "x0_mm": rec["config"]["x0_m"] * 1e3,
                 "angle0_deg": math.degrees(rec["config"]["angle0_rad"])}
    walls = {}
    for observe in (True, False):
        t0 = time.perf_counter()
        out = replay(rec, observe=observe)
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
    row["observer_ms_per_tick"] = (walls[True] - walls[False]) / len(rec["t"]) * 1e3
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=301)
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
    lines = []
    started = time.strftime("%Y-%m-%d")
    for obj in objects:
        for plant in plants:
            rows = [session(obj, plant, args.first_seed + i) for i in range(args.sessions)]
            worst_p95 = max(r["observer"]["pos_p95_mm"] for r in rows)
            worst_ang = max(r["observer"]["angle_p95_deg"] for r in rows)
            cell = {
                "figure": "twin object error", "object": obj, "plant": plant,
                "sessions": len(rows), "seeds": [r["seed"] for r in rows],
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
                "observer_ms_per_tick": round(float(np.mean([r["observer_ms_per_tick"]
                                                             for r in rows])), 3),
                "target_pos_p95_mm": TARGET_P95_MM, "target_angle_p95_deg": TARGET_ANGLE_DEG,
                "target_met": bool(worst_p95 <= TARGET_P95_MM
                                   and worst_ang <= TARGET_ANGLE_DEG),
            }
            lines.append(cell)
            print(json.dumps(cell), flush=True)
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


def markdown(lines: list[dict]) -> str:
    """The cells as docs/twin.md's table: the worst session of each cell, observer on/off."""
    def worst(c: dict, key: str) -> str:
        return f"{max(c[key]):.2f}"

    out = ["| object | plant | sessions | position p50, mm (on / off) | p95, mm (on / off) | "
           "angle p95, deg (on / off) | observer ms a tick | target met |",
           "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for c in lines:
        if "object" not in c:
            continue
        out.append(f"| {c['object']} | {c['plant']} | {c['sessions']} | "
                   f"{worst(c, 'observer_pos_p50_mm')} / {worst(c, 'physics_only_pos_p50_mm')} | "
                   f"{worst(c, 'observer_pos_p95_mm')} / {worst(c, 'physics_only_pos_p95_mm')} | "
                   f"{worst(c, 'observer_angle_p95_deg')} / "
                   f"{worst(c, 'physics_only_angle_p95_deg')} | "
                   f"{c['observer_ms_per_tick']:.1f} | {'yes' if c['target_met'] else 'no'} |")
    s = lines[-1]
    out.append("")
    out.append(f"Worst session of each cell; {s['cells_met']} of {s['cells']} cells meet the "
               f"target ({s['date']}, {s['machine']}: `{s['command'].strip()}`).")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
