"""etroll features: Table II features computed once, stored beside the dataset, used by etroll
classify; bit for bit the pipeline's own, resumable after SIGKILL, never stale."""

from __future__ import annotations

import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from augment.config import build_config
from augment.generate import generate
from etroll.cli import main
from learn.data import load_traces
from learn.features import PeakFeatures
from learn.store import features_dir, load_stored

ROOT = Path(__file__).resolve().parent.parent
N_SHARDS = 6  # 12 rolls, 2 a shard


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("feat") / "d.h5"
    generate(build_config(per_class=4, seed=5), out, workers=2, progress=False, shard_size=2)
    return out


def copy_dataset(src: Path, dst_dir: Path) -> Path:
    """The master and its shards (not its features) in a directory of their own."""
    dst_dir.mkdir(parents=True)
    shutil.copy2(src, dst_dir / src.name)
    shutil.copytree(src.with_name(src.name + ".shards"), dst_dir / (src.name + ".shards"))
    return dst_dir / src.name


def run_cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "etroll", *args], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


def feature_files(ds: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(features_dir(ds).glob("features-*.h5"))}


def in_pipeline(ds: Path, method: str, window: str) -> tuple[np.ndarray, dict]:
    """What etroll classify computes from the traces: PeakFeatures on load_traces."""
    d = load_traces(ds, window)
    feats = PeakFeatures(fs=d["rate_hz"], channels=d["used_channels"], method=method,
                         n_peaks=1 if window == "single" else 2)
    return feats.fit(d["X"]).transform(d["X"]), d


@pytest.mark.parametrize("method, window", [("paper", "full"), ("improved", "full"),
                                            ("paper", "single"), ("improved", "single")])
def test_stored_features_are_the_pipelines_bit_for_bit(dataset, tmp_path, method, window,
                                                       capsys):
    ds = copy_dataset(dataset, tmp_path / "a")
    flags = ["--method", method, *(["--single-roll"] if window == "single" else [])]
    assert main(["features", str(ds), "--workers", "2", "--no-progress", "--json",
                 *flags]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["rolls"], summary["shards"], summary["computed_shards"]) == (12, N_SHARDS,
                                                                                 N_SHARDS)
    stored, why = load_stored(ds, method, window)
    assert why == "" and stored is not None
    F, d = in_pipeline(ds, method, window)
    assert stored["F"].dtype == F.dtype and stored["F"].tobytes() == F.tobytes()
    assert np.array_equal(stored["y"], d["y"]) and np.array_equal(stored["index"], d["index"])
    # every file says what it holds: rows of its rolls, their labels, status, feature names
    with h5py.File(ds) as m:
        label, status = m["label"][:], m["status"][:]
    names = PeakFeatures(n_peaks=1 if window == "single" else 2,
                         channels=d["used_channels"]).get_feature_names_out()
    for path in sorted(features_dir(ds).glob("features-*.h5")):
        with h5py.File(path) as f:
            s, e = int(f.attrs["start"]), int(f.attrs["stop"])
            assert np.array_equal(f["label"][:], label[s:e])
            assert np.array_equal(f["status"][:], status[s:e])
            assert [n.decode() for n in f["feature_names"][:]] == list(names)
            assert json.loads(f.attrs["options"])["window"] == window
            assert f["features"].shape == (e - s, len(names))
    # one worker writes the same files, byte for byte
    one = copy_dataset(dataset, tmp_path / "b")
    assert main(["features", str(one), "--workers", "1", "--no-progress", *flags]) == 0
    assert feature_files(one) == feature_files(ds)


