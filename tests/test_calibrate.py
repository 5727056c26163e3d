"""twinmode.calibrate and ``etroll calibrate``: fitting the taxel model to a real strip.

Synthetic sessions (exact recovery): a palm study's sensor inputs, the "real" raw from a strip
with known per-taxel gains, baselines and a 1.0 mm hole offset (the twin's default: 0.6 mm)
plus the chip's noise; the "predicted" raw from the twin's unit. One end-to-end test mirrors a
run against the in-process emulated E-TRoll.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from twin.gripper import Finger, GripperState
from twin.params import apply_params_to_unit, load_params
from twin.procedure import PALM_STUDY
from twin.roll import RollConfig, run_roll
from twin.sensor import BarometerArray
from twin.taxels import across_extent, line_loads, sense, unit
from twinmode.calibrate import fit_sensor
from twinmode.mirror import SensorInputs

#: the "real" strip, relative to the twin's unit: 10-20 % gain spread, baseline offsets, the
#: hole 1.0 mm off the package centre
#: What the fit recovers from synthetic sessions (the twin's own model, the chip's 5 Pa noise),
#: as docs/twin_mode.md's calibration section claims it: the hole offset within 0.005 mm, the
#: gains within 0.5 %, the kernel's FWHM within 0.01 mm (several times the fit's sds: 0.001 mm,
#: 0.1 %).
HOLE_TOL_M = 0.005e-3
GAIN_TOL = 0.005
FWHM_TOL_M = 0.01e-3
TRUE_GAINS = np.array([1.12, 0.85, 1.18, 0.88, 1.15, 0.83, 1.19, 0.86, 1.13, 0.84, 1.17, 0.89])
TRUE_OFFSETS_PA = np.array([150, -220, 310, -90, 40, -260, 180, 120, -330, 270, -60, 200.0])
TRUE_HOLE_M = 1.0e-3


def true_strip(offsets: bool = True, fwhm_m: float | None = None) -> BarometerArray:
    base, _ = unit()
    p = base.params
    layout = replace(p.layout, hole_offset_m=TRUE_HOLE_M)
    params = replace(p, layout=layout, fwhm_along_m=fwhm_m or p.fwhm_along_m)
    return BarometerArray(params, base.gains * TRUE_GAINS,
                          base.baselines_pa + (TRUE_OFFSETS_PA if offsets else 0.0),
                          layout.holes_along_strip())


@functools.cache
def _roll(obj: str, x0_m: float):
    return run_roll(RollConfig(obj, x0_m=x0_m), PALM_STUDY)


def synthetic_session(obj: str, x0_m: float, seed: int, strip: BarometerArray,
                      noise: bool = True) -> dict:
    """A session dict as twinmode.mirror.replay returns it, with the "real" raw sensed by
    ``strip`` from the roll's own sensor inputs."""
    roll = _roll(obj, x0_m)
    base, cal = unit()
    p = base.params
    inputs = SensorInputs(roll.theta_rad[:, Finger.SENSING], roll.palm_width_m,
                          roll.object_pos_m, roll.object_quat_xyzw,
                          roll.strip_contacts[..., 2].sum(axis=1))
    d = inputs.as_dict()
    grid, q = line_loads(roll.config.prism, p, d["theta_sensing"], d["palm_width"],
                         d["object_pos"], d["object_quat"], d["strip_force"])
    ext = np.array([across_extent(float(y), roll.config.prism.height_m, p.strip_width_m)
                    for y in roll.object_pos_m[:, 1]])
    rng = np.random.default_rng(seed) if noise else None
    real = sense(q, grid, ext, strip, cal, rng, roll.rate_hz, with_drift=False).raw_pa
    predicted = sense(q, grid, ext, base, cal, None, roll.rate_hz, with_drift=False).raw_pa
    states = [GripperState(time_s=float(roll.t_s[k]), theta_rad=roll.theta_rad[k],
                           theta_dot_rad_s=roll.theta_dot_rad_s[k], torque_nm=roll.torque_nm[k],
                           palm_width_m=float(roll.palm_width_m[k]),
                           palm_width_rate_m_s=float(roll.palm_width_rate_m_s[k]))
              for k in range(roll.samples)]
    return {"name": f"{obj}-{seed}", "t": roll.t_s, "phase": roll.phase, "states": states,
            "phase_names": roll.phase_names, "real_raw": real, "predicted_raw": predicted,
            "inputs": inputs, "object_pos": roll.object_pos_m,
            "object_quat": roll.object_quat_xyzw, "x0_m": x0_m, "object": obj,
            "calibration": cal, "used_channels": p.used_channels, "rate_hz": roll.rate_hz,
            # the object poses are the roll's own: the track is known (what a session file
            # must say for the hole offset to be fitted)
            "placement_known": True}


