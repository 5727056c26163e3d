"""Record tests/data/swap_run.h5: a short roll with one role swap on the emulated E-TRoll (the
twin's default friction and pose, so that only the mirroring can differ), through the hardware
path, with the plant's ground truth added under /plant_truth (the object's link-frame position
at each taxel sample, on the plant's clock = the taxel stream's device time).

    python tests/data/record_swap_run.py [--out tests/data/swap_run.h5]

The run in the repository was recorded with this script (on a 2-core machine under load: the
plant lagged real time by up to tens of ms, as a busy host does). tests/test_twin.py replays it.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import h5py
import numpy as np

from real.hardware import HardwareConfig
from real.plant import EmulatedETroll
from real.plant_params import PlantParams
from real.record import run_hardware, save_hardware_record
from twin.controllers import make_palm_controller
from twin.gripper import Finger
from twin.procedure import TABLE_I, Phase

HERE = Path(__file__).resolve().parent


def swap_procedure():
    """Grasp, the rubber finger pulls to 80 deg, roles swap, the sensing finger pulls to 96."""
    g, cw, ccw, _ = TABLE_I.phases
    return dataclasses.replace(TABLE_I, phases=(
        g, dataclasses.replace(cw, target_theta_rad=math.radians(80)),
        Phase(ccw.name, Finger.SENSING, math.radians(96), ccw.speed_rad_s, hold_s=0.3)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(HERE / "swap_run.h5"))
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    plant = PlantParams(strip_friction=1.2, rubber_friction=1.5, x0_m=0.0)
    with EmulatedETroll(plant, HardwareConfig(), seed=args.seed) as emu:
        rec, error = run_hardware(emu.host_config(), emu.taxel_port, "cylinder",
                                  swap_procedure(), make_palm_controller("dynamic"),
                                  procedure_name="swap")
        truth, stats = list(emu.truth), emu.stats
    if error is not None:
        raise SystemExit(f"the run failed: {error}")
    path = save_hardware_record(rec, args.out, {"plant": dataclasses.asdict(plant)})
    with h5py.File(path, "a") as f:
        g = f.create_group("plant_truth")
        g["t"] = np.array([t for t, _, _ in truth])
        g["object_pos"] = np.array([p for _, p, _ in truth])
        g.attrs["doc"] = "the plant's object link-frame position (m) at each taxel sample (s)"
        g.attrs["max_lag_s"] = stats.max_lag_s
        g.attrs["late_steps"] = stats.late_steps
    print(f"wrote {path}: plant max lag {stats.max_lag_s * 1e3:.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
