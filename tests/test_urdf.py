"""Every description is current, loads in PyBullet without warnings, parses in an independent
parser, and carries the paper's and the datasheet's numbers."""

from __future__ import annotations

import math
import shutil
import subprocess

import numpy as np
import pybullet as pb
import pytest

import urdf
from urdf.build import mass_properties, stale_files
from urdf.spec import ALL_OBJECTS, DEFAULT_GRIPPER, PLA_DENSITY, PrismSpec

NAMES = ["etroll", *ALL_OBJECTS]


def test_generated_files_are_current():
    assert stale_files() == [], "run `python -m urdf.build` and commit the result"


@pytest.mark.parametrize("name", NAMES)
def test_loads_in_pybullet_without_warnings(name, capfd):
    cid = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(urdf.path(f"{name}.urdf")), physicsClientId=cid,
                           flags=pb.URDF_USE_INERTIA_FROM_FILE)
        for _ in range(10):
            pb.stepSimulation(physicsClientId=cid)
        n_joints = pb.getNumJoints(body, physicsClientId=cid)
    finally:
        pb.disconnect(cid)
    out, err = capfd.readouterr()
    text = (out + err).lower()
    assert "warning" not in text and "error" not in text, text
    assert n_joints == (6 if name == "etroll" else 0)


@pytest.mark.parametrize("name", NAMES)
def test_parses_in_yourdfpy(name):
    yourdfpy = pytest.importorskip("yourdfpy")
    robot = yourdfpy.URDF.load(str(urdf.path(f"{name}.urdf")), build_scene_graph=False,
                               load_meshes=False)
    if name == "etroll":
        assert len(robot.robot.links) == 7
        assert len(robot.robot.joints) == 6
        joints = {j.name: j for j in robot.robot.joints}
        assert joints["palm_right"].mimic.joint == "palm_left"
        # paper II-A: 50-150 mm between the finger bases, each rack moves half of it
        assert joints["palm_left"].limit.lower == pytest.approx(0.025)
        assert joints["palm_left"].limit.upper == pytest.approx(0.075)
        # XM430-W350-R datasheet at 12 V: 4.1 N m stall, 46 rpm no load
        fj = joints["left_finger_joint"]
        assert fj.limit.effort == pytest.approx(4.1)
        assert fj.limit.velocity == pytest.approx(46 * 2 * math.pi / 60)
    else:
        assert len(robot.robot.links) == 1 and len(robot.robot.joints) == 0


@pytest.mark.parametrize("name", NAMES)
def test_check_urdf(name):
    exe = shutil.which("check_urdf")
    if exe is None:
        pytest.skip("check_urdf (liburdfdom-tools) not installed")
    res = subprocess.run([exe, str(urdf.path(f"{name}.urdf"))], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


def _shell_infill(solid_outer: float, solid_inner: float, infill: float) -> float:
    return PLA_DENSITY * (solid_outer - solid_inner) + infill * PLA_DENSITY * solid_inner


def test_cylinder_mass_and_inertia_match_closed_form():
    obj = ALL_OBJECTS["cylinder"]
    r, h, s = obj.inscribed_diameter_m / 2, obj.height_m, obj.shell_thickness_m
    v_o, v_i = math.pi * r * r * h, math.pi * (r - s) ** 2 * (h - 2 * s)
    mass = _shell_infill(v_o, v_i, obj.infill)
    # about the axis (y): m r^2 / 2 per solid, combined like the mass
    i_axis = _shell_infill(v_o * r * r / 2, v_i * (r - s) ** 2 / 2, obj.infill)
    mp = mass_properties(obj)
    assert mp.mass_kg == pytest.approx(mass, rel=2e-3)
    assert mp.inertia_kg_m2[1, 1] == pytest.approx(i_axis, rel=2e-3)
    # a part of 15-20 g: the range docs/sources.md found stable at 240 Hz
    assert 0.010 < mp.mass_kg < 0.025


def test_square_prism_mass_and_inertia_match_closed_form():
    obj = ALL_OBJECTS["square"]
    a, h, s = obj.inscribed_diameter_m, obj.height_m, obj.shell_thickness_m
    ai, hi = a - 2 * s, h - 2 * s
    mass = _shell_infill(a * a * h, ai * ai * hi, obj.infill)
    i_axis = _shell_infill(a * a * h * (2 * a * a) / 12, ai * ai * hi * (2 * ai * ai) / 12,
                           obj.infill)
    mp = mass_properties(obj)
    assert mp.mass_kg == pytest.approx(mass, rel=1e-9)
    assert mp.inertia_kg_m2[1, 1] == pytest.approx(i_axis, rel=1e-9)


def test_hexagon_width_between_faces_and_corners():
    hexagon = ALL_OBJECTS["hexagon"]
    assert hexagon.width_along_x(0.0) == pytest.approx(0.030)  # face to face (paper III-A)
    assert hexagon.width_along_x(math.pi / 6) == pytest.approx(0.030 / math.cos(math.pi / 6))


def test_invalid_prism_is_rejected():
    with pytest.raises(ValueError):
        PrismSpec("bad", sides=2)


def test_taxel_layout_matches_paper():
    lay = DEFAULT_GRIPPER.taxels
    c = lay.centers_along_strip() + lay.midpoint_along_finger_m
    assert lay.n_taxels == 12  # two TakkStrip 2 of six
    assert (c[5] + c[6]) / 2 == pytest.approx(0.085)  # midpoint between taxels 6 and 7
    assert np.all(np.diff(c) > 0) and c[-1] < DEFAULT_GRIPPER.finger_length_m
    assert DEFAULT_GRIPPER.strip_start_m < c[0] and c[-1] < DEFAULT_GRIPPER.strip_end_m
    assert lay.used_channels == tuple(range(1, 11))  # the middle ten
