"""The streaming reader (augment.open_dataset) against augment.dataset.load of the same dataset:
the same values, bit for bit, batch by batch; selections equal masks computed from load's
arrays; shuffles are seeded permutations; memory and open files stay bounded; shards are
verified exactly as load verifies them and never read through the master's virtual datasets."""

from __future__ import annotations

import multiprocessing
import os
import pickle
import shutil
import subprocess
import sys
import tracemalloc
from pathlib import Path

import h5py
import numpy as np
import pytest

from augment import open_dataset
from augment.config import build_config
from augment.dataset import load
from augment.generate import generate
from augment.layout import ROLL_FIELDS, DatasetError, shard_dir

ALL = tuple(f.name for f in ROLL_FIELDS) + ("raw", "calibrated")
POSES = ("theta", "palm_width", "object_pos", "object_quat")
N = 6


def _copy(src: Path, dst_dir: Path) -> Path:
    dst_dir.mkdir()
    out = dst_dir / src.name
    shutil.copy(src, out)
    shutil.copytree(shard_dir(src), shard_dir(out))
    return out


def _shards(master: Path) -> list[Path]:
    return sorted(shard_dir(master).glob("shard-*.h5"))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """6 rolls of two objects in shards of 2, so batches cross shard boundaries."""
    out = tmp_path_factory.mktemp("reader") / "d.h5"
    generate(build_config(objects=("cylinder", "hexagon"), per_class=3, seed=7), out,
             workers=2, progress=False, shard_size=2)
    return out


@pytest.fixture(scope="module")
def reference(dataset) -> dict:
    return load(dataset, fields=ALL)


@pytest.fixture(scope="module")
def holed(dataset, tmp_path_factory) -> Path:
    """The dataset with its middle shard (rolls 2-3) gone (those rows are missing) and roll 5
    marked failed (as the generator marks a roll whose object was lost)."""
    out = _copy(dataset, tmp_path_factory.mktemp("holed") / "c")
    _shards(out)[1].unlink()
    with h5py.File(_shards(out)[-1], "r+") as g:
        g["status"][1] = 1
    return out


def _concat(batches: list[dict], name: str) -> np.ndarray:
    return np.concatenate([b[name] for b in batches])


def _assert_bitwise(a: np.ndarray, b: np.ndarray, name: str) -> None:
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape, name
    np.testing.assert_array_equal(np.frombuffer(np.ascontiguousarray(a).tobytes(), np.uint8),
                                  np.frombuffer(np.ascontiguousarray(b).tobytes(), np.uint8),
                                  err_msg=name)


# ------------------------------------------------------------------ values
@pytest.mark.parametrize("batch_size", [1, 3, 4, 7])
def test_batches_concatenated_equal_load_bit_for_bit(dataset, reference, batch_size):
    with open_dataset(dataset) as ds:
        assert len(ds) == N and ds.complete and ds.missing_rolls == 0
        assert ds.label_names == reference["label_names"] == ["cylinder", "hexagon"]
        assert ds.rate_hz == reference["rate_hz"] and ds.config == reference["config"]
        np.testing.assert_array_equal(ds.used_channels, reference["used_channels"])
        batches = list(ds.batches(batch_size, fields=ALL))
    assert [len(b["index"]) for b in batches] == [min(batch_size, N - s)
                                                  for s in range(0, N, batch_size)]
    np.testing.assert_array_equal(_concat(batches, "index"), np.arange(N))
    for name in ALL:
        _assert_bitwise(_concat(batches, name), reference[name], name)
    assert set(batches[0]) == {*ALL, "index"}


def test_only_the_fields_asked_for_and_poses_decoded(dataset, reference):
    with open_dataset(dataset) as ds:
        (b,) = ds.batches(N, fields=("calibrated", *POSES))
    assert set(b) == {"calibrated", *POSES, "index"}  # raw_counts read for it, not returned
    for name in POSES:
        assert b[name].dtype == np.float32
        np.testing.assert_array_equal(b[name], reference[name], err_msg=name)
    length = reference["length"]
    for i in range(N):  # decoded: NaN exactly past each roll's length
        assert not np.isnan(b["object_pos"][i, : length[i]]).any()
        assert np.isnan(b["object_pos"][i, length[i]:]).all()


