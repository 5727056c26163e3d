"""The barometer model, stage by stage, against physics and the paper (not its own output)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from twin.sensor import (
    CALIBRATION_MASSES_KG,
    G_N_PER_KG,
    BarometerArray,
    BarometerParams,
    calibrate,
    circle_gap_profile,
    gap_profile,
    moving_average,
    relax,
    surface_pressure,
)

ARRAY = BarometerArray.default()
P = ARRAY.params


def gauge(array: BarometerArray, positions, forces, rng=None) -> np.ndarray:
    return array.read(np.asarray(positions, float), np.asarray(forces, float), rng) - \
        array.baselines_pa


# ------------------------------------------------------------------------ API
def test_public_api_shapes():
    from twin.sensor import BarometerArray as Imported

    b = Imported.default()
    out = b.read(np.array([[0.0, 0.0], [0.01, 0.002]]), np.array([0.2, 0.3]))
    assert out.shape == (12,) and b.centers_m.shape == (12,) and b.holes_m.shape == (12,)
    # holes sit off the package centres, each within its package
    off = b.holes_m - b.centers_m
    assert np.all(np.abs(off) > 0) and np.all(np.abs(off) < P.layout.package_length_m / 2)


@pytest.mark.parametrize("positions, forces, message", [
    ([[0.0, np.nan]], [0.2], "positions_m must be finite"),
    ([[0.0, 0.0]], [np.nan], "forces_n must be finite"),
    ([[0.0, 0.0]], [np.inf], "forces_n must be finite"),
    ([[0.0, 0.0], [0.01, 0.0]], [0.2, -0.1], r"forces_n must be >= 0.*-0.1 N"),
    # (2, K) with K = 3: reshape(-1, 2) would have made three wrong points of it
    ([[0.0, 0.01, 0.02], [0.0, 0.001, 0.002]], [0.1, 0.2, 0.3], r"transposed\? pass positions_m.T"),
    ([[0.0, 0.0], [0.01, 0.0]], [0.2], "2 positions but 1 forces"),
    ([[0.0, 0.0, 0.0]], [0.2], r"must be \(K, 2\)"),
    ([[0.0, 0.0]], [[0.2]], r"forces_n must be \(K,\)"),
])
def test_read_refuses_bad_point_loads(positions, forces, message):
    with pytest.raises(ValueError, match=message):
        ARRAY.read(np.array(positions, float), np.array(forces, float))


def test_read_accepts_one_load_as_a_pair_and_no_load():
    one = ARRAY.read(np.array([0.004, 0.001]), np.array(0.3))
    np.testing.assert_array_equal(one, ARRAY.read(np.array([[0.004, 0.001]]), np.array([0.3])))
    np.testing.assert_array_equal(ARRAY.read(np.zeros((0, 2)), np.zeros(0)), ARRAY.baselines_pa)


def test_zero_reading_with_no_contact():
    assert np.all(gauge(ARRAY, np.zeros((0, 2)), np.zeros(0)) == 0.0)
    noisy = gauge(ARRAY, np.zeros((0, 2)), np.zeros(0), np.random.default_rng(1))
    assert np.abs(noisy).max() < 6 * P.noise_pa


# ------------------------------------------------------------------------ stage 1
def test_asymmetry_hole_side_reads_more():
    """Same force, same distance from the package centre: the hole side reads more."""
    i = 6
    c, h = ARRAY.centers_m[i], ARRAY.holes_m[i]
    side = math.copysign(1.0, h - c)
    d = 2.0e-3
    near = gauge(ARRAY, [[c + side * d, 0.0]], [0.3])[i]
    far = gauge(ARRAY, [[c - side * d, 0.0]], [0.3])[i]
    assert near > 1.2 * far


def test_mirror_symmetry_without_hole_offset():
    lay = replace(P.layout, hole_offset_m=0.0)
    sym = BarometerArray(replace(P, layout=lay))
    for x in (0.0013, 0.007, 0.021):
        a = gauge(sym, [[x, 0.001]], [0.4])
        b = gauge(sym, [[-x, 0.001]], [0.4])
        np.testing.assert_allclose(a, b[::-1], atol=P.quantum_pa)


def test_load_spreads_between_neighbours():
    mid = (ARRAY.holes_m[5] + ARRAY.holes_m[6]) / 2
    r = gauge(ARRAY, [[mid, 0.0]], [0.5])
    assert r[5] > 0.2 * r.max() and r[6] > 0.2 * r.max()
    assert r[5] == pytest.approx(r[6], rel=1e-3)


def test_total_response_is_smooth_along_the_strip():
    """A load moved slowly along the strip: no gaps between taxels, no jumps."""
    xs = np.linspace(ARRAY.holes_m[1], ARRAY.holes_m[10], 2000)
    total = np.array([ARRAY.pressure_points([[x, 0.0]], [0.3]).sum() for x in xs])
    assert total.min() > 0.5 * total.max()
    step = np.abs(np.diff(total)).max()
    assert step < 0.01 * total.max()


def test_patch_closed_form_matches_point_quadrature():
    """An independent implementation: the same distributed load as many point loads."""
    lo, hi, cop = -0.010, 0.007, -0.0005  # a 17 mm face, centre of pressure off-centre
    ys = -0.01 + (np.arange(80) + 0.5) * 0.02 / 80  # midpoint rule
    xs = lo + (np.arange(680) + 0.5) * (hi - lo) / 680
    L, mid = hi - lo, (lo + hi) / 2
    dens = 1 + 12 * (cop - mid) * (xs - mid) / L**2  # trapezoid with that centroid
    w = np.outer(dens, np.ones_like(ys)).ravel()
    w = w / w.sum()
    pts = np.column_stack([np.repeat(xs, ys.size), np.tile(ys, xs.size)])
    ref = ARRAY.pressure_points(pts, w * 1.0)
    got = ARRAY.pressure_patches(lo, hi, cop, -0.01, 0.01, 1.0)
    np.testing.assert_allclose(got, ref, rtol=2e-3, atol=1e-4 * ref.max())


def test_point_patch_equals_point_load():
    got = ARRAY.pressure_patches(0.004, 0.004, 0.004, 0.001, 0.001, 0.3)
    np.testing.assert_allclose(got, ARRAY.pressure_points([[0.004, 0.001]], [0.3]), rtol=1e-12)


def test_face_reads_lower_than_edge_for_same_force():
    """Paper III-D: a flat face spreads the force, so its amplitude is lower than an edge's."""
    x = ARRAY.holes_m[6]
    edge = ARRAY.pressure_patches(x, x, x, -0.01, 0.01, 1.0).max()
    face = ARRAY.pressure_patches(x - 0.0087, x + 0.0087, x, -0.01, 0.01, 1.0).max()
    assert face < 0.6 * edge