@pytest.fixture(scope="module")
def sessions():
    strip = true_strip()
    return {"fit": synthetic_session("cylinder", 0.002, 1, strip),
            "holdout": synthetic_session("hexagon", -0.003, 2, strip)}


@pytest.fixture(scope="module")
def fitted(sessions):
    return fit_sensor([sessions["fit"]])


# ------------------------------------------------------------------------------ recovery
def test_the_fit_recovers_the_strip(fitted):
    r = fitted
    loaded = np.flatnonzero(r.loaded)
    assert len(loaded) >= 5  # the cylinder rolls over at least five taxels
    assert np.all(np.abs(r.gains[loaded] / TRUE_GAINS[loaded] - 1) <= GAIN_TOL)
    assert abs(r.hole_offset_m - TRUE_HOLE_M) <= HOLE_TOL_M
    assert abs(r.fwhm_along_m - unit()[0].params.fwhm_along_m) <= FWHM_TOL_M
    base = unit()[0].baselines_pa
    assert np.all(np.abs(r.baselines_pa - (base + TRUE_OFFSETS_PA)) < 5.0)  # every taxel
    assert np.all(r.gains[~r.loaded] == 1.0)  # not loaded: the unit's gain, said so
    assert np.all(np.isnan(r.gains_sd[~r.loaded]))
    # uncertainties from the Jacobian: finite and positive, the residual sd the chip's noise
    assert 0 < r.sd["hole_offset_m"] < 0.1e-3 and np.all(r.gains_sd[loaded] > 0)
    assert np.all(np.isfinite(r.baselines_pa_sd))
    assert 4.0 < r.residual_sd_pa < 6.0
    assert r.after["combined"]["nrmse"] < 0.5 * r.before["combined"]["nrmse"]


@pytest.mark.parametrize("offsets", [True, False], ids=["baseline-offsets", "unit-baselines"])
def test_the_fit_at_least_halves_the_error_on_a_holdout(sessions, fitted, offsets):
    """On another object and noise seed, not fitted; with the unit's baselines the gain is
    all from the gains and the hole offset."""
    if offsets:
        r, holdout = fitted, sessions["holdout"]
    else:
        strip = true_strip(offsets=False)
        r = fit_sensor([synthetic_session("cylinder", 0.002, 1, strip)])
        holdout = synthetic_session("hexagon", -0.003, 2, strip)
    ev = r.evaluate(holdout)
    # the target: the held-out NRMSE at least halved
    assert ev["after"]["nrmse"] <= 0.5 * ev["before"]["nrmse"], ev
    assert len(ev["after"]["nrmse_per_channel"]) == 12


def test_a_wider_kernel_is_recovered():
    strip = true_strip(fwhm_m=7.5e-3)
    r = fit_sensor([synthetic_session("cylinder", 0.002, 3, strip)])
    assert abs(r.fwhm_along_m - 7.5e-3) <= FWHM_TOL_M
    assert abs(r.hole_offset_m - TRUE_HOLE_M) <= HOLE_TOL_M


def test_nan_samples_are_skipped(sessions):
    s = dict(sessions["fit"])
    real = s["real_raw"].copy()
    real[:15] = np.nan  # the live twin's ticks before the first taxel sample
    real[np.random.default_rng(0).random(real.shape) < 0.05] = np.nan
    s["real_raw"] = real
    r = fit_sensor([s])
    used = list(r.channels)
    # every finite sample of the ticks on which the real strip (a used taxel 200 Pa above its
    # rest) and the twin's (its force) agree about the contact
    force = s["inputs"].strip_force_n
    rest = np.nanmedian(real[15:40], axis=0)
    with pytest.warns(RuntimeWarning, match="All-NaN"):  # the first 15 ticks: no sample
        real_loaded = np.nan_to_num(np.nanmax(real[:, used] - rest[used], axis=1)) > 200.0
    agree = real_loaded == (force > 0)
    assert 0.5 * np.isfinite(real[:, used]).sum() < r.n_samples
    assert r.n_samples == int(np.isfinite(real[agree][:, used]).sum())
    loaded = np.flatnonzero(r.loaded)
    assert np.all(np.abs(r.gains[loaded] / TRUE_GAINS[loaded] - 1) <= GAIN_TOL)
    assert abs(r.hole_offset_m - TRUE_HOLE_M) <= HOLE_TOL_M
    assert math.isfinite(r.after["combined"]["nrmse"])