def test_classify_from_stored_features_equals_classify_from_traces(dataset, tmp_path,
                                                                    monkeypatch, capsys):
    import augment.dataset
    import learn.data

    ds = copy_dataset(dataset, tmp_path / "a")
    common = ["--cv", "3", "--json", "--force"]
    assert main(["classify", str(ds), *common, "--out", str(tmp_path / "traces"),
                 "--save-model", str(tmp_path / "traces.skops")]) == 0
    from_traces = json.loads(capsys.readouterr().out)
    assert from_traces["features_source"] == "traces"
    assert main(["features", str(ds), "--no-progress"]) == 0
    capsys.readouterr()

    def no_traces(*a, **k):
        raise AssertionError("classify loaded the dataset's traces although features are stored")

    monkeypatch.setattr(learn.data, "load_any", no_traces)
    monkeypatch.setattr(learn.data, "load_traces", no_traces)
    monkeypatch.setattr(augment.dataset, "load", no_traces)  # reads only the peaks figure's rolls
    assert main(["classify", str(ds), *common, "--out", str(tmp_path / "stored"),
                 "--save-model", str(tmp_path / "stored.skops")]) == 0
    from_stored = json.loads(capsys.readouterr().out)
    monkeypatch.undo()
    assert from_stored.pop("features_source") == "stored"
    assert from_stored.pop("features_dir") == str(features_dir(ds))
    del from_traces["features_source"]
    assert {k: v for k, v in from_stored.items() if k != "model_file"} == \
        {k: v for k, v in from_traces.items() if k != "model_file"}
    # the figures too: the peaks figure's traces are the same rolls, read alone
    for name in ("confusion.png", "peaks.png"):
        assert (tmp_path / "stored" / name).read_bytes() == (tmp_path / "traces" / name
                                                            ).read_bytes(), name
    # the model fitted on stored rows takes traces, and is the one fitted on the traces
    from learn.models import load_model

    a, _ = load_model(tmp_path / "traces.skops")
    b, _ = load_model(tmp_path / "stored.skops")
    X = load_traces(ds)["X"]
    assert np.array_equal(a.predict(X), b.predict(X))
    assert [s for s, _ in a.steps] == [s for s, _ in b.steps]
    assert np.array_equal(a.named_steps["pca"].components_, b.named_steps["pca"].components_)
    predicted = []
    for model in (tmp_path / "traces.skops", tmp_path / "stored.skops"):
        assert main(["predict", "--model", str(model), str(ds), "--json"]) == 0
        predicted.append(json.loads(capsys.readouterr().out))
    assert predicted[0] == predicted[1]
    # the text output says where the features came from
    assert main(["classify", str(ds)]) == 0
    assert capsys.readouterr().out.splitlines()[0] == "features: stored (d.h5.features)"
    # --single-roll: 40 features, stored separately; equal results again
    assert main(["classify", str(ds), "--single-roll", "--json"]) == 0
    single_traces = json.loads(capsys.readouterr().out)
    assert main(["features", str(ds), "--single-roll", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["classify", str(ds), "--single-roll", "--json"]) == 0
    single_stored = json.loads(capsys.readouterr().out)
    assert (single_traces.pop("features_source"), single_stored.pop("features_source"),
            single_stored.pop("features_dir")) == ("traces", "stored", str(features_dir(ds)))
    assert single_stored == single_traces and single_stored["n_features"] == 40


def test_a_failed_roll_is_stored_without_features_and_left_out_like_the_traces(
        dataset, tmp_path, capsys):
    ds = copy_dataset(dataset, tmp_path / "a")
    shard = next(iter(sorted(ds.with_name(ds.name + ".shards").glob("shard-*.h5"))))
    with h5py.File(shard, "r+") as f:  # roll 1 lost its object
        f["status"][1] = 1
    assert main(["features", str(ds), "--no-progress"]) == 0
    first = sorted(features_dir(ds).glob("features-*.h5"))[0]
    with h5py.File(first) as f:
        assert np.isnan(f["features"][1]).all() and (f["peak_counts"][1] == -1).all()
        assert f["status"][1] == 1 and np.isfinite(f["features"][0]).all()
    stored, _ = load_stored(ds)
    F, d = in_pipeline(ds, "paper", "full")
    assert stored["F"].tobytes() == F.tobytes() and list(stored["index"]) == list(d["index"])
    capsys.readouterr()
    res = run_cli("classify", str(ds), "--json")
    assert res.returncode == 0 and json.loads(res.stdout)["features_source"] == "stored"
    assert res.stderr.strip() == (f"etroll classify: warning: {ds}: incomplete dataset, using "
                                  "11 of 12 rolls (1 failed)")


def test_stored_features_outlive_the_shards_but_figures_and_models_need_them(dataset,
                                                                            tmp_path):
    ds = copy_dataset(dataset, tmp_path / "a")
    assert run_cli("features", str(ds), "--no-progress").returncode == 0
    shutil.rmtree(ds.with_name(ds.name + ".shards"))
    res = run_cli("classify", str(ds), "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["features_source"] == "stored"
    for flag, value in (("--out", "res"), ("--save-model", "m.skops")):
        res = run_cli("classify", str(ds), flag, str(tmp_path / value))
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 2 and len(lines) == 1, res.stderr
        assert "need the dataset's shards" in lines[0] and "Traceback" not in res.stderr
        assert not (tmp_path / value).exists()


#: etroll features, pausing SLOW_S after each file it stores (one worker: in this process)
SLOW = """
import os, sys, time
import learn.store as store
orig = store.compute_shard_file
def slow(*a, **k):
    n = orig(*a, **k)
    print("stored", a[0].start, flush=True)
    time.sleep(float(os.environ["SLOW_S"]))
    return n
store.compute_shard_file = slow
from etroll.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_resume_after_sigkill_redoes_only_the_missing_shards(dataset, tmp_path):
    reference = copy_dataset(dataset, tmp_path / "ref")
    assert run_cli("features", str(reference), "--no-progress").returncode == 0
    ds = copy_dataset(dataset, tmp_path / "killed")
    proc = subprocess.Popen([sys.executable, "-c", SLOW, "features", str(ds), "--workers", "1",
                             "--no-progress"], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "SLOW_S": "0.4"})
    try:
        for _ in range(2):  # two shards stored, the third being computed
            assert proc.stdout.readline().startswith("stored")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    where = features_dir(ds)
    kept = {p.name: p.stat().st_mtime_ns for p in where.glob("features-*.h5")}
    assert 2 <= len(kept) < N_SHARDS
    (where / ".features-000000010-000000012-x.h5.abcd.tmp").write_bytes(b"half")  # a torn write
    res = run_cli("features", str(ds), "--json", "--no-progress")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["computed_shards"] == N_SHARDS - len(kept)
    assert summary["reused_shards"] == len(kept)
    assert {p.name: p.stat().st_mtime_ns for p in where.glob("features-*.h5")
            if p.name in kept} == kept  # the finished ones untouched
    assert feature_files(ds) == feature_files(reference)  # identical files
    assert list(where.glob("*.tmp")) == []
    # a third run has nothing to do
    assert json.loads(run_cli("features", str(ds), "--json").stdout)["computed_shards"] == 0


def test_a_second_writer_is_refused_in_one_line(dataset, tmp_path):
    ds = copy_dataset(dataset, tmp_path / "a")
    proc = subprocess.Popen([sys.executable, "-c", SLOW, "features", str(ds), "--workers", "1",
                             "--no-progress"], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "SLOW_S": "60"})
    try:
        assert proc.stdout.readline().startswith("stored")
        res = run_cli("features", str(ds))
    finally:
        proc.kill()
        proc.wait(timeout=30)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert f"another etroll features (pid {proc.pid}) is writing" in lines[0]
    assert len(list(features_dir(ds).glob("features-*.h5"))) == 1


def test_stale_or_incomplete_features_are_not_used(dataset, tmp_path, capsys):
    ds = copy_dataset(dataset, tmp_path / "a")
    assert main(["features", str(ds), "--method", "improved", "--no-progress"]) == 0
    capsys.readouterr()
    # another method: not used, and classify says why
    assert main(["classify", str(ds)]) == 0
    assert capsys.readouterr().out.splitlines()[0] == (
        "features: computed from the traces (d.h5.features holds none for these options: "
        "etroll features stores them)")
    assert load_stored(ds, "improved")[0] is not None and load_stored(ds, "paper")[0] is None
    # one file missing: not used; etroll features computes only that one
    assert main(["features", str(ds), "--json", "--no-progress"]) == 0
    digest = json.loads(capsys.readouterr().out)["options_digest"]
    paper = sorted(features_dir(ds).glob(f"features-*-{digest}.h5"))
    assert len(paper) == N_SHARDS
    paper[3].unlink()
    stored, why = load_stored(ds)
    assert stored is None and why == (f"d.h5.features holds {N_SHARDS - 1} of {N_SHARDS} "
                                      "shards for these options")
    assert main(["classify", str(ds)]) == 0
    assert "holds 5 of 6 shards" in capsys.readouterr().out.splitlines()[0]
    assert main(["features", str(ds), "--json", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["computed_shards"] == 1
    # a file under the right name that says it holds other options, or is not HDF5: not
    # used, and recomputed
    with h5py.File(paper[2], "r+") as f:
        f.attrs["options_digest"] = "0" * 16
    paper[4].write_bytes(b"not hdf5")
    assert load_stored(ds)[0] is None
    assert main(["features", str(ds), "--json", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["computed_shards"] == 2
    assert load_stored(ds)[0] is not None
    # another dataset (another digest) given this one's features, one of them even under
    # its own name: not used; its own are computed
    other = tmp_path / "b" / "d.h5"
    other.parent.mkdir()
    generate(build_config(per_class=1, seed=6), other, workers=1, progress=False, shard_size=2)
    shutil.copytree(features_dir(ds), features_dir(other))
    with h5py.File(other) as f:
        other_digest = str(f.attrs["digest"])
    forged = paper[0].name.replace(paper[0].name.split("-")[3], other_digest)
    shutil.copy(paper[0], features_dir(other) / forged)
    stored, why = load_stored(other)
    assert stored is None and why == "d.h5.features holds none for these options"
    assert main(["features", str(other), "--json", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["computed_shards"] == 2
    stored, _ = load_stored(other)
    assert stored["F"].tobytes() == in_pipeline(other, "paper", "full")[0].tobytes()


@pytest.mark.parametrize("case", ["missing", "not_hdf5", "roll_file", "directory",
                                  "incomplete", "foreign_shard", "workers_0", "bad_method"])
def test_bad_input_one_line_exit_2_nothing_written(case, dataset, tmp_path):
    ds = copy_dataset(dataset, tmp_path / "a")
    args = ["features", str(ds)]
    message = {"missing": "no such file", "not_hdf5": "not an HDF5 file",
               "roll_file": "a roll file", "directory": "a directory, not a file",
               "incomplete": "incomplete dataset", "foreign_shard": "belongs to another dataset",
               "workers_0": "argument --workers: must be >= 1",
               "bad_method": "argument --method: invalid choice"}[case]
    shards = sorted(ds.with_name(ds.name + ".shards").glob("shard-*.h5"))
    if case == "missing":
        args = ["features", str(tmp_path / "a" / "none.h5")]
    elif case == "not_hdf5":
        (tmp_path / "a" / "x.h5").write_text("no")
        args = ["features", str(tmp_path / "a" / "x.h5")]
    elif case == "roll_file":
        shutil.copy(ROOT / "tests" / "data" / "swap_run.h5", tmp_path / "a" / "run.h5")
        args = ["features", str(tmp_path / "a" / "run.h5")]
    elif case == "directory":
        args = ["features", str(tmp_path / "a")]
    elif case == "incomplete":
        shards[2].unlink()
    elif case == "foreign_shard":
        with h5py.File(shards[1], "r+") as f:
            f.attrs["digest"] = "0123456789abcdef"
    elif case == "workers_0":
        args += ["--workers", "0"]
    else:
        args += ["--method", "best"]
    before = sorted(tmp_path.rglob("*"))
    res = run_cli(*args)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert lines[0].startswith("etroll features: error: ") and message in lines[0], lines[0]
    assert "Traceback" not in res.stderr
    assert sorted(tmp_path.rglob("*")) == before  # no features directory, no file


@pytest.mark.parametrize("case", ["symlink_to_dir", "symlink_to_device", "device", "file",
                                  "fifo"])
def test_an_output_directory_that_is_not_a_plain_directory_is_refused(case, dataset, tmp_path):
    ds = copy_dataset(dataset, tmp_path / "a")
    where = features_dir(ds)
    message = "is a symlink" if case.startswith("symlink") else "is not a directory"
    if case == "symlink_to_dir":
        (tmp_path / "elsewhere").mkdir()
        where.symlink_to(tmp_path / "elsewhere")
    elif case == "symlink_to_device":
        where.symlink_to("/dev/null")
    elif case == "device":
        if os.geteuid() != 0:
            pytest.skip("creating a device node needs root")
        os.mknod(where, 0o600 | stat.S_IFCHR, os.makedev(1, 3))  # like /dev/null
    elif case == "file":
        where.write_text("mine")
    else:
        os.mkfifo(where)
    before = sorted(tmp_path.rglob("*"))
    res = run_cli("features", str(ds))
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and message in lines[0], res.stderr
    assert sorted(tmp_path.rglob("*")) == before
    if case == "file":
        assert where.read_text() == "mine"


def test_a_directory_on_a_features_files_name_is_refused_before_the_work(dataset, tmp_path):
    ds = copy_dataset(dataset, tmp_path / "a")
    assert run_cli("features", str(ds), "--no-progress").returncode == 0
    files = sorted(features_dir(ds).glob("features-*.h5"))
    files[1].unlink()
    files[1].mkdir()
    before = {p.name: p.stat().st_mtime_ns for p in files if p.is_file()}
    res = run_cli("features", str(ds))
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and "is a directory" in lines[0], res.stderr
    assert {p.name: p.stat().st_mtime_ns for p in files if p.is_file()} == before


def test_progress_bar_moves_per_roll_and_says_features(dataset, tmp_path):
    ds = copy_dataset(dataset, tmp_path / "a")
    res = run_cli("features", str(ds), "--workers", "1")
    assert res.returncode == 0 and "features: 100%" in res.stderr and "12/12" in res.stderr
    assert res.stdout.splitlines()[-1] == f"written to {features_dir(ds)}"
    t0 = time.perf_counter()
    res = run_cli("features", str(ds))  # nothing to do: no bar
    assert res.returncode == 0 and res.stderr == "" and time.perf_counter() - t0 < 60
