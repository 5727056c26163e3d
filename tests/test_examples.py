"""Every script in examples/ runs (smoke), so none of them rots."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).resolve().parent.parent / "examples").glob("*.py"))
# quick arguments for examples that take them
SMOKE_ARGS: dict[str, list[str]] = {}


@pytest.mark.parametrize("script", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_runs(script):
    res = subprocess.run([sys.executable, str(script), *SMOKE_ARGS.get(script.name, [])],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip(), "an example should print what it shows"
