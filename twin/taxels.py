"""From a recorded roll to the twelve taxel traces (engine-free).

strip normal force (physics) + object boundary near the strip (recorded pose) -> surface line
load along the strip (elastic-foundation rubber) -> spatial response through the rubber (Pa) ->
relaxation -> drift -> chip (baseline, noise, ceiling, quantum) -> raw (T, 12) Pa ->
calibration -> calibrated (T, 12) N -> moving average of 20 samples.

Why not PyBullet's contact points directly: its rigid manifold jumps from one edge of a prism to
the next in a single step, so a face never lies on the strip at 45 Hz, and it places its points
anywhere along a line contact. The rubber's compliance is what makes a landing face share its
load (paper Fig. 11), so the load is distributed from the geometry, with the physics' force.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from twin.geometry import surface_frames
from twin.gripper import Finger
from twin.seeds import roll_streams
from twin.sensor import (
    BarometerArray,
    BarometerParams,
    Calibration,
    calibrate,
    circle_gap_profile,
    drift,
    gap_profile,
    moving_average,
    profile_grid,
    relax,
    surface_pressure,
)
from urdf.spec import DEFAULT_GRIPPER

#: Seed of "our" virtual TakkStrip pair: the one physical unit every roll is sensed with, as in
#: the paper's one gripper (its taxel-to-taxel gain and baseline spread are drawn from it).
UNIT_SEED = 2024


@functools.lru_cache(maxsize=8)
def unit(params: BarometerParams | None = None, seed: int = UNIT_SEED
         ) -> tuple[BarometerArray, Calibration]:
    """The virtual unit for ``seed`` and its calibration (paper III-B), cached."""
    array = BarometerArray.manufactured(params or BarometerParams(),
                                        np.random.default_rng([seed, 0]))
    return array, calibrate(array, np.random.default_rng([seed, 1]))


@dataclass
class TaxelTraces:
    """The sensed taxel traces of one roll."""

    raw_pa: np.ndarray  # (T, n) chip output, absolute Pa
    calibrated_n: np.ndarray  # (T, n) N, through the paper's linear calibration
    filtered_n: np.ndarray  # (T, n) N, moving average of 20 samples (paper Fig. 10)
    used_channels: tuple[int, ...]
    calibration: Calibration
    params: BarometerParams
    gains: np.ndarray
    rate_hz: float

    def summary(self) -> dict:
        used = list(self.used_channels)
        peak = self.filtered_n[:, used].max(axis=0)
        return {"taxel_peak_n": [round(float(x), 3) for x in peak],
                "taxel_saturated_samples": int((self.raw_pa >= self.params.ceiling_pa).sum())}

    def as_file_dict(self) -> dict:
        cal = self.calibration
        return {
            "raw": (self.raw_pa.astype(np.float64), "Pa", "chip output, absolute, 12 channels"),
            "calibrated": (self.calibrated_n.astype(np.float32), "N", "linear calibration"),
            "filtered": (self.filtered_n.astype(np.float32), "N", "moving average, 20 samples"),
            "used_channels": (np.asarray(self.used_channels, np.int8), "1",
                              "0-based channels the paper used (the middle ten)"),
            "calibration_slope": (cal.slope_pa_per_n, "Pa/N", "per-taxel fit"),
            "calibration_intercept": (cal.intercept_pa, "Pa", "per-taxel fit"),
            "calibration_r2": (cal.r_squared, "1", "per-taxel fit"),
            "gains": (self.gains, "1", "this unit's relative taxel gains"),
        }


def sense(line_load_n_m: np.ndarray, grid_m: np.ndarray, across_extent_m,
          array: BarometerArray, calibration: Calibration, rng: np.random.Generator | None,
          rate_hz: float | None = None, relaxation: bool = True, with_drift: bool = True
          ) -> TaxelTraces:
    """Stages 1-7 on a trace of surface line loads (T, J) N/m along ``grid_m``, sampled at
    ``rate_hz`` (default: the array's own rate)."""
    p = array.params
    rate_hz = rate_hz or p.sample_rate_hz
    ext = np.broadcast_to(np.asarray(across_extent_m, dtype=float), (line_load_n_m.shape[0], 2))
    pressure = array.pressure_profile(grid_m, line_load_n_m, ext[:, 0], ext[:, 1])
    if relaxation:
        pressure = relax(pressure, p, rate_hz)
    if with_drift and rng is not None:
        pressure = pressure + drift(pressure.shape[0], p, rng, rate_hz)
    raw = array.digitize(pressure, rng)
    cal = calibration.apply(raw)
    return TaxelTraces(raw_pa=raw, calibrated_n=cal,
                       filtered_n=moving_average(cal, p.filter_window),
                       used_channels=p.used_channels, calibration=calibration, params=p,
                       gains=array.gains.copy(), rate_hz=rate_hz)


def roll_line_loads(roll, params: BarometerParams) -> tuple[np.ndarray, np.ndarray]:
    """Stage 0 for a roll: the strip's total normal force from the physics, distributed along
    the strip by the rubber's elastic foundation under the object's recorded boundary.
    Returns (grid (J,), line load (T, J) N/m)."""
    return line_loads(roll.config.prism, params, roll.theta_rad[:, Finger.SENSING],
                      roll.palm_width_m, roll.object_pos_m, roll.object_quat_xyzw,
                      roll.strip_contacts[..., 2].sum(axis=1))


def line_loads(obj, params: BarometerParams, theta_sensing_rad, palm_width_m, object_pos_m,
               object_quat_xyzw, strip_force_n) -> tuple[np.ndarray, np.ndarray]:
    """Stage 0 from joint states, the object's link-frame pose and the strip's total normal
    force, for T samples (arrays with a leading T axis). Returns (grid (J,), (T, J) N/m)."""
    g = DEFAULT_GRIPPER
    mid = g.taxels.midpoint_along_finger_m
    grid = profile_grid(params, g.strip_start_m - mid, g.strip_end_m - mid)
    pos = np.atleast_2d(np.asarray(object_pos_m, dtype=float))
    along, normal = boundary_from_pose(obj, theta_sensing_rad, palm_width_m, pos,
                                       object_quat_xyzw)
    if obj.is_cylinder:
        gap = circle_gap_profile(along[:, 0], obj.inscribed_diameter_m / 2, grid)
    else:
        gap = gap_profile(along, normal, grid)
    width = np.array([np.subtract(*across_extent(float(y), obj.height_m,
                                                 params.strip_width_m)[::-1])
                      for y in pos[:, 1]])
    q = surface_pressure(gap, np.atleast_1d(strip_force_n), width, float(grid[1] - grid[0]),
                         params.foundation_modulus_n_m3)
    return grid, q


def across_extent(object_y_m: float, object_length_m: float, strip_width_m: float
                  ) -> tuple[float, float]:
    """Where along +y the object covers the strip: its length clipped to the strip's width."""
    lo = max(object_y_m - object_length_m / 2, -strip_width_m / 2)
    hi = min(object_y_m + object_length_m / 2, strip_width_m / 2)
    return (lo, max(lo, hi))


def sense_roll(roll, array: BarometerArray | None = None, calibration: Calibration | None = None,
               relaxation: bool = True, noise: bool = True) -> TaxelTraces:
    """The one way a roll is sensed (``etroll roll``, the generator, snapshots): stage 0 from the
    roll's physics and pose, then stages 1-7 with ``array`` (default: the project's unit) and
    the noise stream of the roll's (seed, index) (:func:`twin.roll.roll_streams`)."""
    if array is None or calibration is None:
        array, calibration = unit()
    obj = roll.config.prism
    ext = np.array([across_extent(float(y), obj.height_m, array.params.strip_width_m)
                    for y in roll.object_pos_m[:, 1]])
    grid, q = roll_line_loads(roll, array.params)
    rng = None
    if noise:
        rng = np.random.default_rng(roll_streams(roll.config.seed, roll.config.index)[2])
    return sense(q, grid, ext, array, calibration, rng, roll.rate_hz, relaxation=relaxation,
                 with_drift=noise)


def boundary_in_strip_frame(roll) -> tuple[np.ndarray, np.ndarray]:
    """The object's mid-plane cross-section in the strip frame, (along, normal distance from the
    rubber surface): (T, V) polygon vertices, or (T, 1) the centre for a cylinder."""
    return boundary_from_pose(roll.config.prism, roll.theta_rad[:, Finger.SENSING],
                              roll.palm_width_m, roll.object_pos_m, roll.object_quat_xyzw)


def boundary_from_pose(obj, theta_sensing_rad, palm_width_m, object_pos_m, object_quat_xyzw
                       ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`boundary_in_strip_frame` from arrays: the sensing finger's angle (T,), the palm
    width (T,), the object's link-frame position (T, 3) and quaternion x, y, z, w (T, 4)."""
    from scipy.spatial.transform import Rotation

    xz = np.zeros((1, 2)) if obj.is_cylinder else obj.polygon_xz()
    local = np.stack([xz[:, 0], np.zeros(len(xz)), xz[:, 1]], axis=1)  # (V, 3) object frame
    rot = Rotation.from_quat(np.atleast_2d(object_quat_xyzw)).as_matrix()  # (T, 3, 3)
    world = np.einsum("tij,vj->tvi", rot, local) + np.atleast_2d(object_pos_m)[:, None, :]
    origin, frame = surface_frames(np.atleast_1d(theta_sensing_rad),
                                   np.atleast_1d(palm_width_m), Finger.SENSING)
    strip = np.einsum("tvi,tij->tvj", world - origin[:, None, :], frame)
    return strip[..., 2], strip[..., 0]


class StreamingSensor:
    """Causal sensing, one sample at a time: the raw reading at tick k from what is known at
    tick k only (joint states, the object's pose and the strip's normal force). The emulated
    E-TRoll's taxel stream and twin mode use it; over a whole roll it gives exactly what
    :func:`sense` gives (stages 0-3 and 2 are causal; only the paper's centred moving average,
    stage 7, is not, and it stays offline).

    ``rng`` draws the drift rates first and then each sample's noise, in the order
    :func:`sense` draws them."""

    def __init__(self, obj, array: BarometerArray | None = None,
                 calibration: Calibration | None = None, rng: np.random.Generator | None = None,
                 relaxation: bool = True, with_drift: bool = True,
                 rate_hz: float | None = None) -> None:
        from urdf.spec import resolve_object

        if array is None or calibration is None:
            array, calibration = unit()
        self.obj = resolve_object(obj)
        self.array, self.calibration, self.rng = array, calibration, rng
        p = array.params
        self.rate_hz = float(rate_hz or p.sample_rate_hz)
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.k = 0
        r, tau = p.relaxation_fraction, p.relaxation_tau_s
        self._relax = relaxation and r > 0
        # stage 3 as in twin.sensor.relax: the same first-order low-pass (scipy.signal.lfilter),
        # its state carried from tick to tick
        decay = math.exp(-1.0 / (self.rate_hz * tau)) if self._relax else 0.0
        if self._relax:  # import it now: ~0.4 s, which a real-time loop cannot pay mid-run
            from scipy import signal  # noqa: F401
        self._ba = ([1.0 - decay], [1.0, -decay])
        self._zi = np.zeros((1, p.n_taxels))  # filter state, Pa
        self._drift_rate = None
        if with_drift and rng is not None:
            self._drift_rate = rng.normal(0.0, p.drift_sd_pa_per_s, size=p.n_taxels)

    def step(self, theta_sensing_rad: float, palm_width_m: float, object_pos_m,
             object_quat_xyzw, strip_force_n: float) -> np.ndarray:
        """The raw chip output (n,) Pa of this tick; advances the sensor by one sample."""
        force = float(strip_force_n)
        if not math.isfinite(force) or force < 0:
            raise ValueError(f"strip force must be finite and >= 0 N, got {strip_force_n!r}")
        p = self.array.params
        pos = np.asarray(object_pos_m, dtype=float).reshape(1, 3)
        grid, q = line_loads(self.obj, p, [theta_sensing_rad], [palm_width_m], pos,
                             np.asarray(object_quat_xyzw, dtype=float).reshape(1, 4), [force])
        lo, hi = across_extent(float(pos[0, 1]), self.obj.height_m, p.strip_width_m)
        x = self.array.pressure_profile(grid, q, lo, hi)[0]
        if self._relax:
            from scipy import signal

            low, self._zi = signal.lfilter(*self._ba, x[None, :], axis=0, zi=self._zi)
            x = x - p.relaxation_fraction * low[0]
        if self._drift_rate is not None:
            x = x + self.k / self.rate_hz * self._drift_rate
        self.k += 1
        return self.array.digitize(x, self.rng)

    def calibrated(self, raw_pa: np.ndarray) -> np.ndarray:
        """Stage 5 on a raw reading: N."""
        return self.calibration.apply(raw_pa)
