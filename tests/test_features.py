"""Table II features against hand-computed values on synthetic peaks; the Table III models."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.pipeline import Pipeline

from learn.features import PeakFeatures, detect_peaks, feature_names, peak_features, threshold
from learn.models import (
    PAPER_TABLE_III,
    ModelFileError,
    evaluate,
    load_model,
    make_pipelines,
    save_model,
)

FS = 45.0


def triangle(n: int, a: int, p: int, b: int, amp: float) -> np.ndarray:
    """Linear rise from sample a to the top at p, linear fall to b: a peak of known shape."""
    k = np.arange(n, dtype=float)
    up = np.clip((k - a) / (p - a), 0, None) * (k <= p)
    down = np.clip((b - k) / (b - p), 0, None) * (k > p)
    return amp * (up + down)


def test_asymmetric_peak_features_match_hand_computation():
    x = triangle(1500, a=100, p=300, b=350, amp=1.0)
    # threshold 0.2 (20 % of 1.0 > 0.05); above it from sample 141 (x(140) = 0.2 exactly)
    # to 339, first below at 340 (x(340) = 0.2)
    start, end, top = 141, 340, 300
    width = (end - start) / FS
    ttp = top / FS
    mid = (start + end) / 2 / FS
    expected = [1.0, ttp, width, (mid - ttp) / width * 100]
    got = peak_features(x[:, None], FS)[0]
    np.testing.assert_allclose(got[0], expected, rtol=1e-12)
    assert got[0, 3] == pytest.approx(-29.90, abs=0.01)  # a late maximum: negative skew
    np.testing.assert_array_equal(got[1], 0.0)  # no second peak: zeros


def test_symmetric_peak_has_zero_skew():
    x = triangle(1000, a=200, p=300, b=400, amp=0.5)
    amp, ttp, width, skew = peak_features(x, FS)[0, 0]
    assert amp == 0.5 and ttp == pytest.approx(300 / FS)
    assert skew == pytest.approx(100 * ((221 + 380) / 2 - 300) / (380 - 221), abs=1e-9)


def test_threshold_rule_of_table_ii():
    assert threshold(np.array([0.0, 0.1])) == 0.05  # 20 % of 0.1 is 0.02: the 0.05 floor
    assert threshold(np.array([0.0, 2.0])) == pytest.approx(0.4)
    assert threshold(np.array([np.nan, 1.0])) == pytest.approx(0.2)


def test_two_largest_peaks_in_time_order():
    x = triangle(2000, 100, 150, 200, 0.3) + triangle(2000, 600, 650, 700, 1.0) + \
        triangle(2000, 1200, 1250, 1300, 0.8)
    f = peak_features(x, FS)[0]
    np.testing.assert_allclose(f[:, 0], [1.0, 0.8])
    np.testing.assert_allclose(f[:, 1], [650 / FS, 1250 / FS])


def test_flat_channel_has_no_peaks():
    assert np.all(peak_features(np.zeros((500, 3)), FS) == 0)
    assert np.all(peak_features(np.full((500, 1), 0.04), FS) == 0)  # below the 0.05 floor


def split_peak() -> np.ndarray:
    """One wide peak with a brief dip below the threshold in the middle, and a noise blip."""
    x = triangle(1500, 100, 400, 700, 1.0)
    x[395:405] = 0.15  # dips below 0.2 for 10 samples (0.22 s)
    x[1000:1003] = 0.5  # a 3-sample blip
    return x


def test_paper_method_splits_improved_merges():
    x = split_peak()
    paper = detect_peaks(x, FS, "paper")
    improved = detect_peaks(x, FS, "improved")
    assert len(paper) == 3  # split in two, plus the blip
    assert len(improved) == 1  # merged, blip (< 0.2 s) dropped
    p = improved[0]
    # hysteresis: from where the trace first exceeds half the threshold to where it first
    # falls to it again; the dip took the top, so the maximum is x(405) = 295 / 300
    half = 0.5 * 0.2 * (295 / 300)
    assert p.start == math.floor(100 + 300 * half) + 1
    assert p.end == math.ceil(700 - 300 * half)
    assert p.top == 405 and p.amplitude == pytest.approx(295 / 300)


def test_transformer_in_a_pipeline():
    X = np.stack([np.column_stack([triangle(800, 100 + 10 * c, 200 + 10 * c, 300 + 10 * c, 1.0)
                                   for c in range(12)]) for _ in range(4)])
    t = PeakFeatures()
    assert t.fit_transform(X).shape == (4, 80)
    assert len(t.get_feature_names_out()) == 80
    assert feature_names()[0] == "taxel2_peak1_amplitude"
    c = clone(PeakFeatures(method="improved", n_peaks=1))
    assert c.get_params()["method"] == "improved" and c.fit_transform(X).shape == (4, 40)
    with pytest.raises(ValueError):
        PeakFeatures().fit(X[0])


def test_table_iii_pipelines():
    pipes = make_pipelines(seed=0)
    assert set(pipes) == set(PAPER_TABLE_III)
    for p in pipes.values():
        assert isinstance(p, Pipeline) and p.named_steps["pca"].n_components == 0.95
    sub = pipes["Random Subspace KNN"].named_steps["model"]
    assert sub.n_estimators == 30 and sub.max_features == 0.5 and not sub.bootstrap
    assert sub.estimator.n_neighbors == 1


def synthetic_dataset(n_per_class: int = 12, seed: int = 0):
    """Three classes that differ in peak width and height, as edges and faces do."""
    rng = np.random.default_rng(seed)
    X, y = [], []
    for label, (half, amp) in enumerate(((10, 0.3), (40, 0.45), (90, 0.6))):
        for _ in range(n_per_class):
            chans = []
            for c in range(12):
                p = 300 + 60 * c + int(rng.integers(-20, 20))
                chans.append(triangle(1500, p - half, p, p + half, amp + rng.normal(0, 0.02)) +
                             rng.normal(0, 0.005, 1500))
            X.append(np.column_stack(chans))
            y.append(label)
    return np.stack(X), np.array(y)


def test_evaluate_separates_separable_classes():
    X, y = synthetic_dataset()
    res = evaluate(X, y, cv=3, seed=0)
    assert res["models"]["Random Subspace KNN"] > 0.9
    assert 1 <= res["pca_components"] <= 80 and res["n_features"] == 80
    assert len(res["pca_components_per_fold"]) == 3


def test_model_file_roundtrip_and_refusal(tmp_path):
    X, y = synthetic_dataset(6)
    model = make_pipelines(seed=0)["Random Subspace KNN"].fit(X, y)
    path = save_model(model, tmp_path / "m.skops", ["a", "b", "c"])
    loaded, names = load_model(path)
    np.testing.assert_array_equal(loaded.predict(X), model.predict(X))
    assert names == ["a", "b", "c"]
    # a file carrying a type outside the Table III set is refused, not executed
    import skops.io as sio
    from sklearn.preprocessing import FunctionTransformer

    evil = tmp_path / "evil.skops"
    sio.dump({"model": FunctionTransformer(func=np.sum), "format": "etroll-model-1"}, evil)
    with pytest.raises(ModelFileError, match="untrusted"):
        load_model(evil)
    junk = tmp_path / "junk.skops"
    junk.write_bytes(b"nope")
    with pytest.raises(ModelFileError):
        load_model(junk)


# ------------------------------------------------------------------ input validation
@pytest.mark.parametrize("fs", [0.0, -45.0, float("nan"), float("inf"), True, "45"])
def test_peak_features_refuses_a_bad_rate(fs):
    with pytest.raises(ValueError, match="sample rate fs must be a finite number > 0"):
        peak_features(np.zeros((100, 2)), fs)


def test_peak_features_refuses_nan_inside_but_accepts_padding():
    x = triangle(1500, 100, 300, 500, 1.0)[:, None].repeat(3, axis=1)
    padded = x.copy()
    padded[1200:] = np.nan  # learn.data pads short rolls at the end
    padded[:50] = np.nan  # and blanks samples outside an analysis window
    np.testing.assert_array_equal(peak_features(padded, FS), peak_features(x, FS))
    holed = x.copy()
    holed[250, 1] = np.nan
    with pytest.raises(ValueError, match="NaN at sample 250 of channel 1, inside"):
        peak_features(holed, FS)
    x[10, 2] = np.inf
    with pytest.raises(ValueError, match="infinite at sample 10 of channel 2"):
        peak_features(x, FS)


def test_peak_features_refuses_a_transposed_trace():
    x = np.column_stack([triangle(1500, 100 + 50 * c, 300 + 50 * c, 500 + 50 * c, 1.0)
                         for c in range(10)])
    assert peak_features(x, FS).shape == (10, 2, 4)
    with pytest.raises(ValueError, match=r"got shape \(10, 1500\).*pass trace.T"):
        peak_features(x.T, FS)  # (C, T): would silently be 1500 channels of 10 samples
    with pytest.raises(ValueError, match="fewer samples than channels"):
        PeakFeatures().fit(np.stack([x, x]).transpose(0, 2, 1))
    with pytest.raises(ValueError, match="n_peaks"):
        peak_features(x, FS, n_peaks=0)
    with pytest.raises(ValueError, match="no samples"):
        peak_features(np.zeros((0, 3)), FS)


def test_folds_too_small_for_the_models_say_so():
    from learn.models import check_folds

    y = np.repeat([0, 1, 2], 2)
    with pytest.raises(ValueError, match="trains on 3 rolls per fold.*Linear Discriminant"):
        check_folds(y, 2)
    with pytest.raises(ValueError, match="needs at least 3 rolls in each class"):
        check_folds(y, 3)
    with pytest.raises(ValueError, match="at least 2 folds"):
        check_folds(y, 1)
    with pytest.raises(ValueError, match="at least 2 classes"):
        check_folds(np.zeros(6, int), 2)
    assert check_folds(np.repeat([0, 1, 2], 3), 3) == 6
    X, y = synthetic_dataset(2)
    with pytest.raises(ValueError, match="Linear Discriminant"):  # not sklearn's traceback
        evaluate(X, y, cv=2)


def test_save_model_is_atomic_and_refuses_what_it_must_not_replace(tmp_path):
    from common.files import OutputError

    X, y = synthetic_dataset(3)
    model = make_pipelines(seed=0, n_train=9)["KNN"].fit(X, y)
    target = tmp_path / "target.skops"
    link = tmp_path / "link.skops"
    link.symlink_to(target.name)
    assert save_model(model, link, ["a", "b", "c"]) == target  # the link's target is written
    assert link.is_symlink() and load_model(link)[1] == ["a", "b", "c"]
    with pytest.raises(OutputError, match="exists; pass --force"):
        save_model(model, target, ["a", "b", "c"], force=False)
    with pytest.raises(OutputError, match="not a regular file"):
        save_model(model, "/dev/null", ["a", "b", "c"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.skops", "target.skops"]


# ------------------------------------------------------------------ figures
def captured_figure(monkeypatch):
    import learn.plots

    figs = []
    monkeypatch.setattr(learn.plots, "_save", lambda fig, path, dpi, force: figs.append(fig))
    return figs


def test_confusion_figure_labels_fit_five_classes(monkeypatch):
    from learn.plots import confusion_figure

    figs = captured_figure(monkeypatch)
    names = ["cylinder", "hexagon", "square", "triangle", "pentagon"]
    confusion_figure(np.eye(5, dtype=int) * 30, names, "KNN: 100.0% (3-fold)", "c.png")
    ax = figs[0].axes[0]
    ticks = ax.get_xticklabels()
    assert [t.get_text() for t in ticks] == names and all(t.get_rotation() > 0 for t in ticks)
    assert ax.get_xlabel() == "predicted class" and ax.get_ylabel() == "true class"
    with pytest.raises(ValueError, match="does not match"):
        confusion_figure(np.eye(3), names, "t", "c.png")


def test_peaks_figure_has_a_legend_and_units(monkeypatch):
    from learn.plots import peaks_figure

    figs = captured_figure(monkeypatch)
    x = np.column_stack([triangle(900, 100 + 40 * c, 200 + 40 * c, 300 + 40 * c, 0.5)
                         for c in range(12)])
    peaks_figure([x, x], ["cylinder", "square"], "p.png")
    fig = figs[0]
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    for marker in ("peak start", "peak end", "peak (amplitude)", "temporal mid-point",
                   "threshold (Table II)"):
        assert marker in labels
    assert all(ax.get_ylabel().endswith("(N)") for ax in fig.axes)
    assert "(s)" in fig.axes[-1].get_xlabel()
