"""Roll the 30 mm cylinder with a fixed and with a dynamic palm (paper Fig. 2) and print how far
it turned and how much of its circumference touched the taxel strip.

    python examples/palm_study.py
"""

from __future__ import annotations

from twin.procedure import PALM_STUDY
from twin.roll import RollConfig, run_roll


def main() -> None:
    for palm in ("fixed", "dynamic"):
        s = run_roll(RollConfig("cylinder", palm=palm), PALM_STUDY).summary()
        print(f"{palm:8s} rotation {s['rotation_deg']:6.1f} deg, contact arc "
              f"{s['contact_arc_mm']:5.1f} mm, palm {s['palm_width_mm'][0]:.1f}-"
              f"{s['palm_width_mm'][1]:.1f} mm")


if __name__ == "__main__":
    main()
