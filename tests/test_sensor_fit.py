"""twin.sensorfit and ``etroll sensor fit|show``: a strip characterised from a probe recording.

Round trips: recordings synthesised with known parameters (not the twin's defaults: other
pitches and taxel counts, per-taxel hole offsets, gains, widths, relaxation), with the chip's
noise and quantum, load-cell noise and saturating presses, by forward models independent of
the fitter: the project's own twin.sensor for the Gaussian strips, and a separate numpy model
(its own kernels and relaxation recursion) written here for the others. The fit must recover
them within the issue's tolerances, pick the kernel family the data came from, and write a
params file the twin loads and senses with as the parameters say.
"""

from __future__ import annotations

import argparse
import json
import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from common.cli import CliError, Parser
from twin import sensorfit
from twin.sensorfit import Recording, fit_recording, read_recording, write_recording

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "probe_recording.csv"

# What docs/strip.md and docs/sensor_fit.md claim the fit recovers from these strips (centres
# within 0.001 mm, widths within 0.2 %, gains within 0.08 %), with the margin their noise
# needs (several sds of the fit); the issue (#13) asked only 0.2 mm, 0.3 mm, 5 % and 5 %.
CENTRE_TOL_MM = 0.005
HOLE_TOL_MM = 0.05
WIDTH_REL_TOL = 0.005
GAIN_REL_TOL = 0.005


# ------------------------------------------------------------------------- a probe rig
def rig(packages_mm: np.ndarray, holes_mm: np.ndarray, rate_hz: float, step_mm: float = 1.0,
        forces=(0.3, 0.6), holds=(1, -2), saturate=(), sat_force: float = 1.6):
    """(t s, x mm, force N): presses every ``step_mm`` from 10 mm before the first package to
    10 mm after the last, alternating ``forces``; 8 s holds on the holes of ``holds``; strong
    presses on the holes of ``saturate``."""
    parts = []

    def press(x, f, hold_s):
        n_rest, n_ramp, n_hold = (int(round(s * rate_hz)) for s in (0.35, 0.2, hold_s))
        prof = np.concatenate([np.zeros(n_rest), np.linspace(0, 1, n_ramp, endpoint=False),
                               np.ones(n_hold), np.linspace(1, 0, n_ramp, endpoint=False)])
        parts.append((np.full(prof.size, x), prof * f))

    for j, x in enumerate(np.arange(packages_mm[0] - 10, packages_mm[-1] + 10 + 1e-9, step_mm)):
        press(x, forces[j % len(forces)], 0.6)
    for k in holds:
        press(holes_mm[k], 0.5, 8.0)
    for k in saturate:
        press(holes_mm[k], sat_force, 0.6)
    press(packages_mm[0] - 10, 0.0, 1.0)
    x = np.concatenate([p[0] for p in parts])
    f = np.concatenate([p[1] for p in parts])
    return np.arange(x.size) / rate_hz, x, f


def independent_strip(t, x_mm, load, holes_mm, gains, baselines, fwhm_mm, family, shape,
                      dip, r, tau, rng, noise=5.0, quantum=0.16, ceiling=110_000.0,
                      drift_pa_per_min=None):
    """A strip's readings, written here (not the fitter's code): kernel, relaxation by its
    recursion, baseline (drifting linearly about the mid-time), noise, ceiling, quantum."""
    u = x_mm[:, None] - holes_mm[None, :]

    def shape_fn(v, w):
        if family == "gaussian":
            return np.exp(-np.log(2) * (2 * v / w) ** 2)
        if family == "student_t":  # half maximum at |v| = w / 2
            c = 4 * (2 ** (2 / (shape + 1)) - 1)
            return (1 + c * (v / w) ** 2) ** (-(shape + 1) / 2)
        return 2.0 ** (-np.abs(2 * v / w) ** shape)  # generalised Gaussian

    k = (1 + dip) * shape_fn(u, fwhm_mm) - dip * shape_fn(u, 2.5 * fwhm_mm)
    clean = k * load[:, None] * gains[None, :]
    low = np.zeros(len(holes_mm))
    relaxed = np.empty_like(clean)
    prev = t[0]
    for j in range(t.size):
        a = math.exp(-(t[j] - prev) / tau) if j else math.exp(-(t[1] - t[0]) / tau)
        low = a * low + (1 - a) * clean[j]
        relaxed[j] = clean[j] - r * low
        prev = t[j]
    y = relaxed + baselines[None, :] + rng.normal(0, noise, clean.shape)
    if drift_pa_per_min is not None:
        y += (t - 0.5 * (t[0] + t[-1]))[:, None] / 60.0 * drift_pa_per_min
    return np.round(np.minimum(y, ceiling) / quantum) * quantum


