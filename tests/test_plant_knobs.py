"""Plants that differ from the twin the way a real robot does (real.plant): softer rubber, a
heavier, rounded object, servo backlash and compliance; each checked against geometry and
arithmetic, and the two example plant files load and run."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from real.plant import ServoSlop, lockstep_run
from real.plant_params import PlantError, PlantParams, load_plant_file
from twin.gripper import Finger

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
ETROLL = [sys.executable, "-m", "etroll"]


def test_backlash_is_a_dead_band_and_compliance_gives_way_under_load():
    slop = ServoSlop(backlash_rad=math.radians(2.0))
    f = Finger.RUBBER
    assert slop.target(f, 1.0, 0.0) == 1.0  # the first goal: where it is
    # reversing by less than the dead band moves nothing; beyond it, the output trails by half
    assert slop.target(f, 1.0 - math.radians(1.5), 0.0) == pytest.approx(1.0 - math.radians(0.5))
    assert slop.target(f, 1.0 - math.radians(3.0), 0.0) == pytest.approx(1.0 - math.radians(2.0))
    assert slop.target(f, 1.0 - math.radians(2.5), 0.0) == pytest.approx(1.0 - math.radians(2.0))
    stiff = ServoSlop(stiffness_nm_per_rad=10.0)
    assert stiff.target(f, 1.0, 0.1) == pytest.approx(1.0 - 0.01)  # 0.1 N m / 10 N m/rad
    assert not ServoSlop().active and slop.active and stiff.active


def test_a_rounded_square_keeps_its_faces_and_loses_its_corners():
    p = PlantParams(object="square", edge_radius_m=1.5e-3)
    obj = p.prism()
    assert obj.inscribed_diameter_m == pytest.approx(0.030, abs=1e-6)
    # the corner: the inset square's corner (15 - r) sqrt 2 from the centre, plus r
    expected = (0.015 - 1.5e-3) * math.sqrt(2) + 1.5e-3
    assert obj.circumradius_m == pytest.approx(expected, rel=2e-3)
    assert PlantParams(object="cylinder", edge_radius_m=1.5e-3).prism().name == "cylinder"
    # still a square: its outline has 20 vertices, its symmetry is a quarter turn
    assert obj.sides > 4 and obj.symmetry_sides == 4
    assert obj.symmetry_rad == pytest.approx(math.pi / 2)
    assert obj.edge_radius_m == pytest.approx(1.5e-3)
    # across the corners (45 deg) it is 2 r (sqrt 2 - 1) narrower than the sharp 30 sqrt 2 mm
    assert obj.width_along_x(math.pi / 4) == pytest.approx(
        0.030 * math.sqrt(2) - 2 * 1.5e-3 * (math.sqrt(2) - 1), rel=2e-3)
    assert obj.width_along_x(0.0) == pytest.approx(0.030, abs=1e-6)


def test_rounding_is_checked():
    from urdf.spec import rounded_prism

    assert rounded_prism("hexagon", 0.0).name == "hexagon"
    for bad in (-1e-3, 0.006, math.nan):
        with pytest.raises(ValueError, match="0-5 mm"):
            rounded_prism("square", bad)
    with pytest.raises(ValueError, match="already rounded"):
        rounded_prism(rounded_prism("square", 1e-3), 1e-3)


def test_the_example_plants_load_and_their_knobs_act():
    soft, _ = load_plant_file(EXAMPLES / "soft_plant.toml")
    assert soft.rubber_stiffness_n_m == 1.0e4 and soft.object_mass_scale == 1.5
    assert soft.edge_radius_m == pytest.approx(1.5e-3)
    assert soft.physics().finger_contact_stiffness_n_m == 1.0e4
    sloppy, _ = load_plant_file(EXAMPLES / "sloppy_plant.toml")
    assert sloppy.backlash_rad == pytest.approx(math.radians(1.5))
    assert sloppy.servo_stiffness_nm_per_rad == pytest.approx(0.2 * 180 / math.pi)
    # Table I ends with the pulling finger back at 90 deg: the sloppy servo stops short of it by
    # at least half its backlash (the last goal reversed), the ideal one reaches it
    ideal = lockstep_run(dataclasses.replace(PlantParams(), object="cylinder"), seed=5)
    slop = lockstep_run(dataclasses.replace(sloppy, object="cylinder"), seed=5)
    end_ideal = abs(math.degrees(ideal["theta"][-1, Finger.SENSING]) - 90.0)
    end_slop = abs(math.degrees(slop["theta"][-1, Finger.SENSING]) - 90.0)
    assert end_ideal < 0.2 and end_slop >= 0.9 * 0.75, (end_ideal, end_slop)


@pytest.mark.parametrize("bad", ["backlash_deg = 10", "edge_radius_mm = -1",
                                 "object_mass_scale = 0", "rubber_stiffness_n_m = -5",
                                 "servo_stiffness_nm_per_deg = 'x'"])
def test_bad_knobs_are_one_line(tmp_path, bad):
    f = tmp_path / "p.toml"
    f.write_text(f"[plant]\n{bad}\n")
    with pytest.raises(PlantError):
        load_plant_file(f)
    res = subprocess.run([*ETROLL, "emulate", "--plant", str(f), "--duration-s", "0.5"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_the_emulator_runs_a_structural_plant():
    res = subprocess.run([*ETROLL, "emulate", "--plant", str(EXAMPLES / "soft_plant.toml"),
                          "--object", "square", "--duration-s", "1"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "plant: square" in res.stderr
    np.testing.assert_equal(res.stdout.count("/dev/"), 2)
