"""The augmentation generator: determinism, resume after SIGKILL, locking, checking, Ray."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from augment.config import ConfigError, Range, build_config, sample_roll
from augment.dataset import check, info, load
from augment.generate import GeneratorError, exclusive, generate
from augment.layout import DatasetError, shard_dir
from augment.simulate import simulate_roll

FIELDS = ("raw_counts", "length", "label", "status", "theta", "palm_width",
          "object_pos", "params/x0_m", "params/angle0_rad", "params/taxel_gain")
SMALL = {"per_class": 2, "seed": 11}


def arrays(path: Path) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as f:
        return {k: f[k][:] for k in FIELDS}


def assert_same(a: dict, b: dict) -> None:
    for k in FIELDS:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("w1") / "d.h5"
    generate(build_config(**SMALL), out, workers=1, progress=False, shard_size=2)
    return out


def test_default_config_is_the_papers_90_rolls():
    cfg = build_config()
    assert cfg.n_rolls == 90 and cfg.per_class == 30
    assert [c.name for c in cfg.classes] == ["cylinder", "hexagon", "square"]
    xs = np.array([sample_roll(cfg, i).values["x0_m"] for i in range(90)])
    assert np.abs(xs).max() <= 0.010  # paper: within a 20 mm range centred on the midpoint
    labels = [sample_roll(cfg, i).label for i in range(90)]
    assert np.bincount(labels).tolist() == [30, 30, 30]


def test_dataset_is_self_describing_and_plain_h5py_readable(one_worker):
    with h5py.File(one_worker, "r") as f:
        counts = f["raw_counts"][:]
        raw = np.where(counts < 0, np.nan, counts * f.attrs["quantum_pa"])  # as docs/dataset.md
        length, label = f["length"][:], f["label"][:]
        names = [n.decode() for n in f["label_names"][:]]
        assert counts.shape[0] == 6 and counts.shape[2] == 12 and counts.dtype == np.int32
        assert f["raw_counts"].attrs["unit"] == "quantum" and f.attrs["quantum_pa"] == 0.16
        assert f["params/x0_m"].attrs["unit"] == "m"
        assert f["calibration/slope"].shape == (12,)
        assert f.attrs["complete"] and "seed" in f.attrs["config"]
    assert names == ["cylinder", "hexagon", "square"]
    assert sorted(label.tolist()) == [0, 0, 1, 1, 2, 2]
    assert np.all((1450 <= length) & (length <= 1550))
    for i, n in enumerate(length):
        assert not np.isnan(raw[i, :n]).any() and np.isnan(raw[i, n:]).all()
    # the barometers' absolute readings, about an atmosphere
    assert 9.0e4 < np.nanmedian(raw) < 1.1e5
    assert check(one_worker) == []
    assert info(one_worker)["classes"] == {"cylinder": 2, "hexagon": 2, "square": 2}


def test_same_arrays_whatever_the_worker_count(one_worker, tmp_path, capsys):
    out = tmp_path / "d.h5"
    generate(build_config(**SMALL), out, workers=2, progress=True, shard_size=3)
    assert_same(arrays(one_worker), arrays(out))
    bar = capsys.readouterr().err
    # the bar moves per roll (not per shard of 3), with a rate and an ETA
    assert re.search(r"\b[1245]/6\b", bar), bar
    assert "roll/s" in bar and "<" in bar


def test_a_worker_with_other_code_refuses_its_shard():
    """A cluster task carries the driver's code digest; a worker whose own sources differ
    refuses (its rolls would differ under the same dataset digest), in one line."""
    from augment.errors import CodeMismatchError
    from augment.simulate import SIM_PACKAGES, compute_shard
    from common.code import code_digest

    cfg = build_config(**SMALL).to_dict()
    mine = code_digest(SIM_PACKAGES)
    assert len(mine) == 16 and code_digest(SIM_PACKAGES) == mine
    with pytest.raises(CodeMismatchError, match=r"runs other etroll code \(digest "
                       f"{mine}, the driver's 0123456789abcdef\\): install"):
        compute_shard(cfg, 0, 1, 10, code="0123456789abcdef")
    arrays = compute_shard(cfg, 0, 1, 2000, code=mine)
    assert arrays["raw_counts"].shape[0] == 1


def test_one_index_alone_reproduces_its_row(one_worker):
    cfg = build_config(**SMALL)
    row = simulate_roll(cfg, 4, samples=h5py.File(one_worker, "r").attrs["samples"])
    with h5py.File(one_worker, "r") as f:
        np.testing.assert_array_equal(row["raw_counts"], f["raw_counts"][4])
        assert row["label"] == f["label"][4]


def test_raw_and_calibrated_read_back_exactly_what_the_sensor_model_computed(one_worker):
    """The dataset stores the chip's output as integer counts of its quantum and no calibrated
    traces; reading gives back the sensor model's own float64 raw, bit for bit, and the
    calibrated traces it computed from them (a second path: the roll sensed again here)."""
    from augment.config import roll_sensor
    from twin.roll import run_roll
    from twin.taxels import sense_roll

    cfg = build_config(**SMALL)
    d = load(one_worker, fields=("raw", "calibrated", "length"))
    s = sample_roll(cfg, 4)
    array, calibration = roll_sensor(cfg, s)
    tr = sense_roll(run_roll(s.roll_config(cfg)), array, calibration)
    n = int(d["length"][4])
    assert d["raw"].dtype == np.float64
    np.testing.assert_array_equal(d["raw"][4][:n], tr.raw_pa[:n])
    np.testing.assert_array_equal(d["calibrated"][4][:n], tr.calibrated_n[:n].astype(np.float32))
    assert np.isnan(d["raw"][4][n:]).all() and np.isnan(d["calibrated"][4][n:]).all()


def test_poses_read_back_within_their_stated_step(one_worker):
    """Finger angles, palm width and object pose are stored as int32 multiples of a stated step
    (CF packing: scale_factor, _FillValue): read back, each is the roll's own value (the roll
    run again here) to within half a step, NaN past the roll's length; plain h5py sees the
    integers and the attributes that decode them."""
    from augment.layout import ROLL_FIELDS
    from twin.roll import run_roll

    cfg = build_config(**SMALL)
    d = load(one_worker, fields=("theta", "palm_width", "object_pos", "object_quat", "length"))
    roll = run_roll(sample_roll(cfg, 4).roll_config(cfg))
    n = int(d["length"][4])
    steps = {f.name: f.scale for f in ROLL_FIELDS if f.packed}
    assert steps == {"theta": 1e-4, "palm_width": 1e-5, "object_pos": 1e-5, "object_quat": 1e-4}
    for name, truth in (("theta", roll.theta_rad), ("palm_width", roll.palm_width_m),
                        ("object_pos", roll.object_pos_m), ("object_quat", roll.object_quat_xyzw)):
        err = np.abs(d[name][4][:n].astype(np.float64) - truth[:n])
        f32 = np.abs(truth[:n]) * np.finfo(np.float32).eps  # decoded as float32
        assert (err <= 0.5 * steps[name] + f32).all(), name
        assert err.max() > 0, name  # really packed, not stored whole
        assert np.isnan(d[name][4][n:]).all(), name
    with h5py.File(one_worker, "r") as f:
        ds = f["object_pos"]
        assert ds.dtype == np.int32 and ds.attrs["units"] == "m"
        decoded = ds[4, :n] * ds.attrs["scale_factor"] + ds.attrs["add_offset"]
        np.testing.assert_allclose(decoded, roll.object_pos_m[:n], atol=0.5e-5 * 1.001)
        assert (ds[4, n:] == ds.attrs["_FillValue"]).all()


@pytest.mark.skipif(shutil.which("h5dump") is None, reason="needs hdf5-tools (.ci/run installs it)")
def test_h5dump_reads_the_master_and_its_packing(one_worker):
    """The HDF5 command-line tools read the master's virtual datasets without our code: the
    packed object position and the attributes that decode it."""
    out = subprocess.run(["h5dump", "-d", "/object_pos", "-s", "4,0,0", "-c", "1,1,3",
                          str(one_worker)], capture_output=True, text=True, check=True,
                         cwd="/").stdout
    with h5py.File(one_worker, "r") as f:
        first = f["object_pos"][4, 0]
    values = re.search(r"\(4,0,0\): (-?\d+), (-?\d+), (-?\d+)", out)
    assert values and [int(v) for v in values.groups()] == first.tolist(), out
    assert 'ATTRIBUTE "scale_factor"' in out and "1e-05" in out, out


@pytest.mark.parametrize("sig, workers", [(signal.SIGKILL, "1"), (signal.SIGTERM, "2")])
def test_resume_after_sigkill_or_sigterm_equals_uninterrupted(one_worker, tmp_path, sig,
                                                              workers):
    out = tmp_path / "d.h5"
    cmd = [sys.executable, "-m", "etroll", "augment", "--per-class", "2", "--seed", "11",
           "--workers", workers, "--shard-size", "2", "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    sdir = shard_dir(out)
    deadline = time.time() + 120
    while time.time() < deadline and not list(sdir.glob("shard-*.h5")):
        time.sleep(0.05)
    proc.send_signal(sig)
    err = proc.communicate(timeout=60)[1]
    finished = [p for p in sdir.glob("shard-*.h5")
                if int(p.name.split("-")[2]) - int(p.name.split("-")[1]) == 2]
    assert 1 <= len(finished) < 3, "kill should land mid-run"
    if sig == signal.SIGTERM:  # like Ctrl-C: one line, a clean pool, nothing half-written
        assert proc.returncode == 143, err
        assert len(err.strip().splitlines()) == 1 and "terminated" in err, err
        assert "leaked" not in err
        assert not list(sdir.glob(".*")) and not out.with_name(out.name + ".lock").exists()
    assert check(out) != []  # the interrupted dataset says it is incomplete
    res = subprocess.run(cmd + ["--json"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    resumed = json.loads(res.stdout)["resumed"]
    assert 2 * len(finished) <= resumed < 6, res.stdout  # whole shards, and parts
    assert check(out) == []
    assert_same(arrays(one_worker), arrays(out))


@pytest.mark.parametrize("workers", ["1", "2"])
def test_an_interrupt_keeps_every_finished_roll_and_resume_continues_them(one_worker, tmp_path,
                                                                          workers):
    """Ctrl-C before any shard is whole used to keep 0 rolls: the finished ones are kept as
    parts, read back as they were computed, and the resumed dataset equals an uninterrupted
    one."""
    import threading

    from augment.reader import open_dataset

    out = tmp_path / "d.h5"
    cmd = [sys.executable, "-m", "etroll", "augment", "--per-class", "2", "--seed", "11",
           "--workers", workers, "--shard-size", "3", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seen: list[str] = []
    first = threading.Event()

    def watch() -> None:  # the progress bar: a roll finished
        for ch in iter(lambda: proc.stderr.read(1), ""):
            seen.append(ch)
            if re.search(r"\| [1-9]/6", "".join(seen[-40:])):
                first.set()

    reader = threading.Thread(target=watch, daemon=True)
    reader.start()
    assert first.wait(120), "no roll finished"
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    reader.join(10)
    last = "".join(seen).replace("\r", "\n").strip().splitlines()[-1]
    assert proc.returncode == 130, last
    kept = int(re.search(r"interrupted: (\d+) of 6 rolls kept", last).group(1))
    names = [p.name for p in shard_dir(out).glob("shard-*.h5")]
    spans = [tuple(int(x) for x in n.split("-")[1:3]) for n in names]
    whole = sum(e - s for s, e in spans if e - s == 3)
    assert 1 <= kept < 6 and kept == sum(e - s for s, e in spans), (last, names)
    assert kept > whole, f"no part kept: {names}"
    assert not list(shard_dir(out).glob(".*"))
    summary = info(out)
    assert summary["done"] == kept and not summary["complete"]
    names = tuple(k.removeprefix("params/") for k in FIELDS)
    ref, got = load(one_worker, fields=names), load(out, fields=names)
    kept_rows = got["status"] >= 0
    assert kept_rows.sum() == kept
    for k in names:  # the kept rolls read back as computed; the others as missing
        np.testing.assert_array_equal(got[k][kept_rows], ref[k][kept_rows], err_msg=k)
    with open_dataset(out) as ds:  # the streaming reader sees the same rows
        batch = next(ds.batches(6, fields=("status", "raw_counts")))
        np.testing.assert_array_equal(batch["status"], got["status"])
        np.testing.assert_array_equal(batch["raw_counts"], got["raw_counts"])
    res = subprocess.run(cmd + ["--json", "--no-progress"], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["resumed"] == kept
    assert sorted(p.name.split("-")[1] for p in shard_dir(out).glob("shard-*.h5")) == [
        "000000000", "000000003"]  # whole shards only: the parts are gone
    assert check(out) == []
    assert_same(arrays(one_worker), arrays(out))


def test_second_generator_is_refused(tmp_path):
    out = tmp_path / "d.h5"
    with exclusive(out):
        res = subprocess.run([sys.executable, "-m", "etroll", "augment", "--per-class", "1",
                              "--out", str(out), "--no-progress"], capture_output=True,
                             text=True, timeout=120)
    assert res.returncode == 2
    assert "another generator" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_other_dataset_at_same_path_is_refused(one_worker, tmp_path):
    out = tmp_path / "d.h5"
    shutil.copy(one_worker, out)
    with pytest.raises(GeneratorError, match="another dataset"):
        generate(build_config(per_class=2, seed=12), out, workers=1, progress=False)


def test_corrupted_and_foreign_files_are_reported(one_worker, tmp_path):
    d = tmp_path / "copy"
    d.mkdir()
    out = d / one_worker.name
    shutil.copy(one_worker, out)
    shutil.copytree(shard_dir(one_worker), shard_dir(out))
    shard = sorted(shard_dir(out).glob("shard-*.h5"))[1]
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])  # truncated shard
    problems = check(out)
    assert any(shard.name in p and "unreadable" in p for p in problems)
    (sorted(shard_dir(out).glob("shard-*.h5"))[0]).unlink()
    assert any("missing" in p for p in check(out))
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = 1
    assert "not an E-TRoll dataset" in check(foreign)[0]
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all")
    assert "not an HDF5 file" in check(junk)[0]
    res = subprocess.run([sys.executable, "-m", "etroll", "dataset", "check", str(junk)],
                         capture_output=True, text=True)
    assert res.returncode == 1 and "not an HDF5 file" in res.stderr


def test_info_on_a_corrupt_shard_is_one_line_naming_it(one_worker, tmp_path):
    out = tmp_path / one_worker.name
    shutil.copy(one_worker, out)
    shutil.copytree(shard_dir(one_worker), shard_dir(out))
    shard = sorted(shard_dir(out).glob("shard-*.h5"))[1]
    shard.write_bytes(shard.read_bytes()[:4000])
    etroll = [sys.executable, "-m", "etroll", "dataset"]
    res = subprocess.run([*etroll, "info", str(out)], capture_output=True, text=True)
    assert res.returncode == 2 and res.stdout == "", res.stdout
    assert len(res.stderr.strip().splitlines()) == 1 and shard.name in res.stderr, res.stderr
    res = subprocess.run([*etroll, "check", str(out)], capture_output=True, text=True)
    assert res.returncode == 1 and shard.name in res.stderr and "Traceback" not in res.stderr
    with pytest.raises(DatasetError, match=shard.name):
        load(out)


def _plain_h5py(path: Path, cwd: Path, **env: str) -> list:
    """/params/x0_m of ``path`` read by plain h5py, from the working directory ``cwd``."""
    code = ("import h5py, sys, json; f = h5py.File(sys.argv[1]); "
            "print(json.dumps([None if x != x else x for x in f['params/x0_m'][:].tolist()]))")
    res = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True,
                         text=True, cwd=cwd, env={**os.environ, **env}, check=True)
    return json.loads(res.stdout)


def test_a_copied_master_reads_only_its_own_shards(tmp_path, monkeypatch):
    one = {"objects": ("cylinder",), "per_class": 1}
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir(), (tmp_path / "c").mkdir()
    mask = os.umask(0o002)
    try:
        generate(build_config(seed=1, **one), tmp_path / "a" / "d.h5", workers=1,
                 progress=False)
    finally:
        os.umask(mask)
    generate(build_config(seed=2, **one), tmp_path / "b" / "d.h5", workers=1, progress=False)
    a, b, c = (tmp_path / d / "d.h5" for d in "abc")
    for p in (a, *shard_dir(a).iterdir()):  # the umask's permissions, like any new file
        assert p.stat().st_mode & 0o777 == 0o664, p
    x_a, x_b = _plain_h5py(a, tmp_path), _plain_h5py(b, tmp_path)
    assert x_a != x_b
    shutil.copy(a, c)  # the master alone, run from b/, beside another d.h5.shards
    etroll = [sys.executable, "-m", "etroll", "dataset"]
    res = subprocess.run([*etroll, "info", "--json", str(c)], capture_output=True, text=True,
                         cwd=tmp_path / "b")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["complete"] is False and summary["done"] == 0
    assert "rolls 0" in summary["missing"] and "1 rolls missing" in summary["missing"]
    assert _plain_h5py(c, tmp_path / "b") == [None]  # fill values, never b's rows
    assert _plain_h5py(c, tmp_path, HDF5_VDS_PREFIX=str(tmp_path / "b")) == [None]
    monkeypatch.chdir(tmp_path / "b")
    assert load(c, fields=("status",))["status"].tolist() == [-1]
    assert any("missing" in p for p in check(c))
    monkeypatch.chdir(tmp_path)
    shutil.copytree(shard_dir(a), shard_dir(c))  # with its shards: readable from anywhere
    assert _plain_h5py(c, tmp_path / "b") == x_a == _plain_h5py(c, Path("/"))
    assert info(c)["complete"] and check(c) == []
    (foreign,) = shard_dir(b).iterdir()  # another dataset's shard under this one's name
    (own,) = shard_dir(c).iterdir()
    shutil.copy(foreign, own)
    res = subprocess.run([*etroll, "info", str(c)], capture_output=True, text=True)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert own.name in res.stderr and "another dataset" in res.stderr
    assert any("another dataset" in p for p in check(c))
    with pytest.raises(DatasetError, match="another dataset"):
        load(c)


def test_lock_file_gets_the_umasks_permissions(tmp_path):
    out = tmp_path / "d.h5"
    mask = os.umask(0o002)
    try:
        with exclusive(out):
            assert out.with_name("d.h5.lock").stat().st_mode & 0o777 == 0o664
    finally:
        os.umask(mask)


def test_varied_parameters_are_recorded_within_their_ranges(tmp_path):
    cfg = build_config(per_class=1, object_friction=Range(0.8, 1.2), noise_pa=Range(2, 9),
                       taxel_gain_spread=0.1, hole_offset_tolerance_m=1e-4)
    out = tmp_path / "v.h5"
    generate(cfg, out, workers=1, progress=False)
    with h5py.File(out, "r") as f:
        fr = f["params/object_friction"][:]
        noise = f["params/noise_pa"][:]
        gains = f["params/taxel_gain"][:]
        holes = f["params/taxel_hole_m"][:]
    assert np.all((0.8 <= fr) & (fr <= 1.2)) and fr.std() > 0
    assert np.all((2 <= noise) & (noise <= 9))
    assert not np.allclose(gains[0], gains[1]) and not np.allclose(holes[0], holes[1])


def test_toml_config_with_custom_prism(tmp_path):
    cfg = build_config(str(Path(__file__).parent.parent / "examples" / "augment_config.toml"))
    assert [c.name for c in cfg.classes][-1] == "heptagon" and cfg.n_rolls == 400
    assert cfg.object_friction == Range(0.9, 1.1)
    bad = tmp_path / "bad.toml"
    bad.write_text("per_class = 3\nwobble = 1\n")
    with pytest.raises(ConfigError, match="unknown keys"):
        build_config(str(bad))
    bad.write_text("per_class = [\n")
    with pytest.raises(ConfigError):
        build_config(str(bad))
    bad.write_text('[[custom_objects]]\nname = "dent"\nvertices_mm = [[0, 0], [10, 10], [20, 0],'
                   ' [10, 5]]\n')
    with pytest.raises(ConfigError, match="convex"):
        build_config(str(bad))


def test_custom_prism_rolls_into_the_dataset(tmp_path):
    cfgfile = tmp_path / "c.toml"
    cfgfile.write_text('objects = ["cylinder"]\nper_class = 1\n[[custom_objects]]\n'
                       'name = "wedge"\nvertices_mm = [[-15, -10], [15, -10], [0, 20]]\n')
    out = tmp_path / "c.h5"
    generate(build_config(str(cfgfile)), out, workers=1, progress=False)
    d = load(out)
    assert d["label_names"] == ["cylinder", "wedge"] and np.all(d["status"] == 0)


@pytest.mark.parametrize("address", ["bogus", "127.0.0.1:1", "127.0.0.1:99999"])
def test_bad_ray_address_is_one_line_and_leaves_nothing(tmp_path, address):
    t0 = time.time()
    res = subprocess.run([sys.executable, "-m", "etroll", "augment", "--per-class", "1",
                          "--backend", "ray", "--ray-address", address, "--out", "d.h5",
                          "--no-progress"], capture_output=True, text=True, timeout=90,
                         cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and address in res.stderr, res.stderr
    assert time.time() - t0 < 30
    assert os.listdir(tmp_path) == []


def test_huge_request_starts_at_once_in_flat_memory_and_stops_cleanly(tmp_path):
    out = tmp_path / "d.h5"
    t0 = time.time()
    proc = subprocess.Popen([sys.executable, "-m", "etroll", "augment", "--per-class",
                             "100000000", "--shard-size", "1", "--workers", "2", "--out",
                             str(out), "--no-progress"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        sdir = shard_dir(out)
        while time.time() - t0 < 40 and len(list(sdir.glob("shard-*.h5"))) < 2:
            time.sleep(0.05)
        first = time.time() - t0
        status = Path(f"/proc/{proc.pid}/status").read_text()
        peak_kb = int(re.search(r"VmHWM:\s+(\d+)", status).group(1))
        assert first < 40, "no roll finished in 40 s"
        assert peak_kb < 1_000_000, f"driver peak memory {peak_kb} kB"
        proc.send_signal(signal.SIGTERM)
        err = proc.communicate(timeout=60)[1]
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 143, err
    assert len(err.strip().splitlines()) == 1 and "leaked" not in err, err
    shards = sorted(sdir.glob("shard-*.h5"))
    assert len(shards) >= 2 and not list(sdir.glob(".*"))
    assert out.stat().st_size < 1_000_000  # the master maps the finished shards only
    summary = info(out)
    assert summary["rolls"] == 300_000_000 and summary["done"] == len(shards)
    assert not summary["complete"] and "rolls missing" in summary["missing"]
    with h5py.File(out, "r") as f:
        assert f.attrs["finished_shards"] == len(shards)
        assert (f["status"][:2] >= 0).all()


def test_ray_backend_matches_local(tmp_path, one_worker):
    pytest.importorskip("ray")
    out = tmp_path / "r.h5"
    generate(build_config(**SMALL), out, workers=2, backend="ray", progress=False, shard_size=3)
    assert_same(arrays(one_worker), arrays(out))


def test_cli_rejects_bad_augment_input(tmp_path):
    for args in (["--per-class", "0"], ["--objects", "sphere"], ["--workers", "-2"],
                 ["--config", str(tmp_path / "none.toml")], ["--out", str(tmp_path)]):
        res = subprocess.run([sys.executable, "-m", "etroll", "augment", *args,
                              "--no-progress"], capture_output=True, text=True, timeout=120,
                             cwd=tmp_path)
        assert res.returncode == 2, args
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("body", ['x_range_mm = "a"', "objects = 5", "random_angle = 3",
                                  'per_class = "x"', "seed = -2", "noise_pa = [5, 1]",
                                  '[[custom_objects]]\nname = "p"\nsides = "many"'])
def test_bad_config_values_are_one_clear_error(body, tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(body + "\n")
    with pytest.raises(ConfigError):
        build_config(str(cfg))


def test_a_dataset_of_an_older_format_is_refused_in_one_line(one_worker, tmp_path, capsys):
    """Format 3 stored float32 poses (format 2 also float32 raw and calibrated traces); this
    etroll reads format 4 only and says to regenerate (the master's version attribute is what
    it checks)."""
    import shutil

    from etroll.cli import main

    old = tmp_path / "old.h5"
    shutil.copy(one_worker, old)
    shutil.copytree(shard_dir(one_worker), shard_dir(old))
    with h5py.File(old, "a") as f:
        f.attrs["version"] = 3
    with pytest.raises(DatasetError, match="format version 3, this etroll reads version 4"):
        load(old)
    assert main(["dataset", "info", str(old)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "regenerate it with etroll augment" in err[0]
