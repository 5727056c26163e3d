"""The paper's proportional palm controller against eq. (5): palm-width jitter (RMS of the
second difference of the 45 Hz width) near perpendicular and elsewhere, over a Table I cylinder
roll, for several constant gains.

    python examples/palm_gain_sweep.py [--gains 0.165 0.3 0.4]
"""

from __future__ import annotations

import argparse

import numpy as np

from twin.controllers import ParallelPalmController, ProportionalPalmController
from twin.procedure import TABLE_I
from twin.roll import RollConfig, run_roll


def jitter_um(roll) -> tuple[float, float]:
    dd = np.diff(roll.palm_width_m, 2)
    near = np.abs(np.degrees(roll.theta_rad[2:, 0]) - 90) < 10
    return (float(np.sqrt(np.mean(dd[near] ** 2)) * 1e6),
            float(np.sqrt(np.mean(dd[~near] ** 2)) * 1e6))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--gains", type=float, nargs="+", default=[0.165, 0.3, 0.4])
    args = ap.parse_args()
    cfg = RollConfig("cylinder")
    rows = [("eq. (5)", ParallelPalmController())]
    rows += [(f"k = {g:.3f} m/rad", ProportionalPalmController(g)) for g in args.gains]
    print(f"{'palm controller':18} {'near 90 deg (um)':>17} {'elsewhere (um)':>15}")
    for name, ctrl in rows:
        near, far = jitter_um(run_roll(cfg, TABLE_I, palm=ctrl))
        print(f"{name:18} {near:>17.1f} {far:>15.1f}")


if __name__ == "__main__":
    main()