def check_recovery(fit, holes_mm, offsets_mm, gains, fwhm_mm, dead=()):
    b = fit.best_fit
    live = fit.live
    assert sorted(fit.dead) == sorted(dead)
    assert np.abs(b.centres_mm - holes_mm[live]).max() < CENTRE_TOL_MM
    assert np.abs(fit.hole_offsets_mm - offsets_mm[live]).max() < HOLE_TOL_MM
    assert abs(b.fwhm_mm / fwhm_mm - 1) < WIDTH_REL_TOL
    assert np.abs(b.gains / gains[live] - 1).max() < GAIN_REL_TOL
    return {"centre_mm": float(np.abs(b.centres_mm - holes_mm[live]).max()),
            "hole_mm": float(np.abs(fit.hole_offsets_mm - offsets_mm[live]).max()),
            "fwhm_rel": abs(b.fwhm_mm / fwhm_mm - 1),
            "gain_rel": float(np.abs(b.gains / gains[live] - 1).max())}


# ------------------------------------------------------------------------- the strips
@pytest.fixture(scope="module")
def twelve():
    """Twelve taxels on the twin's 7.5 mm layout, sensed by the project's own model
    (twin.sensor) with per-taxel holes 0.5-1.6 mm off, other gains, a 5.2 mm kernel, 6 %
    relaxation with tau 1.6 s; taxel 0 dead (as the paper's); a rig frame 12.3 mm off the
    strip's; two saturating presses."""
    from twin.sensor import BarometerArray, relax
    from twin.taxels import unit

    rng = np.random.default_rng(13)
    base, _ = unit()
    bp = base.params
    params = replace(bp, fwhm_along_m=5.2e-3, relaxation_fraction=0.06, relaxation_tau_s=1.6)
    centres = bp.layout.centers_along_strip() * 1e3
    offsets = rng.uniform(0.5, 1.6, 12)
    rel = rng.uniform(0.8, 1.25, 12)
    holes = centres + offsets
    strip = BarometerArray(params, base.gains * rel, base.baselines_pa + rng.normal(0, 300, 12),
                           holes * 1e-3)
    t, x, f = rig(centres, holes, rate_hz=30, holds=(3, 8), saturate=(6,))
    pressure = np.array([strip.pressure_points(np.array([[xi * 1e-3, 0.0]]), np.array([fi]))
                         for xi, fi in zip(x, f, strict=True)])
    raw = strip.digitize(relax(pressure, params, 30.0), rng)
    raw[:, 0] = 101_000 + np.round(rng.normal(0, 5, t.size) / 0.16) * 0.16  # dead
    frame = 12.3
    rec = Recording("twelve", t, (x + frame) * 1e-3, raw,
                    force_n=f + rng.normal(0, 5e-4, f.size),
                    meta={"packages_mm": list(centres + frame)})
    truth = {"holes": holes + frame, "offsets": offsets, "gains": strip.gains * bp.gain_pa_per_n,
             "baselines": strip.baselines_pa, "fwhm": 5.2, "rel": rel, "strip": strip,
             "relaxation": (0.06, 1.6)}
    return rec, fit_recording(rec), truth


@pytest.fixture(scope="module")
def heavy():
    """Eight taxels at 6 mm with a Student-t kernel (nu 1.5, FWHM 4.6 mm, 2 % dip), 5 %
    relaxation with tau 2.2 s, one taxel saturating; the independent model."""
    rng = np.random.default_rng(7)
    packages = 20.0 + 6.0 * np.arange(8)
    offsets = rng.uniform(0.3, 1.5, 8)
    holes = packages + offsets
    gains = 6000 * rng.uniform(0.8, 1.2, 8)
    bases = 101_500 + rng.normal(0, 400, 8)
    t, x, f = rig(packages, holes, rate_hz=40, holds=(2, 5), saturate=(4,), sat_force=2.0)
    drift = rng.uniform(-80, 80, 8)  # Pa/min, the chips' (docs/sources.md: < 100 Pa/min)
    raw = independent_strip(t, x, f, holes, gains, bases, 4.6, "student_t", 1.5, 0.02, 0.05,
                            2.2, rng, drift_pa_per_min=drift)
    rec = Recording("heavy", t, x * 1e-3, raw, force_n=f + rng.normal(0, 5e-4, f.size),
                    meta={"packages_mm": list(packages)})
    truth = {"holes": holes, "offsets": offsets, "gains": gains, "baselines": bases,
             "fwhm": 4.6, "nu": 1.5, "relaxation": (0.05, 2.2), "drift": drift}
    return rec, fit_recording(rec), truth


