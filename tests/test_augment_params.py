"""Datasets with calibrated parameters: `etroll augment --params P [--params-spread K]`."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from augment.config import AugmentConfig, ConfigError, Range, build_config, roll_sensor, sample_roll
from augment.dataset import load
from augment.generate import generate
from augment.layout import max_samples
from augment.params import CalibratedParams
from augment.simulate import simulate_roll
from etroll.cli import main
from twin.params import apply_params_to_unit, load_params
from twin.taxels import unit

SEED = 5
CYL = {"objects": ("cylinder",), "seed": SEED}


def write_params(
    path: Path,
    *,
    gains=None,
    hole_offset_mm: float | None = None,
    contact: str | None = None,
    gain_sd: float = 0.05,
) -> Path:
    """A params file by hand (twinmode.calibrate's keys): by default the project's own unit (gains 1
    relative to it, its baselines, its hole offset, kernel and relaxation)."""
    base = unit()[0]
    p = base.params
    n = p.n_taxels
    gains = [1.0] * n if gains is None else list(gains)
    hole = p.layout.hole_offset_m * 1e3 if hole_offset_mm is None else hole_offset_mm

    def arr(values) -> str:
        return "[" + ", ".join(repr(float(v)) for v in values) + "]"

    lines = [
        "[sensor]",
        'source = "hand-written for tests"',
        'fitted_on = ["session-a.h5", "session-b.h5"]',
        f"hole_offset_mm = {hole!r}",
        "hole_offset_mm_sd = 0.2",
        f"fwhm_along_mm = {p.fwhm_along_m * 1e3!r}",
        "fwhm_along_mm_sd = nan",
        f"relaxation_fraction = {p.relaxation_fraction!r}",
        "relaxation_fraction_sd = 0.004",
        f"gains = {arr(gains)}",
        f"gains_sd = {arr([gain_sd] * n)}",
        f"baselines_pa = {arr(base.baselines_pa)}",
        f"baselines_pa_sd = {arr([20.0] * n)}",
        "",
    ]
    if contact:
        lines += ["[contact]", contact, ""]
    path.write_text("\n".join(lines))
    return path


def rows(path: Path, *names: str) -> dict:
    return load(path, fields=("length", *names))


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("params")
    write_params(d / "unit.toml")
    write_params(d / "double.toml", gains=[2.0] * 12)
    write_params(
        d / "contact.toml",
        gains=[1.0 + 0.05 * i for i in range(12)],
        hole_offset_mm=1.1,
        contact="strip_friction = 0.8\nstrip_friction_sd = 0.05\nrubber_friction = 1.3",
    )
    return d


@pytest.fixture(scope="module")
def default_and_double(files) -> tuple[Path, Path]:
    """The same two cylinder rolls, with the project's unit and with twice its gains."""
    a, b = files / "default.h5", files / "double.h5"
    generate(build_config(per_class=2, **CYL), a, workers=1, progress=False)
    generate(
        build_config(per_class=2, params=str(files / "double.toml"), **CYL),
        b,
        workers=1,
        progress=False,
    )
    return a, b


# ------------------------------------------------------------------ the calibrated strip is used
def test_the_strip_is_built_as_load_params_builds_it(files):
    for name in ("unit.toml", "double.toml", "contact.toml"):
        mine = CalibratedParams.from_file(files / name).array()
        theirs = load_params(files / name)
        assert mine.params == theirs.params
        for k in ("gains", "baselines_pa", "holes_m"):
            np.testing.assert_array_equal(getattr(mine, k), getattr(theirs, k), err_msg=k)
    # a params file of the unit's own values is the unit
    u = unit()[0]
    mine = CalibratedParams.from_file(files / "unit.toml").array()
    np.testing.assert_allclose(mine.gains, u.gains, rtol=1e-12)
    np.testing.assert_allclose(mine.holes_m, u.holes_m, atol=1e-12)


def test_twice_the_gains_give_twice_the_pressure(default_and_double):
    a, b = default_and_double
    da, db = rows(a, "raw", "taxel_gain"), rows(b, "raw", "taxel_gain")
    base = unit()[0]
    np.testing.assert_allclose(db["taxel_gain"], 2 * da["taxel_gain"], rtol=1e-12)
    ceiling = base.params.ceiling_pa - 1.0
    for i in range(2):
        n = int(da["length"][i])
        assert int(db["length"][i]) == n  # the same physics
        ra, rb = da["raw"][i][:n], db["raw"][i][:n]
        loaded = (ra - base.baselines_pa > 300) & (ra < ceiling) & (rb < ceiling)
        assert loaded.sum() > 200
        ratio = (rb - base.baselines_pa)[loaded] / (ra - base.baselines_pa)[loaded]
        assert np.median(ratio) == pytest.approx(2.0, abs=0.03)
        assert np.percentile(ratio, 5) > 1.9
    with h5py.File(b) as f:  # the dataset's calibration is the calibrated strip's
        _, cal = apply_params_to_unit(Path(b).parent / "double.toml")
        np.testing.assert_array_equal(f["calibration/slope"][:], cal.slope_pa_per_n)
        assert not np.allclose(f["calibration/slope"][:], unit()[1].slope_pa_per_n)


def test_a_hole_offset_moves_the_peak_times(tmp_path):
    """The holes 2 mm towards the finger base peak later in the roll towards the base (Table I's
    88 deg roll) than holes 2.5 mm towards the tip; the stored hole positions say so."""
    s = max_samples()
    out = {}
    for name, hole in (("base", -2.0), ("tip", 2.5)):
        cfg = build_config(
            per_class=1,
            params=str(write_params(tmp_path / f"{name}.toml", hole_offset_mm=hole)),
            **CYL,
        )
        out[name] = simulate_roll(cfg, 0, s)
    holes = out["tip"]["taxel_hole_m"] - out["base"]["taxel_hole_m"]
    np.testing.assert_allclose(holes, 4.5e-3, atol=1e-12)
    from twin.procedure import TABLE_I

    phase = [p.name for p in TABLE_I.phases].index("roll_ccw_88")
    base = unit()[0]
    t = {}
    for name, r in out.items():
        n = int(r["length"])
        sel = np.flatnonzero(r["phase"][:n] == phase)
        raw = r["raw_counts"][:n] * base.params.quantum_pa
        w = np.clip(raw[sel][:, 2:9] - base.baselines_pa[2:9], 0, None)
        t[name] = (w * sel[:, None]).sum(0) / w.sum(0)  # response-weighted time, samples
    shift = t["base"] - t["tip"]
    assert np.all(shift > 10), shift
    assert shift.mean() > 25, shift


# ------------------------------------------------------------------ identity and reproducibility
def test_the_config_holds_the_values_and_the_digest_follows_them(files, tmp_path):
    cfg = build_config(per_class=1, params=str(files / "double.toml"), **CYL)
    d = cfg.to_dict()
    assert d["params"]["gains"] == [2.0] * 12 and d["params"]["fwhm_along_mm_sd"] is None
    assert d["params"]["source"] == "hand-written for tests" and d["params_spread"] == 0.0
    json.dumps(d, allow_nan=False)  # plain JSON: no NaN
    assert AugmentConfig.from_dict(json.loads(json.dumps(d))) == cfg
    # the same content elsewhere: the same dataset; one value changed: another
    moved = shutil.copy(files / "double.toml", tmp_path / "moved.toml")
    assert build_config(per_class=1, params=str(moved), **CYL).digest() == cfg.digest()
    gains = [2.0] * 12
    gains[5] = 2.001
    other = write_params(tmp_path / "other.toml", gains=gains)
    assert build_config(per_class=1, params=str(other), **CYL).digest() != cfg.digest()
    sd = write_params(tmp_path / "sd.toml", gains=[2.0] * 12, gain_sd=0.06)
    assert build_config(per_class=1, params=str(sd), **CYL).digest() != cfg.digest()
    spread = build_config(per_class=1, params=str(files / "double.toml"), params_spread=1, **CYL)
    assert spread.digest() != cfg.digest() and spread.params_spread == 1.0
    # without params the config is what it was (no new keys: old datasets keep their digest)
    plain = build_config(per_class=1, **CYL).to_dict()
    assert "params" not in plain and "params_spread" not in plain


def test_a_dataset_reproduces_without_its_params_file(default_and_double, tmp_path):
    _, b = default_and_double
    d = load(b, fields=("raw", "length"))
    assert d["config"]["params"]["gains"] == [2.0] * 12
    cfg_dict = dict(d["config"])  # as stored, but the file it names no longer exists
    cfg_dict["params"] = {**cfg_dict["params"], "file": str(tmp_path / "gone.toml")}
    row = simulate_roll(AugmentConfig.from_dict(cfg_dict), 1, max_samples())
    n = int(d["length"][1])
    np.testing.assert_array_equal(row["raw_counts"][:n] * 0.16, d["raw"][1][:n])


def test_contact_frictions_apply_unless_the_config_sets_them(files, tmp_path):
    cfg = build_config(per_class=1, params=str(files / "contact.toml"), **CYL)
    assert cfg.strip_friction == Range(0.8, 0.8) and cfg.rubber_friction == Range(1.3, 1.3)
    v = sample_roll(cfg, 0).values
    assert (v["strip_friction"], v["rubber_friction"]) == (0.8, 1.3)
    toml = tmp_path / "sub" / "c.toml"
    toml.parent.mkdir()
    shutil.copy(files / "contact.toml", toml.parent / "p.toml")
    toml.write_text('params = "p.toml"\nstrip_friction = [1.1, 1.1]\nobjects = ["cylinder"]\n')
    cfg = build_config(str(toml), per_class=1)  # params relative to the config file
    assert cfg.params.file == str(toml.parent / "p.toml")
    assert cfg.strip_friction == Range(1.1, 1.1) and cfg.rubber_friction == Range(1.3, 1.3)
    assert [c[0] for c in cfg.params.contact] == ["rubber_friction"]
    v = sample_roll(cfg, 0).values
    assert (v["strip_friction"], v["rubber_friction"]) == (1.1, 1.3)


def test_etroll_roll_with_params_equals_the_same_index_of_etroll_augment(files, tmp_path, capsys):
    """One path: `etroll roll --seed S --index I --params P` is roll I of `etroll augment
    --seed S --params P`, the strip and the [contact] frictions included."""
    p = str(files / "contact.toml")
    ds, roll_file = tmp_path / "d.h5", tmp_path / "r.h5"
    common = f"--seed {SEED} --params {p}".split()
    augment = "augment --objects cylinder --per-class 2 --workers 1 --no-progress".split()
    roll = "roll --object cylinder --index 1".split()
    assert main([*augment, *common, "--out", str(ds)]) == 0
    assert main([*roll, *common, "--out", str(roll_file)]) == 0
    capsys.readouterr()
    from twin.io import read_roll_file

    d = load(ds, fields=("raw", "length", "strip_friction", "rubber_friction"))
    r = read_roll_file(roll_file)
    n = int(d["length"][1])
    assert r["taxels"]["raw"].shape[0] == n
    np.testing.assert_array_equal(d["raw"][1][:n], r["taxels"]["raw"])  # float64, exactly
    assert r["config"]["physics"]["strip_friction"] == 0.8 == d["strip_friction"][1]
    assert r["config"]["physics"]["rubber_friction"] == 1.3 == d["rubber_friction"][1]
    # the frictions changed the roll: not the default dataset's row
    plain = tmp_path / "plain.h5"
    assert main([*roll, "--seed", str(SEED), "--out", str(plain)]) == 0
    other = read_roll_file(plain)["taxels"]["raw"]
    m = min(other.shape[0], n)
    assert not np.array_equal(other[:m], d["raw"][1][:m])
    # the dataset says it was made with calibrated params
    capsys.readouterr()
    assert main(["dataset", "info", str(ds), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)["params"]
    assert info["source"] == "hand-written for tests" and info["spread"] == 0.0
    assert info["fitted_on"] == ["session-a.h5", "session-b.h5"]
    assert info["contact"] == ["rubber_friction", "strip_friction"]


# ------------------------------------------------------------------ randomising around the values
def test_draws_have_the_requested_sd(files):
    p = CalibratedParams.from_file(files / "contact.toml")
    rng = np.random.default_rng(0)
    k, m = 2.0, 4000
    draws = [p.draw(k, rng) for _ in range(m)]

    def check(values, centre, sd):
        values = np.asarray(values)
        assert values.std() == pytest.approx(k * sd, rel=0.05)
        assert abs(values.mean() - centre) < 4 * k * sd / math.sqrt(m)

    check([d["hole_offset_mm"] for d in draws], p.hole_offset_mm, 0.2)
    check([d["relaxation_fraction"] for d in draws], p.relaxation_fraction, 0.004)
    check([d["gains"][3] for d in draws], 1.15, 0.05)
    check([d["baselines_pa"][7] for d in draws], p.baselines_pa[7], 20.0)
    check([d["strip_friction"] for d in draws], 0.8, 0.05)
    g = np.array([d["gains"] for d in draws])
    assert abs(np.corrcoef(g[:, 0], g[:, 1])[0, 1]) < 0.06  # taxels drawn independently
    # nan sd (fwhm), no sd (tau, rubber friction): held at the value
    assert {d["fwhm_along_mm"] for d in draws} == {p.fwhm_along_mm}
    assert {d["relaxation_tau_s"] for d in draws} == {p.relaxation_tau_s}
    assert {d["rubber_friction"] for d in draws} == {1.3}
    # spread 0: the calibrated values exactly
    exact = p.draw(0.0, rng)
    assert exact["hole_offset_mm"] == p.hole_offset_mm and exact["strip_friction"] == 0.8
    np.testing.assert_array_equal(exact["gains"], p.gains)
    # clipped to the ranges load_params accepts (relaxation fraction >= 0)
    wide = np.array([p.draw(20.0, rng)["relaxation_fraction"] for _ in range(500)])
    assert wide.min() == 0.0 and wide.max() <= 0.5 and (wide == 0).sum() > 50


def test_per_roll_draws_follow_seed_and_index_only(files):
    cfg = build_config(per_class=600, params=str(files / "contact.toml"), params_spread=1.5, **CYL)
    samples = [sample_roll(cfg, i) for i in range(600)]
    holes = np.array([s.strip["hole_offset_mm"] for s in samples])
    assert holes.std() == pytest.approx(1.5 * 0.2, rel=0.1)
    fr = np.array([s.values["strip_friction"] for s in samples])
    assert fr.std() == pytest.approx(1.5 * 0.05, rel=0.1)
    # reproducible from (seed, index): another dataset size, the same roll
    small = build_config(per_class=8, params=str(files / "contact.toml"), params_spread=1.5, **CYL)
    again = sample_roll(small, 7)
    assert again.values == samples[7].values
    np.testing.assert_array_equal(again.strip["gains"], samples[7].strip["gains"])
    # the pose streams are those of the dataset without params
    plain = sample_roll(build_config(per_class=8, **CYL), 7).values
    pose = ("x0_m", "angle0_rad")
    assert [plain[k] for k in pose] == [again.values[k] for k in pose]
    # the roll's unit is the drawn strip, varied by the config's knobs around it
    array, _ = roll_sensor(small, again)
    drawn = small.params.array(again.strip)
    np.testing.assert_array_equal(array.holes_m, drawn.holes_m)
    np.testing.assert_array_equal(array.gains, drawn.gains)
    varied = build_config(
        per_class=8,
        params=str(files / "contact.toml"),
        params_spread=1.5,
        taxel_gain_spread=0.1,
        **CYL,
    )
    assert not np.allclose(roll_sensor(varied, sample_roll(varied, 7))[0].gains, drawn.gains)


def test_a_spread_dataset_stores_each_rolls_draws(files, tmp_path):
    cfg = build_config(per_class=1, params=str(files / "contact.toml"), params_spread=3, **CYL)
    out = tmp_path / "s.h5"
    generate(cfg, out, workers=1, progress=False)
    d = load(out, fields=("strip_friction", "taxel_hole_m", "taxel_gain", "taxel_baseline_pa"))
    s = sample_roll(cfg, 0)
    array, _ = roll_sensor(cfg, s)
    assert d["strip_friction"][0] == s.values["strip_friction"] != 0.8
    np.testing.assert_array_equal(d["taxel_hole_m"][0], array.holes_m)
    np.testing.assert_array_equal(d["taxel_gain"][0], array.gains)
    np.testing.assert_array_equal(d["taxel_baseline_pa"][0], array.baselines_pa)
    assert not np.allclose(array.holes_m, cfg.params.array().holes_m)


# ------------------------------------------------------------------ bad input
def run(args: list[str]) -> int:
    try:
        return main(args)
    except SystemExit as e:  # argparse's one-line error
        return int(e.code)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--params", "{tmp}/missing.toml"], "no such params file"),
        (["--params", "{tmp}/broken.toml"], "not a params TOML"),
        (["--params", "{tmp}/range.toml"], "hole_offset_mm"),
        (["--params", "{tmp}"], "directory"),
        (["--params", "{tmp}/good.toml", "--params-spread", "-1"], "must be >= 0"),
        (["--params", "{tmp}/good.toml", "--params-spread", "nan"], "must be finite"),
        (["--params", "{tmp}/good.toml", "--params-spread", "lots"], "expected a number"),
        (["--params-spread", "1"], "needs params"),
        (["--config", "{tmp}/spread-only.toml"], "needs params"),
        (["--config", "{tmp}/bad-spread.toml"], "params_spread"),
        (["--config", "{tmp}/bool-spread.toml"], "params_spread"),
        (["--config", "{tmp}/bad-path.toml"], "params must be a file name"),
        (["--config", "{tmp}/relative.toml"], "no such params file"),
    ],
)
def test_bad_params_input_is_one_line_and_writes_nothing(
    extra, message, tmp_path, monkeypatch, capsys
):
    (tmp_path / "broken.toml").write_text("[sensor\n")
    write_params(tmp_path / "range.toml", hole_offset_mm=9.0)
    write_params(tmp_path / "good.toml")
    (tmp_path / "spread-only.toml").write_text("params_spread = 1.0\n")
    (tmp_path / "bad-spread.toml").write_text('params = "good.toml"\nparams_spread = -0.5\n')
    (tmp_path / "bool-spread.toml").write_text('params = "good.toml"\nparams_spread = true\n')
    (tmp_path / "bad-path.toml").write_text("params = 3\n")
    (tmp_path / "relative.toml").write_text('params = "elsewhere.toml"\n')
    monkeypatch.chdir(tmp_path)
    before = sorted(tmp_path.iterdir())
    args = [a.format(tmp=tmp_path) for a in extra]
    assert run(["augment", "--per-class", "1", "--out", "d.h5", "--no-progress", *args]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and message in err[0] and "error" in err[0], err
    assert sorted(tmp_path.iterdir()) == before


def test_bad_spread_values_are_refused_by_the_config(files):
    for k in (-1.0, math.nan, math.inf, "1", True):
        with pytest.raises(ConfigError, match="params_spread"):
            build_config(params=str(files / "unit.toml"), params_spread=k)
    with pytest.raises(ConfigError, match="needs params"):
        AugmentConfig(params_spread=0.5)


def test_roll_with_a_bad_params_file_is_one_line(tmp_path, monkeypatch, capsys):
    import twin.roll

    def computed(*a, **k):
        raise AssertionError("the roll ran with a bad params file")

    monkeypatch.setattr(twin.roll, "run_roll", computed)
    (tmp_path / "bad.toml").write_text('[sensor]\n[contact]\nstrip_friction = "x"\n')
    monkeypatch.chdir(tmp_path)
    assert run(["roll", "--params", "bad.toml", "--out", "r.h5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "strip_friction" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]