def _lagged(session: dict, samples: int) -> dict:
    """The session with its real stream arriving ``samples`` ticks late."""
    real = session["real_raw"]
    out = np.full_like(real, np.nan)
    out[samples:] = real[:-samples]
    return {**session, "real_raw": out}


def test_a_late_stream_is_aligned_and_the_strip_recovered_as_without_the_lag(sessions, fitted):
    """While the strip rolls a time lag looks like a hole offset; the fit chooses the lag with
    the offset and finds the same strip as on the stream that was not late."""
    rate = sessions["fit"]["rate_hz"]
    r = fit_sensor([_lagged(sessions["fit"], 3)])
    assert r.lags_s == [pytest.approx(3 / rate)] and r.lags_on_bound == [False]
    assert fitted.lags_s == [0.0]
    assert abs(r.hole_offset_m - fitted.hole_offset_m) < 0.01e-3
    np.testing.assert_allclose(r.gains[r.loaded], fitted.gains[fitted.loaded], rtol=0.005)
    assert "alignment" in r.table() and "alignment" not in fitted.table()


def test_an_alignment_beyond_what_the_hardware_can_lag_is_said(sessions):
    from twinmode.calibrate import MAX_LAG_S

    rate = sessions["fit"]["rate_hz"]
    bound = round(MAX_LAG_S * rate)
    r = fit_sensor([_lagged(sessions["fit"], 3 * bound)])
    assert r.lags_s == [pytest.approx(bound / rate)] and r.lags_on_bound == [True]
    assert "(on its bound)" in r.table()


def test_the_hole_stays_in_its_package_and_a_fit_on_the_bound_is_not_identified():
    """A strip whose holes sit 2 mm off centre cannot be a BMP280's (a 2.5 mm long package): the
    fit stops at the package's edge and says the offset is not identified."""
    from twinmode.calibrate import PACKAGE_HALF_LENGTH_M

    base, _ = unit()
    layout = replace(base.params.layout, hole_offset_m=2.0e-3)
    far = BarometerArray(replace(base.params, layout=layout), base.gains * TRUE_GAINS,
                         base.baselines_pa, layout.holes_along_strip())
    r = fit_sensor([synthetic_session("cylinder", 0.002, 1, far)])
    assert r.hole_offset_m == pytest.approx(PACKAGE_HALF_LENGTH_M, abs=1e-6)
    assert r.not_identified["hole_offset_m"] == "on its bound"
    assert "hole_offset_m" not in r.identified()
    assert "hole offset (mm)" in r.table() and "(not identified: on its bound)" in r.table()


def test_what_the_data_identify_is_said(fitted):
    """Exact synthetic data identify every strip parameter and the loaded taxels' gains; the
    taxels never loaded are not identified (their gains held at 1)."""
    ident = fitted.identified()
    for name in ("hole_offset_m", "fwhm_along_m", "relaxation_fraction"):
        assert name in ident, fitted.not_identified
    for c in range(12):
        assert (f"taxel {c + 1} gain" in ident) == bool(fitted.loaded[c])
    held = fit_sensor([synthetic_session("cylinder", 0.002, 1, true_strip())], fit_tau=False)
    assert held.not_identified["relaxation_tau_s"].startswith("held")
    assert "relaxation_tau_s" not in held.identified()


def test_residuals_correlated_in_time_widen_the_sd():
    """AR(1) noise (rho 0.8, sd 5 Pa) in place of white noise of the same sd: the sd of the hole
    offset grows by sqrt((1 + rho) / (1 - rho)) = 3, and still covers the error."""
    strip = true_strip()
    clean = synthetic_session("cylinder", 0.002, 1, strip, noise=False)
    rng = np.random.default_rng(7)
    t, n = clean["real_raw"].shape
    rho, sd = 0.8, 5.0
    from scipy.signal import lfilter

    white = rng.normal(0.0, sd, (t, n))
    ar = lfilter([math.sqrt(1 - rho**2)], [1.0, -rho], rng.normal(0.0, sd, (t, n)), axis=0)
    fits = {}
    for name, noise in (("white", white), ("ar1", ar)):
        fits[name] = fit_sensor([{**clean, "real_raw": clean["real_raw"] + noise}], fit_tau=False)
    ratio = fits["ar1"].sd["hole_offset_m"] / fits["white"].sd["hole_offset_m"]
    assert 2.5 < ratio < 3.5, ratio
    assert abs(fits["ar1"].hole_offset_m - TRUE_HOLE_M) < 3 * fits["ar1"].sd["hole_offset_m"]


