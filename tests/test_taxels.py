"""The taxel pipeline on simulated rolls: edges against faces (paper Figs. 10-11)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import find_peaks, peak_widths

from twin.roll import RollConfig, run_roll
from twin.sensor import BarometerParams
from twin.taxels import roll_line_loads, sense_roll, unit

HEX_SIDE_M = 0.030 / np.sqrt(3)


@pytest.fixture(scope="module")
def hexagon_rolls():
    poses = [(0.002, 0.2), (-0.004, 0.5), (0.006, 0.9)]
    return [run_roll(RollConfig("hexagon", x0_m=x, angle0_rad=a, seed=i))
            for i, (x, a) in enumerate(poses)]


def _vertex_changes(roll) -> np.ndarray:
    """Samples at which the physics' strip contact moves from one vertex (edge of the prism) to
    the next: the moments a face lands on the strip. From the physics alone: the contact
    centroid in the object's frame, nearest polygon vertex."""
    from scipy.spatial.transform import Rotation

    p = roll.contact_centroid_world_m[:, 0]
    ok = np.isfinite(p[:, 0])
    rot = Rotation.from_quat(roll.object_quat_xyzw).as_matrix()
    local = np.einsum("tji,tj->ti", rot, p - roll.object_pos_m)  # object frame
    v = roll.config.prism.polygon_xz()
    dist = np.hypot(local[:, 0, None] - v[:, 0], local[:, 2, None] - v[:, 1])
    nearest = np.argmin(dist, axis=1)
    assert np.median(dist.min(axis=1)[ok]) < 2e-3  # pivoting on a vertex most of the time
    return np.flatnonzero(ok[1:] & ok[:-1] & (nearest[1:] != nearest[:-1])) + 1


@pytest.mark.parametrize("name", ["hexagon", "square", "triangle", "pentagon"])
def test_edge_peaks_are_wider_than_face_peaks(name):
    """Paper Fig. 11: an edge the object pivots on makes a wide peak, a face landing a brief
    one. Peaks are labelled from the physics (a peak within 0.25 s of the contact passing to
    the next vertex is a face peak), widths measured on the model's traces."""
    from twin.roll import initial_pose

    face_s, edge_s = [], []
    for seed in (0, 1):
        x0, a0 = initial_pose(name, seed)
        roll = run_roll(RollConfig(name, x0_m=x0, angle0_rad=a0, seed=seed))
        changes = _vertex_changes(roll)
        assert changes.size >= 2  # the roll passes over at least one face each way
        tr = sense_roll(roll, noise=False, relaxation=False)
        for c in tr.used_channels:
            y = tr.calibrated_n[:, c]
            peaks, _ = find_peaks(y, height=0.05, prominence=0.02)
            if peaks.size == 0:
                continue
            widths = peak_widths(y, peaks, rel_height=0.5)[0] / roll.rate_hz
            for p, w in zip(peaks, widths, strict=True):
                at_face = np.abs(changes - p).min() <= 0.25 * roll.rate_hz
                (face_s if at_face else edge_s).append(w)
    assert len(face_s) >= 3 and len(edge_s) >= 3
    assert np.median(edge_s) > 5 * np.median(face_s)
    assert np.median(edge_s) > 1.0  # s: an edge pivots for seconds at 5.65 deg/s


def test_force_from_physics_is_conserved_by_the_foundation(hexagon_rolls):
    r = hexagon_rolls[0]
    grid, q = roll_line_loads(r, BarometerParams())
    np.testing.assert_allclose(q.sum(axis=1) * (grid[1] - grid[0]),
                               r.strip_contacts[..., 2].sum(axis=1), rtol=1e-9, atol=1e-12)


def test_traces_shapes_calibration_and_reproducibility(roll_of):
    r = roll_of("cylinder")
    a, b = sense_roll(r), sense_roll(r)
    assert a.raw_pa.shape == (r.samples, 12) and a.calibrated_n.shape == (r.samples, 12)
    np.testing.assert_array_equal(a.raw_pa, b.raw_pa)  # noise seeded by the roll's seed
    _, cal = unit()
    assert np.all(cal.r_squared > 0.999)
    # every used taxel sees the rolling cylinder (it passes over each of the middle ten)
    peaks = a.filtered_n[:, list(a.used_channels)].max(axis=0)
    assert np.all(peaks > 0.1)


def test_relaxation_can_be_switched_off(roll_of):
    r = roll_of("cylinder")
    on = sense_roll(r, noise=False)
    off = sense_roll(r, noise=False, relaxation=False)
    assert not np.allclose(on.raw_pa, off.raw_pa)
    # creep lowers a held reading by at most a few percent
    ratio = on.calibrated_n.max() / off.calibrated_n.max()
    assert 0.95 < ratio <= 1.0


@pytest.mark.parametrize("name", ["hexagon", "cylinder"])
def test_streaming_sensor_is_causal_and_equals_the_offline_pipeline(name):
    """Tick by tick, from what is known at each tick, the raw readings equal the whole-roll
    pipeline's (same unit, same noise stream); a prefix does not depend on what follows."""
    from twin.roll import initial_pose
    from twin.seeds import roll_streams
    from twin.taxels import StreamingSensor

    x0, a0 = initial_pose(name, 3)
    r = run_roll(RollConfig(name, x0_m=x0, angle0_rad=a0, seed=3))
    offline = sense_roll(r)
    array, cal = unit()
    s = StreamingSensor(name, array, cal, np.random.default_rng(roll_streams(3, 0)[2]))
    raw = np.array([s.step(r.theta_rad[k, 0], r.palm_width_m[k], r.object_pos_m[k],
                           r.object_quat_xyzw[k], r.strip_contacts[k, :, 2].sum())
                    for k in range(r.samples)])
    np.testing.assert_array_equal(raw, offline.raw_pa)
    with pytest.raises(ValueError):
        s.step(1.5, 0.07, r.object_pos_m[0], r.object_quat_xyzw[0], float("nan"))
