"""etroll classify / predict end to end on a small simulated dataset."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from augment.config import build_config
from augment.generate import generate
from etroll.cli import main
from learn.data import load_traces


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("cls") / "d.h5"
    generate(build_config(per_class=3, seed=5), out, workers=2, progress=False)
    return out


def test_classify_json_and_figures(small_dataset, tmp_path, capsys):
    out_dir = tmp_path / "res"
    model = tmp_path / "best.skops"
    assert main(["classify", str(small_dataset), "--json", "--out", str(out_dir),
                 "--save-model", str(model)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert set(res["models"]) == set(res["paper"]["models"])
    # cross-validated over 9 rolls: every accuracy is a count of 9 (the JSON keeps 4 digits),
    # and the best model's is its confusion matrix's diagonal (checked below)
    assert all(abs(a * 9 - round(a * 9)) < 0.01 for a in res["models"].values())
    assert res["n_features"] == 80 and res["pca_components"] >= 1
    assert res["paper"]["models"]["Random Subspace KNN"] == 0.956
    for name in ("confusion.png", "peaks.png", "results.json"):
        assert (out_dir / name).stat().st_size > 0
    cm = np.asarray(res["confusion_matrix"])
    assert cm.sum() == 9
    assert np.trace(cm) / 9 == pytest.approx(res["models"][res["best"]], abs=1e-3)
    assert res["models"][res["best"]] == max(res["models"].values())
    assert json.loads((out_dir / "results.json").read_text())["models"] == res["models"]
    # existing outputs are replaced only with --force
    again = ["classify", str(small_dataset), "--out", str(out_dir), "--save-model", str(model)]
    assert main(again) == 2
    assert "exists; pass --force" in capsys.readouterr().err
    assert main([*again, "--force"]) == 0
    text = capsys.readouterr().out
    assert "9 rolls, 3 cylinder, 3 hexagon, 3 square; 80 features" in text
    assert [ln for ln in text.splitlines() if ln.startswith("written to")] == [
        f"written to {out_dir / n}" for n in ("confusion.png", "peaks.png", "results.json")] + \
        [f"written to {model}"]
    # the saved model classifies the dataset's rolls
    assert main(["predict", "--model", str(model), str(small_dataset), "--json"]) == 0
    pred = json.loads(capsys.readouterr().out)
    data = load_traces(small_dataset)
    truth = [str(data["label_names"][int(k)]) for k in data["y"]]
    assert len(pred["predictions"]) == 9
    hits = [p == t for p, t in zip(pred["predictions"], truth, strict=True)]
    assert pred["accuracy"] == pytest.approx(np.mean(hits))


def test_single_roll_window_halves_the_features(small_dataset, capsys):
    data = load_traces(small_dataset, "single")
    full = load_traces(small_dataset, "full")
    kept = np.isfinite(data["X"][:, :, 0]).sum(axis=1) / np.isfinite(full["X"][:, :, 0]).sum(1)
    assert np.all((0.4 < kept) & (kept < 0.6))  # step 3 is about half the procedure
    assert main(["classify", str(small_dataset), "--single-roll", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["n_features"] == 40


def test_predict_a_single_roll_file(small_dataset, tmp_path, capsys):
    model = tmp_path / "m.skops"
    assert main(["classify", str(small_dataset), "--save-model", str(model)]) == 0
    roll = tmp_path / "r.h5"
    assert main(["roll", "--object", "hexagon", "--seed", "3", "--out", str(roll)]) == 0
    capsys.readouterr()
    assert main(["predict", "--model", str(model), str(roll), "--json"]) == 0
    out = capsys.readouterr()
    pred = json.loads(out.out)["predictions"]
    assert len(pred) == 1 and pred[0] in ("cylinder", "hexagon", "square")
    assert out.err == ""  # a Table I roll: nothing to warn about
    # a recorded run of another procedure (the twin-mode swap run) is labelled, with a warning
    # that it is not a Table I roll (it used to be labelled without a word)
    swap = Path(__file__).parent / "data" / "swap_run.h5"
    assert main(["predict", "--model", str(model), str(swap), "--json"]) == 0
    out = capsys.readouterr()
    assert len(json.loads(out.out)["predictions"]) == 1
    assert out.err.count("\n") == 1 and "is a swap run, not a Table I roll" in out.err, out.err


@pytest.mark.parametrize("args, message", [
    (["classify", "/nonexistent.h5"], ""),
    (["classify", "{ds}", "--cv", "5"], "at least 5 rolls in each class"),  # 3 per class
    (["classify", "{ds}", "--cv", "1"], "argument --cv: must be >= 2, got 1"),
    (["classify", "{ds}", "--out", "/proc/res"], "cannot create directories in /proc"),
    (["classify", "{ds}", "--save-model", "/proc/x.skops"], "cannot create files in /proc"),
    (["classify", "{ds}", "--save-model", "/dev/null"], "not a regular file"),
    (["classify", "{ds}", "--save-model", "model.txt"], "unsupported format .txt"),
    (["predict", "--model", "/nonexistent.skops", "{ds}"], ""),
])
def test_bad_input(args, message, small_dataset, tmp_path):
    args = [a.format(ds=small_dataset) for a in args]
    res = run_cli(*args, cwd=tmp_path)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert message in res.stderr and "Traceback" not in res.stderr
    assert list(tmp_path.iterdir()) == []


def run_cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "etroll", *args], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


def copy_dataset(src: Path, dst_dir: Path) -> Path:
    """A copy of a dataset: its directory, master file and shards (the master's links are
    relative)."""
    shutil.copytree(src.parent, dst_dir)
    return dst_dir / src.name


def fail_rolls(path: Path, rolls: list[int]) -> None:
    """Mark rolls as failed (status 1) in the shard files that hold them, as a lost object
    would (found through the master's virtual dataset map)."""
    with h5py.File(path, "r") as f:
        where = [(m.vspace.get_select_bounds(), m.file_name, m.dset_name)
                 for m in f["status"].virtual_sources()]
    for i in rolls:
        for ((lo, *_), (hi, *_)), name, dset in where:
            if lo <= i <= hi:
                with h5py.File(path.parent / name, "r+") as f:
                    f[dset][i - lo] = 1


@pytest.fixture(scope="module")
def model_file(small_dataset, tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "m.skops"
    assert main(["classify", str(small_dataset), "--save-model", str(path), "--json"]) == 0
    return path


def test_classify_cv_2_with_two_rolls_per_class_says_why(small_dataset, tmp_path):
    # one roll of each class failed: 2 per class, so 2 folds train on 3 rolls for 3 classes,
    # which Linear Discriminant cannot fit (sklearn raised a traceback)
    ds = copy_dataset(small_dataset, tmp_path / "two")
    fail_rolls(ds, [0, 1, 2])
    res = run_cli("classify", str(ds), "--cv", "2")
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert "trains on 3 rolls per fold" in lines[0] and "Linear Discriminant" in lines[0]


def test_incomplete_dataset_and_unseen_classes_warn(small_dataset, model_file, tmp_path):
    ds = copy_dataset(small_dataset, tmp_path / "odd")
    fail_rolls(ds, [0])
    res = run_cli("classify", str(ds), "--cv", "2", "--json")
    assert res.returncode == 0, res.stderr
    assert res.stderr.strip().splitlines() == [
        f"etroll classify: warning: {ds}: incomplete dataset, using 8 of 9 rolls (1 failed)"]
    assert json.loads(res.stdout)["rolls"] == 8
    # the same rolls, but the dataset calls its squares triangles: a class the model never saw
    with h5py.File(ds, "r+") as f:
        del f["label_names"]
        f["label_names"] = np.array(["cylinder", "hexagon", "triangle"],
                                    dtype=h5py.string_dtype())
    res = run_cli("predict", "--model", str(model_file), str(ds))
    assert res.returncode == 0, res.stderr
    warned = res.stderr.strip().splitlines()
    assert len(warned) == 2 and all(": warning: " in w for w in warned)
    assert "never saw the class triangle (3 rolls)" in res.stderr and "8 of 9" in res.stderr
    assert "accuracy on the classes the model knows" in res.stdout


@pytest.mark.parametrize("case", ["out_is_a_file", "results_exist", "model_exists",
                                  "model_in_proc_leaves_no_dir"])
def test_classify_checks_every_output_before_the_work(case, small_dataset, tmp_path, monkeypatch,
                                                      capsys):
    import learn.data
    import learn.models

    def computed(*a, **k):
        raise AssertionError("the work started before the outputs were checked")

    monkeypatch.setattr(learn.data, "load_traces", computed)
    monkeypatch.setattr(learn.models, "evaluate", computed)
    res, model = tmp_path / "res", tmp_path / "m.skops"
    args = ["classify", str(small_dataset)]
    if case == "out_is_a_file":
        res.write_text("x")
        args += ["--out", str(res)]
    elif case == "results_exist":
        res.mkdir()
        (res / "results.json").write_text("{}")
        args += ["--out", str(res)]
    elif case == "model_exists":
        model.write_text("x")
        args += ["--save-model", str(model)]
    else:
        args += ["--out", str(tmp_path / "new" / "res"), "--save-model", "/proc/m.skops"]
    before = sorted(tmp_path.rglob("*"))
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("etroll classify: error: "), err
    assert sorted(tmp_path.rglob("*")) == before  # nothing created, nothing replaced


def test_a_recording_recalibrated_with_its_own_calibration_is_the_stored_trace():
    """learn.data's ``calibration``: the raw stream of a hardware recording through the unit's
    calibration equals the calibrated trace stored (float32) by etroll hw run; through a
    strip whose gains are doubled (a second Calibration, slope x2) it halves."""
    from dataclasses import replace
    from pathlib import Path

    from learn.data import load_roll_trace
    from twin.taxels import unit

    path = Path(__file__).resolve().parent / "data" / "swap_run.h5"
    _, cal = unit()
    stored = load_roll_trace(path)
    again = load_roll_trace(path, cal)
    np.testing.assert_allclose(again, stored, rtol=1e-5, atol=1e-5)
    doubled = replace(cal, slope_pa_per_n=cal.slope_pa_per_n * 2)
    np.testing.assert_allclose(load_roll_trace(path, doubled), again / 2, rtol=1e-6,
                               atol=1e-6)


def test_an_interrupted_classify_says_which_outputs_it_wrote(small_dataset, tmp_path,
                                                             monkeypatch, capsys):
    """`classify --out res --save-model m.skops` interrupted while saving the model left res/
    and no model without saying so."""
    import learn.models

    def interrupted(*args, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(learn.models, "save_model", interrupted)
    out_dir, model = tmp_path / "res", tmp_path / "m.skops"
    assert main(["classify", str(small_dataset), "--out", str(out_dir), "--save-model",
                 str(model)]) == 130
    err = capsys.readouterr().err
    assert err == f"etroll classify: interrupted; written: {out_dir}; not written: {model}\n"
    assert (out_dir / "results.json").is_file() and not model.exists()
