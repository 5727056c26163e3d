"""One Table I roll of each of the paper's three objects, from a seeded random initial pose.

    python examples/roll_three_objects.py [--seed 0]
"""

from __future__ import annotations

import argparse

from twin.roll import RollConfig, initial_pose, run_roll


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    for name in ("cylinder", "hexagon", "square"):
        x0, a0 = initial_pose(name, args.seed)
        s = run_roll(RollConfig(name, x0_m=x0, angle0_rad=a0, seed=args.seed)).summary()
        print(f"{name:9s} {s['duration_s']:.1f} s, {s['samples']} samples, rotation "
              f"{s['rotation_deg']:.0f} deg, contact span {s['contact_span_mm']:.0f} mm, "
              f"slip {s['max_slip_mm']:.2f} mm")


if __name__ == "__main__":
    main()