# ------------------------------------------------------------------------ stage 0
def test_elastic_foundation_conserves_force_and_matches_wedge_closed_form():
    """A symmetric wedge (prism edge) with faces at phi to the strip: F = k w d^2 / tan(phi),
    loaded half-width d / tan(phi)."""
    grid = np.arange(-0.02, 0.02, 1e-5)
    phi = math.radians(30)
    gap = (np.abs(grid) * math.tan(phi))[None, :]
    k, w, f = P.foundation_modulus_n_m3, 0.02, 1.2
    q = surface_pressure(gap, np.array([f]), w, 1e-5, k)
    assert q.sum() * 1e-5 == pytest.approx(f, rel=1e-9)
    d = math.sqrt(f * math.tan(phi) / (k * w))
    half = (q[0] > 0).sum() * 1e-5 / 2
    assert half == pytest.approx(d / math.tan(phi), rel=0.02)


def test_flat_face_loads_uniformly():
    grid = np.linspace(-0.01, 0.01, 401)
    gap = np.where(np.abs(grid) <= 0.0086, 0.0, np.inf)[None, :]
    q = surface_pressure(gap, np.array([1.0]), 0.02, grid[1] - grid[0], 3e8)
    loaded = q[0][q[0] > 0]
    assert loaded.std() < 1e-9 * loaded.mean()


def test_gap_profile_of_square_and_circle():
    grid = np.linspace(-0.03, 0.03, 601)
    # a square face-down on the strip: zero gap over the face, nothing beyond
    sq = np.array([[-0.015, 0.0], [0.015, 0.0], [0.015, 0.03], [-0.015, 0.03]])
    g = gap_profile(sq[None, :, 0], sq[None, :, 1], grid)[0]
    assert np.all(g[np.abs(grid) < 0.0149] < 1e-12)
    assert np.all(np.isinf(g[np.abs(grid) > 0.0151]))
    # the same square turned 45 deg: a wedge, gap = |x| (faces at 45 deg)
    r = 0.015 * math.sqrt(2)
    dia = np.array([[0.0, 0.0], [r, r], [0.0, 2 * r], [-r, r]])
    g = gap_profile(dia[None, :, 0], dia[None, :, 1], grid)[0]
    inside = np.abs(grid) < r - 1e-4
    np.testing.assert_allclose(g[inside], np.abs(grid[inside]), atol=1e-12)
    c = circle_gap_profile(np.array([0.0]), 0.015, grid)[0]
    assert c[300] == 0.0 and c[330] == pytest.approx(0.015 - math.sqrt(0.015**2 - 0.003**2))


