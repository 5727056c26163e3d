"""Reproductions of the paper's experiments that are not a dataset: the palm study (Fig. 2)."""

from __future__ import annotations

from twin.procedure import PALM_STUDY
from twin.roll import RollConfig, run_roll

#: Paper II-A, Fig. 2: 30 mm cylinder, right finger from perpendicular to 44 deg.
PAPER_PALM_STUDY = {
    "fixed": {"rotation_deg": 36.4, "contact_arc_mm": 21.0},
    "dynamic": {"rotation_deg": 86.6, "contact_arc_mm": 34.2},
    "arc_increase_pct": 62.9,
    "rotation_increase_pct": 137.9,
}

EXPLANATION = (
    "Arc = length of the cylinder's circumference that touched the sensing strip, measured from "
    "the contact point's angle in the object's frame (it equals the contact's travel along the "
    "strip: no slip). Dynamic palm: rolling without slip between parallel fingers predicts an "
    "object rotation of W0 tan(44 deg) / (2 R) - 44 deg = 82.3 deg for W0 = 68.5 mm, which the "
    "simulation follows; the paper's 86.6 deg is 4 deg more, which this rigid-body model does not"
    " explain (the rubber's compliance and the real palm's settling are not modelled). Fixed "
    "palm: a rigid 30 mm cylinder cannot stay between parallel fingers at a fixed 68.5 mm, so the"
    " pushing finger stays more upright (about 57 deg when the pulling finger reaches 46 deg) and"
    " the object turns 43-44 deg, as the prototype in notes/pybullet.md found; the paper's 36.4 "
    "deg with a 21.0 mm arc implies 80 deg of rotation relative to the sensing finger, i.e. a "
    "sensing finger that kept nearly parallel, which rigid fingers at a fixed width cannot do."
)


def palm_study(seed: int = 0) -> dict:
    """Roll the 30 mm cylinder 44 deg with a fixed 68.5 mm palm and with the eq. (5) palm."""
    out: dict = {}
    for mode in ("fixed", "dynamic"):
        roll = run_roll(RollConfig("cylinder", palm=mode, seed=seed), PALM_STUDY)
        s = roll.summary()
        out[mode] = {"rotation_deg": s["rotation_deg"], "contact_arc_mm": s["contact_arc_mm"],
                     "contact_travel_mm": s["contact_span_mm"], "max_slip_mm": s["max_slip_mm"],
                     "palm_width_mm": s["palm_width_mm"]}
    f, d = out["fixed"], out["dynamic"]
    out["arc_increase_pct"] = round(100 * (d["contact_arc_mm"] / f["contact_arc_mm"] - 1), 1)
    out["rotation_increase_pct"] = round(100 * (d["rotation_deg"] / f["rotation_deg"] - 1), 1)
    out["paper"] = PAPER_PALM_STUDY
    out["explanation"] = EXPLANATION
    return out
