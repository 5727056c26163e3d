"""The object's frame: every pose that leaves the world is the URDF link (mesh) frame, so the
taxel model's polygon lies where the physics has it.

Regression: PyBullet reports a base in its inertial frame and diagonalises the inertia tensor;
for the hexagon and the triangle (Ixx = Izz, off-diagonal round-off ~1e-22) it turned that frame
45 deg about the prism axis, and the sensor model read the polygon 45 deg off: the physics' and
the model's centres of pressure on the strip differed by ~4.4 mm (hexagon) and ~22 mm
(triangle)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.roll import RollConfig, initial_pose, run_roll
from twin.sensor import BarometerParams
from twin.taxels import roll_line_loads
from twin.world import SimWorld
from urdf.spec import ALL_OBJECTS, PrismSpec

#: A user prism with no symmetry: its centre of mass is off the vertex mean and its inertia has
#: genuine off-diagonal terms, so PyBullet shifts and turns its inertial frame.
KITE = PrismSpec("kite", 4, vertices_m=((-0.015, -0.008), (0.014, -0.012), (0.010, 0.016),
                                        (-0.012, 0.010)))
PRISMS = [*ALL_OBJECTS.values(), PrismSpec("heptagon", 7), KITE]


@pytest.mark.parametrize("obj", PRISMS, ids=lambda o: o.name)
def test_reported_pose_is_the_placed_link_frame(obj):
    angle = 0.3
    with SimWorld(obj, x0_m=0.002, angle0_rad=angle) as w:
        if obj is KITE:  # the case the composition exists for: a shifted, turned inertial frame
            assert np.linalg.norm(w._com_offset) > 5e-4
        pos, quat = w.object_pose()
        # rotation about +y by the placed angle: quaternion (0, sin(a/2), 0, cos(a/2))
        expected = np.array([0.0, math.sin(angle / 2), 0.0, math.cos(angle / 2)])
        assert abs(abs(float(np.dot(quat, expected))) - 1.0) < 1e-6, quat
        g = w.spec
        assert pos[2] == pytest.approx(g.palm_height_m + g.taxels.midpoint_along_finger_m
                                       + 0.002, abs=1e-7)


def _centres_of_pressure(obj: PrismSpec, seed: int = 5) -> tuple[np.ndarray, np.ndarray]:
    x0, a0 = initial_pose(obj, seed)
    roll = run_roll(RollConfig(obj.name, x0_m=x0, angle0_rad=a0, seed=seed,
                               custom_object=None if obj.name in ALL_OBJECTS else obj))
    grid, q = roll_line_loads(roll, BarometerParams())
    s = roll.strip_contacts
    force = s[..., 2].sum(axis=1)
    loaded = force > 0.05  # N: a settled grip is ~1 N
    physics = (s[..., 0] * s[..., 2]).sum(axis=1)[loaded] / force[loaded]
    model = (q * grid).sum(axis=1)[loaded] / q.sum(axis=1)[loaded]
    return physics, model


@pytest.mark.parametrize("obj", PRISMS, ids=lambda o: o.name)
def test_physics_and_model_centres_of_pressure_agree(obj):
    physics, model = _centres_of_pressure(obj)
    assert physics.size > 1000
    assert float(np.median(np.abs(physics - model))) < 1e-3  # m


def test_symmetric_prisms_have_exactly_diagonal_inertia():
    from urdf.build import mass_properties

    for obj in ALL_OBJECTS.values():
        i = mass_properties(obj).inertia_kg_m2
        assert np.count_nonzero(i - np.diag(np.diag(i))) == 0, obj.name
        assert not mass_properties(obj).center_of_mass_m.any(), obj.name


def test_user_prism_centre_of_mass_is_the_area_centroid():
    from urdf.build import mass_properties

    v = KITE.polygon_xz()
    x, z = v[:, 0], v[:, 1]
    cross = x * np.roll(z, -1) - np.roll(x, -1) * z
    area = cross.sum() / 2
    cx = ((x + np.roll(x, -1)) * cross).sum() / (6 * area)
    cz = ((z + np.roll(z, -1)) * cross).sum() / (6 * area)
    com = mass_properties(KITE).center_of_mass_m
    # a shell and a 25 % infill of the same outline: the centroid up to the shell's inset
    assert com[0] == pytest.approx(cx, abs=2e-4) and com[2] == pytest.approx(cz, abs=2e-4)
    assert abs(com[1]) < 1e-9
