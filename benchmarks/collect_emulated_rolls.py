"""Record Table I rolls on the emulated E-TRoll through the hardware path (what `etroll emulate`
plus `etroll hw run` do), for twin mode's figures (docs/twin_mode.md): N rolls per class,
the object placed as the paper did (within 10 mm of the array midpoint, a random angle), the
same emulated robot (plant seed) throughout.

    python benchmarks/collect_emulated_rolls.py --per-class 10 --out-dir emulated_rolls
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from real.hardware import HardwareConfig
from real.plant import EmulatedETroll
from real.plant_params import PlantParams, load_plant_file
from real.record import config_dict, run_hardware, save_hardware_record
from twin.controllers import make_palm_controller
from twin.procedure import PALM_STUDY, TABLE_I, draw_initial_pose
from urdf.spec import ALL_OBJECTS

OBJECTS = ("cylinder", "hexagon", "square")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--per-class", type=int, default=10)
    ap.add_argument("--out-dir", default=None, help="where the roll files go (required unless "
                    "--quick, which uses a temporary directory)")
    ap.add_argument("--plant-seed", type=int, default=7, help="which emulated robot")
    ap.add_argument("--plant", default=None, help="a plant file (real/plant_params.py; its "
                    "object and pose are replaced by each roll's, its seed by --plant-seed)")
    ap.add_argument("--seed", type=int, default=100, help="initial poses")
    ap.add_argument("--first", type=int, default=0, help="first roll index (to extend a set)")
    ap.add_argument("--quick", action="store_true", help="one palm study (smoke test)")
    args = ap.parse_args(argv)
    if args.out_dir is None and not args.quick:
        ap.error("--out-dir is required")
    import tempfile

    tmp = tempfile.TemporaryDirectory() if args.out_dir is None else None
    out = Path(args.out_dir or tmp.name)
    out.mkdir(parents=True, exist_ok=True)
    base = load_plant_file(args.plant)[0] if args.plant else PlantParams()
    procedure, name = (PALM_STUDY, "palm-study") if args.quick else (TABLE_I, "table1")
    n = 1 if args.quick else args.per_class
    done, failed, t0 = 0, 0, time.perf_counter()
    for i in range(args.first, args.first + n):
        for k, obj in enumerate(OBJECTS[:1] if args.quick else OBJECTS):
            # each roll's pose from its own stream (seed, index, object): --first extends a
            # set with new poses, and a roll's pose does not depend on which ran before it
            x0, a0 = draw_initial_pose(ALL_OBJECTS[obj], np.random.default_rng([args.seed, i, k]))
            path = out / f"{obj}_{i:03d}.h5"
            if path.exists():
                continue
            plant = replace(base, object=obj, x0_m=x0, angle0_rad=a0, seed=args.plant_seed)
            with EmulatedETroll(plant, HardwareConfig(), seed=i) as emu:
                rec, error = run_hardware(emu.host_config(), emu.taxel_port,
                                          obj, procedure, make_palm_controller("dynamic"),
                                          procedure_name=name)
            if error is not None:
                failed += 1
                print(f"{path.name}: {error}", file=sys.stderr)
                continue
            save_hardware_record(rec, path, {**config_dict(HardwareConfig(), name, "dynamic",
                                                           emu.taxel_port),
                                             "plant": {"x0_m": x0, "angle0_deg":
                                                       math.degrees(a0),
                                                       "seed": args.plant_seed}})
            done += 1
    print(json.dumps({"recorded": done, "failed": failed, "out_dir": str(out),
                      "seconds": round(time.perf_counter() - t0, 1),
                      "target_failed": 0, "target_met": failed == 0}))
    if tmp is not None:
        tmp.cleanup()
    return 0 if failed == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
