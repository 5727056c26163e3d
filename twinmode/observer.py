"""Twin mode's observer: where the real object is, from what the hardware measures, and how far
to pull the twin's object towards it each tick.

The mirror (:mod:`twinmode.mirror`) drives the twin's joints to the measured ones, but its object
moves by the twin's own physics, so every difference from the real robot (friction, placement, a
face landing a little early) accumulates. The observer closes that loop. Its state is the twin
object's error in the hand's plane, in two coordinates: ``along`` (m), the position along the
sensing strip, which the joints cannot see (parallel fingers hold an object anywhere along them);
and ``angle`` (rad), the rotation about the prism axis, which decides whether a face or an edge
meets each finger. Its estimate is a grid (point-mass) Bayes filter whose belief is kept from
tick to tick (so a pose the hand cannot yet tell from another, a prism held on an edge and its
mirror image, keeps both until the measurements part them):

- predict: the twin's simulated step is the process model; the belief diffuses by the process
  noise (scipy.ndimage.gaussian_filter; :class:`ObserverParams`);
- measure, on the grid's cells:
  1. the gap: the distance between the finger surfaces that the measured joints give, against
     the twin's own plus the change of the object's width that the cell's angle makes (a
     hexagon across its corners is 4.6 mm wider than across its faces); the pushing finger
     closes on the object, so the gap is a measurement of the object's width across the fingers;
  2. the rubber finger's torque, against the twin's scaled by the lever of the cell's pad
     contact (torque = normal force x lever);
  3. the taxels, on the most probable cells (and, while the belief is wide, on a coarse scan of
     the whole range): the pattern the sensor model predicts for the cell's pose (stages 0-1,
     with the twin's strip force, its amplitude known to 30 %) against the real calibrated
     readings, re-zeroed on the session's own rest samples;
- update: the belief is multiplied by the (tempered) likelihood; the mean of its dominant mode
  moves the twin's object, at most ``max_step_*`` a tick (the solver must not see a jump), and
  the belief moves with it (scipy.ndimage.shift).

Engine-free: it gets states, poses and readings, and returns a :class:`Correction`; the mirror
applies it to its world. Causal: tick k's correction acts from tick k+1 on, so tick k's
prediction never saw tick k's readings.

What it cannot separate: a uniform hole offset of the strip and the object's position along it
shift the taxel pattern alike, so the observer places the object where the twin's own hole
offset says (docs/twin.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from twin.geometry import surface_frames
from twin.gripper import Finger, GripperState
from twin.sensor import circle_gap_profile, gap_profile, profile_grid, surface_pressure
from twin.taxels import across_extent, boundary_from_pose
from urdf.spec import DEFAULT_GRIPPER, PrismSpec, resolve_object, rounded_prism


@dataclass(frozen=True)
class ObserverParams:
    """The observer's noise model, SI units. Each figure is an assumption unless it says
    otherwise; the benchmark (benchmarks/twin_accuracy.py) measures what they give."""

    #: The object's placement along the strip before any contact: the paper places it within
    #: a 20 mm range centred on the array midpoint (III-C), a uniform sd of 20 / sqrt(12) mm.
    prior_along_sd_m: float = 0.020 / math.sqrt(12.0)
    #: How fast the twin's physics drifts from the real object's: 2 mm and 3 deg over a second
    #: (uncorrected, the twin's object ends up to 13 mm off: benchmarks/twin_accuracy.py).
    process_along_m_per_sqrt_s: float = 2.0e-3
    process_angle_rad_per_sqrt_s: float = math.radians(3.0)
    #: The measured gap's error: an XM430 encoder step (2 pi / 4096 rad) at the 85 mm contact
    #: is 0.13 mm, on each finger, plus the rubber's compliance.
    gap_sd_m: float = 0.25e-3
    #: The sensor model's error on a calibrated taxel reading, N: an absolute floor (the
    #: unloaded channels' model error: cross-talk and baseline drift, 30x the chip's ~5 Pa)
    #: plus a fraction of that channel's own reading (a gain error scales each channel's own
    #: load: the real strip's gains differ by ~10 %, its kernel by more; barometer-under-
    #: rubber data show 40 % gain spread between neighbours and noise that does not grow with
    #: load). Until 2026-12-25 the fraction was of the strongest reading on every channel,
    #: which drowned the small readings beside a contact that place it (docs/twin.md).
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
    #: left the hand). 0.3 mm is of the order of the solver's own penetrations (0.03-0.6 mm,
    #: measured on rolls); at 0.1 mm a tick a square that the twin's physics tipped back onto
    #: the face it came from, while the real one rolled over its corner, took seconds to be
    #: turned back (docs/twin.md, "Turning a squeezed prism").
    max_width_step_m: float = 0.3e-3
    #: The first fix: once the belief is this narrow (sd) on a tick with taxels, the twin's
    #: object is moved to its estimate in one step (its placement was unknown until then;
    #: assumption: about the sd of a settled belief, 0.5-2 mm and under 2 deg on the default
    #: plant's sessions).
    place_sd_along_m: float = 1.5e-3
    place_sd_angle_rad: float = math.radians(3.0)
    #: The belief's grid: along the strip +-20 mm (the placement's 10 mm and a margin) at
    #: 0.25 mm (stage 0's own grid step, so a candidate's load pattern moves by whole steps;
    #: against 0.5 mm it took a calibrated cylinder's p50 from 0.27 to 0.18 mm and its NRMSE
    #: from 0.013 to 0.009, measured on the twin_accuracy plant, seed 301), and the angle at
    #: 2 deg over one period of the object's symmetry.
    #: The real object's edges rounded by this radius, m (0: as sharp as the twin's prism;
    #: ``etroll twin --object-edge-mm``, measured with calipers). The twin's object is then
    #: the rounded prism (urdf.spec.rounded_prism): its physics, the taxels' loads and the
    #: widths a candidate angle predicts; a worn or coarsely printed 30 mm square is 1.2 mm
    #: narrower across its corners than a sharp one.
    edge_radius_m: float = 0.0
    grid_half_range_along_m: float = 20e-3
    grid_step_along_m: float = 0.25e-3
    grid_step_angle_rad: float = math.radians(2.0)
    #: The taxel model is run on this many of the most probable cells a tick (its cost).
    taxel_candidates: int = 48
    #: While the belief is wide (sd along above scan_below_sd_m), the taxel model also scans
    #: the whole range along, every scan_step_along_m, at the three most probable angles.
    scan_below_sd_m: float = 2.0e-3
    scan_step_along_m: float = 2.0e-3
    #: Lost: the best candidate's taxel misfit (chi^2 per used channel) above this on
    #: ``lost_ticks`` ticks running means the real object is outside the belief (assumption:
    #: about one model sd per channel); the observer then starts again from the placement
    #: prior.
    lost_fit: float = 1.0
    lost_ticks: int = 3
    #: Successive ticks' misfits are not independent (the sensor model's errors repeat from
    #: one tick to the next), so each tick's likelihood counts as 1 / tempering of a tick.
    tempering: float = 4.0

    def __post_init__(self) -> None:
        for name in ("prior_along_sd_m", "process_along_m_per_sqrt_s",
                     "process_angle_rad_per_sqrt_s", "gap_sd_m", "taxel_sd_n",
                     "amplitude_sd", "max_step_along_m", "max_step_angle_rad",
                     "max_width_step_m", "place_sd_along_m", "place_sd_angle_rad",
                     "grid_half_range_along_m", "grid_step_along_m",
                     "grid_step_angle_rad", "tempering", "scan_below_sd_m",
                     "scan_step_along_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"observer {name} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.taxel_sd_rel) and self.taxel_sd_rel >= 0):
            raise ValueError(f"observer taxel_sd_rel must be >= 0, got {self.taxel_sd_rel!r}")
        if not (isinstance(self.edge_radius_m, int | float) and 0 <= self.edge_radius_m <= 5e-3):
            raise ValueError(f"observer edge_radius_m must be 0-5 mm, got {self.edge_radius_m!r}")
        if not (math.isfinite(self.contact_n) and self.contact_n > 0):
            raise ValueError(f"observer contact_n must be > 0, got {self.contact_n!r}")
        if not (isinstance(self.taxel_candidates, int) and self.taxel_candidates >= 1):
            raise ValueError(f"observer taxel_candidates must be a whole number >= 1, got "
                             f"{self.taxel_candidates!r}")
        if not (isinstance(self.lost_ticks, int) and self.lost_ticks >= 1):
            raise ValueError(f"observer lost_ticks must be a whole number >= 1, got "
                             f"{self.lost_ticks!r}")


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
    (``array``, ``calibration``: the twin's, whose predictions are compared).

    The belief is a grid over the twin object's error, kept from tick to tick: along the strip
    (+-``grid_half_range_along_m`` at ``grid_step_along_m``) by the angle about the prism axis
    (one period of the object's symmetry at ``grid_step_angle_rad``; one cell for a cylinder).
    Kept, not redrawn as a Gaussian every tick, so that two poses the hand cannot yet tell
    apart (a prism held on an edge, and its mirror image shifted along the strip) both stay
    in it until the measurements separate them."""

    def __init__(self, obj: PrismSpec | str, array, calibration,
                 params: ObserverParams | None = None, rate_hz: float = 45.0) -> None:
        from scipy import ndimage  # noqa: F401  (imported now: a live tick cannot pay it)

        self.params = p = params or ObserverParams()
        self.obj = resolve_object(obj)
        if p.edge_radius_m > 0 and self.obj.edge_radius_m == 0:  # the real prism's outline
            self.obj = rounded_prism(self.obj, p.edge_radius_m)
        self.array, self.calibration = array, calibration
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.dt = 1.0 / float(rate_hz)
        self.used = np.asarray(array.params.used_channels, dtype=int)
        if self.obj.is_cylinder:  # the angle of a cylinder changes nothing the hand measures
            self._symmetry = 2.0 * math.pi
            self.angles = np.zeros(1)
        else:
            self._symmetry = self.obj.symmetry_rad
            n_a = max(3, int(round(self._symmetry / p.grid_step_angle_rad)))
            self.angles = (np.arange(n_a) - n_a // 2) * (self._symmetry / n_a)
        n_s = 2 * int(round(p.grid_half_range_along_m / p.grid_step_along_m)) + 1
        self.alongs = (np.arange(n_s) - n_s // 2) * p.grid_step_along_m
        self.belief = self._prior()
        self.baseline = RestBaseline(contact_pa=10.0 * array.params.noise_pa
                                     + 10.0 * float(np.median(calibration.slope_pa_per_n))
                                     * 1e-3)
        self._vertices = None if self.obj.is_cylinder else self.obj.polygon_xz()
        if self._vertices is not None:
            from scipy.spatial.transform import Rotation

            v = self._vertices
            #: the polygon's corners in the object's frame (V, 3), and the belief's turns about
            #: the prism axis as matrices (Na, 3, 3): a candidate's orientation is
            #: R_y(angle) R(twin), so one rotation a tick serves every candidate
            self._local = np.stack([v[:, 0], np.zeros(len(v)), v[:, 1]], axis=1)
            self._turns = Rotation.from_euler("y", self.angles[:, None]).as_matrix()
        # stage 0's grid along the strip (twin.taxels.line_loads'), and the same grid padded by
        # the belief's range each side: a candidate's load pattern is its angle's, moved
        g = DEFAULT_GRIPPER
        mid = g.taxels.midpoint_along_finger_m
        self._grid = profile_grid(array.params, g.strip_start_m - mid, g.strip_end_m - mid)
        self._step = float(self._grid[1] - self._grid[0])
        self._pad = int(math.ceil(p.grid_half_range_along_m / self._step)) + 1
        self._ext_grid = self._grid[0] + (np.arange(self._grid.size + 2 * self._pad)
                                          - self._pad) * self._step
        #: the best candidate's taxel misfit at the last update, per used channel (chi^2 / n)
        self.last_fit = math.nan
        self._lost_run = 0
        #: times the observer found the object outside its belief and searched the prior again
        self.reacquired = 0
        #: the twin's object was placed where the first confident belief put it (see
        #: ``place_sd_*``); until then (and again after a reacquisition) it is not
        self.placed = False
        #: the twin's object is not turned (only moved along the strip) while this is set: the
        #: mirror sets it while the twin of the prism's mirror image runs beside this one, so
        #: that each twin stays its own hypothesis until the taxels choose between them (turned
        #: towards the other's angle, the two fit alike and the choice waits for its timeout)
        self.hold_angle = False
        #: the belief after the last update with a measurement, before the correction moved
        #: it: (along m, angle rad, sd along m, sd angle rad) of the real object against the
        #: twin's; None before the first
        self.last_estimate: tuple[float, float, float, float] | None = None

    def _prior(self) -> np.ndarray:
        """The placement prior: along, the paper's range (a Gaussian of its sd); any angle."""
        s = self.alongs / self.params.prior_along_sd_m
        b = np.exp(-0.5 * s * s)[:, None] * np.ones(len(self.angles))[None, :]
        return b / b.sum()

    @property
    def var_along(self) -> float:
        b = self.belief.sum(axis=1)
        m = float(b @ self.alongs)
        return float(b @ (self.alongs - m) ** 2)

    # ------------------------------------------------------------------ the object's width
    def _width(self, mats: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """The object's extent along ``normal`` (3,) for orientations ``mats`` (K, 3, 3)
        (rotation matrices, object to world), m."""
        if self._vertices is None:
            return np.full(len(mats), self.obj.inscribed_diameter_m)
        d = np.einsum("kij,vj->kvi", mats, self._local) @ normal
        return d.max(axis=1) - d.min(axis=1)

    def _candidate_loads(self, ii: np.ndarray, jj: np.ndarray, pos: np.ndarray,
                         quats_a: np.ndarray | None, twin: GripperState, force_n: float,
                         width_m: float, frame: tuple[np.ndarray, np.ndarray] | None = None,
                         mats_a: np.ndarray | None = None) -> np.ndarray:
        """Stage 0 (twin.taxels.line_loads) for the candidates (alongs[ii], angles[jj]): (K, J)
        N/m on the strip's grid. Moving the object along the strip moves its load pattern with
        it, so the pattern is computed once per angle, on the padded grid, and shifted by the
        candidate's offset in whole grid steps (0.25 mm: half the belief's cells).

        ``frame`` (the strip's surface frame: origin (3,), rotation (3, 3)) and ``mats_a`` (the
        candidates' orientations as matrices) given, the polygon is put in the strip frame as
        :func:`twin.taxels.boundary_from_pose` puts it, without recomputing either per angle."""
        uj, inv = np.unique(jj, return_inverse=True)
        n_u = uj.size
        if frame is not None and mats_a is not None and self._vertices is not None:
            origin, rot = frame
            world = np.einsum("kij,vj->kvi", mats_a[uj], self._local) + pos
            strip = (world - origin) @ rot
            along, normal = strip[..., 2], strip[..., 0]
        else:
            along, normal = boundary_from_pose(
                self.obj, np.full(n_u, float(twin.theta_rad[Finger.SENSING])),
                np.full(n_u, float(twin.palm_width_m)), np.repeat(pos[None, :], n_u, axis=0),
                quats_a[uj])
        if self.obj.is_cylinder:
            gap = circle_gap_profile(along[:, 0], self.obj.inscribed_diameter_m / 2,
                                     self._ext_grid)
        else:
            gap = gap_profile(along, normal, self._ext_grid)
        q_ext = surface_pressure(gap, np.full(n_u, force_n), width_m, self._step,
                                 self.array.params.foundation_modulus_n_m3)
        shift = np.rint(self.alongs[ii] / self._step).astype(int)
        cols = (self._pad - shift)[:, None] + np.arange(self._grid.size)[None, :]
        return q_ext[inv.reshape(-1)[:, None], cols]

    def _contact_along(self, pos: np.ndarray, mats: np.ndarray, origin: np.ndarray,
                       normal: np.ndarray, along: np.ndarray) -> np.ndarray:
        """Where a finger surface (frame ``origin`` (3,), ``normal`` (3,) out of the gap,
        ``along`` (3,) base to tip) touches the object at poses ``pos`` (K, 3), ``mats``
        (K, 3, 3): its vertex farthest along ``normal`` (a face: the middle of its corners), as
        (K,) m along the finger from the surface frame's origin (the array midpoint's level)."""
        world = np.einsum("kij,vj->kvi", mats, self._local) + pos[:, None, :]
        d = world @ normal
        near = d >= d.max(axis=1, keepdims=True) - 0.2e-3  # a face: both its corners
        a = (world - origin) @ along
        return (np.where(near, a, 0.0).sum(axis=1) / near.sum(axis=1))

    # ------------------------------------------------------------------ the belief in time
    def _predict(self) -> None:
        """The twin's step is the process model: the error diffuses by the process noise."""
        from scipy import ndimage

        p = self.params
        sig_s = p.process_along_m_per_sqrt_s * math.sqrt(self.dt) / p.grid_step_along_m
        sig_a = 0.0 if len(self.angles) == 1 else \
            p.process_angle_rad_per_sqrt_s * math.sqrt(self.dt) / (self.angles[1] - self.angles[0])
        self.belief = ndimage.gaussian_filter(self.belief, (sig_s, sig_a),
                                              mode=("constant", "wrap"), truncate=3.0)
        self._normalise()

    def _moved(self, along_m: float, angle_rad: float) -> None:
        """The twin's object was moved by (along, angle): its error is that much smaller. One
        linear shift of the grid, zero beyond its ends along and periodic in angle (the angle
        axis padded with its own wrapped columns, then cropped)."""
        from scipy import ndimage

        ds = -along_m / self.params.grid_step_along_m
        da = -angle_rad / (self.angles[1] - self.angles[0]) if len(self.angles) > 1 else 0.0
        if not (ds or da):
            return
        pad = int(math.ceil(abs(da))) if da else 0  # a linear shift reads one cell beyond
        b = self.belief
        if pad:
            b = np.concatenate([b[:, -pad:], b, b[:, :pad]], axis=1)
        b = ndimage.shift(b, (ds, da), order=1, mode="constant")
        self.belief = b[:, pad:b.shape[1] - pad] if pad else b
        self._normalise()

    def object_moved(self, along_m: float, angle_rad: float) -> None:
        """The twin's object was moved by (along the strip m, about the prism axis rad) by
        something other than this observer (the mirror's re-grasp): the belief, of the real
        object against the twin's, moves with it."""
        if not (math.isfinite(along_m) and math.isfinite(angle_rad)):
            raise ValueError(f"object_moved needs finite values, got {along_m!r}, {angle_rad!r}")
        self._moved(along_m, angle_rad)

    def _normalise(self) -> None:
        total = float(self.belief.sum())
        if not (math.isfinite(total) and total > 0):
            self.belief = self._prior()
        else:
            self.belief /= total

    def _estimate(self) -> tuple[float, float, float, float]:
        """The dominant mode's mean (along m, angle rad) and the whole belief's spread about it
        (sd along, sd angle): two modes give a large sd until one of them has lost."""
        b = self.belief
        i, j = np.unravel_index(int(np.argmax(b)), b.shape)
        lo, hi = max(0, i - 3), min(b.shape[0], i + 4)
        cols = (np.arange(j - 3, j + 4) % b.shape[1]) if b.shape[1] > 1 else np.array([0])
        cols = np.unique(cols)
        region = b[lo:hi][:, cols]
        w = region / region.sum()
        m_s = float(w.sum(axis=1) @ self.alongs[lo:hi])
        if b.shape[1] > 1:  # the angle about the mode's cell, unwrapped around it
            rel = (self.angles[cols] - self.angles[j] + self._symmetry / 2) % self._symmetry \
                - self._symmetry / 2
            m_a = float(self.angles[j] + w.sum(axis=0) @ rel)
            da = (self.angles - m_a + self._symmetry / 2) % self._symmetry - self._symmetry / 2
            sd_a = math.sqrt(float(b.sum(axis=0) @ da ** 2))
        else:
            m_a, sd_a = 0.0, 0.0
        sd_s = math.sqrt(float(b.sum(axis=1) @ (self.alongs - m_s) ** 2))
        return m_s, m_a, sd_s, sd_a

    # ------------------------------------------------------------------ one tick
    def update(self, measured: GripperState, twin: GripperState, pos: np.ndarray,
               quat: np.ndarray, strip_force_n: float, pad_force_n: float,
               real_raw_pa: np.ndarray | None) -> Correction:
        """The correction for the twin's object after tick k: ``measured`` is the hardware's
        state of tick k, ``twin`` the mirror's world state after its step, ``pos``/``quat``
        the twin object's link-frame pose, the forces the twin's on the strip and the pad, N,
        ``real_raw_pa`` (n,) the real readings of tick k (None or NaN: none)."""
        p = self.params
        self._predict()
        real_n = None
        if real_raw_pa is not None:
            raw = np.asarray(real_raw_pa, dtype=float)
            base = self.baseline.update(raw)
            if base is not None and np.isfinite(raw).all():
                real_n = (raw - base)[self.used] / self.calibration.slope_pa_per_n[self.used]
        taxels = real_n is not None and float(real_n.max()) >= p.contact_n
        gap = strip_force_n > 0 and pad_force_n > 0 and not self.obj.is_cylinder
        if not (taxels or gap):
            m_s, m_a, sd_s, sd_a = self._estimate()
            return Correction(sd_along_m=sd_s, sd_angle_rad=sd_a)
        pos = np.asarray(pos, dtype=float)
        quat = np.asarray(quat, dtype=float)
        o_s, rot = surface_frames(np.array([twin.theta_rad[Finger.SENSING]]),
                                  np.array([twin.palm_width_m]), Finger.SENSING)
        o_s = o_s[0]
        along_axis, normal = rot[0][:, 2], rot[0][:, 0]
        n_s, n_a = self.belief.shape
        cost = np.zeros((n_s, n_a))  # the measurements' chi^2 on every cell
        m0 = mats_a = quats_a = None
        if self._vertices is None:  # a cylinder: its one angle, as a quaternion
            quats_a = _quat_mul(_rot_y(self.angles), quat[None, :])  # (Na, 4)
        else:
            from scipy.spatial.transform import Rotation

            m0 = Rotation.from_quat(quat).as_matrix()  # the twin object's orientation
            mats_a = self._turns @ m0  # every candidate angle's orientation
        used = 0
        if gap:
            widths = self._width(mats_a, normal)
            w0 = self._width(m0[None], normal)[0]
            along0 = float((pos - o_s) @ along_axis)
            meas = strip_gap_m(measured, along0) - strip_gap_m(twin, along0)
            if math.isfinite(meas):
                cost += (((meas - (widths - w0)) / p.gap_sd_m) ** 2)[None, :]
                used |= 1
            # the rubber finger's torque: the lever of the pad contact moves with the candidate
            o_p, rot_p = surface_frames(np.array([twin.theta_rad[Finger.RUBBER]]),
                                        np.array([twin.palm_width_m]), Finger.RUBBER)
            frame = (o_p[0], rot_p[0][:, 0], rot_p[0][:, 2])
            l_mid = DEFAULT_GRIPPER.taxels.midpoint_along_finger_m
            lever0 = self._contact_along(pos[None, :], m0[None], *frame)[0] + l_mid
            tau_twin = float(twin.torque_nm[Finger.RUBBER])
            tau_meas = float(measured.torque_nm[Finger.RUBBER])
            if lever0 > 0 and math.isfinite(tau_meas):
                # the lever at (s, a): the angle's contact point, moved along with s
                lever_a = self._contact_along(np.repeat(pos[None, :], n_a, axis=0), mats_a,
                                              *frame) + l_mid
                pad_along = float(frame[2] @ along_axis)  # ~ +-1 with parallel fingers
                lever = lever_a[None, :] + pad_along * self.alongs[:, None]
                sd = p.torque_sd_nm + p.torque_sd_rel * abs(tau_meas)
                cost += ((tau_meas - tau_twin * lever / lever0) / sd) ** 2
                used |= 4
        if taxels:
            # the taxel model on the cells that matter: the most probable ones so far
            pre = np.log(np.maximum(self.belief, 1e-300)) - 0.5 * cost / p.tempering
            k = min(p.taxel_candidates, pre.size)
            idx = np.argpartition(pre.ravel(), -k)[-k:]
            ii, jj = np.unravel_index(idx, pre.shape)
            if self._estimate()[2] > p.scan_below_sd_m:
                # a wide belief (the start, or the object lost): also scan the whole range
                # along, coarsely, at the most probable angles, so that a place the belief
                # thinks unlikely can still win on the taxels
                every = max(1, int(round(p.scan_step_along_m / p.grid_step_along_m)))
                rows = np.arange(0, n_s, every)
                best_cols = np.argsort(pre.max(axis=0))[-min(3, n_a):]
                si, sj = np.meshgrid(rows, best_cols, indexing="ij")
                pairs = np.unique(np.concatenate([np.stack([ii, jj], 1),
                                                  np.stack([si.ravel(), sj.ravel()], 1)]),
                                  axis=0)
                ii, jj = pairs[:, 0], pairs[:, 1]
                k = len(ii)
            lo, hi = across_extent(float(pos[1]), self.obj.height_m,
                                   self.array.params.strip_width_m)
            # the pattern's shape: a twin object off the strip still has one (its amplitude:
            # below)
            q = self._candidate_loads(ii, jj, pos, quats_a, twin, max(float(strip_force_n), 1.0),
                                      hi - lo, frame=(o_s, rot[0]), mats_a=mats_a)
            pred = self.array.pressure_profile(self._grid, q, lo, hi)[:, self.used] \
                / self.calibration.slope_pa_per_n[self.used]  # (K, n) N
            r = real_n
            wgt = 1.0 / (p.taxel_sd_n + p.taxel_sd_rel * np.abs(r)) ** 2  # (n,) each its own
            # the amplitude: the twin's strip force is the physics' (the same push, the same
            # squeeze), known to within amplitude_sd; a fully free amplitude would leave the
            # place of a contact seen by one taxel (at the array's end) undetermined
            prior = 1.0 / p.amplitude_sd ** 2
            pp = np.einsum("kn,kn,n->k", pred, pred, wgt)
            amp = np.clip(((pred * wgt) @ r + prior) / (pp + prior), 0.0, None)
            resid = r[None, :] - amp[:, None] * pred
            chi2 = np.einsum("kn,kn,n->k", resid, resid, wgt) + (amp - 1.0) ** 2 * prior
            # a cell not evaluated: interpolated along its angle's evaluated cells, else the
            # worst evaluated one (it was improbable)
            taxel_cost = np.full((n_s, n_a), float(chi2.max()))
            for j in np.unique(jj):
                sel = jj == j
                order = np.argsort(ii[sel])
                xs, ys = ii[sel][order], chi2[sel][order]
                span = slice(int(xs[0]), int(xs[-1]) + 1)
                taxel_cost[span, j] = np.interp(np.arange(span.start, span.stop), xs, ys)
            cost += taxel_cost
            used |= 2
            self.last_fit = float(chi2.min()) / len(self.used)
            self._lost_run = self._lost_run + 1 if self.last_fit > p.lost_fit else 0
        self.belief = self.belief * np.exp(-0.5 * (cost - cost.min()) / p.tempering)
        self._normalise()
        if self._lost_run >= p.lost_ticks:  # the object is not where the belief holds it
            self.belief = self._prior()
            self._lost_run = 0
            self.reacquired += 1
            self.placed = False
        m_s, m_a, sd_s, sd_a = self._estimate()
        self.last_estimate = (m_s, m_a, sd_s, sd_a)
        c_s = float(np.clip(m_s, -p.max_step_along_m, p.max_step_along_m))
        c_a = float(np.clip(m_a, -p.max_step_angle_rad, p.max_step_angle_rad))
        if not self.placed and taxels and sd_s <= p.place_sd_along_m \
                and sd_a <= p.place_sd_angle_rad:
            # the first confident fix: the twin's object goes there at once (its placement was
            # never known; a prism's mirror image has the same width, so the fingers feel no
            # jump), unless the turn would press it into the fingers (below)
            self.placed = True
            c_s, c_a = m_s, m_a
        if self.hold_angle:
            c_a = 0.0
        if c_a and gap:  # squeezed: never press the object into the fingers
            w_now = self._width(m0[None], normal)[0]
            # Rotation.from_euler("y", c_a)'s matrix, at a twentieth of its cost (1.4 us)
            c, sn = math.cos(c_a), math.sin(c_a)
            turn = np.array([[c, 0.0, sn], [0.0, 1.0, 0.0], [-sn, 0.0, c]])
            w_new = self._width((turn @ m0)[None], normal)[0]
            grow = abs(w_new - w_now)
            if grow > p.max_width_step_m:
                c_a *= p.max_width_step_m / grow
        # the mirror applies it now: the error is that much smaller; its spread is the same
        # (the belief moved as a whole), so the sd stands
        self._moved(c_s, c_a)
        return Correction(along_m=c_s, angle_rad=c_a, sd_along_m=sd_s, sd_angle_rad=sd_a,
                          used=used)


#: A twin object that carried no load on the strip this long, while the real strip felt the
#: object, has left the grasp (s; 0.5 s is 22 ticks at 45 Hz: longer than a role swap's
#: ~15 ms unpowered fingers; assumption).
LOST_CONTACT_S = 0.5
#: The paper places the object within 10 mm of the array midpoint (III-C).
PLACEMENT_RANGE_M = 0.010


def session_problems(t_s: np.ndarray, real_raw_pa: np.ndarray, strip_force_n: np.ndarray,
                     calibration, used_channels, correction: np.ndarray | None = None,
                     contact_n: float = ObserverParams.contact_n,
                     regrasps: Sequence[float] | np.ndarray = ()) -> list[str]:
    """What went wrong in a twin session, said with when, from its arrays: the twin's object
    off the strip while the real strip was loaded (for ``LOST_CONTACT_S`` or longer), and,
    with the observer's corrections (T, 5), a start far from the midpoint (its first
    second of corrections adding up to more than ``PLACEMENT_RANGE_M``), and ``regrasps``
    (s since the first tick: the twin's object dropped out of a grasp that held the real one
    and was put back, twinmode.mirror.Mirror.LOST_GRASP_RAD). Empty: none."""
    t = np.asarray(t_s, dtype=float)
    out: list[str] = []
    drops = np.asarray(regrasps, dtype=float).ravel()
    if drops.size:
        more = f" (and {drops.size - 1} more time{'s' if drops.size > 2 else ''})" \
            if drops.size > 1 else ""
        out.append(f"the twin's object dropped out of the grasp at {drops[0]:.1f} s{more} "
                   f"while the real hand held its object, and was put back where it had been")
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
