"""Every script in examples/ runs (smoke), so none of them rots."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).resolve().parent.parent / "examples").glob("*.py"))
# quick arguments for examples that take them
SMOKE_ARGS: dict[str, list[str]] = {}


@pytest.fixture(scope="module")
def example_runs() -> dict[str, subprocess.CompletedProcess]:
    """Every example, two at a time (separate processes: the pair takes the two cores)."""
    from concurrent.futures import ThreadPoolExecutor

    def run(script: Path) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, str(script), *SMOKE_ARGS.get(script.name, [])],
                              capture_output=True, text=True, timeout=900)

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip([p.name for p in EXAMPLES], pool.map(run, EXAMPLES), strict=True))


@pytest.mark.parametrize("script", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_runs(script, example_runs):
    res = example_runs[script.name]
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip(), "an example should print what it shows"
