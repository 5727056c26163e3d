"""Reproductions of the paper's experiments that are not a dataset: the palm study (Fig. 2)."""

from __future__ import annotations

import math

from twin.procedure import PALM_STUDY
from twin.roll import RollConfig, run_roll

#: Paper II-A, Fig. 2: 30 mm cylinder, right finger from perpendicular to 44 deg.
PAPER_PALM_STUDY = {
    "fixed": {"rotation_deg": 36.4, "contact_arc_mm": 21.0},
    "dynamic": {"rotation_deg": 86.6, "contact_arc_mm": 34.2},
    "arc_increase_pct": 62.9,
    "rotation_increase_pct": 137.9,
}

def no_slip_rotation_deg(width_m: float, radius_m: float, theta_deg: float) -> float:
    """Object rotation when a cylinder of ``radius_m`` rolls without slip between fingers kept
    parallel, starting perpendicular at palm width ``width_m``, while the pulling finger turns by
    ``theta_deg``: the contact travels W0 tan(theta) / 2 along each finger, so the object turns
    W0 tan(theta) / (2 R) relative to the fingers, less the fingers' own turn."""
    th = math.radians(theta_deg)
    return math.degrees(width_m * math.tan(th) / (2 * radius_m) - th)


def _explanation(out: dict, fixed_roll, dyn_width_m: float, radius_m: float,
                 theta_deg: float) -> str:
    """The paragraph under the table, every figure in it computed from this run."""
    predicted = no_slip_rotation_deg(dyn_width_m, radius_m, theta_deg)
    sensing, rubber = (math.degrees(x) for x in fixed_roll.theta_rad[-1])  # from +x
    paper_relative = math.degrees(PAPER_PALM_STUDY["fixed"]["contact_arc_mm"] * 1e-3 / radius_m)
    d = out["dynamic"]["rotation_deg"]
    return (
        "Arc = length of the cylinder's circumference that touched the sensing strip, from the "
        "contact point's angle in the object's frame (with no slip it equals the contact's "
        f"travel along the strip). Dynamic palm: rolling without slip between parallel fingers "
        f"predicts W0 tan({theta_deg:.0f} deg) / (2 R) - {theta_deg:.0f} deg = "
        f"{predicted:.1f} deg for W0 = {dyn_width_m * 1e3:.1f} mm; the simulation gives "
        f"{d:.1f} deg. The paper's {PAPER_PALM_STUDY['dynamic']['rotation_deg']} deg is "
        f"{PAPER_PALM_STUDY['dynamic']['rotation_deg'] - d:.1f} deg more, which this rigid-body "
        "model does not explain (the rubber's compliance and the real palm's settling are not "
        "modelled). Fixed palm: a rigid cylinder cannot stay between parallel fingers at a fixed "
        f"width, so the pushing (sensing) finger stays more upright ({sensing:.0f} deg when the "
        f"pulling finger ends at {rubber:.0f} deg) and the object turns "
        f"{out['fixed']['rotation_deg']:.1f} deg. The paper's "
        f"{PAPER_PALM_STUDY['fixed']['rotation_deg']} deg with a "
        f"{PAPER_PALM_STUDY['fixed']['contact_arc_mm']} mm arc implies {paper_relative:.0f} deg "
        "of rolling relative to the sensing finger, i.e. a sensing finger that kept nearly "
        "parallel, which rigid fingers at a fixed width cannot do."
    )


def palm_study(seed: int = 0) -> dict:
    """Roll the 30 mm cylinder 44 deg with a fixed 68.5 mm palm and with the eq. (5) palm."""
    out: dict = {}
    rolls = {}
    for mode in ("fixed", "dynamic"):
        roll = run_roll(RollConfig("cylinder", palm=mode, seed=seed), PALM_STUDY)
        rolls[mode] = roll
        s = roll.summary()
        out[mode] = {"rotation_deg": s["rotation_deg"], "contact_arc_mm": s["contact_arc_mm"],
                     "contact_travel_mm": s["contact_span_mm"], "max_slip_mm": s["max_slip_mm"],
                     "palm_width_mm": s["palm_width_mm"]}
    f, d = out["fixed"], out["dynamic"]
    out["arc_increase_pct"] = round(100 * (d["contact_arc_mm"] / f["contact_arc_mm"] - 1), 1)
    out["rotation_increase_pct"] = round(100 * (d["rotation_deg"] / f["rotation_deg"] - 1), 1)
    obj = rolls["dynamic"].config.prism
    theta_deg = math.degrees(abs(PALM_STUDY.phases[-1].target_theta_rad - math.pi / 2))
    out["no_slip_rotation_deg"] = round(no_slip_rotation_deg(
        float(rolls["dynamic"].palm_width_m[0]), obj.inscribed_diameter_m / 2, theta_deg), 1)
    out["paper"] = PAPER_PALM_STUDY
    out["explanation"] = _explanation(out, rolls["fixed"], float(rolls["dynamic"].palm_width_m[0]),
                                      obj.inscribed_diameter_m / 2, theta_deg)
    return out
