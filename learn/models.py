"""The six classifiers of the paper's Table III, each a Pipeline: peak features -> standardise ->
PCA keeping 95 % of the variance -> model; stratified k-fold evaluation; safe model files.

MATLAB Classification Learner presets, as scikit-learn (the paper used MATLAB):

* Linear Discriminant: ``LinearDiscriminantAnalysis``.
* Gaussian SVM: ``SVC(kernel="rbf")`` (MATLAB's "Medium Gaussian SVM", one-vs-one).
* KNN: ``KNeighborsClassifier(10)`` (MATLAB's "Medium KNN": 10 neighbours, Euclidean).
* Bagged Trees: 30 bagged decision trees (MATLAB's "Bagged Trees" preset, 30 learners).
* Random Subspace KNN: 30 nearest-neighbour learners, each on half the predictors, no bootstrap
  (MATLAB's "Subspace KNN": Ensemble method Subspace, 30 learners, subspace dimension = half).
* SVM Kernel: a Gaussian kernel approximated by random features and a linear SVM (MATLAB's
  ``fitckernel``, "SVM Kernel").

Standardising before PCA is our choice (assumption): the features mix units (N, s, %), and PCA
on raw values would be ruled by the time features.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

import numpy as np
from sklearn.base import clone
from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
from sklearn.ensemble import BaggingClassifier
from sklearn.kernel_approximation import RBFSampler
from sklearn.metrics import accuracy_score, confusion_matrix
from sklearn.model_selection import StratifiedKFold, cross_val_predict
from sklearn.neighbors import KNeighborsClassifier
from sklearn.pipeline import Pipeline, make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.svm import SVC, LinearSVC
from sklearn.tree import DecisionTreeClassifier

from learn.features import PeakFeatures

#: Paper Table III, three-fold cross-validation accuracies.
PAPER_TABLE_III = {
    "Linear Discriminant": 0.622,
    "Gaussian SVM": 0.822,
    "KNN": 0.700,
    "Bagged Trees": 0.756,
    "Random Subspace KNN": 0.956,
    "SVM Kernel": 0.767,
}
PAPER_PCA_COMPONENTS = 22  # paper III-E: "22 components with a 95% variance"


def _models(seed: int, knn_k: int = 10) -> dict[str, object]:
    return {
        "Linear Discriminant": LinearDiscriminantAnalysis(),
        "Gaussian SVM": SVC(kernel="rbf", gamma="scale", random_state=seed),
        "KNN": KNeighborsClassifier(n_neighbors=knn_k),
        "Bagged Trees": BaggingClassifier(DecisionTreeClassifier(random_state=seed),
                                          n_estimators=30, random_state=seed),
        "Random Subspace KNN": BaggingClassifier(KNeighborsClassifier(n_neighbors=1),
                                                 n_estimators=30, max_features=0.5,
                                                 bootstrap=False, bootstrap_features=False,
                                                 random_state=seed),
        "SVM Kernel": make_pipeline(RBFSampler(gamma=0.1, n_components=500, random_state=seed),
                                    LinearSVC(C=1.0, random_state=seed)),
    }


def make_pipelines(seed: int = 0, features: PeakFeatures | Literal["passthrough"] | None = None,
                   variance: float = 0.95, n_train: int | None = None) -> dict[str, Pipeline]:
    """The Table III models, each features -> scaler -> PCA(95 %) -> model. ``n_train``: the
    smallest training set they will see (KNN's 10 neighbours are capped to it).
    ``features="passthrough"``: the pipelines take feature rows computed beforehand (a
    features file, :mod:`learn.store`) instead of traces; :func:`with_features` puts the
    feature step back in front of such a fitted pipeline."""
    knn_k = 10 if n_train is None else max(1, min(10, n_train))
    from sklearn.decomposition import PCA

    feats = ("passthrough" if isinstance(features, str) and features == "passthrough"
             else clone(features or PeakFeatures()))
    return {name: Pipeline([("features", feats), ("scale", StandardScaler()),
                            ("pca", PCA(n_components=variance, svd_solver="full")),
                            ("model", model)])
            for name, model in _models(seed, knn_k).items()}


def check_folds(y: np.ndarray, cv: int, seed: int = 0) -> int:
    """Check that stratified ``cv``-fold cross-validation can train every Table III model on
    the labels ``y``, and return the smallest training fold. Raises ValueError (one line):
    fewer than 2 folds or 2 classes, a class with fewer rolls than folds, or training folds
    no larger than the number of classes (Linear Discriminant needs more rows than classes)."""
    y = np.asarray(y)
    if isinstance(cv, bool) or not isinstance(cv, int | np.integer) or cv < 2:
        raise ValueError(f"cross-validation needs at least 2 folds, got {cv!r}")
    if y.ndim != 1 or y.size == 0:
        raise ValueError(f"labels must be a non-empty 1-D array, got shape {y.shape}")
    classes, counts = np.unique(y, return_counts=True)
    if classes.size < 2:
        raise ValueError(f"classification needs at least 2 classes, got {classes.size}")
    if counts.min() < cv:
        raise ValueError(f"{cv}-fold cross-validation needs at least {cv} rolls in each class; "
                         f"the smallest class has {int(counts.min())}")
    folds = StratifiedKFold(n_splits=cv, shuffle=True, random_state=seed)
    n_train = min(len(tr) for tr, _ in folds.split(np.zeros((y.size, 1)), y))
    if n_train <= classes.size:
        raise ValueError(f"{cv}-fold cross-validation trains on {n_train} rolls per fold, but "
                         f"Linear Discriminant needs more training rolls than the "
                         f"{classes.size} classes; use more rolls per class")
    return n_train


def with_features(model: Pipeline, features: PeakFeatures) -> Pipeline:
    """A pipeline fitted on feature rows (``make_pipelines(features="passthrough")``) with the
    feature step ``features`` (fitted) in front, so that it takes traces. The same model as
    the whole pipeline fitted on the traces: PeakFeatures is stateless (its ``fit`` only
    checks the input), so the later steps see the same rows either way."""
    if model.steps[0][0] != "features":
        raise ValueError("expected a Table III pipeline (its first step named 'features')")
    return Pipeline([("features", features), *model.steps[1:]])


def evaluate(X: np.ndarray, y: np.ndarray, cv: int = 3, seed: int = 0,
             features: PeakFeatures | None = None, precomputed: bool = False) -> dict[str, Any]:
    """Stratified ``cv``-fold cross-validated accuracy of every model (features computed once
    and shared: the feature step is stateless, so this equals running each full pipeline).
    ``precomputed``: X is already the feature matrix (n, F) that ``features`` makes of the
    traces (a features file, :mod:`learn.store`); the results are those of the traces.
    Raises ValueError when the folds cannot train every model (see :func:`check_folds`)."""
    y = np.asarray(y)
    if len(X) != y.size:
        raise ValueError(f"{len(X)} {'feature rows' if precomputed else 'traces'} but {y.size} "
                         "labels")
    n_train = check_folds(y, cv, seed)
    if precomputed:
        F = np.asarray(X, dtype=float)
        if F.ndim != 2:
            raise ValueError(f"precomputed features must be (n_rolls, n_features), got {F.shape}")
    else:
        F = (features or PeakFeatures()).fit(X).transform(X)
    folds = StratifiedKFold(n_splits=cv, shuffle=True, random_state=seed)
    results: dict[str, Any] = {"models": {}, "confusion": {}, "predictions": {}}
    for name, pipe in make_pipelines(seed, "passthrough", n_train=n_train).items():
        head = Pipeline(pipe.steps[1:])  # scaler, PCA, model on the shared features
        pred = cross_val_predict(head, F, y, cv=folds)
        results["models"][name] = float(accuracy_score(y, pred))
        results["confusion"][name] = confusion_matrix(y, pred, labels=np.unique(y))
        results["predictions"][name] = pred
    def pca_of(rows: np.ndarray) -> int:
        from sklearn.decomposition import PCA

        scaled = StandardScaler().fit_transform(rows)
        return int(PCA(n_components=0.95, svd_solver="full").fit(scaled).n_components_)

    results["pca_components"] = pca_of(F)
    results["pca_components_per_fold"] = [pca_of(F[tr]) for tr, _ in folds.split(F, y)]
    results["n_features"] = int(F.shape[1])
    results["features"] = F
    return results


# ------------------------------------------------------------------ model files (no pickle)
def _trusted_types() -> list[str]:
    """Every type a saved Table III pipeline contains: sklearn's and ours, nothing else."""
    return [
        "learn.features.PeakFeatures",
        "sklearn.pipeline.Pipeline", "sklearn.preprocessing._data.StandardScaler",
        "sklearn.decomposition._pca.PCA",
        "sklearn.discriminant_analysis.LinearDiscriminantAnalysis",
        "sklearn.svm._classes.SVC", "sklearn.svm._classes.LinearSVC",
        "sklearn.neighbors._classification.KNeighborsClassifier",
        "sklearn.neighbors._kd_tree.KDTree", "sklearn.neighbors._ball_tree.BallTree",
        "sklearn.metrics._dist_metrics.EuclideanDistance64",
        "sklearn.ensemble._bagging.BaggingClassifier",
        "sklearn.tree._classes.DecisionTreeClassifier", "sklearn.tree._tree.Tree",
        "sklearn.kernel_approximation.RBFSampler", "numpy.random._mt19937.MT19937",
        "numpy.random.mtrand.RandomState", "builtins.tuple",
    ]


class ModelFileError(ValueError):
    """A model file that is missing, foreign, or holds types we do not trust."""


def save_model(model: Pipeline, path: str | os.PathLike[str], label_names: list[str], *,
               force: bool = True) -> Path:
    """Write a fitted pipeline with skops (no pickle: loading cannot run arbitrary code),
    atomically, to a regular file only (see :func:`common.files.write_atomically`; with
    ``force=False`` an existing file is refused). Returns the path written (a symlink
    resolved to its target)."""
    import skops.io as sio

    from common.files import write_atomically

    obj = {"model": model, "label_names": list(label_names), "format": "etroll-model-1"}
    return write_atomically(path, lambda tmp: sio.dump(obj, tmp), force=force)


def load_model(path: str | os.PathLike[str]) -> tuple[Pipeline, list[str]]:
    """Load a model file written by :func:`save_model`, refusing any type outside the known
    Table III set."""
    import skops.io as sio

    p = Path(path)
    if not p.is_file():
        raise ModelFileError(f"{p}: no such model file")
    try:
        untrusted = sio.get_untrusted_types(file=p)
    except Exception as e:  # skops raises several kinds for a foreign file
        raise ModelFileError(f"{p}: not a skops model file ({type(e).__name__})") from None
    bad = sorted(set(untrusted) - set(_trusted_types()))
    if bad:
        raise ModelFileError(f"{p}: refusing untrusted types {bad}")
    obj = sio.load(p, trusted=untrusted)
    if not isinstance(obj, dict) or obj.get("format") != "etroll-model-1":
        raise ModelFileError(f"{p}: not an E-TRoll model file")
    return obj["model"], list(obj["label_names"])
