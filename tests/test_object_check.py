"""The object check (twinmode/object_check.py): a twin told the wrong object says so, naming the
object the real traces fit and by how much."""

from __future__ import annotations

import json
import math
import subprocess
import sys

from real.plant import PlantParams, lockstep_run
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


def test_a_twin_told_the_wrong_object_says_which_one_the_taxels_fit(tmp_path):
    """A hexagon run on the emulated robot (lockstep), recorded as if the hand held a cylinder:
    ``etroll twin --replay`` ends the session 'diverged', names the hexagon and the margin on
    stderr, and keeps the check in the session; the hexagon itself fits best."""
    from test_observer import _write_record

    from twinmode.session import read_session

    rec = lockstep_run(PlantParams(object="hexagon"), seed=9)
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
