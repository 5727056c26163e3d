"""The etroll command: outputs, and one clear line plus exit 2 for bad input, with no file."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from etroll.cli import main


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "etroll", *args], capture_output=True, text=True,
                          timeout=300)


@pytest.mark.parametrize("args", [
    ["roll", "--object", "sphere"],
    ["roll", "--seed", "-1"],
    ["roll", "--x-mm", "200"],
    ["roll", "--x-mm", "abc"],
    ["roll", "--angle-deg", "inf"],
    ["roll", "--palm", "wobbly"],
    ["roll", "--out", "/nonexistent-dir/roll.h5"],
    ["roll", "--out", "/dev/null"],  # a device is never replaced
    ["roll", "--out", "{tmp}/fifo.h5"],
    ["snapshot", "--width", "8", "--out", "{tmp}/s.png"],
    ["nonsense"],
])
def test_bad_input_one_line_exit_2(args, tmp_path):
    os.mkfifo(tmp_path / "fifo.h5")
    res = run_cli(*(a.format(tmp=tmp_path) for a in args))
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "error" in lines[0], res.stderr
    assert "Traceback" not in res.stderr
    assert [q.name for q in tmp_path.iterdir()] == ["fifo.h5"]


@pytest.mark.parametrize("args, message", [
    (["roll", "--out", "/dev/null"], "/dev/null is not a regular file"),
    (["roll", "--out", "{tmp}/fifo.h5"], "fifo.h5 is not a regular file"),
    (["roll", "--out", "{tmp}/link-to-fifo.h5"], "link-to-fifo.h5 is not a regular file"),
    (["roll", "--out", "/proc/x.h5"], "cannot create files in /proc"),
    (["roll", "--plot", "/proc/x.png"], "cannot create files in /proc"),
    (["roll", "--plot", "{tmp}/out.txt"], "unsupported format .txt; use .png"),
    (["roll", "--out", "{tmp}/old.h5"], "old.h5 exists; pass --force to replace it"),
    (["snapshot", "--out", "{tmp}/old.png"], "old.png exists; pass --force to replace it"),
    (["snapshot", "--out", "/dev/null"], "/dev/null is not a regular file"),
    (["augment", "--per-class", "1", "--out", "{tmp}/a.txt"], "unsupported format .txt"),
])
def test_outputs_are_checked_before_the_roll(args, message, tmp_path, monkeypatch, capsys):
    import twin.roll

    def computed(*a, **k):
        raise AssertionError("the roll ran before its outputs were checked")

    monkeypatch.setattr(twin.roll, "run_roll", computed)
    os.mkfifo(tmp_path / "fifo.h5")
    (tmp_path / "link-to-fifo.h5").symlink_to("fifo.h5")
    for name in ("old.h5", "old.png"):
        (tmp_path / name).write_text("keep")
    before = sorted(tmp_path.iterdir())
    assert main([a.format(tmp=tmp_path) for a in args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert sorted(tmp_path.iterdir()) == before
    assert (tmp_path / "old.h5").read_text() == "keep"


def test_out_through_a_symlink_writes_its_target(tmp_path, capsys):
    link, target = tmp_path / "link.h5", tmp_path / "data" / "target.h5"
    target.parent.mkdir()
    link.symlink_to(target)
    assert main(["roll", "--object", "square", "--out", str(link)]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"written to {target}"
    assert link.is_symlink() and target.is_file()
    from twin.io import read_roll_file

    assert read_roll_file(link)["config"]["object_name"] == "square"
    assert main(["roll", "--out", str(link)]) == 2  # now an existing file: --force needed
    assert "exists; pass --force" in capsys.readouterr().err


def test_urdf_check_says_so_on_success():
    res = subprocess.run([sys.executable, "-m", "urdf.build", "--check"], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert re.fullmatch(r"urdf: \d+ generated files up to date\n", res.stdout)


def test_unwritable_out_leaves_no_file(tmp_path):
    """A directory the user cannot write into: by its mode, or, for root (whom modes do not
    stop), by the immutable attribute, which stops root too."""
    locked = tmp_path / "locked"
    locked.mkdir()
    os.chmod(locked, 0o500)
    immutable = os.geteuid() == 0
    if immutable:
        subprocess.run(["chattr", "+i", str(locked)], check=True)
    try:
        res = run_cli("roll", "--out", str(locked / "r.h5"))
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 2 and len(lines) == 1, res.stderr
        assert "not writable" in lines[0] or "cannot create files" in lines[0], lines
        assert list(locked.iterdir()) == []
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(locked)], check=True)
        os.chmod(locked, 0o700)


def test_out_is_a_directory(tmp_path):
    res = run_cli("roll", "--out", str(tmp_path))
    assert res.returncode == 2 and "directory" in res.stderr


def test_roll_json_and_file(tmp_path, capsys):
    out = tmp_path / "roll.h5"
    assert main(["roll", "--object", "square", "--seed", "4", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    for key in ("duration_s", "samples", "rotation_deg", "max_slip_mm", "contact_span_mm"):
        assert key in summary
    assert summary["object"] == "square" and 1450 <= summary["samples"] <= 1550
    from twin.io import read_roll_file

    data = read_roll_file(out)
    assert data["theta"].shape == (summary["samples"], 2)
    assert data["config"]["seed"] == 4
    assert [p.name for p in tmp_path.iterdir()] == ["roll.h5"]  # no temporary left


def test_palm_study_json(capsys):
    assert main(["palm-study", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert set(res["fixed"]) >= {"rotation_deg", "contact_arc_mm"}
    assert res["paper"]["dynamic"]["rotation_deg"] == 86.6
    assert res["dynamic"]["contact_arc_mm"] > res["fixed"]["contact_arc_mm"]


def _subcommands(parser=None, prefix=()) -> list[tuple[str, ...]]:
    """Every command path of the etroll parser (``hw run``, ``dataset info``, ...), from the
    parser itself: a command added later is covered without editing this list."""
    import argparse

    from etroll.cli import build_parser

    parser = parser or build_parser()
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out.append((*prefix, name))
                out += _subcommands(sub, (*prefix, name))
    return out


def test_help_for_every_subcommand(capsys):
    """Every command and subcommand prints its usage and exits 0 (in-process: one parser)."""
    paths = _subcommands()
    assert {("roll",), ("hw", "run"), ("twin",), ("calibrate",), ("compare",)} <= set(paths)
    assert len(paths) >= 15
    for path in paths:
        with pytest.raises(SystemExit) as done:
            main([*path, "--help"])
        out = capsys.readouterr().out
        assert done.value.code == 0 and out.startswith("usage: etroll " + " ".join(path)), path


def png_size(path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def test_snapshot_writes_png(tmp_path, capsys):
    out = tmp_path / "f.png"
    assert main(["snapshot", "--object", "cylinder", "--times", "0", "0.2", "--out", str(out)]) == 0
    assert capsys.readouterr().out == f"written to {out}\n"
    width, height = png_size(out)
    assert width == 2 * 480 and height > 360  # two 480 x 360 frames at their own resolution


def test_snapshot_frames_mark_the_sensing_and_the_rubber_finger():
    from twin.render import finger_pixels, label_fingers, snapshot
    from twin.world import SimWorld

    with SimWorld("square") as world:
        plain = snapshot(world)
        labelled = snapshot(world, labels=True)
        from twin.render import _camera

        view, proj = _camera(world, 480, 360, 0.26, 0.0, -5.0, (0.0, 0.0, 0.07))
        px = finger_pixels(world, view, proj, 480, 360)
    assert plain.shape == labelled.shape == (360, 480, 3) and plain.dtype == np.uint8
    # seen from -y, the sensing finger (at -x) is on the left, both inside the frame
    assert 0 < px["sensing"][0] < 240 < px["rubber"][0] < 480
    assert 0 < px["sensing"][1] < 360 and 0 < px["rubber"][1] < 360
    changed = np.any(plain != labelled, axis=2)
    assert changed[:40, :200].any() and changed[:40, 280:].any()  # a name in each top corner
    u, v = (int(round(c)) for c in px["sensing"])
    assert changed[v - 8:v + 9, u - 8:u + 9].any()  # and a mark on the finger
    np.testing.assert_array_equal(label_fingers(plain, {}), plain)


def test_fig10_says_its_time_window(roll_of, monkeypatch):
    import twin.plots
    from twin.taxels import sense_roll

    figs = []
    monkeypatch.setattr(twin.plots, "save_figure", lambda fig, path, **k: figs.append(fig))
    roll = roll_of("hexagon")
    twin.plots.fig10(roll, sense_roll(roll), "unused.png")
    assert "18-32 s" in figs[0]._suptitle.get_text()


@pytest.mark.parametrize("times", [["-1"], ["5", "999"]])
def test_snapshot_bad_times(tmp_path, times):
    """A time past the roll's end (Table I lasts ~33 s) was clamped to the last frame
    without a word."""
    res = run_cli("snapshot", "--times", *times, "--out", str(tmp_path / "f.png"))
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    if "999" in times:
        assert "past the end of the roll" in lines[0], lines
    assert not (tmp_path / "f.png").exists()


def test_roll_plot_writes_fig10(tmp_path, capsys):
    out = tmp_path / "fig10.png"
    assert main(["roll", "--object", "hexagon", "--plot", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(summary["plot_channels"]) == 2 and len(summary["taxel_peak_n"]) == 10
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_config_that_is_a_directory_is_one_line(tmp_path):
    res = run_cli("augment", "--config", str(tmp_path), "--out", str(tmp_path / "d.h5"))
    assert res.returncode == 2 and "directory" in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert not (tmp_path / "d.h5").exists()


@pytest.mark.parametrize("args, message", [
    (["hw", "ping", "--port", "/dev/null", "--baud", "12345"], "baud 12345 not supported"),
    (["hw", "ping", "--port", "/dev/null", "--baud", "-1"], "baud -1 not supported"),
    (["hw", "ping", "--port", "/dev/null", "--ids", "300", "1", "2"], "ids must be unique"),
    (["hw", "ping", "--port", "/dev/null", "--latency-timer-ms", "0"], "latency_timer_ms"),
    (["hw", "run", "--port", "/dev/null", "--taxel-port", "/dev/null", "--object", "cylinder",
      "--taxel-baud", "-5", "--out", "{tmp}/r.h5"], "--taxel-baud must be a positive"),
    (["twin", "--port", "/dev/null", "--taxel-port", "/dev/null", "--object", "cylinder",
      "--taxel-baud", "-5", "--out", "{tmp}/s.h5"], "--taxel-baud must be a positive"),
])
def test_bad_bus_settings_are_one_line_before_any_io(args, message, tmp_path, capsys):
    """A bus setting the servos cannot take is refused in one line, exit 2, nothing written
    (it was a ValueError traceback)."""
    assert main([a.format(tmp=tmp_path) for a in args]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and message in err[0], err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args", [
    ["dataset", "info", "{fifo}"], ["dataset", "check", "{fifo}"], ["classify", "{fifo}"],
    ["predict", "--model", "{fifo}", "{fifo}"], ["predict", "--model", "{dir}", "{fifo}"],
])
def test_an_input_that_is_a_fifo_or_a_directory_is_one_line_not_a_hang(args, tmp_path):
    """A fifo would block its reader forever (dataset info and classify did); a directory is
    not a model file that is missing."""
    fifo = tmp_path / "in.h5"
    os.mkfifo(fifo)
    res = run_cli(*[a.format(fifo=fifo, dir=tmp_path) for a in args])
    err = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(err) == 1, res.stderr
    assert "not a regular file" in err[0] or "a directory, not a file" in err[0]


def test_a_frame_larger_than_the_renderer_takes_is_one_line(tmp_path, capsys):
    """--width/--height beyond 4096 pixels: refused before the roll (100000 x 100000 aborted
    with a C++ bad_alloc after 53 s)."""
    assert main(["snapshot", "--width", "100000", "--height", "100000", "--out",
                 str(tmp_path / "s.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "at most 4096 pixels a side" in err[0]
    assert list(tmp_path.iterdir()) == []


def test_reproduce_does_not_create_missing_parents(tmp_path, capsys):
    """As every other command: the report's folder may be new, its parents must exist."""
    assert main(["reproduce", "--out", str(tmp_path / "no" / "such" / "rep"), "--quick"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such directory" in err[0]
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_while_the_commands_load_is_one_line(monkeypatch, capsys):
    """Ctrl-C in the first ~0.3 s (while every package's commands are imported) printed a
    50-line KeyboardInterrupt traceback."""
    import etroll.cli

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(etroll.cli, "build_parser", interrupted)
    assert main(["palm-study"]) == 130
    err = capsys.readouterr().err
    assert err == "etroll: interrupted\n"


@pytest.mark.parametrize("case", ["missing", "directory", "fifo", "foreign", "unreadable"])
def test_every_hdf5_reader_says_why_it_cannot_open_a_file_in_the_same_words(case, tmp_path,
                                                                             monkeypatch):
    """Permission denied read as "not an HDF5 file (truncated or foreign)", a missing file
    as "not an HDF5 file" in classify and predict: every reader now opens through
    common.files.open_hdf5."""
    from augment.dataset import info
    from augment.layout import DatasetError
    from learn.data import load_traces
    from learn.store import FeaturesError, load_stored
    from twin.io import check_roll_file, read_roll_file
    from twinmode.compare_io import SessionError, load_session
    from twinmode.session import read_session

    path = tmp_path / "f.h5"
    if case == "directory":
        path.mkdir()
    elif case == "fifo":
        os.mkfifo(path)
    elif case in ("foreign", "unreadable"):
        path.write_text("not hdf5")
    if case == "unreadable":  # as root every file is readable: the check is what is tested
        real_access = os.access
        monkeypatch.setattr(os, "access", lambda p, mode, **kw: os.fspath(p) != str(path)
                            and real_access(p, mode, **kw))
    why = {"missing": "no such file", "directory": "a directory, not a file",
           "fifo": "not a regular file (a fifo, socket or device)",
           "foreign": "not an HDF5 file (truncated or foreign)",
           "unreadable": "permission denied"}[case]
    expected = f"{path}: {why}"
    readers = [(info, DatasetError), (read_roll_file, ValueError), (read_session, ValueError),
               (load_traces, ValueError), (load_stored, FeaturesError),
               (load_session, SessionError)]
    for read, error in readers:
        with pytest.raises(error) as e:
            read(str(path))
        assert str(e.value) == expected, read.__name__
    assert check_roll_file(path) == [expected]
    if case == "unreadable":
        return  # the monkeypatch does not reach a subprocess
    for cmd in (["classify", str(path)], ["dataset", "info", str(path)],
                ["features", str(path)], ["compare", str(path)]):
        res = subprocess.run([sys.executable, "-m", "etroll", *cmd], capture_output=True,
                             text=True, timeout=120)
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 2 and len(lines) == 1 and lines[0].endswith(expected), \
            (cmd, res.stderr)


def test_an_interrupted_roll_says_which_outputs_it_wrote(tmp_path, monkeypatch, capsys):
    """`roll --out r.h5 --plot r.png` interrupted after the roll file left r.h5 and no PNG
    without saying so."""
    import twin.plots

    def interrupted(*args, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(twin.plots, "fig10", interrupted)
    out, plot = tmp_path / "r.h5", tmp_path / "r.png"
    assert main(["roll", "--out", str(out), "--plot", str(plot)]) == 130
    err = capsys.readouterr().err
    assert err == f"etroll roll: interrupted; written: {out}; not written: {plot}\n"
    assert out.is_file() and not plot.exists()
    assert not list(tmp_path.glob(".*"))  # no temporary file left


def test_dataset_info_reads_a_roll_file_as_dataset_check_does(tmp_path, capsys):
    """`dataset info run.h5` refused a hardware run that `dataset check` accepts."""
    from twin.io import read_roll_file

    run = os.path.join(os.path.dirname(__file__), "data", "swap_run.h5")
    roll = tmp_path / "r.h5"
    assert main(["roll", "--object", "square", "--seed", "2", "--out", str(roll)]) == 0
    capsys.readouterr()
    for path, source, procedure, obj in ((run, "hardware", "swap", "cylinder"),
                                         (str(roll), "simulation", "table1", "square")):
        assert main(["dataset", "check", path]) == 0
        capsys.readouterr()
        assert main(["dataset", "info", path, "--json"]) == 0
        got = json.loads(capsys.readouterr().out)
        t = read_roll_file(path)["t"]
        assert (got["kind"], got["source"], got["procedure"], got["object"]) == (
            "roll file", source, procedure, obj)
        assert got["samples"] == t.size and got["duration_s"] == pytest.approx(t[-1] - t[0],
                                                                              abs=1e-3)