# ------------------------------------------------------------------------- round trips
def test_a_gaussian_strip_is_recovered(twelve):
    rec, fit, truth = twelve
    acc = check_recovery(fit, truth["holes"], truth["offsets"], truth["gains"], truth["fwhm"],
                         dead=(0,))
    assert "no response above noise" in fit.dead[0]
    b = fit.best_fit
    assert fit.best == "gaussian"  # the data's own family, by BIC
    assert all(f.bic > b.bic for k, f in fit.families.items() if k != "gaussian")
    assert np.abs(b.baselines_pa - truth["baselines"][fit.live]).max() < 2.0
    assert abs(b.relax_fraction - truth["relaxation"][0]) < 0.005
    assert abs(b.relax_tau_s / truth["relaxation"][1] - 1) < 0.15
    assert fit.tau_identified
    assert abs(fit.pitch_mm - 7.5) < 0.1 and fit.orientation == 1
    assert fit.hole_reference == "packages"
    assert fit.quantum_pa == pytest.approx(0.16)
    assert np.median(fit.noise_pa[fit.live]) == pytest.approx(5.0, rel=0.1)
    assert abs(b.dip - 0.02) < 0.005
    assert np.median(b.r2) > 0.999
    assert np.all(b.rms_pa < 6.0)  # the noise (5 Pa) and nothing more
    assert np.isfinite(fit.ceiling_pa).any() and np.nanmax(fit.ceiling_pa) == 110_000.0
    # the sds say how far off the values are (no model error here): errors within 5 sd
    z_centre = (b.centres_mm - truth["holes"][fit.live]) / b.centres_mm_sd
    z_gain = (b.gains - truth["gains"][fit.live]) / b.gains_sd
    assert np.abs(z_centre).max() < 5 and np.abs(z_gain).max() < 5
    assert abs(b.fwhm_mm - truth["fwhm"]) < 5 * b.fwhm_mm_sd
    print("gaussian 12 taxels, max errors:", acc, "max |z| centres",
          float(np.abs(z_centre).max()), "gains", float(np.abs(z_gain).max()))


def test_the_heavier_tailed_family_is_picked_when_the_data_come_from_it(heavy):
    rec, fit, truth = heavy
    acc = check_recovery(fit, truth["holes"], truth["offsets"], truth["gains"], truth["fwhm"])
    assert fit.best == "student_t"
    b = fit.best_fit
    assert b.shape == pytest.approx(truth["nu"], rel=0.15)
    assert fit.families["gaussian"].bic - b.bic > 100
    assert abs(b.relax_fraction - truth["relaxation"][0]) < 0.005
    assert abs(b.relax_tau_s / truth["relaxation"][1] - 1) < 0.15
    assert np.abs(b.drift_pa_per_s * 60 - truth["drift"]).max() < 3.0  # Pa/min
    assert np.abs(b.baselines_pa - truth["baselines"]).max() < 2.0  # at the mid-time
    # saturation: the taxel pressed at 2 N pins at the ceiling; those samples left out
    k = fit.live.index(4)
    assert fit.ceiling_pa[k] == 110_000.0 and fit.n_pinned[k] > 0
    assert fit.saturation_load()[k] == pytest.approx(
        (110_000 - truth["baselines"][4]) / truth["gains"][4], rel=0.05)
    # the twin's own kernel is fitted too and is worse, not selected
    assert fit.twin.bic > b.bic
    print("student-t 8 taxels, max errors:", acc)


