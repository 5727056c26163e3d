"""Snapshots and animations of a roll (issue 11): rendered from the roll itself through its frame
hooks (the same roll, array for array), each frame showing the taxels, contacts and state; the
Fig. 5 strip, the animation, the dataset's strips and `etroll dataset show`."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from PIL import Image

from etroll.cli import main
from twin.roll import RollConfig, initial_pose, run_roll
from twin.taxels import sense_roll

SEED = 4
ANIMATION_SIZE = (360, 200)


def hexagon_config(seed: int = SEED, **kw) -> RollConfig:
    x0, a0 = initial_pose("hexagon", seed)
    return RollConfig("hexagon", x0_m=x0, angle0_rad=a0, seed=seed, **kw)


@pytest.fixture(scope="module")
def plain():
    roll = run_roll(hexagon_config())
    return roll, sense_roll(roll)


@pytest.fixture(scope="module")
def framed():
    """The same roll with the default Fig. 5 frames (segmentation masks kept) and an
    animation track, rendered by TinyRenderer."""
    from twin.animation import AnimationLayout
    from twin.snapshots import snapshot_roll

    layout = AnimationLayout.of(*ANIMATION_SIZE)
    return snapshot_roll(hexagon_config(), segmentation=True, every_s=2.0,
                         animation_size=(layout.hand_width, layout.render_height),
                         renderer="tiny")


def assert_same_roll(a, b, ta, tb) -> None:
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            np.testing.assert_array_equal(va, vb, err_msg=f.name)
    for name in ("raw_pa", "calibrated_n", "filtered_n"):
        np.testing.assert_array_equal(getattr(ta, name), getattr(tb, name), err_msg=name)


def test_frames_do_not_change_the_roll_array_for_array(plain, framed):
    roll, traces = plain
    assert len(framed.frames) == 5 and len(framed.recorder.animation) > 10
    assert_same_roll(roll, framed.roll, traces, framed.traces)


def test_an_egl_roll_is_the_same_roll_and_says_its_renderer(plain):
    """EGL where its plugin loads (here Mesa's software llvmpipe), else TinyRenderer without a
    word: either way the same arrays, and the frames name the renderer that made them."""
    from twin.snapshots import snapshot_roll

    res = snapshot_roll(hexagon_config(), [0.0, 12.0], width=160, height=120, renderer="egl",
                        segmentation=True)
    assert_same_roll(plain[0], res.roll, plain[1], res.traces)
    names = {f.renderer for f in res.frames}
    assert len(names) == 1 and (names.pop().startswith("EGL (") or res.recorder.renderer ==
                                "TinyRenderer")
    for f in res.frames:
        assert f.image.std() > 10
        u, v = (int(round(c)) for c in f.object_px)
        assert (f.segmentation[v - 2:v + 3, u - 2:u + 3] == f.object_body).mean() > 0.8


def test_auto_takes_tinyrenderer_without_hardware_rendering(monkeypatch):
    import twin.render as render

    monkeypatch.setattr(render, "_gpu_device_present", lambda: False)
    assert not render.egl_on_offer()
    from twin.world import SimWorld

    with render.RendererSession("auto") as session, SimWorld("cylinder") as world:
        assert session.name(world) == render.TINY
    with pytest.raises(ValueError, match="renderer must be one of"):
        render.RendererSession("opengl")


def test_default_frames_are_the_table_i_boundaries(framed):
    roll = framed.roll
    frames = framed.frames
    assert [f.event for f in frames] == [
        "start", "end of step 1: grasp", "end of step 2: roll_cw_44",
        "end of step 3: roll_ccw_88", "end of step 4: roll_cw_back"]
    starts = np.flatnonzero(np.diff(roll.phase.astype(int)) != 0) + 1
    assert [f.k for f in frames[1:-1]] == starts.tolist()  # the first sample of the next step
    assert frames[0].k == 0 and frames[-1].k == roll.samples - 1 and frames[-1].final
    for f in frames[:-1]:  # the text is the sample's state
        assert f.time_s == pytest.approx(roll.t_s[f.k])
        assert f.palm_width_m == pytest.approx(roll.palm_width_m[f.k])
        np.testing.assert_allclose(f.theta_rad, roll.theta_rad[f.k])
    # the last picture is after the last sample: the world's time, on its 240 Hz steps
    assert frames[-1].time_s == pytest.approx(roll.t_s[-1] + 1 / roll.rate_hz, abs=1 / 240)


def test_frames_are_not_blank_and_show_the_object_where_the_camera_should(framed):
    for f in framed.frames + framed.recorder.animation[:3]:
        assert f.image.dtype == np.uint8 and f.image.std() > 10  # not a flat picture
        seg = f.segmentation
        h, w = seg.shape
        u, v = (int(round(c)) for c in f.object_px)
        assert 0 <= u < w and 0 <= v < h
        near = seg[max(v - 3, 0):v + 4, max(u - 3, 0):u + 4]
        assert (near == f.object_body).mean() > 0.8, (f.event, np.unique(near))
        assert (seg == f.object_body).sum() > 0.005 * h * w  # the object, not a speck
        assert (seg == -1).any() and len(set(np.unique(seg)) - {-1}) >= 2  # hand and object


def test_taxel_bar_colours_follow_the_readings(framed):
    from twin.snapshots import annotate, colour_index, colour_lut, colour_scale_n

    cal = framed.traces.calibrated_n
    vmax = colour_scale_n(cal)
    lut = colour_lut()
    loaded = 0
    for f in framed.frames:
        r = cal[f.k]
        img = annotate(f, r, vmax)
        px = np.round(f.taxel_px).astype(int)
        colours = img[px[:, 1], px[:, 0]].astype(int)
        expected = lut[colour_index(r, vmax)].astype(int)
        exact = np.all(colours == expected, axis=1)
        assert exact.sum() >= 10, (f.event, colours, expected)  # a line may cross one or two
        k = int(np.argmax(r))
        if r[k] > 0.1 * vmax:  # a taxel clearly reads most: the hottest colour is there
            loaded += 1
            assert exact[k]
            shown = np.argmin(((lut[None].astype(int) - colours[:, None]) ** 2).sum(-1), axis=1)
            assert int(np.argmax(np.where(exact, shown, -1))) == k
    assert loaded >= 3


def test_the_strip_is_the_annotated_frames_pixel_for_pixel(framed, tmp_path):
    from twin.snapshots import annotate, colour_scale_n
    from twin.strip import write_strip

    path = tmp_path / "strip.png"
    write_strip(framed.frames, framed.traces.calibrated_n, path, what="hexagon")
    png = Image.open(path)
    strip = np.asarray(png.convert("RGB"))
    vmax = colour_scale_n(framed.traces.calibrated_n)
    w = framed.frames[0].image.shape[1]
    assert strip.shape[1] == 5 * w
    for i, f in enumerate(framed.frames):
        a = annotate(f, framed.traces.calibrated_n[f.k], vmax)
        np.testing.assert_array_equal(strip[30:30 + a.shape[0], i * w:(i + 1) * w], a)
    assert png.text["Renderer"] == "TinyRenderer"
    meta = json.loads(png.text["etroll:frames"])
    assert [m["event"] for m in meta] == [f.event for f in framed.frames]
    assert all(m["renderer"] == "TinyRenderer" for m in meta)


def test_fixed_palm_snapshot_keeps_the_fixed_palm(tmp_path, capsys):
    """The snapshot runs the roll's own configuration: --palm fixed holds its 68.5 mm width
    through every frame (the dynamic palm opens past 90 mm)."""
    widths = {}
    for palm in ("fixed", "dynamic"):
        out = tmp_path / f"{palm}.png"
        assert main(["snapshot", "--object", "cylinder", "--palm", palm, "--renderer", "tiny",
                     "--width", "160", "--height", "120", "--out", str(out)]) == 0
        meta = json.loads(Image.open(out).text["etroll:frames"])
        assert len(meta) == 5
        widths[palm] = [m["palm_width_mm"] for m in meta]
    capsys.readouterr()
    assert max(abs(w - 68.5) for w in widths["fixed"]) < 0.5, widths
    assert max(widths["dynamic"]) > 85


def test_same_seed_same_pictures(framed, tmp_path):
    from twin.snapshots import snapshot_roll
    from twin.strip import write_strip

    again = snapshot_roll(hexagon_config(), renderer="tiny")
    for a, b in zip(framed.frames, again.frames, strict=True):
        np.testing.assert_array_equal(a.image, b.image)
    write_strip(framed.frames, framed.traces.calibrated_n, tmp_path / "a.png")
    write_strip(again.frames, again.traces.calibrated_n, tmp_path / "b.png")
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()


def test_gif_has_the_expected_frames_and_size(plain, tmp_path, capsys):
    from twin.animation import gif_delay_cs

    out = tmp_path / "roll.gif"
    fps, speed = 5, 4
    assert main(["snapshot", "--object", "hexagon", "--seed", str(SEED), "--renderer", "tiny",
                 "--gif", str(out), "--fps", str(fps), "--speed", str(speed), "--size",
                 "400x200"]) == 0
    printed = capsys.readouterr().out
    assert printed.splitlines()[-1] == f"written to {out}"
    roll = plain[0]
    every = speed / fps
    expected = sum(1 for j in range(10_000) if j * every <= roll.t_s[-1] + 1e-9)
    gif = Image.open(out)
    assert gif.size == (400, 200) and gif.n_frames == expected
    assert gif.info["duration"] == 10 * gif_delay_cs(fps)
    assert b"TinyRenderer" in gif.info["comment"] and "4x real time" in printed
    # a frame halfway: the hand on the left, the heatmap grown to about half its width
    gif.seek(expected // 2)
    frame = np.asarray(gif.convert("RGB"))
    Image.fromarray(frame).save(tmp_path / "middle.png")
    assert frame[:, :150].std() > 10
    gif.seek(0)
    first = np.asarray(gif.convert("RGB"))
    assert not np.array_equal(first[:, 250:], frame[:, 250:])  # the heatmap grew


def test_animation_heatmap_grows_with_the_readings(framed):
    from twin.animation import AnimationLayout, animation_images
    from twin.snapshots import colour_lut

    layout = AnimationLayout.of(*ANIMATION_SIZE)
    roll, cal = framed.roll, framed.traces.calibrated_n
    anim = framed.recorder.animation
    images = list(animation_images(anim, cal, roll.t_s, roll.phase, layout, roll.phase_names))
    assert len(images) == len(anim) and all(i.shape == (200, 360, 3) for i in images)
    lut = {tuple(c) for c in colour_lut()}
    counts = [sum(tuple(p) in lut for p in img[:, layout.hand_width:].reshape(-1, 3)[::7])
              for img in images[::4]]
    assert counts == sorted(counts) and counts[-1] > counts[0]  # more data drawn each time


def test_mp4_and_its_one_line_without_imageio_ffmpeg(tmp_path, capsys, monkeypatch):
    """The test extra installs imageio-ffmpeg, so the MP4 is always written and read back;
    without it (patched away) the command says so in one line and writes nothing."""
    import imageio_ffmpeg

    import twin.animation

    out = tmp_path / "roll.mp4"
    args = ["snapshot", "--object", "cylinder", "--renderer", "tiny", "--gif", str(out),
            "--fps", "5", "--speed", "8", "--size", "320x160"]
    assert twin.animation.mp4_available()
    assert main(args) == 0
    reader = imageio_ffmpeg.read_frames(str(out))
    meta = next(reader)
    assert tuple(meta["size"]) == (320, 160)
    assert sum(1 for _ in reader) > 10
    out.unlink()
    monkeypatch.setattr(twin.animation, "mp4_available", lambda: False)
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "imageio-ffmpeg" in err[0]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("extra, message", [
    (["--gif", "{tmp}/a.gif", "--fps", "0"], "--fps must be > 0"),
    (["--gif", "{tmp}/a.gif", "--fps", "90"], "at most 45"),
    (["--gif", "{tmp}/a.gif", "--speed", "-1"], "--speed must be > 0"),
    (["--gif", "{tmp}/a.gif", "--fps", "30", "--speed", "0.5"], "frames per roll second"),
    (["--gif", "{tmp}/a.gif", "--size", "wide"], "expected WxH"),
    (["--gif", "{tmp}/a.gif", "--size", "40x30"], "too small"),
    (["--gif", "{tmp}/a.avi"], "unsupported format .avi"),
    (["--out", "{tmp}/a.png", "--fps", "5"], "--fps is for the animation"),
    (["--out", "{tmp}/a.png", "--size", "400x200"], "--size is for the animation"),
    (["--gif", "{tmp}/a.gif", "--times", "3"], "--times is for the strip of frames"),
    (["--gif", "{tmp}/a.gif", "--width", "300"], "--width is for the strip of frames"),
    ([], "nothing to write"),
    (["--gif", "{tmp}/old.gif"], "old.gif exists; pass --force"),
    (["--gif", "/dev/null"], "/dev/null is not a regular file"),
    (["--out", "{tmp}/x.png", "--gif", "{tmp}/x.png"], "unsupported format .png"),
    (["--out", "{tmp}/a.png", "--renderer", "opengl"], "invalid choice"),
])
def test_bad_snapshot_flags_are_one_line_and_write_nothing(extra, message, tmp_path,
                                                           monkeypatch, capsys):
    import twin.roll

    def computed(*a, **k):
        raise AssertionError("the roll ran before the flags were checked")

    monkeypatch.setattr(twin.roll, "run_roll", computed)
    (tmp_path / "old.gif").write_text("keep")
    before = sorted(tmp_path.iterdir())
    args = ["snapshot", *(a.format(tmp=tmp_path) for a in extra)]
    try:
        code = main(args)
    except SystemExit as e:  # argparse's own errors
        code = e.code
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert sorted(tmp_path.iterdir()) == before


# ---------------------------------------------------------------------------- datasets
@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """The same tiny dataset (one roll per class) with and without --snapshots 2."""
    d = tmp_path_factory.mktemp("snapds")
    made = {}
    for name, extra in (("plain", []), ("snap", ["--snapshots", "2"])):
        out = d / f"{name}.h5"
        assert main(["augment", "--per-class", "1", "--seed", "3", "--out", str(out),
                     "--workers", "2", "--no-progress", "--json", *extra]) == 0
        made[name] = out
    return made


def test_augment_snapshots_leave_the_dataset_as_it_is(datasets, capsys):
    from augment.dataset import load
    from augment.layout import ROLL_FIELDS

    capsys.readouterr()
    names = tuple(f.name for f in ROLL_FIELDS)
    a, b = load(datasets["plain"], fields=names), load(datasets["snap"], fields=names)
    for name in names:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert a["config"] == b["config"]
    snap_dir = datasets["snap"].with_name("snap_snapshots")
    assert sorted(p.name for p in snap_dir.iterdir()) == ["roll_00000.png", "roll_00001.png"]
    assert not datasets["plain"].with_name("plain_snapshots").exists()
    for i, p in enumerate(sorted(snap_dir.iterdir())):
        png = Image.open(p)
        assert png.text["etroll:matches_stored"] == "True"  # the re-run is the stored roll
        assert png.text["etroll:index"] == str(i)
        assert len(json.loads(png.text["etroll:frames"])) == 5


def test_dataset_show_draws_a_stored_roll_and_its_frames(datasets, tmp_path, capsys):
    out, frames = tmp_path / "roll.png", tmp_path / "frames.png"
    assert main(["dataset", "show", str(datasets["plain"]), "--index", "1", "--out", str(out),
                 "--frames", str(frames), "--renderer", "tiny"]) == 0
    assert capsys.readouterr().out.splitlines() == [f"written to {out}",
                                                    f"written to {frames}"]
    fig = np.asarray(Image.open(out).convert("RGB"))
    assert fig.shape[0] > 500 and fig.std() > 20
    png = Image.open(frames)
    assert png.text["etroll:matches_stored"] == "True"
    assert png.size[0] == 5 * 480


@pytest.mark.parametrize("args, message", [
    (["--index", "9"], "no roll 9; the dataset has rolls 0-2"),
    (["--index", "0", "--out", "{tmp}/x.txt"], "unsupported format .txt"),
    (["--index", "0", "--frames", "{tmp}/r.png"], "--out and --frames name the same file"),
])
def test_dataset_show_bad_input_is_one_line(datasets, args, message, tmp_path, capsys):
    argv = ["dataset", "show", str(datasets["plain"]), "--out", str(tmp_path / "r.png"),
            *(a.format(tmp=tmp_path) for a in args)]
    if "--out" in args:
        del argv[3:5]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_augment_snapshots_more_than_the_rolls_is_refused(tmp_path, capsys):
    assert main(["augment", "--per-class", "1", "--out", str(tmp_path / "d.h5"),
                 "--snapshots", "4", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--snapshots 4: the dataset has 3 rolls" in err[0]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("fmt", ["gif", "mp4"])
def test_a_frame_factory_writes_the_same_animation_as_a_list(fmt, tmp_path):
    """A GIF render held every frame three times over (900 MB for a Table I roll); made
    from a factory, no RGB frame is kept, and the file is the same."""
    from twin.animation import write_animation

    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    frames = [np.roll(base, 3 * i, axis=1) for i in range(13)]
    made = []

    def factory():
        made.append(1)
        return iter([f.copy() for f in frames])

    a, b = tmp_path / f"list.{fmt}", tmp_path / f"factory.{fmt}"
    assert write_animation(frames, a, 10.0) == 13
    assert write_animation(factory, b, 10.0, count=13) == 13
    assert len(made) == (2 if fmt == "gif" else 1)  # GIF: palette pass, then the frames
    if fmt == "gif":
        assert a.read_bytes() == b.read_bytes()
    else:
        import imageio_ffmpeg

        assert imageio_ffmpeg.count_frames_and_secs(str(b))[0] == 13
    with pytest.raises(ValueError, match="frame count"):
        write_animation(factory, tmp_path / "x.gif", 10.0)
