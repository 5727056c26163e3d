"""The etroll command: outputs, and one clear line plus exit 2 for bad input, with no file."""

from __future__ import annotations

import json
import os
import subprocess
import sys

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
    ["nonsense"],
])
def test_bad_input_one_line_exit_2(args, tmp_path):
    res = run_cli(*args)
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "error" in lines[0], res.stderr
    assert "Traceback" not in res.stderr


def test_unwritable_out_leaves_no_file(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    os.chmod(locked, 0o500)
    try:
        if os.access(locked, os.W_OK):  # root ignores permissions
            pytest.skip("running as a user that can write anywhere")
        res = run_cli("roll", "--out", str(locked / "r.h5"))
        assert res.returncode == 2
        assert list(locked.iterdir()) == []
    finally:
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


def test_help_for_every_subcommand():
    for sub in ("roll", "palm-study"):
        res = run_cli(sub, "--help")
        assert res.returncode == 0 and "usage" in res.stdout


def test_snapshot_writes_png(tmp_path):
    out = tmp_path / "f.png"
    assert main(["snapshot", "--object", "cylinder", "--times", "0", "0.2", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_snapshot_bad_times(tmp_path):
    res = run_cli("snapshot", "--times", "-1", "--out", str(tmp_path / "f.png"))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "f.png").exists()


def test_roll_plot_writes_fig10(tmp_path, capsys):
    out = tmp_path / "fig10.png"
    assert main(["roll", "--object", "hexagon", "--plot", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(summary["plot_channels"]) == 2 and len(summary["taxel_peak_n"]) == 10
    assert out.read_bytes()[:4] == b"\x89PNG"
