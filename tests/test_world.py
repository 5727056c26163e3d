"""The simulated hand against physics and the datasheet."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.gripper import Finger, Gripper
from twin.world import SimWorld


def test_sim_world_is_a_gripper():
    with SimWorld("cylinder") as w:
        assert isinstance(w, Gripper)


def test_palm_racks_move_symmetrically_like_rack_and_pinion():
    with SimWorld("cylinder", palm_width_m=0.10) as w:
        w.command_palm_width(0.12)
        w.advance(1.0)
        import pybullet as pb

        left, right = (pb.getJointState(w.hand, j, physicsClientId=w.client)[0] for j in w.j_palm)
        assert left == pytest.approx(right, abs=1e-4)
        assert w.state().palm_width_m == pytest.approx(0.12, abs=5e-4)


def test_palm_speed_is_limited_by_servo_and_pinion():
    with SimWorld("cylinder", palm_width_m=0.06) as w:
        w.command_palm_width(0.15)
        w.advance(0.5)
        rate = w.state().palm_width_rate_m_s
        # both racks at the no-load speed times the pinion radius (datasheet 46 rpm, 12 mm)
        assert rate == pytest.approx(2 * w.spec.palm_speed_limit_m_s, rel=0.05)


def test_position_mode_follows_profile_velocity():
    with SimWorld("cylinder", palm_width_m=0.12) as w:
        w.command_finger_position(Finger.SENSING, math.radians(46), math.radians(5.65))
        w.advance(2.0)
        s = w.state()
        assert math.degrees(s.theta_dot_rad_s[0]) == pytest.approx(-5.65, rel=0.01)
        assert math.degrees(s.theta_rad[0]) == pytest.approx(90 - 2 * 5.65, abs=0.2)


def test_pushing_torque_balances_contact_force():
    """Static balance of the pushing finger: tau = F * l + finger weight moment."""
    with SimWorld("cylinder") as w:
        tau = 0.10
        w.command_finger_torque(Finger.SENSING, -tau)
        w.advance(1.0)
        cs = w.surface_contacts(Finger.SENSING)
        origin, _ = w.finger_surface_pose(Finger.SENSING)
        lever = w.spec.taxels.midpoint_along_finger_m + float(np.mean(cs.along_m))
        # the finger plate's centre of mass sits ~14 mm inside the joint axis, leaning inwards
        g = w.spec
        plate_x = g.surface_offset_m - g.strip_thickness_m - g.finger_plate_thickness_m / 2
        weight_moment = g.finger_mass_kg * 9.81 * plate_x
        assert cs.total_n == pytest.approx((tau + weight_moment) / lever, rel=0.05)


def test_object_mass_comes_from_trimesh():
    from urdf.build import mass_properties
    from urdf.spec import ALL_OBJECTS

    with SimWorld("hexagon") as w:
        assert w.object_mass_kg == pytest.approx(mass_properties(ALL_OBJECTS["hexagon"]).mass_kg)


def test_unknown_object_is_rejected():
    with pytest.raises(ValueError, match="unknown object"):
        SimWorld("sphere")


@pytest.mark.parametrize("physics_hz", [240.0, 333.0, 1000.0])
def test_45_hz_samples_land_on_the_nearest_physics_step(physics_hz):
    """Sampling (sensor stage 4) is the procedure's loop: advance(k / 45) stops at the physics
    step nearest to k / 45 s, within half a step, at any physics rate."""
    from twin.world import PhysicsParams

    with SimWorld("cylinder", params=PhysicsParams(physics_hz=physics_hz)) as w:
        for k in range(1, 60):
            w.advance(k / 45.0)
            assert abs(w.time_s - k / 45.0) <= 0.5 / physics_hz + 1e-12
