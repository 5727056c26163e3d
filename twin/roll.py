"""One simulated roll: set up the world, run a procedure, record at 45 Hz, summarise.

The recorder keeps per-tick Python small (one batch of PyBullet queries at 45 Hz; the physics
steps in between run bare), so a 33 s roll costs little more than its stepping.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from twin.controllers import FixedPalm, PalmController, make_palm_controller
from twin.geometry import surface_frames
from twin.gripper import Finger, Gripper, GripperState
from twin.procedure import INITIAL_RANGE_M, TABLE_I, Procedure, draw_initial_pose, run_procedure
from twin.seeds import roll_streams
from twin.world import MAX_CONTACTS, PhysicsParams, SimWorld
from urdf.spec import DEFAULT_GRIPPER, GripperSpec, PrismSpec, resolve_object


@dataclass(frozen=True)
class RollConfig:
    """Everything that defines one roll; a roll is reproducible from this alone."""

    object_name: str = "cylinder"
    x0_m: float = 0.0  # initial object centre along the strip from the array midpoint
    angle0_rad: float = 0.0  # initial rotation about the prism axis
    palm: str = "dynamic"  # dynamic (eq. 5), fixed, proportional
    fixed_width_m: float = 0.0685  # for palm="fixed" (paper Fig. 2)
    seed: int = 0
    index: int = 0  # roll index within the seed (a dataset's roll number): see roll_streams
    physics: PhysicsParams = field(default_factory=PhysicsParams)
    push_torque_nm: float | None = None  # None: the procedure's (Table I default)
    custom_object: PrismSpec | None = None  # a user-supplied prism instead of object_name

    @property
    def prism(self) -> PrismSpec:
        return self.custom_object or resolve_object(self.object_name)

    def validate(self, gripper: GripperSpec = DEFAULT_GRIPPER) -> None:
        obj = self.prism
        make_palm_controller(self.palm)
        if self.seed < 0 or self.index < 0:
            raise ValueError(f"seed and index must be >= 0, got {self.seed}, {self.index}")
        # the object must start wholly on the taxel strip
        mid = gripper.taxels.midpoint_along_finger_m
        lo = gripper.strip_start_m - mid + obj.circumradius_m
        hi = gripper.strip_end_m - mid - obj.circumradius_m
        if not lo <= self.x0_m <= hi:
            raise ValueError(f"initial position {self.x0_m * 1e3:.1f} mm is outside the fingers' "
                             f"reach ({lo * 1e3:.1f} to {hi * 1e3:.1f} mm from the array midpoint)")
        if not math.isfinite(self.angle0_rad):
            raise ValueError("initial angle must be finite")


@dataclass
class Roll:
    """The record of one roll, sampled at ``rate_hz``. Arrays have T rows (samples).

    Contacts are padded to ``MAX_CONTACTS`` points per finger with zero force:
    ``strip_contacts[..., 0:3]`` = along (m), across (m), normal force (N) in the strip frame.
    """

    config: RollConfig
    rate_hz: float
    t_s: np.ndarray  # (T,)
    phase: np.ndarray  # (T,) int8, index into the procedure's phases
    theta_rad: np.ndarray  # (T, 2) finger angles to the palm
    theta_dot_rad_s: np.ndarray  # (T, 2)
    torque_nm: np.ndarray  # (T, 2)
    palm_width_m: np.ndarray  # (T,)
    palm_width_rate_m_s: np.ndarray  # (T,)
    object_pos_m: np.ndarray  # (T, 3)
    object_quat_xyzw: np.ndarray  # (T, 4)
    object_linvel_m_s: np.ndarray  # (T, 3)
    object_angvel_rad_s: np.ndarray  # (T, 3)
    strip_contacts: np.ndarray  # (T, MAX_CONTACTS, 3)
    pad_contacts: np.ndarray  # (T, MAX_CONTACTS, 3)
    contact_centroid_world_m: np.ndarray  # (T, 2, 3) force-weighted, per finger (NaN if none)
    min_distance_m: np.ndarray  # (T,) most negative signed distance (penetration)
    object_mass_kg: float = 0.0
    phase_names: tuple[str, ...] = ()

    @property
    def samples(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if self.samples else 0.0

    def object_angle_rad(self) -> np.ndarray:
        """Unwrapped rotation of the object about the prism axis (+y), rad."""
        x, y, z, w = self.object_quat_xyzw.T
        r00 = 1 - 2 * (y * y + z * z)
        r02 = 2 * (x * z + y * w)
        return np.unwrap(np.arctan2(r02, r00))

    def slip_m(self) -> np.ndarray:
        """Accumulated tangential slip (T, 2) at each finger's contact, m: the integral of the
        relative velocity of object and finger material points at the contact centroid, along
        the finger; restarted whenever contact is lost. Rolling without slip keeps it ~0."""
        from scipy.integrate import cumulative_trapezoid

        g = DEFAULT_GRIPPER
        out = np.zeros((self.samples, 2))
        for f in Finger:
            p = self.contact_centroid_world_m[:, f]
            ok = np.isfinite(p[:, 0])
            sign = -1.0 if f == Finger.SENSING else 1.0
            joint = np.zeros_like(p)
            joint[:, 0] = sign * self.palm_width_m / 2
            joint[:, 2] = g.palm_height_m
            v_carriage = np.zeros_like(p)
            v_carriage[:, 0] = sign * self.palm_width_rate_m_s / 2
            q_dot = -self.theta_dot_rad_s[:, f]
            w_f = np.zeros_like(p)
            w_f[:, 1] = q_dot
            v_f = v_carriage + np.cross(w_f, p - joint)
            v_o = self.object_linvel_m_s + np.cross(self.object_angvel_rad_s, p - self.object_pos_m)
            q = math.pi / 2 - self.theta_rad[:, f]
            along = np.stack([np.sin(q), np.zeros_like(q), np.cos(q)], axis=1)
            rate = np.where(ok, np.einsum("ij,ij->i", v_o - v_f, along), 0.0)
            # integrate each contiguous run of contact separately
            run_id = np.cumsum(np.r_[1, np.diff(ok.astype(int)) != 0])
            for r in np.unique(run_id[ok]):
                idx = np.flatnonzero((run_id == r) & ok)
                if idx.size > 1:
                    out[idx, f] = cumulative_trapezoid(rate[idx], self.t_s[idx], initial=0.0)
        return out

    def touched_arc_m(self, finger: Finger = Finger.SENSING) -> float:
        """Length of the object's perimeter that touched a finger, m: the spread of the contact
        point's angle in the object's own frame over the roll, times the object's radius
        (exact for the cylinder; for a prism, the circumradius arc)."""
        p = self.contact_centroid_world_m[:, finger]
        ok = np.isfinite(p[:, 0])
        if ok.sum() < 2:
            return 0.0
        rel = p[ok] - self.object_pos_m[ok]
        world_angle = np.arctan2(rel[:, 0], rel[:, 2])  # angle about +y (z -> x)
        material = np.unwrap(world_angle - self.object_angle_rad()[ok])
        obj = self.config.prism
        return float((material.max() - material.min()) * obj.circumradius_m)

    def summary(self) -> dict:
        """The figures `etroll roll --json` prints."""
        ang = self.object_angle_rad()
        s = self.strip_contacts
        force = s[..., 2].sum(axis=1)
        touching = force > 0
        moment = (s[..., 0] * s[..., 2]).sum(axis=1)
        along = np.where(touching, moment / np.where(touching, force, 1), np.nan)
        span = float(np.nanmax(along) - np.nanmin(along)) if touching.any() else 0.0
        grip = np.minimum(s[..., 2].sum(axis=1), self.pad_contacts[..., 2].sum(axis=1))
        settled = self.t_s >= 0.5
        return {
            "object": self.config.object_name,
            "palm": self.config.palm,
            "seed": self.config.seed,
            "index": self.config.index,
            "x0_mm": self.config.x0_m * 1e3,
            "angle0_deg": math.degrees(self.config.angle0_rad),
            "duration_s": round(self.duration_s, 3),
            "samples": self.samples,
            "rotation_deg": round(math.degrees(float(ang.max() - ang.min())), 2),
            "max_slip_mm": round(float(np.abs(self.slip_m()).max()) * 1e3, 3),
            "contact_span_mm": round(span * 1e3, 2),
            "contact_arc_mm": round(self.touched_arc_m() * 1e3, 2),
            "max_penetration_mm": round(float(-self.min_distance_m.min()) * 1e3, 3),
            "min_grip_force_n": round(float(grip[settled].min()), 3) if settled.any() else 0.0,
            "palm_width_mm": [round(float(self.palm_width_m.min()) * 1e3, 2),
                              round(float(self.palm_width_m.max()) * 1e3, 2)],
            "object_mass_g": round(self.object_mass_kg * 1e3, 2),
        }

    def config_dict(self) -> dict:
        return asdict(self.config)


def initial_pose(object_name: str | PrismSpec, seed: int, index: int = 0,
                 range_m: float = INITIAL_RANGE_M, random_angle: bool = True
                 ) -> tuple[float, float]:
    """The initial pose of roll ``index`` of ``seed``: the first draws of its pose stream."""
    rng = np.random.default_rng(roll_streams(seed, index)[0])
    return draw_initial_pose(resolve_object(object_name), rng, range_m, random_angle)


class _Recorder:
    """Collects raw tuples at each tick (a handful of PyBullet queries, no numpy); the arrays
    and the strip-frame contacts are built once, vectorised, when the roll ends."""

    def __init__(self, world: SimWorld) -> None:
        self.world = world
        self.rows: list[tuple] = []
        self.contacts: list[list[tuple]] = []

    def __call__(self, k: int, state: GripperState, phase: int) -> None:
        w = self.world
        pos, quat = w.object_pose_raw()
        lin, ang = w.object_velocity_raw()
        self.rows.append((state.time_s, phase, *state.theta_rad.tolist(),
                          *state.theta_dot_rad_s.tolist(), *state.torque_nm.tolist(),
                          state.palm_width_m, state.palm_width_rate_m_s, *pos, *quat, *lin, *ang))
        self.contacts.append(w.raw_contacts())

    def arrays(self, spec: GripperSpec) -> dict[str, np.ndarray]:
        a = np.asarray(self.rows, dtype=float).reshape(-1, 23)
        n = a.shape[0]
        out = {"t": a[:, 0], "phase": a[:, 1].astype(np.int8), "theta": a[:, 2:4],
               "theta_dot": a[:, 4:6], "torque": a[:, 6:8], "width": a[:, 8],
               "width_rate": a[:, 9], "pos": a[:, 10:13], "quat": a[:, 13:17],
               "lin": a[:, 17:20], "ang": a[:, 20:23]}
        contacts = np.zeros((2, n, MAX_CONTACTS, 3))
        centroid = np.full((n, 2, 3), np.nan)
        min_dist = np.zeros(n)
        # flatten (tick, finger, x, y, z, distance, force) and transform per finger at once
        flat = [(k, *c) for k, cs in enumerate(self.contacts) for c in cs]
        if flat:
            f = np.asarray(flat, dtype=float)
            tick, fing, xyz, dist, force = f[:, 0].astype(int), f[:, 1], f[:, 2:5], f[:, 5], f[:, 6]
            np.minimum.at(min_dist, tick, np.minimum(dist, 0.0))
            for finger in Finger:
                sel = (fing == finger) & (force > 0)
                if not sel.any():
                    continue
                tk = tick[sel]
                origin, rot = surface_frames(out["theta"][:, finger], out["width"], finger, spec)
                local = np.einsum("ij,ijk->ik", xyz[sel] - origin[tk], rot[tk])
                # slot of each point within its tick
                slot = np.zeros(tk.size, dtype=int)
                starts = np.r_[0, np.flatnonzero(np.diff(tk)) + 1]
                slot = np.arange(tk.size) - np.repeat(starts, np.diff(np.r_[starts, tk.size]))
                ok = slot < MAX_CONTACTS
                contacts[finger, tk[ok], slot[ok], 0] = local[ok, 2]
                contacts[finger, tk[ok], slot[ok], 1] = local[ok, 1]
                contacts[finger, tk[ok], slot[ok], 2] = force[sel][ok]
                total = np.bincount(tk, weights=force[sel], minlength=n)
                has = total > 0
                for axis in range(3):
                    m = np.bincount(tk, weights=force[sel] * xyz[sel][:, axis], minlength=n)
                    centroid[has, finger, axis] = m[has] / total[has]
        out.update(strip=contacts[Finger.SENSING], pad=contacts[Finger.RUBBER],
                   centroid=centroid, min_dist=min_dist)
        return out


#: A frame hook: ``hook(world, k, state, phase_index)`` after the k-th 45 Hz sample is
#: recorded. It may look at the world (render it, read contacts) but must not change it.
FrameHook = Callable[[SimWorld, int, GripperState, int], None]


def run_roll(config: RollConfig, procedure: Procedure = TABLE_I,
             palm: PalmController | None = None, on_tick: FrameHook | None = None,
             on_finish: Callable[[SimWorld], None] | None = None,
             drive: Callable[[SimWorld], Gripper] | None = None) -> Roll:
    """Simulate one roll of ``config`` through ``procedure`` and return its record: the one
    function that builds and runs a roll, for ``etroll roll``, ``snapshot`` and ``augment``.
    ``drive(world)``: the :class:`twin.gripper.Gripper` the procedure commands, wrapping the
    world (an emulated plant's servos with backlash and compliance: real.plant); default the
    world itself."""
    config.validate()
    if palm is None:
        palm = make_palm_controller(config.palm, config.fixed_width_m)
    width = palm.width_m if isinstance(palm, FixedPalm) else None
    if config.push_torque_nm is not None:
        procedure = replace(procedure, push_torque_nm=config.push_torque_nm)
    with SimWorld(config.prism, x0_m=config.x0_m, angle0_rad=config.angle0_rad,
                  palm_width_m=width, params=config.physics) as world:
        rec = _Recorder(world)
        if on_tick is None:
            hook = rec
        else:
            def hook(k: int, state: GripperState, phase: int) -> None:
                rec(k, state, phase)
                on_tick(world, k, state, phase)
        run_procedure(world if drive is None else drive(world), procedure, palm,
                      on_sample=hook)
        if on_finish is not None:
            on_finish(world)
        mass = world.object_mass_kg
        spec = world.spec
    a = rec.arrays(spec)
    return Roll(
        config=config, rate_hz=procedure.rate_hz, t_s=a["t"], phase=a["phase"],
        theta_rad=a["theta"], theta_dot_rad_s=a["theta_dot"], torque_nm=a["torque"],
        palm_width_m=a["width"], palm_width_rate_m_s=a["width_rate"], object_pos_m=a["pos"],
        object_quat_xyzw=a["quat"], object_linvel_m_s=a["lin"], object_angvel_rad_s=a["ang"],
        strip_contacts=a["strip"], pad_contacts=a["pad"], contact_centroid_world_m=a["centroid"],
        min_distance_m=a["min_dist"], object_mass_kg=mass,
        phase_names=tuple(p.name for p in procedure.phases),
    )
