"""Two choices of twin/world.py, measured: (1) the implicit cylinder against PyBullet's default
hull of a URDF cylinder, in the palm study (rotation, contact arc against contact travel);
(2) what a world costs to set up: a new DIRECT connection against loading both URDFs.
Target: the implicit cylinder's contact travel equals the touched arc within 0.5 mm.

    python benchmarks/world_choices.py
"""

from __future__ import annotations

import json
import statistics
import time

import twin.world as world_module
import urdf
from twin.procedure import PALM_STUDY
from twin.roll import RollConfig, run_roll
from twin.world import pb

#: Target: |contact travel along the strip - touched arc| for the implicit cylinder in the palm
#: study, mm (rolling without slip; the bound of tests/test_roll.py's no-slip test).
TARGET_ARC_VS_TRAVEL_MM = 0.5


def palm_study(implicit: bool) -> dict:
    original = world_module.pb.loadURDF

    def load(path, *a, **kw):
        if not implicit:
            kw["flags"] = kw.get("flags", 0) & ~pb.URDF_USE_IMPLICIT_CYLINDER
        return original(path, *a, **kw)

    world_module.pb.loadURDF = load
    try:
        s = run_roll(RollConfig("cylinder", palm="dynamic"), PALM_STUDY).summary()
    finally:
        world_module.pb.loadURDF = original
    return {"rotation_deg": s["rotation_deg"], "contact_arc_mm": s["contact_arc_mm"],
            "contact_travel_mm": s["contact_span_mm"],
            "arc_vs_travel_pct": round(100 * (s["contact_span_mm"] / s["contact_arc_mm"] - 1), 1),
            "arc_vs_travel_mm": round(abs(s["contact_span_mm"] - s["contact_arc_mm"]), 2)}


def setup_costs(repeat: int = 7) -> dict:
    connect, load = [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        cid = pb.connect(pb.DIRECT)
        t1 = time.perf_counter()
        pb.loadURDF(str(urdf.path("etroll.urdf")), useFixedBase=True, physicsClientId=cid)
        pb.loadURDF(str(urdf.path("cylinder.urdf")), physicsClientId=cid)
        t2 = time.perf_counter()
        pb.disconnect(physicsClientId=cid)
        connect.append(t1 - t0)
        load.append(t2 - t1)
    return {"connect_ms": round(statistics.median(connect) * 1e3, 2),
            "load_both_urdfs_ms": round(statistics.median(load) * 1e3, 2)}


def main() -> None:
    implicit = palm_study(True)
    print(json.dumps({"implicit_cylinder": implicit, "hull_cylinder": palm_study(False),
                      **setup_costs(), "target_arc_vs_travel_mm": TARGET_ARC_VS_TRAVEL_MM,
                      "target_met": bool(implicit["arc_vs_travel_mm"] <= TARGET_ARC_VS_TRAVEL_MM)}))


if __name__ == "__main__":
    main()