def test_the_default_prediction_is_the_twins(sessions, fitted):
    """"Before" recomputed from the inputs is what the twin predicted (to the chip's quantum)."""
    from twinmode.calibrate.model import default_prediction
    from twinmode.calibrate.sessions import prepare

    s = sessions["fit"]
    pred = default_prediction(prepare(s, unit()[0], 0), unit()[0])
    assert np.max(np.abs(pred - s["predicted_raw"])) < 0.1


# ------------------------------------------------------------------------------ params file
def test_params_round_trip(fitted, sessions, tmp_path):
    path = fitted.save_params(tmp_path / "params.toml")
    text = path.read_text()
    for key in ("hole_offset_mm", "fwhm_along_mm", "relaxation_fraction", "gains =",
                "baselines_pa =", "gains_sd", "hole_offset_mm_sd", "source", "fitted_on"):
        assert key in text
    base, _ = unit()
    array = load_params(path)
    assert np.allclose(array.gains, base.gains * fitted.gains, rtol=1e-6)
    assert np.allclose(array.baselines_pa, fitted.baselines_pa, atol=0.1)  # chip quantum
    assert np.allclose(array.holes_m, array.centers_m + fitted.hole_offset_m, atol=1e-9)
    assert array.params.fwhm_along_m == pytest.approx(fitted.fwhm_along_m, rel=1e-6)
    assert array.params.relaxation_fraction == pytest.approx(fitted.relaxation_fraction,
                                                             rel=1e-6)
    array2, cal = apply_params_to_unit(path)
    assert np.array_equal(array2.gains, array.gains) and cal.slope_pa_per_n.shape == (12,)
    # the twin with the fitted strip predicts the real strip (noise-free) on the holdout
    holdout = synthetic_session("hexagon", -0.003, 2, true_strip(), noise=False)
    ev = fitted.evaluate(holdout)
    assert ev["after"]["nrmse"] < 0.2 * ev["before"]["nrmse"]


def _write(tmp_path, fitted, edit) -> str:
    import tomllib

    path = fitted.save_params(tmp_path / "p.toml")
    data = tomllib.loads(path.read_text())
    edit(data["sensor"])
    lines = ["[sensor]"]
    for k, v in data["sensor"].items():
        lines.append(f"{k} = {json.dumps(v) if not isinstance(v, float) else repr(v)}"
                     .replace("NaN", "nan"))
    path.write_text("\n".join(lines) + "\n")
    return str(path)


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.update(gains=s["gains"][:11]), "gains needs 12 values"),
    (lambda s: s["gains"].__setitem__(3, -1.0), r"gains\[3\] = -1.0 outside"),
    (lambda s: s.update(hole_offset_mm=9.0), "hole_offset_mm = 9.0 outside"),
    (lambda s: s.update(fwhm_along_mm="wide"), "fwhm_along_mm must be a finite number"),
    (lambda s: s.update(relaxation_fraction=float("inf")), "relaxation_fraction must be a fin"),
    (lambda s: s.pop("baselines_pa"), "missing key .sensor. baselines_pa"),
    (lambda s: s["baselines_pa"].__setitem__(0, 5.0), r"baselines_pa\[0\] = 5.0 outside"),
    (lambda s: s.update(hole_offset=1.0), "unknown key .sensor. hole_offset"),
    (lambda s: s.update(gains_sd=[-1.0] * 12), "gains_sd must be >= 0"),
    (lambda s: s.update(loaded=[1] * 12), "loaded needs 12 true/false"),
])
def test_bad_params_values_name_the_key(tmp_path, fitted, edit, message):
    path = _write(tmp_path, fitted, edit)
    with pytest.raises(ValueError, match=message) as e:
        load_params(path)
    assert str(e.value).startswith(path) and "\n" not in str(e.value)