def test_a_generalised_gaussian_sixteen_taxel_strip_is_recognised():
    """16 taxels at 4 mm, a sharp-peaked, heavy-tailed kernel (beta 1.3), no relaxation, no
    package positions (offsets only about the grid), sampled irregularly."""
    rng = np.random.default_rng(3)
    packages = 4.0 * np.arange(16)
    offsets = rng.uniform(-0.4, 0.4, 16)
    holes = packages + offsets
    gains = 5000 * rng.uniform(0.85, 1.15, 16)
    bases = 100_800 + rng.normal(0, 200, 16)
    t, x, f = rig(packages, holes, rate_hz=25, step_mm=0.8, holds=())
    t = t + rng.uniform(0, 0.01, t.size)  # jitter: not uniform, still increasing
    raw = independent_strip(t, x, f, holes, gains, bases, 3.6, "gen_gaussian", 1.3, 0.0,
                            0.0, 1.0, rng)
    fit = fit_recording(Recording("gg", t, x * 1e-3, raw, force_n=f))
    assert fit.best == "gen_gaussian"
    b = fit.best_fit
    assert b.shape == pytest.approx(1.3, rel=0.1)
    assert abs(b.fwhm_mm / 3.6 - 1) < WIDTH_REL_TOL
    assert np.abs(b.centres_mm - holes).max() < CENTRE_TOL_MM
    assert np.abs(b.gains / gains - 1).max() < GAIN_REL_TOL
    assert abs(fit.pitch_mm - 4.0) < 0.05
    # without packages: the holes' scatter about a regular grid, mean zero
    assert fit.hole_reference == "grid"
    rel = offsets - np.polyval(np.polyfit(np.arange(16), offsets, 1), np.arange(16))
    assert np.abs(fit.hole_offsets_mm - rel).max() < HOLE_TOL_MM
    assert abs(b.relax_fraction) < 0.003
    assert not fit.tau_identified  # no relaxation: no time constant
    tw = fit.twin_params()
    assert tw["hole_offset_mm"] == pytest.approx(0.6) and math.isnan(tw["hole_offset_mm_sd"])
    assert tw["relaxation_tau_s"] == pytest.approx(2.5)


def test_a_depth_only_recording_gives_gains_in_pa_per_m(tmp_path):
    """Five taxels at 5 mm, the rig knows only the indentation (up to 0.6 mm); the response
    is linear in depth here, so the secant gain is the gain."""
    rng = np.random.default_rng(11)
    packages = 10.0 + 5.0 * np.arange(5)
    offsets = rng.uniform(0.2, 1.2, 5)
    holes = packages + offsets
    gains = 9e6 * rng.uniform(0.85, 1.15, 5)  # Pa/m: 9 kPa per mm
    bases = 102_000 + rng.normal(0, 300, 5)
    t, x, f = rig(packages, holes, rate_hz=30, forces=(0.3, 0.6))
    depth = f * 1e-3  # m
    raw = independent_strip(t, x, depth, holes, gains, bases, 4.8, "gaussian", None, 0.02,
                            0.04, 1.5, rng)
    rec = Recording("depth", t, x * 1e-3, raw, depth_m=depth - 2e-4 * (depth == 0),
                    meta={"packages_mm": list(packages)})
    fit = fit_recording(rec)
    assert fit.load_kind == "depth" and fit.gain_unit == "Pa/m"
    acc = check_recovery(fit, holes, offsets, gains, 4.8)
    assert fit.twin.gamma == pytest.approx(1.0, abs=0.03)
    assert fit.best == "gaussian"
    out = fit.save_params(tmp_path / "depth.toml")
    from twin.params import load_params

    array = load_params(out)  # the twin keeps its Pa/N: depth gives no force scale
    assert array.params.fwhm_along_m == pytest.approx(4.8e-3, rel=0.05)
    assert any("depth only" in n for n in tomllib.loads(out.read_text())["fit"]["notes"])
    print("depth 5 taxels, max errors:", acc)


def test_depth_with_a_superlinear_response_fits_its_exponent():
    rng = np.random.default_rng(5)
    packages = 6.0 * np.arange(4)
    holes = packages + 0.8
    gains = np.array([8e6, 7e6, 9e6, 7.5e6])  # secant gains at the deepest press, Pa/m
    t, x, f = rig(packages, holes, rate_hz=30, forces=(0.4, 0.8), holds=(1,))
    depth = f * 1e-3
    d_ref = depth.max()
    load = d_ref * (depth / d_ref) ** 1.9
    raw = independent_strip(t, x, load, holes, gains, np.full(4, 1.2e5), 5.0, "gaussian",
                            None, 0.02, 0.03, 2.0, rng, ceiling=2e5)
    fit = fit_recording(Recording("deep", t, x * 1e-3, raw, depth_m=depth))
    assert fit.twin.gamma == pytest.approx(1.9, abs=0.05)
    assert np.abs(fit.best_fit.gains / gains - 1).max() < GAIN_REL_TOL
    # baselines of 120 kPa are outside the twin's chip (30-110 kPa): said, and shifted
    tw = fit.twin_params()
    assert np.all(tw["baselines_pa"] < 110_000)
    assert any("outside the twin's chip range" in n for n in tw["notes"])


