"""The observer over several Table I sessions of the emulator's default plant, against the
plant's ground truth: the issue's targets (the twin's object within 1 mm and 3 deg, p95 over a
whole session) on every object, as docs/twin.md claims them (on most sessions of a prism, not on
every one).

Apart from tests/test_observer.py so that pytest-xdist runs these sessions on another worker."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from real.plant import lockstep_run
from real.plant_params import PlantParams
from twinmode.mirror import replay

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from twin_accuracy import errors  # noqa: E402

#: Seven sessions no observer parameter was chosen on (tuned on 11-14, 101-103, 201-203 and
#: 210-239; benchmarked on 301-303).
SEEDS = range(240, 247)


@pytest.mark.parametrize("obj", ["cylinder", "hexagon", "square"])
def test_the_median_session_keeps_the_object_within_the_target(obj):
    """docs/twin.md: the default twin with its observer keeps the object within 1 mm (p95) and
    3 deg on most sessions of the default plant (its own friction, gains, hole offset and
    noise). The median session's p95 is held to the target. With the taxels' error modelled as
    a fraction of the strongest reading on every channel (before 2026-12-25's change), the
    small readings beside a contact that place it counted for nothing and the square's median
    session was 1.28 mm off at p95 on these seeds."""
    pos95, ang95 = [], []
    for seed in SEEDS:
        rec = lockstep_run(dataclasses.replace(PlantParams(), object=obj), seed=seed)
        pos, ang = errors(replay(rec), rec["truth"], obj)
        pos95.append(np.percentile(pos, 95))
        ang95.append(np.percentile(ang, 95))
    assert np.median(pos95) <= 1.0, np.round(pos95, 2)
    assert np.median(ang95) <= 3.0, np.round(ang95, 2)
