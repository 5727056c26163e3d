"""Simulated rolls carry the shape: cross-validated accuracy well above chance, for two dataset
seeds, on small datasets (8 rolls a class, 3 classes: chance is 1/3)."""

from __future__ import annotations

import numpy as np
import pytest

from augment.config import build_config
from augment.generate import generate
from learn.data import load_traces
from learn.models import evaluate

SEEDS = (1, 2)
PER_CLASS = 8


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = {}
    for seed in SEEDS:
        path = tmp_path_factory.mktemp(f"q{seed}") / "d.h5"
        generate(build_config(per_class=PER_CLASS, seed=seed), path, workers=2, progress=False)
        d = load_traces(path)
        assert len(d["y"]) == 3 * PER_CLASS
        out[seed] = evaluate(d["X"], d["y"], cv=3, seed=0)["models"]
    return out


def test_accuracy_is_well_above_chance(results):
    # With 24 rolls, a chance-level model reaches 0.6 with probability ~0.1 % (binomial).
    for seed, models in results.items():
        for name in ("Linear Discriminant", "Gaussian SVM", "Random Subspace KNN"):
            assert models[name] >= 0.6, (seed, name, models[name])
        assert max(models.values()) >= 0.75, (seed, models)


def test_accuracy_is_stable_across_dataset_seeds(results):
    a, b = (results[s] for s in SEEDS)
    for name in ("Linear Discriminant", "Gaussian SVM", "Random Subspace KNN"):
        assert abs(a[name] - b[name]) <= 0.25, (name, a[name], b[name])
    mean = [np.mean([v for k, v in r.items() if k != "KNN"]) for r in (a, b)]
    assert min(mean) > 0.6