# ------------------------------------------------------------------------- the model
def test_the_default_kernel_is_the_twins():
    """The Gaussian with the twin's dip is the twin's response along the strip (twin.sensor),
    so the [sensor] fwhm means the same in both."""
    from twin.sensor import BarometerArray

    arr = BarometerArray.default()
    u = np.linspace(-12e-3, 12e-3, 97)
    got = np.array([arr.pressure_points(np.array([[arr.holes_m[5] + v, 0.0]]),
                                        np.array([1.0]))[5] for v in u])
    want = arr.params.gain_pa_per_n * arr.gains[5] * sensorfit.kernel(u * 1e3, 6.1)
    assert np.allclose(got, want, rtol=1e-9, atol=1e-9)
    assert sensorfit.effective_fwhm(4.0, "student_t", 2.0, dip=0.0) == pytest.approx(4.0)
    assert sensorfit.effective_fwhm(4.0, "gen_gaussian", 1.3, dip=0.0) == pytest.approx(4.0)


def test_relaxation_matches_the_twins_and_handles_irregular_sampling():
    from twin.sensor import BarometerParams, relax

    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1000, (300, 3))
    p = BarometerParams(relaxation_fraction=0.07, relaxation_tau_s=1.3)
    t = np.arange(300) / 45.0
    twin = relax(x, p, 45.0)
    assert np.allclose(sensorfit.relax_trace(x, t, 0.07, 1.3, 1 / 45.0), twin)
    assert np.allclose(sensorfit.relax_trace(x, t, 0.07, 1.3, None), twin)
    # irregular sampling (and a long recording: blocks of the vectorised filter), against the
    # recursion written out
    t = np.cumsum(rng.uniform(0.01, 0.2, 3000))
    x = rng.uniform(-500, 1000, (3000, 2))
    low, want = np.zeros(2), np.empty_like(x)
    for j in range(t.size):
        a = math.exp(-((t[j] - t[j - 1]) if j else np.median(np.diff(t))) / 0.4)
        low = a * low + (1 - a) * x[j]
        want[j] = x[j] - 0.07 * low
    assert np.allclose(sensorfit.relax_trace(x, t, 0.07, 0.4, None), want, rtol=1e-9,
                       atol=1e-9)


