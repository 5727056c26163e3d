"""Twin mode's drive choice, measured: the grip force the mirrored simulation produces when
(a) the pulling finger and the palm follow the measured states and the pushing finger is driven
by its measured torque ("current"), against (b) both fingers driven to their measured angles
with the rubber's compliance in the physics ("compliant", contact stiffness E A / t).

A palm study is recorded on the emulated E-TRoll (the simulation as the plant: the pushing
finger pressed with 0.1 N m, so its grip force is the torque over the lever, about 1.2 N), then
mirrored both ways. Printed per drive: the median strip force over the grasped ticks, its
tick-to-tick jitter (RMS of the second difference, N), the 99th percentile jump between ticks,
and the share of grasped ticks without contact (the object lost by the mirror). Target: the
chosen drive keeps contact on every grasped tick with jitter under 0.05 N.

    python benchmarks/mirror_drive.py
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from real.hardware import HardwareConfig
from real.plant import EmulatedETroll
from real.plant_params import PlantParams
from real.record import run_hardware, save_hardware_record
from twin.controllers import make_palm_controller
from twin.io import read_roll_file
from twin.procedure import PALM_STUDY
from twinmode.mirror import Mirror, replay


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.parse_args(argv)  # no options: one palm study is the whole measurement
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.h5"
        with EmulatedETroll(PlantParams(), HardwareConfig()) as emu:
            rec, error = run_hardware(emu.host_config(), emu.taxel_port,
                                      "cylinder", PALM_STUDY, make_palm_controller("dynamic"),
                                      procedure_name="palm-study")
        if error is not None:
            raise SystemExit(f"recording failed: {error}")
        save_hardware_record(rec, path, {})
        record = read_roll_file(path)
    grasped = np.asarray(record["phase"]) > 0
    out: dict = {"ticks": int(grasped.sum())}
    for drive in Mirror.DRIVES:
        # the drives' own physics: the observer (twinmode.observer) would move the object
        f = replay(record, drive=drive, observe=False)["inputs"].strip_force_n[grasped]
        out[drive] = {"median_grip_n": round(float(np.median(f)), 4),
                      "jitter_n": round(float(np.sqrt(np.mean(np.diff(f, 2) ** 2))), 4),
                      "p99_jump_n": round(float(np.percentile(np.abs(np.diff(f)), 99)), 4),
                      "ticks_without_contact": round(float(np.mean(f <= 0)), 4)}
    chosen = out["current"]
    out["chosen"] = "current"
    out["target_jitter_n"] = 0.05  # and contact on every grasped tick
    out["target_met"] = bool(chosen["ticks_without_contact"] == 0
                             and chosen["jitter_n"] < out["target_jitter_n"])
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
