"""Twin mode's observer: where the real object is, from what the hardware measures, and how far
to pull the twin's object towards it each tick.

The mirror (:mod:`twin.mirror`) drives the twin's joints to the measured ones, but its object
moves by the twin's own physics, so every difference from the real robot (friction, placement, a
face landing a little early) accumulates. The observer closes that loop. Its state is the twin
object's error in the hand's plane, in two coordinates: ``along`` (m), the position along the
sensing strip, which the joints cannot see (parallel fingers hold an object anywhere along them);
and ``angle`` (rad), the rotation about the prism axis, which decides whether a face or an edge
meets each finger. Its estimate is a grid (point-mass) Bayes filter:

- predict: the twin's simulated step is the process model; the error's variance grows by the
  process noise (:class:`ObserverParams`);
- measure, on a grid of candidate corrections around the twin's pose (+-3 sd of the prior):
  1. the gap: the distance between the finger surfaces that the measured joints give, against
     the twin's own plus the change of the object's width that the candidate angle makes (a
     hexagon across its corners is 4.6 mm wider than across its faces); the pushing finger
     closes on the object, so the gap is a measurement of the object's width across the fingers;
  2. the taxels: the pattern the sensor model predicts for the candidate pose (stages 0-1, with
     the twin's strip force) against the real calibrated readings, re-zeroed on the session's
     own rest samples, with a free amplitude (the force's size is the physics', not the pose's);
- update: the posterior over the grid gives the correction's mean and variance; the mirror moves
  its object by the mean, at most ``max_step_*`` a tick (the solver must not see a jump).

Engine-free: it gets states, poses and readings, and returns a :class:`Correction`; the mirror
applies it to its world. Causal: tick k's correction acts from tick k+1 on, so tick k's
prediction never saw tick k's readings.

What it cannot separate: a uniform hole offset of the strip and the object's position along it
shift the taxel pattern alike, so the observer places the object where the twin's own hole
offset says (docs/twin.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from twin.geometry import surface_frames
from twin.gripper import Finger, GripperState
from twin.taxels import across_extent, line_loads
from urdf.spec import DEFAULT_GRIPPER, PrismSpec, resolve_object


@dataclass(frozen=True)
class ObserverParams:
    """The observer's noise model, SI units. Each figure is an assumption unless it says
    otherwise; the benchmark (benchmarks/twin_accuracy.py) measures what they give."""

    #: The object's placement along the strip before any contact: the paper places it within
    #: a 20 mm range centred on the array midpoint (III-C), a uniform sd of 20 / sqrt(12) mm.
    prior_along_sd_m: float = 0.020 / math.sqrt(12.0)
    #: How fast the twin's physics drifts from the real object's: 2 mm and 3 deg over a second
    #: (the default twin, uncorrected, drifts ~10 mm over a Table I session).
    process_along_m_per_sqrt_s: float = 2.0e-3
    process_angle_rad_per_sqrt_s: float = math.radians(3.0)
    #: The measured gap's error: an XM430 encoder step (2 pi / 4096 rad) at the 85 mm contact
    #: is 0.13 mm, on each finger, plus the rubber's compliance.
    gap_sd_m: float = 0.25e-3
    #: The sensor model's error on a calibrated taxel reading, N: an absolute floor plus a
    #: fraction of the strongest reading (the real strip's gains differ by ~10 %, its kernel
    #: by more: barometer-under-rubber data show 40 % gain spread between neighbours).
    taxel_sd_n: float = 0.02
    taxel_sd_rel: float = 0.15
    #: How far the real strip force may differ from the twin's, relative sd (the pushing
    #: finger's torque is the measured one; the lever and friction differ; assumption).
    amplitude_sd: float = 0.3
    #: The rubber finger's measured torque against the twin's, scaled by the lever of the
    #: candidate's contact on the pad (torque = normal force x lever): one current step of the
    #: XM430 is 2.69 mA = 4.8 mN m; friction at the contact and the finger's own dynamics add
    #: more, so a floor plus a fraction (assumption).
    torque_sd_nm: float = 0.01
    torque_sd_rel: float = 0.1
    #: Taxels that say nothing: the strongest real reading below this is no contact, N
    #: (10x the chip noise at the unit's ~7000 Pa/N: 5 Pa / 7000 Pa/N ~ 0.7 mN).
    contact_n: float = 0.05
    #: Largest correction applied in one tick: 0.5 mm and 1.5 deg (at 45 Hz, 23 mm/s and
    #: 68 deg/s, faster than any Table I motion: 5.65 deg/s fingers).
    max_step_along_m: float = 0.5e-3
    max_step_angle_rad: float = math.radians(1.5)
    #: Largest change of the object's width across the fingers that one tick's turn may make,
    #: m: a squeezed prism turned wider presses into both fingers by as much, and the solver
    #: throws out an object pressed in by a millimetre (seen: a square turned 1.5 deg a tick
    #: left the hand); 0.1 mm is of the order of the solver's own penetrations (0.03-0.6 mm,
    #: measured on rolls).
    max_width_step_m: float = 0.1e-3
    #: Candidates per axis of the grid, at the least.
    grid_along: int = 11
    grid_angle: int = 7
    #: The coarsest step of the grid along the strip, m: a wide search gets more candidates
    #: (a taxel's kernel is ~6 mm wide: a coarser grid may step over the right place).
    max_grid_step_along_m: float = 1.0e-3
    #: Lost: the best candidate's taxel misfit (chi^2 per used channel) above this on
    #: ``lost_ticks`` ticks running means the real object is outside the grid (measured on
    #: emulated sessions: <= 0.5 while tracking, 1.3-2.9 when 3-30 mm off); the observer then
    #: widens its grid to the prior's again.
    lost_fit: float = 1.0
    lost_ticks: int = 3
    #: The grid never gets finer than this: 0.05 mm and 0.25 deg.
    min_step_along_m: float = 0.05e-3
    min_step_angle_rad: float = math.radians(0.25)
    #: The grid always spans at least this much either side, m: a posterior narrowed by
    #: ticks whose model errors agree (the same gains, the same kernel) must still see a
    #: better fit a few mm away.
    min_half_range_along_m: float = 2.0e-3
    #: Successive ticks' misfits are not independent (the sensor model's errors repeat from
    #: one tick to the next), so each tick's likelihood counts as 1 / tempering of a tick.
    tempering: float = 4.0

    def __post_init__(self) -> None:
        for name in ("prior_along_sd_m", "process_along_m_per_sqrt_s",
                     "process_angle_rad_per_sqrt_s", "gap_sd_m", "taxel_sd_n",
                     "amplitude_sd", "max_step_along_m", "max_step_angle_rad",
                     "max_grid_step_along_m",
                     "max_width_step_m",
                     "min_step_along_m", "min_half_range_along_m", "tempering",
                     "min_step_angle_rad"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"observer {name} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.taxel_sd_rel) and self.taxel_sd_rel >= 0):
            raise ValueError(f"observer taxel_sd_rel must be >= 0, got {self.taxel_sd_rel!r}")
        if not (math.isfinite(self.contact_n) and self.contact_n > 0):
            raise ValueError(f"observer contact_n must be > 0, got {self.contact_n!r}")
        for name in ("grid_along", "grid_angle"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 3 and v % 2 == 1):
                raise ValueError(f"observer {name} must be an odd whole number >= 3, got {v!r}")


#: The observer's columns in a session's ``/observer/correction`` (and :meth:`Correction.as_row`).
OBSERVER_FIELDS = ("along_m", "angle_rad", "sd_along_m", "sd_angle_rad", "used", "fresh")


@dataclass(frozen=True)
class Correction:
    """One tick of the observer: the correction to apply (m along the strip, rad about the
    prism axis), the posterior's sd of the twin object's remaining error, what was measured."""

    along_m: float = 0.0
    angle_rad: float = 0.0
    sd_along_m: float = math.nan
    sd_angle_rad: float = math.nan
    #: which measurements this tick used: bit 0 the gap, bit 1 the taxels, bit 2 the torque
    used: int = 0
    #: 1: the tick brought a taxel sample the observer had not seen (a loop faster than the
    #: taxels' 45 Hz repeats the newest one, and the observer then waits); a replay follows it
    fresh: int = 1

    def as_row(self) -> tuple[float, float, float, float, int, int]:
        return (self.along_m, self.angle_rad, self.sd_along_m, self.sd_angle_rad, self.used,
                self.fresh)


def strip_gap_m(state: GripperState, along_m: float = 0.0) -> float:
    """The distance between the sensing strip's surface and the rubber pad's, along the strip's
    normal, at ``along_m`` from the array midpoint (m), from joint states alone."""
    th = np.asarray(state.theta_rad, dtype=float)
    w = np.array([state.palm_width_m])
    o_s, r_s = surface_frames(th[[Finger.SENSING]], w, Finger.SENSING)
    o_p, r_p = surface_frames(th[[Finger.RUBBER]], w, Finger.RUBBER)
    n_s, n_p = r_s[0][:, 0], r_p[0][:, 0]
    point = o_s[0] + r_s[0][:, 2] * along_m
    denom = float(n_s @ n_p)
    return float((o_p[0] - point) @ n_p / denom) if abs(denom) > 1e-6 else math.nan


def _rot_y(angle: np.ndarray) -> np.ndarray:
    """Quaternions (K, 4) x, y, z, w of rotations by ``angle`` (K,) about +y."""
    h = 0.5 * np.asarray(angle, dtype=float)
    return np.stack([np.zeros_like(h), np.sin(h), np.zeros_like(h), np.cos(h)], axis=1)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of quaternions x, y, z, w (broadcast over leading axes)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


class RestBaseline:
    """Each real taxel's reading at rest (Pa): the mean of the readings from the first tick
    until the strip first feels the object (any channel more than ``contact_pa`` from the
    first reading). A real barometer's baseline is its absolute pressure, off any unit's by
    hundreds of pascals and drifting with the weather, so no stored baseline is trusted."""

    def __init__(self, contact_pa: float) -> None:
        self.contact_pa = float(contact_pa)
        self._sum: np.ndarray | None = None
        self._n = 0
        self.settled = False  # contact seen: the baseline no longer moves

    def update(self, raw_pa: np.ndarray) -> np.ndarray | None:
        raw = np.asarray(raw_pa, dtype=float)
        if not np.isfinite(raw).all():
            return self.value
        if self._sum is None:
            self._sum, self._n = raw.copy(), 1
        elif not self.settled:
            if np.abs(raw - self._sum / self._n).max() > self.contact_pa:
                self.settled = True
            else:
                self._sum += raw
                self._n += 1
        return self.value

    @property
    def value(self) -> np.ndarray | None:
        return None if self._sum is None else self._sum / self._n


class ObjectObserver:
    """The grid Bayes filter of the module docstring for one object and one taxel strip
    (``array``, ``calibration``: the twin's, whose predictions are compared)."""

    def __init__(self, obj: PrismSpec | str, array, calibration,
                 params: ObserverParams | None = None, rate_hz: float = 45.0) -> None:
        self.obj = resolve_object(obj)
        self.array, self.calibration = array, calibration
        self.params = p = params or ObserverParams()
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.dt = 1.0 / float(rate_hz)
        self.used = np.asarray(array.params.used_channels, dtype=int)
        self.var_along = p.prior_along_sd_m ** 2
        if self.obj.is_cylinder:  # the angle of a cylinder changes nothing the hand measures
            self.var_angle = 0.0
            self._symmetry = 2.0 * math.pi
        else:
            self._symmetry = 2.0 * math.pi / self.obj.sides if self.obj.sides else 2.0 * math.pi
            self.var_angle = (self._symmetry / 2.0) ** 2 / 3.0  # uniform over a half symmetry
        self.baseline = RestBaseline(contact_pa=10.0 * array.params.noise_pa
                                     + 10.0 * float(np.median(calibration.slope_pa_per_n))
                                     * 1e-3)
        self._vertices = None if self.obj.is_cylinder else self.obj.polygon_xz()
        #: the best candidate's taxel misfit at the last update, per used channel (chi^2 / n)
        self.last_fit = math.nan
        self._lost_run = 0
        #: times the observer found the object outside its grid and searched the prior again
        self.reacquired = 0

    # ------------------------------------------------------------------ the object's width
    def _width(self, quat: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """The object's extent along ``normal`` (3,) for orientations ``quat`` (K, 4), m."""
        if self._vertices is None:
            return np.full(len(quat), self.obj.inscribed_diameter_m)
        from scipy.spatial.transform import Rotation

        v = self._vertices
        local = np.stack([v[:, 0], np.zeros(len(v)), v[:, 1]], axis=1)
        world = np.einsum("kij,vj->kvi", Rotation.from_quat(quat).as_matrix(), local)
        d = world @ normal
        return d.max(axis=1) - d.min(axis=1)

    def _contact_along(self, pos: np.ndarray, quat: np.ndarray, origin: np.ndarray,
                       normal: np.ndarray, along: np.ndarray) -> np.ndarray:
        """Where a finger surface (frame ``origin`` (3,), ``normal`` (3,) out of the gap,
        ``along`` (3,) base to tip) touches the object at poses ``pos`` (K, 3), ``quat``
        (K, 4): its vertex farthest along ``normal`` (a face: the middle of its corners), as
        (K,) m along the finger from the surface frame's origin (the array midpoint's level)."""
        from scipy.spatial.transform import Rotation

        v = self._vertices
        local = np.stack([v[:, 0], np.zeros(len(v)), v[:, 1]], axis=1)
        world = np.einsum("kij,vj->kvi", Rotation.from_quat(quat).as_matrix(), local) \
            + pos[:, None, :]
        d = world @ normal
        near = d >= d.max(axis=1, keepdims=True) - 0.2e-3  # a face: both its corners
        a = (world - origin) @ along
        return (np.where(near, a, 0.0).sum(axis=1) / near.sum(axis=1))

    # ------------------------------------------------------------------ one tick
    def update(self, measured: GripperState, twin: GripperState, pos: np.ndarray,
               quat: np.ndarray, strip_force_n: float, pad_force_n: float,
               real_raw_pa: np.ndarray | None) -> Correction:
        """The correction for the twin's object after tick k: ``measured`` is the hardware's
        state of tick k, ``twin`` the mirror's world state after its step, ``pos``/``quat``
        the twin object's link-frame pose, the forces the twin's on the strip and the pad, N,
        ``real_raw_pa`` (n,) the real readings of tick k (None or NaN: none)."""
        p = self.params
        self.var_along += p.process_along_m_per_sqrt_s ** 2 * self.dt
        if self.var_angle > 0 or not self.obj.is_cylinder:
            self.var_angle = min(self.var_angle + p.process_angle_rad_per_sqrt_s ** 2 * self.dt,
                                 (self._symmetry / 2.0) ** 2 / 3.0)
        real_n = None
        if real_raw_pa is not None:
            raw = np.asarray(real_raw_pa, dtype=float)
            base = self.baseline.update(raw)
            if base is not None and np.isfinite(raw).all():
                real_n = (raw - base)[self.used] / self.calibration.slope_pa_per_n[self.used]
        taxels = real_n is not None and float(real_n.max()) >= p.contact_n
        gap = strip_force_n > 0 and pad_force_n > 0 and not self.obj.is_cylinder
        if not (taxels or gap):
            return Correction(sd_along_m=math.sqrt(self.var_along),
                              sd_angle_rad=math.sqrt(self.var_angle))
        sd_s = math.sqrt(self.var_along)
        sd_a = math.sqrt(self.var_angle)
        half_s = max(3.0 * sd_s, p.min_half_range_along_m,
                     p.min_step_along_m * (p.grid_along // 2))
        # a wide search (the start, or the object lost) keeps its step at most max_grid_step_m
        n_s = max(p.grid_along, 2 * math.ceil(half_s / p.max_grid_step_along_m) + 1)
        ds = np.linspace(-1.0, 1.0, n_s) * half_s
        if self.obj.is_cylinder:
            da = np.zeros(1)
        else:
            half = min(3.0 * sd_a, self._symmetry / 2.0)
            da = np.linspace(-1.0, 1.0, p.grid_angle) * max(half, p.min_step_angle_rad
                                                             * (p.grid_angle // 2))
        S, A = np.meshgrid(ds, da, indexing="ij")  # (Ns, Na)
        s_flat, a_flat = S.ravel(), A.ravel()
        # the strip frame of the twin's sensing finger: along = column 2, normal = column 0
        _, rot = surface_frames(np.array([twin.theta_rad[Finger.SENSING]]),
                                np.array([twin.palm_width_m]), Finger.SENSING)
        along_axis, normal = rot[0][:, 2], rot[0][:, 0]
        cand_pos = np.asarray(pos, dtype=float)[None, :] + s_flat[:, None] * along_axis
        cand_quat = _quat_mul(_rot_y(a_flat), np.asarray(quat, dtype=float)[None, :])
        cost = np.zeros(len(s_flat))  # the measurements' chi^2; the prior is added below
        used = 0
        if gap:
            widths = self._width(cand_quat, normal)
            w0 = self._width(np.asarray(quat, dtype=float)[None, :], normal)[0]
            # where the object is along the strip (the twin's contact, from its centre)
            along0 = float((np.asarray(pos) - surface_frames(
                np.array([twin.theta_rad[Finger.SENSING]]), np.array([twin.palm_width_m]),
                Finger.SENSING)[0][0]) @ along_axis)
            meas = strip_gap_m(measured, along0) - strip_gap_m(twin, along0)
            if math.isfinite(meas):
                cost = cost + ((meas - (widths - w0)) / p.gap_sd_m) ** 2
                used |= 1
        if gap and self._vertices is not None:
            # the rubber finger's torque: the lever of the pad contact moves with the candidate
            o_p, rot_p = surface_frames(np.array([twin.theta_rad[Finger.RUBBER]]),
                                        np.array([twin.palm_width_m]), Finger.RUBBER)
            frame = (o_p[0], rot_p[0][:, 0], rot_p[0][:, 2])
            l_mid = DEFAULT_GRIPPER.taxels.midpoint_along_finger_m
            lever = self._contact_along(cand_pos, cand_quat, *frame) + l_mid
            lever0 = self._contact_along(np.asarray(pos, dtype=float)[None, :],
                                         np.asarray(quat, dtype=float)[None, :], *frame)[0] \
                + l_mid
            tau_twin = float(twin.torque_nm[Finger.RUBBER])
            tau_meas = float(measured.torque_nm[Finger.RUBBER])
            if lever0 > 0 and math.isfinite(tau_meas):
                pred_tau = tau_twin * lever / lever0
                sd = p.torque_sd_nm + p.torque_sd_rel * abs(tau_meas)
                cost = cost + ((tau_meas - pred_tau) / sd) ** 2
                used |= 4
        if taxels:
            th = np.full(len(s_flat), float(twin.theta_rad[Finger.SENSING]))
            wd = np.full(len(s_flat), float(twin.palm_width_m))
            grid, q = line_loads(self.obj, self.array.params, th, wd, cand_pos, cand_quat,
                                 # the pattern's shape: a twin object off the strip still has
                                 # one (the amplitude is free)
                                 np.full(len(s_flat), max(float(strip_force_n), 1.0)))
            lo, hi = across_extent(float(pos[1]), self.obj.height_m,
                                   self.array.params.strip_width_m)
            pred = self.array.pressure_profile(grid, q, lo, hi)[:, self.used] \
                / self.calibration.slope_pa_per_n[self.used]  # (K, n) N
            r = real_n
            sd = p.taxel_sd_n + p.taxel_sd_rel * float(r.max())
            # the amplitude: the twin's strip force is the physics' (the same push, the same
            # squeeze), known to within amplitude_sd; a fully free amplitude would leave the
            # place of a contact seen by one taxel (at the array's end) undetermined
            prior = 1.0 / p.amplitude_sd ** 2
            pp = np.einsum("kn,kn->k", pred, pred) / sd ** 2
            amp = np.clip((pred @ r / sd ** 2 + prior) / (pp + prior), 0.0, None)
            resid = r[None, :] - amp[:, None] * pred
            chi2 = np.einsum("kn,kn->k", resid, resid) / sd ** 2 + (amp - 1.0) ** 2 * prior
            cost = cost + chi2
            used |= 2
            self.last_fit = float(chi2.min()) / len(self.used)
            self._lost_run = self._lost_run + 1 if self.last_fit > p.lost_fit else 0
        # the posterior over the grid: the tempered measurements and the prior
        cost = cost / p.tempering + (s_flat / sd_s) ** 2
        if sd_a > 0:
            cost = cost + (a_flat / sd_a) ** 2
        wgt = np.exp(-0.5 * (cost - cost.min()))
        wgt /= wgt.sum()
        m_s, m_a = float(wgt @ s_flat), float(wgt @ a_flat)
        step_s = float(ds[1] - ds[0])
        step_a = float(da[1] - da[0]) if len(da) > 1 else 0.0
        # a grid cannot show a spread finer than its step: a uniform cell's variance is the floor
        v_s = max(float(wgt @ (s_flat - m_s) ** 2), step_s ** 2 / 12.0)
        v_a = max(float(wgt @ (a_flat - m_a) ** 2), step_a ** 2 / 12.0) if sd_a > 0 else 0.0
        c_s = float(np.clip(m_s, -p.max_step_along_m, p.max_step_along_m))
        c_a = float(np.clip(m_a, -p.max_step_angle_rad, p.max_step_angle_rad))
        if c_a and gap:  # squeezed: never press the object into the fingers
            q0 = np.asarray(quat, dtype=float)[None, :]
            w_now = self._width(q0, normal)[0]
            w_new = self._width(_quat_mul(_rot_y(np.array([c_a])), q0), normal)[0]
            grow = abs(w_new - w_now)
            if grow > p.max_width_step_m:
                c_a *= p.max_width_step_m / grow
        # what is not applied this tick stays in the error's variance
        self.var_along = v_s + (m_s - c_s) ** 2
        if sd_a > 0:
            self.var_angle = v_a + (m_a - c_a) ** 2
        if self._lost_run >= p.lost_ticks:  # search the whole prior again from the next tick
            self.var_along = max(self.var_along, p.prior_along_sd_m ** 2)
            if not self.obj.is_cylinder:
                self.var_angle = (self._symmetry / 2.0) ** 2 / 3.0
            self._lost_run = 0
            self.reacquired += 1
        return Correction(along_m=c_s, angle_rad=c_a, sd_along_m=math.sqrt(self.var_along),
                          sd_angle_rad=math.sqrt(self.var_angle), used=used)



#: A twin object that carried no load on the strip this long, while the real strip felt the
#: object, has left the grasp (s; 0.5 s is 22 ticks at 45 Hz: longer than a role swap's
#: ~15 ms unpowered fingers; assumption).
LOST_CONTACT_S = 0.5
#: The paper places the object within 10 mm of the array midpoint (III-C).
PLACEMENT_RANGE_M = 0.010


def session_problems(t_s: np.ndarray, real_raw_pa: np.ndarray, strip_force_n: np.ndarray,
                     calibration, used_channels, correction: np.ndarray | None = None,
                     contact_n: float = ObserverParams.contact_n) -> list[str]:
    """What went wrong in a twin session, said with when, from its arrays: the twin's object
    off the strip while the real strip was loaded (for ``LOST_CONTACT_S`` or longer), and,
    with the observer's corrections (T, 5), a start far from the midpoint (its first
    second of corrections adding up to more than ``PLACEMENT_RANGE_M``). Empty: none."""
    t = np.asarray(t_s, dtype=float)
    out: list[str] = []
    if len(t) < 2:
        return out
    used = list(used_channels)
    raw = np.asarray(real_raw_pa, dtype=float)
    ok = np.isfinite(raw).all(axis=1)
    base = raw[ok][0] if ok.any() else np.zeros(raw.shape[1])
    real_n = ((raw - base) / calibration.slope_pa_per_n)[:, used]
    real_loaded = ok & (np.nan_to_num(real_n, nan=0.0).max(axis=1) >= contact_n)
    off = real_loaded & (np.asarray(strip_force_n, dtype=float) <= 0.0)
    # runs of ticks with the twin's object off the strip
    edges = np.diff(np.r_[0, off.astype(int), 0])
    for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
        if t[b - 1] - t[a] >= LOST_CONTACT_S:
            out.append(f"the twin's object left the strip from {t[a] - t[0]:.1f} s to "
                       f"{t[b - 1] - t[0]:.1f} s while the real strip was loaded")
    if correction is not None and len(correction):
        c = np.asarray(correction, dtype=float)
        first = np.flatnonzero(c[:, 4] > 0)
        if first.size:
            k0 = first[0]
            window = (t >= t[k0]) & (t <= t[k0] + 1.0)
            placed = float(np.sum(c[window, 0]))
            if abs(placed) > PLACEMENT_RANGE_M:
                out.append(f"the object started {abs(placed) * 1e3:.1f} mm from the array "
                           f"midpoint (observer, {t[k0] - t[0]:.1f} s), beyond the 10 mm the "
                           f"procedure allows")
    return out