def test_a_missing_shard_reads_as_load_reads_it(holed):
    ref = load(holed, fields=ALL)
    with open_dataset(holed) as ds:
        assert not ds.complete and ds.missing_rolls == 2 == ref["missing_rolls"]
        batches = list(ds.batches(3, fields=ALL))
        np.testing.assert_array_equal(ds.select().indices, [0, 1, 4])
        np.testing.assert_array_equal(ds.select().indices, np.flatnonzero(ref["status"] == 0))
        np.testing.assert_array_equal(ds.select(status="missing").indices, [2, 3])
        np.testing.assert_array_equal(ds.select(status=("failed", -1)).indices, [2, 3, 5])
        np.testing.assert_array_equal(ds.select(status=1, classes="hexagon").indices, [5])
        missing = ds[2]
    for name in ALL:
        _assert_bitwise(_concat(batches, name), ref[name], name)
    assert missing["status"] == -1 and missing["label"] == -1
    assert np.isnan(missing["calibrated"]).all()


def test_items_are_load_rows(dataset, reference):
    with open_dataset(dataset) as ds:
        sel = ds.select(classes="hexagon").with_fields(("raw", "theta", "label", "x0_m"))
        assert len(sel) == 3 and sel.fields == ("raw", "theta", "label", "x0_m")
        for i in range(-len(sel), len(sel)):
            item, row = sel[i], sel.indices[i]
            assert item["index"] == row and set(item) == {"raw", "theta", "label", "x0_m",
                                                          "index"}
            for name in ("raw", "theta", "label", "x0_m"):
                _assert_bitwise(np.asarray(item[name]), reference[name][row], name)
        cut = sel.with_fields(("calibrated",), max_samples=100)[0]["calibrated"]
        np.testing.assert_array_equal(cut, reference["calibrated"][sel.indices[0], :100])
        assert [it["index"] for it in sel] == sel.indices.tolist()  # iteration stops


# ------------------------------------------------------------------ selection
def test_selections_equal_masks_from_load(dataset, reference):
    d = reference
    ok, x0, label = d["status"] == 0, d["x0_m"], d["label"]
    rows = np.arange(N)
    cases = [
        ({}, ok),
        ({"status": "all"}, np.ones(N, bool)),
        ({"status": ("ok", 1)}, np.isin(d["status"], (0, 1))),
        ({"classes": "cylinder"}, ok & (label == 0)),
        ({"classes": [1]}, ok & (label == 1)),
        ({"classes": ("cylinder", 1)}, ok),
        ({"index": slice(1, 5)}, ok & (rows >= 1) & (rows < 5)),
        ({"index": range(0, N, 2)}, ok & (rows % 2 == 0)),
        ({"index": [5, 0, 0, -3]}, ok & np.isin(rows, (0, 3, 5))),
        ({"index": rows > 3}, ok & (rows > 3)),
        ({"params": {"x0_m": (-0.005, 0.005)}}, ok & (x0 >= -0.005) & (x0 <= 0.005)),
        ({"params": {"params/x0_m": (None, 0.0)}}, ok & (x0 <= 0.0)),
        ({"params": {"x0_m": (x0[2], x0[2])}}, rows == 2),  # both ends included
        ({"params": {"x0_m": (0.0, None), "angle0_rad": (None, np.inf)}, "classes": 0},
         ok & (x0 >= 0.0) & (label == 0)),
    ]
    with open_dataset(dataset) as ds:
        for kw, mask in cases:
            sel = ds.select(**kw)
            np.testing.assert_array_equal(sel.indices, np.flatnonzero(mask), err_msg=str(kw))
            assert len(sel) == int(mask.sum())
            np.testing.assert_array_equal(sel.labels, label[mask])
        # a selection of a selection narrows it; its own statuses are kept
        sub = ds.select(status="all", index=slice(0, 4)).select(classes="hexagon")
        np.testing.assert_array_equal(sub.indices, np.flatnonzero((rows < 4) & (label == 1)))
        (b,) = sub.batches(10, fields=("calibrated", "label"))
    np.testing.assert_array_equal(b["index"], sub.indices)
    np.testing.assert_array_equal(b["calibrated"], d["calibrated"][sub.indices])


