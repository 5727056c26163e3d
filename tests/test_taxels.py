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


def test_edge_peaks_are_wider_than_face_peaks(hexagon_rolls):
    face_w, edge_w = [], []
    for r in hexagon_rolls:
        grid, q = roll_line_loads(r, BarometerParams())
        loaded = (q > 0).sum(axis=1) * (grid[1] - grid[0])
        tr = sense_roll(r, noise=False, relaxation=False)
        for c in tr.used_channels:
            y = tr.calibrated_n[:, c]
            peaks, _ = find_peaks(y, height=0.05, prominence=0.02)
            if peaks.size == 0:
                continue
            widths = peak_widths(y, peaks, rel_height=0.5)[0]
            for p, w in zip(peaks, widths, strict=True):
                (face_w if loaded[p] > 0.5 * HEX_SIDE_M else edge_w).append(w)
    assert len(face_w) >= 3 and len(edge_w) >= 10
    assert np.median(edge_w) > 5 * np.median(face_w)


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