# ------------------------------------------------------------------------ stage 2
def test_linear_below_saturation_and_pinned_above():
    x = ARRAY.holes_m[4]
    f_sat = P.saturation_force_n
    forces = np.linspace(0.0, 0.95 * f_sat, 30)
    r = np.array([gauge(ARRAY, [[x, 0.0]], [f])[4] for f in forces])
    slope, intercept = np.polyfit(forces, r, 1)
    pred = slope * forces + intercept
    r2 = 1 - ((r - pred) ** 2).sum() / ((r - r.mean()) ** 2).sum()
    assert r2 > 0.9999
    assert slope == pytest.approx(P.gain_pa_per_n, rel=0.01)
    above = ARRAY.read(np.array([[x, 0.0]]), np.array([1.5 * f_sat]))
    assert above[4] == P.ceiling_pa


def test_quantisation_and_noise_levels():
    rng = np.random.default_rng(3)
    reads = np.array([ARRAY.read(np.array([[0.0, 0.0]]), np.array([0.2]), rng)
                      for _ in range(4000)])
    # on the quantum grid, and the noise sd as documented
    assert np.allclose(reads / P.quantum_pa, np.round(reads / P.quantum_pa), atol=1e-6)
    assert reads[:, 6].std() == pytest.approx(P.noise_pa, rel=0.08)


# ------------------------------------------------------------------------ stage 3
def test_relaxation_of_a_held_load():
    """A step held 8 s creeps down by r (1 - exp(-t / tau)); after release it undershoots."""
    fs = 45.0
    t = np.arange(int(16 * fs)) / fs
    x = np.where(t < 8.0, 1000.0, 0.0)[:, None]
    y = relax(x, P, fs)
    k = int(8 * fs) - 1
    expected = P.relaxation_fraction * (1 - math.exp(-t[k] / P.relaxation_tau_s))
    assert 1 - y[k, 0] / 1000.0 == pytest.approx(expected, rel=0.03)
    assert 0.02 < 1 - y[k, 0] / 1000.0 < 0.035  # sources: 2.4-2.6 % over 8 s
    assert -0.035 < y[k + 2, 0] / 1000.0 < 0  # released: undershoots within -3 %
    off = replace(P, relaxation_fraction=0.0)
    np.testing.assert_array_equal(relax(x, off, fs), x)


# ------------------------------------------------------------------------ stage 5
def test_calibration_like_the_paper():
    unit = BarometerArray.manufactured(P, np.random.default_rng(5))
    cal = calibrate(unit, np.random.default_rng(6))
    assert cal.masses_kg == (7.75e-3, 19.04e-3, 29.70e-3)
    assert np.all(cal.r_squared > 0.999)
    # the weight sits on the package centre, 0.6 mm from the hole: expected slope is the gain
    # times the kernel there (independent closed form)
    s = P.fwhm_along_m / (2 * math.sqrt(2 * math.log(2)))
    d = P.layout.hole_offset_m
    r = P.dip_width_ratio
    kern = (1 + P.dip_fraction) * math.exp(-d * d / (2 * s * s)) - \
        P.dip_fraction * math.exp(-d * d / (2 * s * s * r * r))
    np.testing.assert_allclose(cal.slope_pa_per_n, unit.gains * P.gain_pa_per_n * kern,
                               rtol=0.01)
    # calibrated reading of a centred weight gives its weight back
    w = CALIBRATION_MASSES_KG[1] * G_N_PER_KG
    raw = unit.read(np.array([[unit.centers_m[3], 0.0]]), np.array([w]))
    assert cal.apply(raw)[3] == pytest.approx(w, rel=0.01)


# ------------------------------------------------------------------------ stages 6, 7
def test_faulty_base_taxel_and_used_channels():
    assert P.n_taxels == 12 and P.used_channels == tuple(range(1, 11))
    assert 0 in P.faulty_channels and 0 not in P.used_channels


def test_moving_average_is_a_centred_mean_of_20():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 3))
    y = moving_average(x, 20)
    # interior: the mean of samples k-10 .. k+9 (scipy's centring for an even window)
    ref = np.array([x[k - 10:k + 10].mean(axis=0) for k in range(10, 290)])
    np.testing.assert_allclose(y[10:290], ref, atol=1e-12)


def test_other_arrays_fit_the_same_model():
    p16 = BarometerParams.strip(16, 6e-3)
    b = BarometerArray(p16)
    assert b.read(np.array([[0.0, 0.0]]), np.array([0.2])).shape == (16,)
    assert len(p16.used_channels) == 14
