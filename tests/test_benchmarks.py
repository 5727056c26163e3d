"""Every benchmark script runs (a tiny smoke run), so none of them rots. The figures they
print belong in the README, not in assertions."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent.parent / "benchmarks"
SMOKE = {
    "roll_overhead.py": ["--repeat", "1"],
    "sensor_read.py": ["--repeat", "200"],
    "solver_iterations.py": ["--iterations", "150", "--objects", "cylinder"],
    "augment_throughput.py": ["--per-class", "1", "--workers", "1", "--shard-size", "3"],
    "augment_memory.py": ["--small", "3", "--large", "6", "--workers", "1"],
    "world_choices.py": [],
}


def test_every_benchmark_has_a_smoke_run():
    assert sorted(p.name for p in BENCH.glob("*.py")) == sorted(SMOKE)


@pytest.mark.parametrize("name", sorted(SMOKE))
def test_benchmark_runs_and_prints_json(name):
    res = subprocess.run([sys.executable, str(BENCH / name), *SMOKE[name]], capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    lines = [ln for ln in res.stdout.splitlines() if ln.strip()]
    assert lines and all(isinstance(json.loads(ln), dict) for ln in lines)