# ------------------------------------------------------------------------- into the twin
def test_the_params_file_loads_and_a_roll_senses_as_the_strip_does(twelve, tmp_path):
    from twin.params import apply_params_to_unit, load_params_sd
    from twin.procedure import PALM_STUDY
    from twin.roll import RollConfig, run_roll
    from twin.sensor import calibrate
    from twin.taxels import sense_roll, unit

    rec, fit, truth = twelve
    path = fit.save_params(tmp_path / "sensor.toml")
    data = tomllib.loads(path.read_text())
    assert set(data) == {"sensor", "fit"}
    array, cal = apply_params_to_unit(path)  # etroll roll / twin --params
    load_params_sd(path)  # the sds etroll augment --params-spread draws from
    from augment.params import CalibratedParams

    assert np.allclose(CalibratedParams.from_file(path).array().gains, array.gains)  # augment
    base, _ = unit()
    # the twin's strip is the probe's: gains (Pa/N at the hole), one hole offset, width,
    # relaxation, baselines; the dead taxel keeps the unit's gain and is marked
    absolute = array.gains * array.params.gain_pa_per_n
    assert np.abs(absolute[1:] / truth["gains"][1:] - 1).max() < GAIN_REL_TOL
    assert absolute[0] == pytest.approx(base.gains[0] * base.params.gain_pa_per_n)
    assert data["sensor"]["loaded"] == [False] + [True] * 11
    assert array.params.layout.hole_offset_m * 1e3 == pytest.approx(
        truth["offsets"][1:].mean(), abs=HOLE_TOL_MM)
    assert array.params.fwhm_along_m * 1e3 == pytest.approx(truth["fwhm"], rel=WIDTH_REL_TOL)
    assert array.params.relaxation_fraction == pytest.approx(0.06, abs=0.005)
    assert array.params.relaxation_tau_s == pytest.approx(1.6, rel=0.15)
    assert np.abs(array.baselines_pa[1:] - truth["baselines"][1:]).max() < 2.0
    # a roll sensed with the fitted strip follows the true strip, not the default unit
    roll = run_roll(RollConfig("cylinder"), PALM_STUDY)
    strip = truth["strip"]  # the true strip in the twin's frame, a hole per taxel
    real = sense_roll(roll, strip, calibrate(strip), noise=False).raw_pa
    fitted = sense_roll(roll, array, cal, noise=False).raw_pa
    default = sense_roll(roll, noise=False).raw_pa
    used = list(range(1, 11))

    def rms(a):
        return float(np.sqrt(np.mean((a[:, used] - real[:, used]) ** 2)))

    def rms_loaded(a):  # the response alone, baselines apart
        d = (a - a[0]) - (real - real[0])
        return float(np.sqrt(np.mean(d[:, used] ** 2)))

    print(f"roll raw rms against the true strip: fitted {rms(fitted):.1f} Pa, default "
          f"{rms(default):.1f} Pa; response only: {rms_loaded(fitted):.1f} against "
          f"{rms_loaded(default):.1f} Pa")
    assert rms(fitted) < 0.3 * rms(default)
    assert rms_loaded(fitted) < 0.6 * rms_loaded(default)
    # what is left is the holes' own scatter (the twin holds one offset for the strip): with
    # the fitted per-taxel offsets ([fit.taxels]) the twin's model reproduces the strip
    per_taxel = array.holes_m.copy()
    per_taxel[fit.live] = array.params.layout.centers_along_strip()[fit.live] + \
        np.asarray(data["fit"]["taxels"]["hole_offset_mm"]) * 1e-3
    exact = type(array)(array.params, array.gains, array.baselines_pa, per_taxel)
    assert rms(sense_roll(roll, exact, cal, noise=False).raw_pa) < 1.0  # Pa


# ------------------------------------------------------------------------- the command
def run(argv: list[str], capsys) -> tuple[int, str, str]:
    """``etroll ARGV`` with the sensor command registered, as etroll.cli.main runs it."""
    parser = Parser(prog="etroll")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sensorfit.register(sub)
    try:
        args = parser.parse_args(argv)
        code = int(args.func(args) or 0)
    except CliError as e:
        import sys

        sys.stderr.write(f"etroll {args.command}: error: {e}\n")
        code = 2
    except SystemExit as e:
        code = int(e.code)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_the_example_recording_is_small_and_valid():
    assert EXAMPLE.stat().st_size < 300_000
    rec = read_recording(EXAMPLE)
    assert rec.n_taxels == 8 and rec.load_kind == "force"
    assert rec.meta["packages_mm"] == pytest.approx(12.0 + 6.0 * np.arange(8))


def test_sensor_fit_writes_params_plot_and_json(tmp_path, capsys):
    from twin.params import apply_params_to_unit

    out, png = tmp_path / "sensor.toml", tmp_path / "fit.png"
    code, text, err = run(["sensor", "fit", str(EXAMPLE), "--out", str(out), "--plot",
                           str(png)], capsys)
    assert code == 0, err
    assert "selected (BIC)" in text and f"written to {out}" in text
    assert png.stat().st_size > 20_000 and png.read_bytes()[:4] == b"\x89PNG"
    apply_params_to_unit(out)
    fitd = tomllib.loads(out.read_text())["fit"]
    assert fitd["kernel_selected"] == "gaussian" and fitd["n_taxels"] == 8
    assert fitd["pitch_mm"] == pytest.approx(6.0, abs=0.05)
    # the example's truth (examples/make_probe_recording.py)
    assert fitd["taxels"]["hole_offset_mm"] == pytest.approx(
        [0.9, 1.3, 0.4, 1.1, 0.7, 1.4, 0.6, 1.0], abs=0.02)
    assert fitd["taxels"]["gain"] == pytest.approx(
        [6600, 5400, 7200, 5700, 6300, 5100, 7700, 6000], rel=0.01)
    code, text, err = run(["sensor", "fit", str(EXAMPLE), "--out", str(out), "--json",
                           "--force"], capsys)
    assert code == 0, err
    res = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert res["kernel_selected"] == "gaussian" and len(res["taxels"]) == 8
    assert res["written"] == [str(out)]
    # show: the file beside the twin's default model
    code, text, err = run(["sensor", "show", str(out)], capsys)
    assert code == 0, err
    assert "twin default" in text and "pitch (mm)" in text
    line = next(ln for ln in text.splitlines() if ln.startswith("kernel fwhm along"))
    assert "6.100" in line and "5.0" in line


