"""The PyBullet world: the only module in the project (with :mod:`twin.render`) that imports
pybullet.

It loads the generated gripper and one object, couples the palm like the dual rack and pinion,
emulates the XM430's position mode (profile velocity) and current mode, and exposes joint
states, commands, the object pose and the contacts on the sensing strip in the strip frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from twin._quiet import quiet_fds

with quiet_fds():  # pybullet prints its build time when imported
    import pybullet as pb

import urdf
from twin.gripper import Finger, GripperState
from urdf.spec import DEFAULT_GRIPPER, GripperSpec, PrismSpec, resolve_object

#: Most contact points PyBullet reports for one convex pair (its manifold holds four); we keep
#: room for eight to be safe.
MAX_CONTACTS = 8


@dataclass(frozen=True)
class PhysicsParams:
    """Physics settings of one world. Defaults: docs/sources.md (measured there to
    roll a 30 mm cylinder without visible slip) and urdf.spec for the surfaces."""

    physics_hz: float = 240.0  # PyBullet's default; docs/sources.md: 1 kHz slips less, costs 4x
    # along -z: fingers point up, the most stable orientation (docs/sources.md)
    gravity_m_s2: float = 9.81
    # Measured (benchmarks/solver_iterations.py: three objects from two start positions each,
    # with the 2 mm contact-breaking threshold below; docs/physics.md): at PyBullet's default of
    # 50 the pulling finger overran its 5.65 deg/s profile on the square (p99 8.8-9.7, max
    # 16-19 deg/s) and the square slipped 3-4 mm; at 150 the profile holds (p99 5.7-5.8 deg/s
    # cylinder and hexagon, 6.5-6.6 square) and the largest slip is 0.58 mm (the square 6 mm
    # below the array midpoint; 0.36 mm at it), over the benchmark's 0.5 mm target; 200
    # iterations meet it (0.42 mm) for 10-14 % more CPU, which the world does not pay. 150 costs
    # ~1.3x the CPU of 50 (5.0 against 4.0 s over the six rolls, on the shared 2-core machine).
    solver_iterations: int = 150
    # How far apart a contact point's two surfaces may move before PyBullet drops it from the
    # contact manifold. PyBullet's default, 0.02 m, keeps a rolled prism's lifted-off corners in
    # the solver for up to 20 mm of separation, every step; 2 mm is still ~100x a step's motion
    # (the object moves < 0.02 mm a step at 240 Hz). Measured (benchmarks/world_choices.py
    # --contact-breaking): ~20 % less CPU a roll over the three objects, slip unchanged or
    # smaller (square 0.59 -> 0.36 mm), rotations within 2.2 deg.
    contact_breaking_threshold_m: float = 0.002
    object_friction: float | None = None  # None: the object's PrismSpec.friction
    strip_friction: float | None = None  # None: GripperSpec.strip_friction
    rubber_friction: float | None = None  # None: GripperSpec.rubber_friction
    spinning_friction: float | None = None  # None: GripperSpec.spinning_friction
    object_mass_scale: float = 1.0  # multiplies the trimesh-computed mass (and inertia)
    # The finger surfaces' contact compliance, N/m and N s/m (PyBullet per-link contact
    # stiffness and damping); None: rigid (the twin's default, docs/architecture.md). An
    # emulated plant with softer or stiffer rubber sets them (real.plant_params.PlantParams).
    finger_contact_stiffness_n_m: float | None = None
    finger_contact_damping_n_s_m: float | None = None
    contact_gap_m: float = 0.0002  # initial clearance between object and each finger surface


@dataclass
class ContactSet:
    """Contacts on one finger surface at one instant, in that surface's frame.

    ``along_m``, ``across_m``, ``normal_n`` have one entry per contact point with positive
    normal force; ``min_distance_m`` is the most negative signed distance (penetration)."""

    along_m: np.ndarray
    across_m: np.ndarray
    normal_n: np.ndarray
    min_distance_m: float = 0.0
    world_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def total_n(self) -> float:
        return float(self.normal_n.sum())


class SimWorld:
    """A simulated E-TRoll holding one object, implementing :class:`twin.gripper.Gripper`.

    The object starts with its centre ``x0_m`` along the sensing strip from the array midpoint
    (paper III-C: within +-10 mm), rotated by ``angle0_rad`` about its axis, both fingers
    perpendicular and the palm just wide enough to hold it (``palm_width_m`` overrides).
    """

    def __init__(self, obj: PrismSpec | str = "cylinder", *, x0_m: float = 0.0,
                 angle0_rad: float = 0.0, palm_width_m: float | None = None,
                 gripper: GripperSpec = DEFAULT_GRIPPER,
                 params: PhysicsParams | None = None) -> None:
        self.obj = resolve_object(obj)
        self.spec = gripper
        self.params = params or PhysicsParams()
        self.dt = 1.0 / self.params.physics_hz
        self.steps = 0
        self._cid = _acquire_client()
        try:
            self._build(x0_m, angle0_rad, palm_width_m)
        except Exception:
            self.close()
            raise

    # ------------------------------------------------------------------ set-up
    def _build(self, x0_m: float, angle0_rad: float, palm_width_m: float | None) -> None:
        c, g, p = self._cid, self.spec, self.params
        pb.resetSimulation(physicsClientId=c)
        # setPhysicsEngineParameter survives resetSimulation: set every parameter each time.
        pb.setPhysicsEngineParameter(fixedTimeStep=self.dt, numSolverIterations=p.solver_iterations,
                                     numSubSteps=0, deterministicOverlappingPairs=1,
                                     contactBreakingThreshold=p.contact_breaking_threshold_m,
                                     physicsClientId=c)
        pb.setGravity(0, 0, -p.gravity_m_s2, physicsClientId=c)
        self.hand = pb.loadURDF(str(urdf.path("etroll.urdf")), useFixedBase=True,
                                flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        names = {pb.getJointInfo(self.hand, j, physicsClientId=c)[1].decode(): j
                 for j in range(pb.getNumJoints(self.hand, physicsClientId=c))}
        self.j_palm = (names["palm_left"], names["palm_right"])
        self.j_finger = (names["left_finger_joint"], names["right_finger_joint"])
        self.l_strip = names["sensor_strip_joint"]
        self.l_pad = names["rubber_pad_joint"]
        self._joints = [self.j_palm[0], self.j_palm[1], self.j_finger[0], self.j_finger[1]]
        for j in range(pb.getNumJoints(self.hand, physicsClientId=c)):
            pb.changeDynamics(self.hand, j, linearDamping=0.0, angularDamping=0.0,
                              jointDamping=0.0, physicsClientId=c)
        pb.changeDynamics(self.hand, self.l_strip, restitution=0.0, rollingFriction=0.0,
                          lateralFriction=_or(p.strip_friction, g.strip_friction),
                          spinningFriction=_or(p.spinning_friction, g.spinning_friction),
                          physicsClientId=c)
        pb.changeDynamics(self.hand, self.l_pad, restitution=0.0, rollingFriction=0.0,
                          lateralFriction=_or(p.rubber_friction, g.rubber_friction),
                          spinningFriction=_or(p.spinning_friction, g.spinning_friction),
                          physicsClientId=c)

        # initial placement: both fingers perpendicular, object touching neither (small gap)
        xs = self._object_x_extent(angle0_rad)
        width = palm_width_m
        if width is None:
            width = 2 * g.surface_offset_m + (xs[1] - xs[0]) + 2 * p.contact_gap_m
        if not g.palm_width_min_m <= width <= g.palm_width_max_m:
            raise ValueError(f"palm width {width * 1e3:.1f} mm outside "
                             f"{g.palm_width_min_m * 1e3:.0f}-{g.palm_width_max_m * 1e3:.0f} mm")
        for j in self.j_palm:
            pb.resetJointState(self.hand, j, width / 2, physicsClientId=c)
        for j in self.j_finger:
            pb.resetJointState(self.hand, j, 0.0, physicsClientId=c)
        # centred between the two finger surfaces
        cx = -(xs[0] + xs[1]) / 2
        cz = g.palm_height_m + g.taxels.midpoint_along_finger_m + x0_m
        self.body = pb.loadURDF(str(urdf.object_urdf_path(self.obj)), basePosition=(cx, 0, cz),
                                baseOrientation=pb.getQuaternionFromEuler((0, angle0_rad, 0)),
                                # the primitive cylinder, not PyBullet's default hull of it
                                flags=pb.URDF_USE_INERTIA_FROM_FILE | pb.URDF_USE_IMPLICIT_CYLINDER,
                                physicsClientId=c)
        mass = pb.getDynamicsInfo(self.body, -1, physicsClientId=c)[0] * p.object_mass_scale
        inertia = np.asarray(pb.getDynamicsInfo(self.body, -1, physicsClientId=c)[2])
        pb.changeDynamics(self.body, -1, mass=mass,
                          localInertiaDiagonal=tuple(inertia * p.object_mass_scale),
                          lateralFriction=_or(p.object_friction, self.obj.friction),
                          spinningFriction=_or(p.spinning_friction, g.spinning_friction),
                          rollingFriction=0.0, restitution=0.0, linearDamping=0.0,
                          angularDamping=0.0, physicsClientId=c)
        self.object_mass_kg = mass
        # PyBullet reports and resets a base's pose in its inertial frame, which it may shift to
        # the centre of mass and turn to the inertia's principal axes (for a prism with
        # Ixx = Izz and tiny off-diagonal terms it turned it 45 deg). Every pose that leaves the
        # world is the link (mesh) frame: compose with the inverse local inertial frame.
        local_pos, local_orn = pb.getDynamicsInfo(self.body, -1, physicsClientId=c)[3:5]
        self._inertial = (local_pos, local_orn)
        self._inertial_inv = pb.invertTransform(local_pos, local_orn)
        self._com_offset = np.asarray(local_pos, dtype=float)

        # dual rack and pinion: one motor on the left rack, the right rack geared to it
        # (URDF <mimic> is ignored by PyBullet; gearRatio -1 with the joints' opposite axes).
        pb.setJointMotorControl2(self.hand, self.j_palm[1], pb.VELOCITY_CONTROL, force=0,
                                 physicsClientId=c)
        gear = pb.createConstraint(self.hand, self.j_palm[0], self.hand, self.j_palm[1],
                                   pb.JOINT_GEAR, (1, 0, 0), (0, 0, 0), (0, 0, 0),
                                   physicsClientId=c)
        pb.changeConstraint(gear, gearRatio=-1, maxForce=g.palm_force_limit_n, erp=0.8,
                            physicsClientId=c)
        self.command_palm_width(width)
        for f in Finger:
            self.command_finger_position(f, math.pi / 2, g.servo.no_load_speed_rad_s)
        if p.finger_contact_stiffness_n_m is not None:
            self.soften_finger_surfaces(p.finger_contact_stiffness_n_m,
                                        _or(p.finger_contact_damping_n_s_m, 0.0))
        self.steps = 0

    def _object_x_extent(self, angle_rad: float) -> tuple[float, float]:
        if self.obj.is_cylinder:
            r = self.obj.inscribed_diameter_m / 2
            return (-r, r)
        v = self.obj.polygon_xz()
        x = math.cos(angle_rad) * v[:, 0] + math.sin(angle_rad) * v[:, 1]
        return (float(x.min()), float(x.max()))

    # ------------------------------------------------------------------ Gripper interface
    @property
    def time_s(self) -> float:
        return self.steps * self.dt

    def state(self) -> GripperState:
        (p0, v0, _, _), (p1, v1, _, _), (q0, qd0, _, t0), (q1, qd1, _, t1) = pb.getJointStates(
            self.hand, self._joints, physicsClientId=self._cid)
        half_pi = math.pi / 2
        return GripperState(time_s=self.steps * self.dt,
                            theta_rad=np.array((half_pi - q0, half_pi - q1)),
                            theta_dot_rad_s=np.array((-qd0, -qd1)), torque_nm=np.array((-t0, -t1)),
                            palm_width_m=p0 + p1, palm_width_rate_m_s=v0 + v1)

    def command_finger_position(self, finger: Finger, theta_rad: float,
                                profile_velocity_rad_s: float) -> None:
        # XM430 position mode with Profile Velocity: PyBullet's maxVelocity caps the motor speed
        s = self.spec.servo
        pb.setJointMotorControl2(self.hand, self.j_finger[finger], pb.POSITION_CONTROL,
                                 targetPosition=math.pi / 2 - theta_rad,
                                 maxVelocity=min(profile_velocity_rad_s, s.no_load_speed_rad_s),
                                 force=s.stall_torque_nm, physicsClientId=self._cid)

    def command_finger_torque(self, finger: Finger, torque_nm: float) -> None:
        # XM430 current mode: a velocity motor that cannot exceed the commanded torque and
        # spins up to the no-load speed when unopposed (persists across steps, unlike
        # TORQUE_CONTROL, which PyBullet clears after every step).
        s = self.spec.servo
        tau = min(abs(torque_nm), s.stall_torque_nm)
        direction = -math.copysign(1.0, torque_nm)  # q = pi/2 - theta
        pb.setJointMotorControl2(self.hand, self.j_finger[finger], pb.VELOCITY_CONTROL,
                                 targetVelocity=direction * s.no_load_speed_rad_s, force=tau,
                                 physicsClientId=self._cid)

    def command_palm_width(self, width_m: float) -> None:
        g = self.spec
        half = min(max(width_m, g.palm_width_min_m), g.palm_width_max_m) / 2
        pb.setJointMotorControl2(self.hand, self.j_palm[0], pb.POSITION_CONTROL,
                                 targetPosition=half, maxVelocity=g.palm_speed_limit_m_s,
                                 force=g.palm_force_limit_n / 2, physicsClientId=self._cid)

    # ------------------------------------------------------------------ mirroring (twin mode)
    def track_finger(self, finger: Finger, theta_rad: float, theta_dot_rad_s: float) -> None:
        """Follow a measured finger angle: a position target with velocity feed-forward, held
        by up to the stall torque (twin mode's pulling finger; see twinmode.mirror)."""
        s = self.spec.servo
        pb.setJointMotorControl2(self.hand, self.j_finger[finger], pb.POSITION_CONTROL,
                                 targetPosition=math.pi / 2 - theta_rad,
                                 targetVelocity=-theta_dot_rad_s, force=s.stall_torque_nm,
                                 positionGain=0.3, velocityGain=1.0, physicsClientId=self._cid)

    def track_palm(self, width_m: float, rate_m_s: float) -> None:
        """Follow a measured palm width with velocity feed-forward (both racks, geared)."""
        g = self.spec
        half = min(max(width_m, g.palm_width_min_m), g.palm_width_max_m) / 2
        pb.setJointMotorControl2(self.hand, self.j_palm[0], pb.POSITION_CONTROL,
                                 targetPosition=half, targetVelocity=rate_m_s / 2,
                                 force=g.palm_force_limit_n / 2, positionGain=0.3,
                                 velocityGain=1.0, physicsClientId=self._cid)

    def shift_object(self, delta_m) -> None:
        """Move the object by ``delta_m`` (3,) in the base frame, keeping its orientation and
        velocity (twin mode's re-sync: a shift along the grasping fingers keeps the grasp)."""
        c = self._cid
        pos, orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=c)
        lin, ang = pb.getBaseVelocity(self.body, physicsClientId=c)
        pb.resetBasePositionAndOrientation(self.body, np.add(pos, delta_m).tolist(), orn,
                                           physicsClientId=c)
        pb.resetBaseVelocity(self.body, lin, ang, physicsClientId=c)

    def move_object(self, delta_m, angle_rad: float = 0.0) -> None:
        """Move the object's link frame by ``delta_m`` (3,) in the base frame and turn it by
        ``angle_rad`` about the base's +y (the prism axis) through its own origin, keeping its
        velocity (twin mode's observer pulls the twin's object towards the real one's pose)."""
        c = self._cid
        pos, orn = self.object_pose_raw()
        turn = pb.getQuaternionFromEuler((0.0, angle_rad, 0.0))
        _, orn = pb.multiplyTransforms((0, 0, 0), turn, (0, 0, 0), orn)
        lin, ang = pb.getBaseVelocity(self.body, physicsClientId=c)
        self._set_object_pose(np.add(pos, delta_m).tolist(), orn, lin, ang)

    def place_object(self, pos_m, quat_xyzw) -> None:
        """Put the object's link frame at ``pos_m`` (3,) with orientation ``quat_xyzw`` (4,) in
        the base frame, at rest (twin mode's re-grasp: the twin's object put back where the
        hand still holds the real one)."""
        self._set_object_pose(list(map(float, pos_m)), list(map(float, quat_xyzw)),
                              (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))

    def _set_object_pose(self, pos, orn, lin, ang) -> None:
        """The object's link frame at (pos, orn) in the base frame (PyBullet places its inertial
        frame), moving at (lin, ang)."""
        c = self._cid
        base_pos, base_orn = pb.multiplyTransforms(pos, orn, *self._inertial)
        pb.resetBasePositionAndOrientation(self.body, base_pos, base_orn, physicsClientId=c)
        pb.resetBaseVelocity(self.body, lin, ang, physicsClientId=c)

    def reset_finger(self, finger: Finger, theta_rad: float, theta_dot_rad_s: float = 0.0
                     ) -> None:
        """Set a finger's joint to ``theta_rad`` (rad) moving at ``theta_dot_rad_s`` at once,
        its motor command unchanged (twin mode's re-grasp: the twin's fingers back on the
        measured angles)."""
        pb.resetJointState(self.hand, self.j_finger[finger], math.pi / 2 - float(theta_rad),
                           -float(theta_dot_rad_s), physicsClientId=self._cid)

    def soften_finger_surfaces(self, stiffness_n_m: float, damping_n_s_m: float) -> None:
        """Give the strip and the pad a contact compliance (PyBullet per-link contact stiffness
        and damping), e.g. the rubber's E A / t; rigid by default."""
        for link in (self.l_strip, self.l_pad):
            pb.changeDynamics(self.hand, link, contactStiffness=stiffness_n_m,
                              contactDamping=damping_n_s_m, physicsClientId=self._cid)

    def step(self) -> None:
        """One physics step."""
        pb.stepSimulation(physicsClientId=self._cid)
        self.steps += 1

    def advance(self, until_s: float) -> None:
        n = int(round(until_s * self.params.physics_hz)) - self.steps
        for _ in range(n):
            pb.stepSimulation(physicsClientId=self._cid)
        self.steps += max(n, 0)

    # ------------------------------------------------------------------ an operator's hand
    def hold_object(self) -> None:
        """Hold the object where it is (a fixed constraint to the world), as the operator holds
        it between the open fingers before the grasp closes (Table I step 1); an emulated robot
        waits for its host this way instead of letting the object fall."""
        if getattr(self, "_hold", None) is not None:
            return
        c = self._cid
        pos, orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=c)
        self._hold = pb.createConstraint(self.body, -1, -1, -1, pb.JOINT_FIXED, (0, 0, 0),
                                         (0, 0, 0), pos, childFrameOrientation=orn,
                                         physicsClientId=c)

    def release_object(self) -> None:
        """Let go of a held object (the grasp has closed on it)."""
        if getattr(self, "_hold", None) is not None:
            pb.removeConstraint(self._hold, physicsClientId=self._cid)
            self._hold = None

    @property
    def object_held(self) -> bool:
        return getattr(self, "_hold", None) is not None

    # ------------------------------------------------------------------ observations
    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Pose of the object's link (mesh) frame in the base frame: position (m) and
        orientation quaternion (x, y, z, w). Not PyBullet's inertial frame."""
        pos, orn = self.object_pose_raw()
        return np.asarray(pos), np.asarray(orn)

    def object_pose_raw(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """:meth:`object_pose` as tuples (cheap enough for every tick)."""
        pos, orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=self._cid)
        return pb.multiplyTransforms(pos, orn, *self._inertial_inv)

    def object_velocity_raw(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Linear velocity of the link frame's origin and angular velocity, base frame."""
        lin, ang = pb.getBaseVelocity(self.body, physicsClientId=self._cid)
        if not self._com_offset.any():
            return lin, ang
        com_pos, com_orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=self._cid)
        link_pos, _ = pb.multiplyTransforms(com_pos, com_orn, *self._inertial_inv)
        r = np.subtract(link_pos, com_pos)  # v(link origin) = v(com) + w x r
        return tuple(np.add(lin, np.cross(ang, r)).tolist()), ang

    def surface_contacts(self, finger: Finger) -> ContactSet:
        """Contacts between the object and a finger's surface (taxel strip or rubber pad), in
        that surface's frame: along (base to tip, from the array midpoint), across (+y)."""
        c = self._cid
        link = self.l_strip if finger == Finger.SENSING else self.l_pad
        pts = pb.getContactPoints(bodyA=self.hand, bodyB=self.body, linkIndexA=link,
                                  physicsClientId=c)
        if not pts:
            return ContactSet(np.zeros(0), np.zeros(0), np.zeros(0))
        ls = pb.getLinkState(self.hand, link, computeForwardKinematics=True, physicsClientId=c)
        origin = np.asarray(ls[4])
        rot = np.asarray(pb.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
        arr = np.array([(*pt[5], pt[8], pt[9]) for pt in pts])
        keep = arr[:, 4] > 0
        local = (arr[keep, :3] - origin) @ rot  # world -> link frame
        return ContactSet(along_m=local[:, 2], across_m=local[:, 1], normal_n=arr[keep, 4],
                          min_distance_m=float(min(arr[:, 3].min(), 0.0)),
                          world_m=arr[keep, :3])

    def raw_contacts(self) -> list[tuple[int, float, float, float, float, float]]:
        """All hand-object contacts in one query, cheap enough for every tick:
        ``(finger, x, y, z, signed_distance, normal_force)`` in the base frame, where finger is
        0 for the taxel strip, 1 for the rubber pad, -1 for any other part of the hand."""
        pts = pb.getContactPoints(bodyA=self.hand, bodyB=self.body, physicsClientId=self._cid)
        strip, pad = self.l_strip, self.l_pad
        return [(0 if p[3] == strip else 1 if p[3] == pad else -1, *p[5], p[8], p[9])
                for p in pts]

    def finger_surface_pose(self, finger: Finger) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation matrix of a finger surface frame."""
        link = self.l_strip if finger == Finger.SENSING else self.l_pad
        ls = pb.getLinkState(self.hand, link, computeForwardKinematics=True,
                             physicsClientId=self._cid)
        return np.asarray(ls[4]), np.asarray(pb.getMatrixFromQuaternion(ls[5])).reshape(3, 3)

    # ------------------------------------------------------------------ lifetime
    @property
    def client(self) -> int:
        return self._cid

    def close(self) -> None:
        """Release the physics client: kept for the next world of this process. Connecting
        costs ~16 ms here, four times loading both URDFs (benchmarks/world_choices.py); every
        parameter is set again on build, and resetSimulation clears the rest."""
        if self._cid is not None and self._cid >= 0:
            if len(_IDLE_CLIENTS) < 4 and pb.isConnected(physicsClientId=self._cid):
                _IDLE_CLIENTS.append(self._cid)
            else:
                try:
                    pb.disconnect(physicsClientId=self._cid)
                except pb.error:
                    pass
            self._cid = -1

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: DIRECT clients of closed worlds, reused by the next world of this process.
_IDLE_CLIENTS: list[int] = []


def _acquire_client() -> int:
    while _IDLE_CLIENTS:
        cid = _IDLE_CLIENTS.pop()
        if pb.isConnected(physicsClientId=cid):
            return cid
    return pb.connect(pb.DIRECT)


def _or(x: float | None, default: float) -> float:
    return default if x is None else x