def test_selecting_reads_no_trace(dataset, monkeypatch):
    """Selection reads label, status and the params asked for; batches only the fields asked
    for (raw_counts only for raw or calibrated); nothing goes through a virtual dataset."""
    read: list[str] = []
    real = h5py.Dataset.__getitem__

    def spy(self, *a, **kw):
        assert not self.is_virtual, f"read through the virtual dataset {self.name}"
        read.append(self.name.strip("/"))
        return real(self, *a, **kw)

    monkeypatch.setattr(h5py.Dataset, "__getitem__", spy)
    with open_dataset(dataset) as ds:
        assert set(read) <= {"label_names", "calibration/slope", "calibration/intercept"}
        read.clear()
        ds.select(classes="hexagon", params={"x0_m": (-1.0, 1.0)})
        assert set(read) == {"label", "status", "x0_m"}
        read.clear()
        list(ds.batches(4, fields=("length", "theta")))
        assert set(read) == {"length", "theta"}
        read.clear()
        ds.with_fields(("calibrated",))[1]
        assert set(read) == {"raw_counts"}


# ------------------------------------------------------------------ shuffling, trimming
def test_shuffle_is_a_seeded_permutation_shard_by_shard(dataset, reference):
    with open_dataset(dataset) as ds:
        def order(seed, bs=4, sel=ds):
            batches = list(sel.batches(bs, fields=("calibrated",), shuffle=True, seed=seed))
            for b in batches:  # each roll's data travel with it
                np.testing.assert_array_equal(b["calibrated"], reference["calibrated"][b["index"]])
            return _concat(batches, "index").tolist()

        a = order(0)
        assert sorted(a) == list(range(N)) and a == order(0) == order(0, bs=1)
        assert a != order(1) and a != list(range(N))
        shards = [i // 2 for i in a]  # a shard's rolls come together
        assert all(shards[j] == shards[j + 1] for j in range(0, N, 2))
        sel = ds.select(index=[0, 2, 3, 5])
        assert sorted(order(3, sel=sel)) == [0, 2, 3, 5]
        fresh = [order(None) for _ in range(6)]  # no seed: fresh entropy each time
        assert all(sorted(f) == list(range(N)) for f in fresh) and len(set(map(tuple, fresh))) > 1


def test_drop_last_trim_and_max_samples(dataset, reference):
    length, cal = reference["length"], reference["calibrated"]
    with open_dataset(dataset) as ds:
        assert [len(b["index"]) for b in ds.batches(4, fields=("label",), drop_last=True)] == [4]
        assert [len(b["index"]) for b in ds.batches(3, fields=("label",), drop_last=True)] \
            == [3, 3]
        for b in ds.batches(4, fields=("calibrated", "phase", "label"), trim=True):
            n = int(length[b["index"]].max())
            assert b["calibrated"].shape[1:] == (n, 12) and b["phase"].shape[1] == n
            np.testing.assert_array_equal(b["calibrated"], cal[b["index"], :n])
            assert b["label"].shape == (len(b["index"]),)
        for b in ds.batches(4, fields=("calibrated", "theta"), max_samples=100):
            assert b["calibrated"].shape[1] == 100 and b["theta"].shape[1:] == (100, 2)
            np.testing.assert_array_equal(b["theta"], reference["theta"][b["index"], :100])
        (b,) = ds.batches(N, fields=("calibrated",), max_samples=10**9)
        assert b["calibrated"].shape == cal.shape


def test_streamed_peak_features_equal_load_traces(dataset):
    """The example's pipeline: features of streamed, filtered calibrated traces (trimmed) equal
    those of learn.data.load_traces, which loads everything."""
    from learn.data import load_traces
    from learn.features import PeakFeatures
    from twin.sensor import moving_average

    whole = load_traces(dataset)
    pf = PeakFeatures()
    feats, ys, rows = [], [], []
    with open_dataset(dataset) as ds:
        for b in ds.select().batches(4, fields=("calibrated", "length", "label"), trim=True):
            x = np.full(b["calibrated"].shape, np.nan)
            for j, n in enumerate(b["length"]):
                x[j, :n] = moving_average(b["calibrated"][j, :n], 20)
            feats.append(pf.transform(x))
            ys.append(b["label"])
            rows.append(b["index"])
    np.testing.assert_array_equal(np.concatenate(rows), whole["index"])
    np.testing.assert_array_equal(np.concatenate(ys), whole["y"])
    np.testing.assert_array_equal(np.concatenate(feats), pf.transform(whole["X"]))


# ------------------------------------------------------------------ bounds
def _open_files() -> int:
    return h5py.h5f.get_obj_count(h5py.h5f.OBJ_ALL, h5py.h5f.OBJ_FILE)


def test_batches_and_open_files_stay_bounded(dataset):
    before = _open_files()
    with open_dataset(dataset, max_open_shards=2) as ds:
        assert _open_files() == before  # the master is closed once read
        for bs in (1, 2, 5):
            for b in ds.batches(bs, fields=ALL, shuffle=True, seed=bs):
                assert all(v.shape[0] <= bs for v in b.values())
                assert _open_files() - before <= 2
        for i in (0, 5, 2, 4, 1, 3, 0):
            ds[i]
            assert _open_files() - before <= 2
    assert _open_files() == before


def test_memory_follows_the_batch_not_the_dataset(dataset):
    """Streaming every roll one at a time peaks as streaming one roll does (traced numpy
    allocations), far below load's."""
    fields = ("raw", "calibrated", *POSES)

    def peak(fn) -> int:
        tracemalloc.start()
        try:
            fn()
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    def stream(sel):
        for b in sel.batches(1, fields=fields):
            del b

    with open_dataset(dataset) as ds:
        one, every = ds.select(index=[0]), ds.select(status="all")
        stream(one)  # warm: handles open, small fields read
        p_one, p_all = peak(lambda: stream(one)), peak(lambda: stream(every))
    p_load = peak(lambda: load(dataset, fields=fields))
    assert p_all < 1.25 * p_one, (p_all, p_one)
    assert p_all < 0.4 * p_load, (p_all, p_load)


# ------------------------------------------------------------------ verification
def test_shards_are_looked_for_beside_the_master_only(dataset, tmp_path, monkeypatch):
    """A master copied without its shards reads as missing rolls, as load reads it, even when
    HDF5's own lookup (the current directory, HDF5_VDS_PREFIX) would find the shards."""
    c = tmp_path / "c"
    c.mkdir()
    shutil.copy(dataset, c / dataset.name)
    monkeypatch.chdir(dataset.parent)  # where a plain h5py read would find d.h5.shards
    monkeypatch.setenv("HDF5_VDS_PREFIX", str(dataset.parent))
    ref = load(c / dataset.name, fields=("raw", "status"))
    with open_dataset(c / dataset.name) as ds:
        assert not ds.complete and ds.missing_rolls == N and len(ds.select()) == 0
        (b,) = ds.batches(N, fields=("raw", "status"))
    assert (b["status"] == -1).all() and np.isnan(b["raw"]).all()
    _assert_bitwise(b["raw"], ref["raw"], "raw")


@pytest.mark.parametrize("damage", ["foreign", "truncated", "incomplete"])
def test_a_bad_shard_is_refused_in_load_s_one_line(dataset, tmp_path, damage):
    out = _copy(dataset, tmp_path / "c")
    shard = _shards(out)[1]
    if damage == "truncated":
        shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    else:
        with h5py.File(shard, "r+") as g:
            if damage == "foreign":
                g.attrs["digest"] = "0123456789abcdef"
            else:
                g.attrs["complete"] = False
    with pytest.raises(DatasetError) as from_load:
        load(out)
    with pytest.raises(DatasetError) as from_reader:
        open_dataset(out)
    msg = str(from_reader.value)
    assert msg == str(from_load.value) and shard.name in msg and "\n" not in msg
    assert {"foreign": "another dataset", "truncated": "unreadable",
            "incomplete": "incomplete"}[damage] in msg


def test_what_is_not_a_dataset_is_refused_like_load(dataset, tmp_path):
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = 1
    for p in (junk, other, tmp_path / "absent.h5", tmp_path):
        with pytest.raises(DatasetError) as a:
            load(p)
        with pytest.raises(DatasetError) as b:
            open_dataset(p)
        assert str(a.value) == str(b.value)


def test_bad_arguments_are_one_line_errors(dataset):
    with open_dataset(dataset) as ds:
        bad = [
            (lambda: ds.batches(0), ValueError, "batch_size"),
            (lambda: ds.batches(-2), ValueError, "batch_size"),
            (lambda: ds.batches(2.0), ValueError, "batch_size"),
            (lambda: ds.batches(True), ValueError, "batch_size"),
            (lambda: ds.batches(2, fields=("calibrated", "force")), DatasetError, "force"),
            (lambda: ds.batches(2, max_samples=0), ValueError, "max_samples"),
            (lambda: ds.batches(2, seed=1.5), ValueError, "seed"),
            (lambda: ds.with_fields(("nope",)), DatasetError, "nope"),
            (lambda: ds.select(classes="sphere"), ValueError, "sphere"),
            (lambda: ds.select(classes=2), ValueError, "unknown class 2"),
            (lambda: ds.select(classes=[True]), ValueError, "unknown class"),
            (lambda: ds.select(status="great"), ValueError, "great"),
            (lambda: ds.select(params={"x0_m": (0.01, -0.01)}), ValueError, "low"),
            (lambda: ds.select(params={"x0_m": (np.nan, 0.01)}), ValueError, "numbers"),
            (lambda: ds.select(params={"x0_m": 0.01}), ValueError, "(low, high)"),
            (lambda: ds.select(params={"x0_m": ("a", "b")}), ValueError, "numbers"),
            (lambda: ds.select(params={"colour": (0, 1)}), ValueError, "colour"),
            (lambda: ds.select(params={"taxel_gain": (0, 1)}), ValueError, "taxel_gain"),
            (lambda: ds.select(index=[N]), ValueError, f"index {N} out of range"),
            (lambda: ds.select(index=[-N - 1]), ValueError, "out of range"),
            (lambda: ds.select(index=[0.5]), ValueError, "whole numbers"),
            (lambda: ds.select(index=np.ones(N - 1, bool)), ValueError, "one value per roll"),
            (lambda: ds[N], IndexError, "out of range"),
            (lambda: ds.select()[-N - 1], IndexError, "out of range"),
            (lambda: ds["0"], TypeError, "position"),
            (lambda: open_dataset(dataset, max_open_shards=0), ValueError, "max_open_shards"),
        ]
        for call, kind, text in bad:
            with pytest.raises(kind) as err:
                call()
            assert text in str(err.value) and "\n" not in str(err.value), str(err.value)
        sel = ds.select()
    for call in (lambda: sel[0], lambda: sel.batches(2)):
        with pytest.raises(ValueError, match="closed"):
            call()


# ------------------------------------------------------------------ as a torch-style dataset
_FORKED = None


def _item_in_child(i: int) -> tuple[int, bool, np.ndarray]:
    return os.getpid(), True, _FORKED[i]["calibrated"]


def test_a_selection_survives_pickling_and_fork(dataset, reference):
    """A DataLoader's workers get the selection pickled (spawn) or inherited (fork); either
    way they open their own shard handles and read the same rolls."""
    global _FORKED
    with open_dataset(dataset) as ds:
        sel = ds.select(classes="cylinder").with_fields(("calibrated",))
        sel[0]  # the parent has handles open
        copy = pickle.loads(pickle.dumps(sel))
        np.testing.assert_array_equal(copy[1]["calibrated"],
                                      reference["calibrated"][sel.indices[1]])
        copy.close()
        _FORKED = sel
        try:
            with multiprocessing.get_context("fork").Pool(1) as pool:
                got = pool.map(_item_in_child, range(len(sel)))
        finally:
            _FORKED = None
        assert {pid for pid, _, _ in got} != {os.getpid()}
        for (_, _, cal), row in zip(got, sel.indices, strict=True):
            np.testing.assert_array_equal(cal, reference["calibrated"][row])
        sel[1]  # the parent's own handles still work


def test_import_augment_stays_light():
    code = ("import sys, augment; light = not {'h5py', 'numpy', 'twin'} & set(sys.modules); "
            "print(light, augment.open_dataset.__module__)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert res.stdout.split() == ["True", "augment.reader"]
