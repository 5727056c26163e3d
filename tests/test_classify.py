"""etroll classify / predict end to end on a small simulated dataset."""

from __future__ import annotations

import json
import subprocess
import sys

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
    assert all(0.0 <= a <= 1.0 for a in res["models"].values())
    assert res["n_features"] == 80 and res["pca_components"] >= 1
    assert res["paper"]["models"]["Random Subspace KNN"] == 0.956
    for name in ("confusion.png", "peaks.png", "results.json"):
        assert (out_dir / name).stat().st_size > 0
    assert np.asarray(res["confusion_matrix"]).sum() == 9
    # the saved model classifies the dataset's rolls
    assert main(["predict", "--model", str(model), str(small_dataset), "--json"]) == 0
    pred = json.loads(capsys.readouterr().out)
    assert len(pred["predictions"]) == 9 and 0 <= pred["accuracy"] <= 1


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
    pred = json.loads(capsys.readouterr().out)["predictions"]
    assert len(pred) == 1 and pred[0] in ("cylinder", "hexagon", "square")


@pytest.mark.parametrize("args", [
    ["classify", "/nonexistent.h5"],
    ["classify", "{ds}", "--cv", "5"],  # 3 rolls per class cannot make 5 folds
    ["predict", "--model", "/nonexistent.skops", "{ds}"],
])
def test_bad_input(args, small_dataset):
    args = [a.format(ds=small_dataset) for a in args]
    res = subprocess.run([sys.executable, "-m", "etroll", *args], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