def test_a_broken_params_file_is_one_clear_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sensor\nhole_offset_mm = 1\n")
    with pytest.raises(ValueError, match="not a params TOML"):
        load_params(bad)
    with pytest.raises(ValueError, match="no such params file"):
        load_params(tmp_path / "missing.toml")
    (tmp_path / "other.toml").write_text("[plant]\nseed = 1\n")
    with pytest.raises(ValueError, match="unknown table"):
        load_params(tmp_path / "other.toml")


# ------------------------------------------------------------------------------ command
@pytest.fixture(scope="module")
def session_files(sessions, tmp_path_factory):
    from twinmode.session import save_session

    d = tmp_path_factory.mktemp("sessions")
    return {k: str(save_session(d / f"{k}.h5", s, {"synthetic": True}))
            for k, s in sessions.items()}


def test_calibrate_refuses_a_fit_that_does_not_generalise(tmp_path, capsys):
    """A "real" strip that changed half way through the session (its gains scaled by 1.6 in
    the first half only: a loose connector, a strip pressed back into place): a fit on the
    first half cannot predict the second, so etroll calibrate, which checks each session's
    second half when no holdout is given, writes nothing, says so in one line and exits 1;
    --force writes it, and says it is no better."""
    from etroll.cli import main
    from twinmode.session import save_session

    base, _ = unit()
    s = synthetic_session("cylinder", 0.0, 31, base)
    changed = synthetic_session("cylinder", 0.0, 31, BarometerArray(
        base.params, base.gains * 1.6, base.baselines_pa, base.holes_m))
    half = s["real_raw"].shape[0] // 2
    s["real_raw"] = np.concatenate([changed["real_raw"][:half], s["real_raw"][half:]])
    path = save_session(tmp_path / "changed.h5", s, {"synthetic": True})
    out = tmp_path / "p.toml"
    assert main(["calibrate", str(path), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not generalise" in err[0] and "second half" in err[0], err
    assert not out.exists()
    assert main(["calibrate", str(path), "--out", str(out), "--force"]) == 0
    assert "no better (written because of --force)" in capsys.readouterr().out
    assert out.exists()


def test_the_command_fits_reports_and_writes(session_files, tmp_path, capsys):
    from etroll.cli import main

    out = tmp_path / "params.toml"
    assert main(["calibrate", session_files["fit"], "--holdout", session_files["holdout"],
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "hole offset (mm)" in text and "holdout after" in text
    assert text.strip().splitlines()[-1] == f"written to {out}"
    array = load_params(out)
    assert abs(array.params.layout.hole_offset_m - TRUE_HOLE_M) <= HOLE_TOL_M
    assert main(["calibrate", session_files["fit"], "--holdout", session_files["holdout"],
                 "--out", str(out), "--json", "--force"]) == 0
    res = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(c))
    assert res["holdout"]["after"]["nrmse"] <= 0.5 * res["holdout"]["before"]["nrmse"]
    assert res["fitted_on"] == [session_files["fit"]]


def test_the_command_fits_the_contact_on_request(session_files, tmp_path, capsys):
    """--fit-contact mirrors the session again over the friction grid: the synthetic session
    came from a roll at the twin's own friction that does not slip, so it says "not
    identified" and writes the twin's friction in [contact]."""
    from etroll.cli import main
    from twin.params import load_contact
    from urdf.spec import DEFAULT_GRIPPER

    out = tmp_path / "params.toml"
    assert main(["calibrate", session_files["fit"], "--out", str(out), "--fit-contact"]) == 0
    assert "friction not identified" in capsys.readouterr().out
    assert load_contact(out)["strip_friction"][0] == DEFAULT_GRIPPER.strip_friction
    assert main(["calibrate", session_files["fit"], "--out", str(out), "--fit-contact",
                 "--json", "--force"]) == 0
    res = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(c))
    assert res["contact"]["identified"] is False and len(res["contact"]["profile"]) == 7


@pytest.mark.parametrize("args, message", [
    (["{tmp}/missing.h5"], "missing.h5: no such file"),
    (["{tmp}/text.h5"], "text.h5: not an HDF5 file"),
    (["{tmp}/roll.h5"], "roll.h5: a recorded run, not a twin session: mirror it first"),
    (["{fit}", "--holdout", "{fit}"], "is also a fitting session"),
    (["{fit}", "--holdout", "{tmp}/missing.h5"], "missing.h5: no such file"),
    (["{fit}", "--out", "{tmp}/p.txt"], "unsupported format .txt"),
    (["{fit}", "--out", "{tmp}/old.toml"], "old.toml exists; pass --force"),
    (["{fit}", "--out", "/nonexistent-dir/p.toml"], "does not exist"),
])
def test_bad_input_is_one_line_and_exit_2(session_files, tmp_path, capsys, monkeypatch, args,
                                          message):
    import h5py

    import twinmode.calibrate
    from etroll.cli import main

    def no_fit(*a, **k):
        raise AssertionError("fitted before the inputs were checked")

    monkeypatch.setattr(twinmode.calibrate, "fit_sensor", no_fit)
    (tmp_path / "text.h5").write_text("not hdf5\n")
    (tmp_path / "old.toml").write_text("")
    with h5py.File(tmp_path / "roll.h5", "w") as f:
        f.attrs["format"] = "etroll-roll"
    argv = [a.format(tmp=tmp_path, fit=session_files["fit"]) for a in args]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "p.toml")]
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(["calibrate", *argv]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("etroll calibrate: error:") and message in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before


# ------------------------------------------------------------------------------ end to end
def _plant_session(seed: int, observe: bool = False, x0_known: bool = True) -> dict:
    """A palm study of the emulated E-TRoll (real.plant, stepped in lockstep with its host, so
    deterministic) whose strip has known gains and a 1.0 mm hole offset, the object placed at
    the array midpoint (x0 = 0, as a jig would), mirrored by the twin."""
    from real.plant import lockstep_run
    from real.plant_params import PlantParams
    from twinmode.mirror import replay

    plant = PlantParams(seed=seed, hole_offset_m=TRUE_HOLE_M, x0_m=0.0,
                        taxel_gains=tuple(TRUE_GAINS))
    rec = lockstep_run(plant, PALM_STUDY, seed=seed, x0_m=0.0, angle0_rad=0.0)
    out = replay(rec, observe=observe, x0_m=0.0 if x0_known else None)
    out["name"] = f"plant session {seed}"
    return out


def test_end_to_end_against_the_emulated_plant():
    """Fitted on one session started at a known placement and mirrored without the observer,
    checked on a second (another noise seed) not fitted: the issue's targets, gains within
    5 %, the hole offset within 0.2 mm and the held-out NRMSE at least halved."""
    fit_on, holdout = _plant_session(11), _plant_session(12)
    assert fit_on["placement_known"]
    r = fit_sensor([fit_on])
    loaded = np.flatnonzero(r.loaded)
    assert len(loaded) >= 4
    assert np.all(np.abs(r.gains[loaded] / TRUE_GAINS[loaded] - 1) <= 0.05), r.gains
    assert abs(r.hole_offset_m - TRUE_HOLE_M) <= 0.2e-3, r.hole_offset_m
    assert "hole_offset_m" in r.identified()
    ev = r.evaluate(holdout)
    assert ev["after"]["nrmse"] <= 0.5 * ev["before"]["nrmse"], ev


def test_a_track_placed_by_the_taxels_does_not_identify_the_hole_offset(tmp_path, capsys):
    """A hole offset moves every taxel's response as moving the object does. On a session the
    observer placed (or one without a known start), the fit holds the offset at the twin's and
    says why; ``etroll twin --x0-mm 0 --no-observer`` writes a session that identifies it."""
    from etroll.cli import main
    from twinmode.session import save_session

    observed = _plant_session(11, observe=True)
    assert not observed["placement_known"]
    r = fit_sensor([observed])
    assert r.hole_offset_m == pytest.approx(unit()[0].params.layout.hole_offset_m)
    assert r.not_identified["hole_offset_m"].startswith("held at the twin's")
    assert "x0-mm" in r.not_identified["hole_offset_m"]
    assert "hole_offset_m" not in r.identified()
    assert fit_sensor([observed], fit_hole=True).not_identified.get("hole_offset_m") != \
        r.not_identified["hole_offset_m"]
    # the command line: a session file of a known placement, mirrored again from a session
    base = save_session(tmp_path / "observed.h5", observed, {})
    from twinmode.session import read_session

    assert read_session(base)["placement_known"] == 0
    known = tmp_path / "known.h5"
    assert main(["twin", "--replay", str(base), "--x0-mm", "0", "--no-observer",
                 "--no-object-check", "--out", str(known), "--json"]) == 0
    capsys.readouterr()
    s = read_session(known)
    assert s["placement_known"] == 1 and s["config"]["x0_known_mm"] == 0.0
    fitted = fit_sensor([str(known)])
    assert "hole_offset_m" in fitted.identified()
    assert abs(fitted.hole_offset_m - TRUE_HOLE_M) <= 0.2e-3
    assert main(["twin", "--replay", str(base), "--x0-mm", "80", "--out",
                 str(tmp_path / "off.h5")]) == 2
    assert "--x0-mm 80 is off the strip" in capsys.readouterr().err


# ------------------------------------------------------------------------------ contact
def test_the_profile_minimum_is_found_with_its_curvature_sd():
    """A clean quadratic in log(scale) with its minimum at 0.6: found, and its sd is the
    Gauss-Newton one (var = 2 s^2 / SSR'') computed independently here."""
    from twinmode.calibrate import CONTACT_GRID, profile_minimum

    z = np.log(np.array(CONTACT_GRID))
    a, z0, f0, n = 4.0e6, math.log(0.6), 1.0e7, 5000
    ssr = f0 + a * (z - z0) ** 2
    scale, sd, identified, r2 = profile_minimum(CONTACT_GRID, ssr, noise=1.0, n_samples=n)
    assert identified and r2 > 0.999
    assert scale == pytest.approx(0.6, rel=1e-6)
    d2 = 2 * a / 0.6**2  # d2 SSR / d scale^2 at the minimum
    assert sd == pytest.approx(math.sqrt(2 * (f0 / (n - 1)) / d2), rel=1e-6)


def test_the_friction_grid_stays_within_what_rubber_on_pla_allows(tmp_path):
    from twin.params import FRICTION_RANGE, load_contact
    from twinmode.calibrate import CONTACT_GRID
    from urdf.spec import DEFAULT_GRIPPER

    for mu in (DEFAULT_GRIPPER.strip_friction, DEFAULT_GRIPPER.rubber_friction):
        assert FRICTION_RANGE[0] - 1e-9 <= min(CONTACT_GRID) * mu
        assert max(CONTACT_GRID) * mu <= FRICTION_RANGE[1] + 1e-9
    bad = tmp_path / "p.toml"
    bad.write_text("[contact]\nstrip_friction = 4.0\n")
    with pytest.raises(ValueError, match="strip_friction"):
        load_contact(bad)


@pytest.mark.parametrize("case", ["flat", "noise", "jumps", "edge"])
def test_a_profile_that_does_not_tell_frictions_apart_is_not_identified(case):
    from twinmode.calibrate import CONTACT_GRID, profile_minimum

    z = np.log(np.array(CONTACT_GRID))
    ssr = {"flat": np.full(z.size, 1e7),
           "noise": 1e7 + 1e5 * (z - math.log(0.6)) ** 2,  # the trend under 3x the noise
           "jumps": 1e7 * np.array([1.0, 1.4, 1.6, 1.8, 0.95, 1.0, 1.0]),  # measured: R^2 0.5
           "edge": 1e7 + 1e6 * z}[case]  # falls toward an end: not bracketed
    scale, sd, identified, _ = profile_minimum(CONTACT_GRID, ssr, noise=1e5, n_samples=5000)
    assert not identified and scale == 1.0 and math.isnan(sd)


def test_friction_is_not_identified_from_rolls_that_do_not_slip(tmp_path):
    """The recorded swap run (tests/data), mirrored again at frictions from 0.25x to 2x: the
    cylinder rolls without slip at all of them, so the fit holds the twin's friction and says
    so; the params file's [contact] table reads back with identified = false."""
    import tomllib

    from twin.io import read_roll_file
    from twin.params import load_contact
    from twinmode.calibrate import fit_contact
    from twinmode.mirror import replay
    from urdf.spec import DEFAULT_GRIPPER

    record = read_roll_file(Path(__file__).resolve().parent / "data" / "swap_run.h5")
    sensor = fit_sensor([replay(record)])
    contact = fit_contact([record], sensor)
    assert not contact.identified, contact.summary()
    assert contact.strip_friction == DEFAULT_GRIPPER.strip_friction
    assert "not identified" in contact.summary()
    out = sensor.save_params(tmp_path / "p.toml", contact=contact)
    assert tomllib.loads(out.read_text())["contact"]["identified"] is False
    got = load_contact(out)
    assert got["rubber_friction"][0] == DEFAULT_GRIPPER.rubber_friction
    assert math.isnan(got["rubber_friction"][1])
