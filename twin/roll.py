"""One simulated roll: set up the world, run a procedure, record at 45 Hz, summarise.

The recorder keeps per-tick Python small (one batch of PyBullet queries at 45 Hz; the physics
steps in between run bare), so a 33 s roll costs little more than its stepping.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.integrate import cumulative_trapezoid

from twin.controllers import FixedPalm, PalmController, make_palm_controller
from twin.gripper import Finger, GripperState
from twin.procedure import TABLE_I, Procedure, run_procedure
from twin.world import MAX_CONTACTS, PhysicsParams, SimWorld, resolve_object
from urdf.spec import DEFAULT_GRIPPER, GripperSpec


@dataclass(frozen=True)
class RollConfig:
    """Everything that defines one roll; a roll is reproducible from this alone."""

    object_name: str = "cylinder"
    x0_m: float = 0.0  # initial object centre along the strip from the array midpoint
    angle0_rad: float = 0.0  # initial rotation about the prism axis
    palm: str = "dynamic"  # dynamic (eq. 5), fixed, proportional
    fixed_width_m: float = 0.0685  # for palm="fixed" (paper Fig. 2)
    seed: int = 0
    physics: PhysicsParams = field(default_factory=PhysicsParams)

    def validate(self, gripper: GripperSpec = DEFAULT_GRIPPER) -> None:
        obj = resolve_object(self.object_name)
        make_palm_controller(self.palm)
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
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

    def summary(self) -> dict:
        """The figures `etroll roll --json` prints."""
        ang = self.object_angle_rad()
        s = self.strip_contacts
        force = s[..., 2].sum(axis=1)
        touching = force > 0
        along = np.where(touching, (s[..., 0] * s[..., 2]).sum(axis=1) / np.where(touching, force, 1),
                         np.nan)
        span = float(np.nanmax(along) - np.nanmin(along)) if touching.any() else 0.0
        grip = np.minimum(s[..., 2].sum(axis=1), self.pad_contacts[..., 2].sum(axis=1))
        settled = self.t_s >= 0.5
        return {
            "object": self.config.object_name,
            "palm": self.config.palm,
            "seed": self.config.seed,
            "x0_mm": self.config.x0_m * 1e3,
            "angle0_deg": math.degrees(self.config.angle0_rad),
            "duration_s": round(self.duration_s, 3),
            "samples": self.samples,
            "rotation_deg": round(math.degrees(float(ang.max() - ang.min())), 2),
            "max_slip_mm": round(float(np.abs(self.slip_m()).max()) * 1e3, 3),
            "contact_span_mm": round(span * 1e3, 2),
            "max_penetration_mm": round(float(-self.min_distance_m.min()) * 1e3, 3),
            "min_grip_force_n": round(float(grip[settled].min()), 3) if settled.any() else 0.0,
            "palm_width_mm": [round(float(self.palm_width_m.min()) * 1e3, 2),
                              round(float(self.palm_width_m.max()) * 1e3, 2)],
            "object_mass_g": round(self.object_mass_kg * 1e3, 2),
        }

    def config_dict(self) -> dict:
        return asdict(self.config)


class _Recorder:
    """Preallocated buffers filled at each tick from the world."""

    def __init__(self, world: SimWorld, capacity: int) -> None:
        self.world = world
        n = capacity
        self.t = np.zeros(n)
        self.phase = np.zeros(n, np.int8)
        self.theta = np.zeros((n, 2))
        self.theta_dot = np.zeros((n, 2))
        self.torque = np.zeros((n, 2))
        self.width = np.zeros(n)
        self.width_rate = np.zeros(n)
        self.pos = np.zeros((n, 3))
        self.quat = np.zeros((n, 4))
        self.lin = np.zeros((n, 3))
        self.ang = np.zeros((n, 3))
        self.contacts = np.zeros((2, n, MAX_CONTACTS, 3))
        self.centroid = np.full((n, 2, 3), np.nan)
        self.min_dist = np.zeros(n)
        self.n = 0

    def __call__(self, k: int, state: GripperState, phase: int) -> None:
        if k >= self.t.shape[0]:
            self._grow()
        w = self.world
        self.t[k] = state.time_s
        self.phase[k] = phase
        self.theta[k] = state.theta_rad
        self.theta_dot[k] = state.theta_dot_rad_s
        self.torque[k] = state.torque_nm
        self.width[k] = state.palm_width_m
        self.width_rate[k] = state.palm_width_rate_m_s
        self.pos[k], self.quat[k] = w.object_pose()
        self.lin[k], self.ang[k] = w.object_velocity()
        dmin = 0.0
        for f in Finger:
            cs = w.surface_contacts(f)
            m = min(cs.normal_n.size, MAX_CONTACTS)
            if m:
                self.contacts[f, k, :m, 0] = cs.along_m[:m]
                self.contacts[f, k, :m, 1] = cs.across_m[:m]
                self.contacts[f, k, :m, 2] = cs.normal_n[:m]
                self.centroid[k, f] = cs.normal_n @ cs.world_m / cs.total_n
            dmin = min(dmin, cs.min_distance_m)
        self.min_dist[k] = dmin
        self.n = k + 1

    def _grow(self) -> None:
        for name in ("t", "phase", "theta", "theta_dot", "torque", "width", "width_rate", "pos",
                     "quat", "lin", "ang", "centroid", "min_dist"):
            a = getattr(self, name)
            setattr(self, name, np.concatenate([a, np.zeros_like(a)]))
        self.contacts = np.concatenate([self.contacts, np.zeros_like(self.contacts)], axis=1)
        self.centroid[self.n:] = np.nan


def run_roll(config: RollConfig, procedure: Procedure = TABLE_I,
             palm: PalmController | None = None) -> Roll:
    """Simulate one roll of ``config`` through ``procedure`` and return its record."""
    config.validate()
    if palm is None:
        palm = make_palm_controller(config.palm, config.fixed_width_m)
    width = palm.width_m if isinstance(palm, FixedPalm) else None
    capacity = int(procedure.nominal_duration_s() * procedure.rate_hz * 1.2) + 64
    with SimWorld(config.object_name, x0_m=config.x0_m, angle0_rad=config.angle0_rad,
                  palm_width_m=width, params=config.physics) as world:
        rec = _Recorder(world, capacity)
        n = run_procedure(world, procedure, palm, on_sample=rec)
        mass = world.object_mass_kg
    sl = slice(0, n)
    return Roll(
        config=config, rate_hz=procedure.rate_hz, t_s=rec.t[sl].copy(), phase=rec.phase[sl].copy(),
        theta_rad=rec.theta[sl].copy(), theta_dot_rad_s=rec.theta_dot[sl].copy(),
        torque_nm=rec.torque[sl].copy(), palm_width_m=rec.width[sl].copy(),
        palm_width_rate_m_s=rec.width_rate[sl].copy(), object_pos_m=rec.pos[sl].copy(),
        object_quat_xyzw=rec.quat[sl].copy(), object_linvel_m_s=rec.lin[sl].copy(),
        object_angvel_rad_s=rec.ang[sl].copy(),
        strip_contacts=rec.contacts[Finger.SENSING, sl].copy(),
        pad_contacts=rec.contacts[Finger.RUBBER, sl].copy(),
        contact_centroid_world_m=rec.centroid[sl].copy(), min_distance_m=rec.min_dist[sl].copy(),
        object_mass_kg=mass, phase_names=tuple(p.name for p in procedure.phases),
    )
