"""The object check (twinmode/object_check.py): a twin told the wrong object says so, naming the
object the real traces fit and by how much."""

from __future__ import annotations

import json
import math
import subprocess
import sys

from real.plant import lockstep_run
from real.plant_params import PlantParams
from twinmode.object_check import MARGIN, ObjectFit

ETROLL = [sys.executable, "-m", "etroll"]


def test_the_verdict_needs_the_margin():
    fit = ObjectFit("cylinder", {"cylinder": 0.15, "hexagon": 0.075, "square": 0.22})
    assert fit.best == "hexagon" and fit.mismatch and fit.sureness == 2.0
    assert "fit a hexagon, not the cylinder" in fit.message()
    close = ObjectFit("cylinder", {"cylinder": 0.10, "hexagon": 0.10 / (0.9 * MARGIN)})
    assert not close.mismatch  # within the margin: not said to be another object
    right = ObjectFit("square", {"square": 0.09, "cylinder": 0.2})
    assert not right.mismatch and right.sureness == 1.0 and "fit the square" in right.message()
    silent = ObjectFit("square", {"square": math.nan, "cylinder": math.nan})
    assert silent.best == "square" and not silent.mismatch


def test_hw_run_checks_the_object_through_twin_modes_hook(tmp_path):
    """``etroll hw run`` (real/) never imports twin mode: twin mode registers its object check
    on the hardware layer's hook, and the check of a short hexagon run (the palm study) recorded
    as a square names the hexagon."""
    import argparse

    from test_observer import _write_record

    import real.commands
    from etroll.cli import build_parser
    from twin.procedure import PALM_STUDY

    build_parser()  # registers every package's commands, twin mode's hook among them
    hooks = [h for h in real.commands.AFTER_RUN if h.__module__ == "twinmode.commands"]
    assert len(hooks) == 1
    rec = lockstep_run(PlantParams(object="hexagon"), PALM_STUDY, seed=9)
    rec["config"]["object_name"] = "square"
    run = tmp_path / "run.h5"
    _write_record(rec, run)
    out = hooks[0](str(run), argparse.Namespace(no_object_check=False))
    check = out["object_check"]
    assert check["named"] == "square" and check["best"] == "hexagon" and check["mismatch"]
    assert hooks[0](str(run), argparse.Namespace(no_object_check=True)) is None


def test_a_twin_told_the_wrong_object_says_which_one_the_taxels_fit(tmp_path):
    """A hexagon run on the emulated robot (lockstep; the palm study, for time), recorded as if
    the hand held a cylinder: ``etroll twin --replay`` ends the session 'diverged', names the
    hexagon and the margin on stderr, and keeps the check in the session; the hexagon itself
    fits best."""
    from test_observer import _write_record

    from twin.procedure import PALM_STUDY
    from twinmode.session import read_session

    rec = lockstep_run(PlantParams(object="hexagon"), PALM_STUDY, seed=9)
    rec["config"]["object_name"] = "cylinder"
    run = tmp_path / "run.h5"
    _write_record(rec, run)
    out = tmp_path / "s.h5"
    res = subprocess.run([*ETROLL, "twin", "--replay", str(run), "--out", str(out), "--json"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    check = json.loads(res.stdout)["object_check"]
    assert check["best"] == "hexagon" and check["mismatch"] and check["sureness"] >= MARGIN
    assert check["median_nrmse"]["hexagon"] < check["median_nrmse"]["square"]
    assert "fit a hexagon, not the cylinder" in res.stderr
    s = read_session(out)
    assert s["ended"].startswith("diverged:") and "hexagon" in s["ended"]
    assert json.loads(s["object_check"])["best"] == "hexagon"