def test_show_takes_a_calibrate_params_file_and_refuses_a_bad_one(tmp_path, capsys):
    ok = tmp_path / "calibrated.toml"
    ok.write_text("[sensor]\nhole_offset_mm = 1.0\nfwhm_along_mm = 6.0\n"
                  "relaxation_fraction = 0.03\ngains = [" + ", ".join(["1.1"] * 12) + "]\n"
                  "baselines_pa = [" + ", ".join(["103000.0"] * 12) + "]\n")
    code, text, _ = run(["sensor", "show", str(ok)], capsys)
    assert code == 0 and "1.000" in text and "0.600" in text
    bad = tmp_path / "bad.toml"
    bad.write_text(ok.read_text().replace("fwhm_along_mm = 6.0", "fwhm_along_mm = 99.0"))
    code, _, err = run(["sensor", "show", str(bad)], capsys)
    assert code == 2
    assert err.strip().count("\n") == 0 and "fwhm_along_mm" in err


def _csv(tmp_path, name: str, text: str) -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def _good_rows(n: int = 40) -> list[str]:
    rows = []
    for i in range(n):
        f = 0.5 if (i // 5) % 2 else 0.0
        rows.append(f"{i * 0.05:.2f},{0.001 * (i // 10):.4f},{f},{101000 + 100 * f:.1f},"
                    f"{101200 + 50 * f:.1f}")
    return rows


BAD = {
    "missing_x": ("t_s,force_n,p0_pa,p1_pa\n" + "\n".join(
        ",".join(r.split(",")[:1] + r.split(",")[2:]) for r in _good_rows()),
        "missing column x_m"),
    "wrong_names": ("t_s,x_m,force_n,pressure0,pressure1\n" + "\n".join(_good_rows()),
                    "unknown column 'pressure0'"),
    "mm_units": ("t_s,x_mm,force_n,p0_pa,p1_pa\n" + "\n".join(_good_rows()),
                 "give SI units (m): e.g. x_m"),
    "no_load": ("t_s,x_m,p0_pa,p1_pa\n" + "\n".join(
        ",".join(r.split(",")[:2] + r.split(",")[3:]) for r in _good_rows()),
        "missing column force_n or depth_m"),
    "nan": ("t_s,x_m,force_n,p0_pa,p1_pa\n" + "\n".join(
        r if i != 17 else r.rsplit(",", 1)[0] + ",nan" for i, r in enumerate(_good_rows())),
        "line 19: p1_pa is nan"),
    "not_a_number": ("t_s,x_m,force_n,p0_pa,p1_pa\n" + "\n".join(
        r if i != 3 else r.replace("101", "abc", 1) for i, r in enumerate(_good_rows())),
        "line 5: p0_pa = 'abc"),
    "time_backwards": ("t_s,x_m,force_n,p0_pa,p1_pa\n" + "\n".join(
        r if i != 9 else "0.10" + r[r.index(","):] for i, r in enumerate(_good_rows())),
        "line 11: t_s = 0.1 s after 0.4 s"),
    "one_taxel": ("t_s,x_m,force_n,p0_pa\n" + "\n".join(
        r.rsplit(",", 1)[0] for r in _good_rows()), "one taxel column"),
    "gap_in_taxels": ("t_s,x_m,force_n,p0_pa,p2_pa\n" + "\n".join(_good_rows()),
                      "p1_pa is missing"),
    "never_touches": ("t_s,x_m,force_n,p0_pa,p1_pa\n" + "\n".join(
        ",".join(r.split(",")[:2] + ["0.0"] + r.split(",")[3:]) for r in _good_rows()),
        "the probe never touches"),
    "ragged": ("t_s,x_m,force_n,p0_pa,p1_pa\n" + "\n".join(
        r if i != 4 else r + ",1" for i, r in enumerate(_good_rows())),
        "line 6: 6 values, the header has 5 columns"),
    "empty": ("", "empty recording"),
    "dead_strip": ("t_s,x_m,force_n,p0_pa,p1_pa\n" + "\n".join(
        ",".join(r.split(",")[:3] + ["101000.0", "101200.0"]) for r in _good_rows()),
        "the fit needs at least two"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_recording_is_one_line_exit_2_and_nothing_written(case, tmp_path, capsys):
    text, message = BAD[case]
    src = _csv(tmp_path, "rec.csv", text)
    code, out, err = run(["sensor", "fit", src, "--out", str(tmp_path / "s.toml"), "--plot",
                          str(tmp_path / "f.png")], capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2
    assert len(lines) == 1 and lines[0].startswith("etroll sensor: error: "), err
    assert message in lines[0], lines[0]
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.csv"]


def test_outputs_are_checked_before_the_fit(tmp_path, capsys, monkeypatch):
    def boom(*a, **k):
        raise AssertionError("the fit ran before the outputs were checked")

    monkeypatch.setattr(sensorfit.commands, "fit_recording", boom)  # where the command looks
    old = tmp_path / "old.toml"
    old.write_text("x")
    for argv, message in [
        (["--out", str(old)], "old.toml exists; pass --force to replace it"),
        (["--out", str(tmp_path / "s.txt")], "unsupported format .txt; use .toml"),
        (["--out", str(tmp_path / "s.toml"), "--plot", str(tmp_path / "f.jpg")],
         "unsupported format .jpg; use .png"),
        (["--out", str(tmp_path / "s.toml"), "--packages-mm", "1,x"], "--packages-mm"),
    ]:
        code, _, err = run(["sensor", "fit", str(EXAMPLE), *argv], capsys)
        assert code == 2 and message in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.toml"]


def test_hdf5_holds_the_same_columns(tmp_path):
    import h5py

    rec = read_recording(EXAMPLE)
    path = tmp_path / "rec.h5"
    with h5py.File(path, "w") as f:
        f["t_s"], f["x_m"], f["force_n"] = rec.t_s, rec.x_m, rec.force_n
        for i in range(rec.n_taxels):
            f[f"p{i}_pa"] = rec.p_pa[:, i]
        f.attrs["packages_mm"] = rec.meta["packages_mm"]
    again = read_recording(path)
    assert np.array_equal(again.p_pa, rec.p_pa) and np.array_equal(again.t_s, rec.t_s)
    assert again.meta == rec.meta
    with h5py.File(path, "a") as f:
        f["p1_pa"][5] = np.nan
    with pytest.raises(ValueError, match="row 6: p1_pa is nan"):
        read_recording(path)


def test_written_recordings_read_back(tmp_path):
    rec = read_recording(EXAMPLE)
    path = write_recording(tmp_path / "copy.csv", rec.t_s, rec.x_m, rec.p_pa,
                           force_n=rec.force_n, meta=rec.meta, comment="a copy")
    again = read_recording(path)
    assert np.allclose(again.p_pa, rec.p_pa) and np.allclose(again.x_m, rec.x_m)
    assert again.meta["packages_mm"] == pytest.approx(rec.meta["packages_mm"])


def test_register_adds_fit_and_show():
    parser = argparse.ArgumentParser(prog="etroll")
    sub = parser.add_subparsers(dest="command", parser_class=Parser)
    sensorfit.register(sub)
    args = parser.parse_args(["sensor", "fit", "r.csv", "--out", "s.toml"])
    assert args.func is sensorfit.cmd_sensor_fit and args.plot is None
    args = parser.parse_args(["sensor", "show", "s.toml"])
    assert args.func is sensorfit.cmd_sensor_show


def test_an_unreadable_recording_is_one_line_exit_2(tmp_path, capsys, monkeypatch):
    """An unreadable CSV raised PermissionError (a traceback). As root every file is
    readable, so the refusal is driven through the access check itself."""
    import os

    src = Path(_csv(tmp_path, "rec.csv", "t_s,x_m,force_n,p0_pa,p1_pa\n"
                    + "\n".join(_good_rows())))
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: os.fspath(p) != str(src)
                        and real_access(p, mode, **kw))
    code, _, err = run(["sensor", "fit", str(src), "--out", str(tmp_path / "s.toml")], capsys)
    assert code == 2 and err.strip() == f"etroll sensor: error: {src}: permission denied", err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.csv"]
