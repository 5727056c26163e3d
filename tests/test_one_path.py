"""One path per job: a roll is built, run and sensed by the same functions whichever command
asks for it, from the same seeded streams."""

from __future__ import annotations

import numpy as np

from etroll.cli import main
from twin.io import read_roll_file
from twin.roll import RollConfig, initial_pose, run_roll
from twin.taxels import sense_roll


def test_etroll_roll_equals_the_same_index_of_etroll_augment(tmp_path, capsys):
    """`etroll roll --seed S --index I` is roll I of `etroll augment --seed S` (index 4 of
    three classes is a hexagon)."""
    from augment.dataset import load

    ds = tmp_path / "d.h5"
    assert main(["augment", "--per-class", "2", "--seed", "7", "--out", str(ds), "--workers",
                 "1", "--no-progress"]) == 0
    roll_file = tmp_path / "r.h5"
    assert main(["roll", "--object", "hexagon", "--seed", "7", "--index", "4", "--out",
                 str(roll_file)]) == 0
    capsys.readouterr()
    d = load(ds, fields=("raw", "length", "label"))
    import h5py

    from twin.io import OBJECT_POSE_FRAME

    with h5py.File(ds) as f, h5py.File(roll_file) as g:
        assert f.attrs["object_pose_frame"] == g.attrs["object_pose_frame"] == OBJECT_POSE_FRAME
    assert d["label_names"][int(d["label"][4])] == "hexagon"
    n = int(d["length"][4])
    r = read_roll_file(roll_file)
    assert r["taxels"]["raw"].shape[0] == n
    np.testing.assert_array_equal(np.asarray(d["raw"][4][:n], np.float32),
                                  r["taxels"]["raw"].astype(np.float32))
    # another index gives another roll
    assert not np.array_equal(np.asarray(d["raw"][1][:n], np.float32)[:100],
                              r["taxels"]["raw"].astype(np.float32)[:100])


def test_frames_do_not_change_the_roll():
    from twin.snapshots import snapshot_roll

    x0, a0 = initial_pose("square", 3)
    cfg = RollConfig("square", x0_m=x0, angle0_rad=a0, seed=3, palm="fixed", fixed_width_m=0.07)
    plain = run_roll(cfg)
    seen: list = []

    def hook(world, k, state, phase):
        if k % 400 == 0:
            from twin.render import snapshot

            seen.append(snapshot(world, 64, 48))

    framed = run_roll(cfg, on_tick=hook)
    assert len(seen) >= 3
    for name in ("theta_rad", "palm_width_m", "object_pos_m", "object_quat_xyzw",
                 "strip_contacts"):
        np.testing.assert_array_equal(getattr(plain, name), getattr(framed, name), err_msg=name)
    np.testing.assert_array_equal(sense_roll(plain).raw_pa, sense_roll(framed).raw_pa)
    # the snapshot's roll keeps the configuration's fixed palm
    np.testing.assert_allclose(plain.palm_width_m, 0.07, atol=2e-4)
    shot = snapshot_roll(cfg, [0.0, 100.0], width=64, height=48)  # the one render path
    frames = shot.recorder.frames
    assert round(frames[0].time_s) == 0 and frames[1].time_s > 20 and frames[1].final
    np.testing.assert_array_equal(shot.roll.theta_rad, plain.theta_rad)


def test_dataset_layout_follows_the_sensor_not_a_constant():
    """The taxel count, used channels and rate of a dataset come from the sensor it is sensed
    with (urdf.spec through twin.taxels.unit), and the pose frame is said."""
    from augment.layout import ROLL_FIELDS, field_shape, taxel_params

    p = taxel_params()
    raw = next(f for f in ROLL_FIELDS if f.name == "raw_counts")
    assert field_shape(raw, 2, 100) == (2, 100, p.n_taxels)
    assert field_shape(raw, 2, 100, n_taxels=16) == (2, 100, 16)
    from twin.sensor import BarometerParams

    assert BarometerParams.strip(16, 6e-3).used_channels == tuple(range(1, 15))
