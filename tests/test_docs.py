"""The front door and the docs hold together: every relative link resolves, the README stays a
front door (at most 15 KB: what it is, the two commands, a tour, the headlines), and no link
leaves the project."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_every_relative_link_resolves():
    bad = []
    for page in PAGES:
        for m in re.finditer(r"\]\(([^)#\s]+)", page.read_text()):
            target = m.group(1)
            if not re.match(r"[a-z]+://", target) and not (page.parent / target).exists():
                bad.append(f"{page.relative_to(ROOT)}: {target}")
    assert not bad, bad


def test_the_readme_is_a_front_door():
    text = (ROOT / "README.md").read_text()
    assert len(text.encode()) <= 15_000
    for command in ("pip install -e . && etroll reproduce --out report",
                    "pip install -e '.[test]' && python -m pytest"):
        assert command in text
    assert (ROOT / ".ci" / "run").read_text().count("pip install -e '.[test]' && python -m pytest")


def test_every_relative_link_stays_inside_the_project():
    outside = []
    for page in PAGES:
        for m in re.finditer(r"\]\(([^)#\s]+)", page.read_text()):
            target = m.group(1)
            if re.match(r"[a-z]+://", target):
                continue
            if not (page.parent / target).resolve().is_relative_to(ROOT):
                outside.append(f"{page.relative_to(ROOT)}: {target}")
    assert not outside, outside


def test_the_figures_script_redraws_into_the_directory_given(tmp_path):
    """docs/make_figures.py, on two of its figures (all of them take minutes): each written as
    a PNG where asked, nothing else."""
    import subprocess
    import sys

    res = subprocess.run([sys.executable, str(ROOT / "docs" / "make_figures.py"), "--quick",
                          "--out-dir", str(tmp_path), "--only", "fig10_cylinder.png",
                          "compare_example.png"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["compare_example.png",
                                                          "fig10_cylinder.png"]
    for p in tmp_path.iterdir():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = subprocess.run([sys.executable, str(ROOT / "docs" / "make_figures.py"), "--out-dir",
                          str(tmp_path / "nowhere")], capture_output=True, text=True)
    assert bad.returncode == 2 and "not a directory" in bad.stderr


def test_the_performance_table_is_its_records():
    """docs/performance.md's table is what docs/performance_table.py renders from the records in
    docs/benchmarks/ (``python docs/make_figures.py --only performance``): a table edited by
    hand, or a record written without its table, fails here. Every benchmark has its row, and
    every row's command runs a benchmark that exists."""
    import json
    import shlex
    import sys

    sys.path.insert(0, str(ROOT / "docs"))
    import performance_table as pt

    benchmarks = {p.name for p in (ROOT / "benchmarks").glob("*.py")} - {"record.py"}
    assert set(pt.ROWS) == benchmarks
    records = [json.loads(p.read_text()) for p in sorted((ROOT / "docs" / "benchmarks")
                                                         .glob("*.json"))]
    table = pt.render(records)
    assert pt.block((ROOT / "docs" / "performance.md").read_text()) == table
    rows = [r for r in table.splitlines()[2:] if r.startswith("| ")]  # below the header
    assert len(rows) == len(benchmarks)
    for row in rows:
        command = shlex.split(row.rsplit("`", 2)[1])
        assert command[0] == "python" and command[1].startswith("benchmarks/"), row
        assert (ROOT / command[1]).is_file() and command[1] != "benchmarks/record.py", row


def test_the_figures_script_writes_the_performance_table(tmp_path):
    """``make_figures.py --only performance`` runs nothing: the page, its table rendered from
    the records, where asked (here a copy in another directory), and nothing else."""
    import subprocess
    import sys

    sys.path.insert(0, str(ROOT / "docs"))
    import performance_table as pt

    res = subprocess.run([sys.executable, str(ROOT / "docs" / "make_figures.py"), "--out-dir",
                          str(tmp_path), "--only", "performance"], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["performance.md"]
    page = (tmp_path / "performance.md").read_text()
    assert pt.block(page) == pt.render(pt.load_records())
    assert page == (ROOT / "docs" / "performance.md").read_text()


def test_the_readme_headlines_are_their_records():
    """The README's headline figures are the records' (docs/benchmarks/*.json): a headline
    typed in, or a record rerun without its headline, fails here."""
    import json

    readme = " ".join((ROOT / "README.md").read_text().split())  # one line: wraps ignored
    rec = {p.stem: json.loads(p.read_text())["lines"]
           for p in (ROOT / "docs" / "benchmarks").glob("*.json")}
    at = rec["augment_throughput"][0]
    assert f"{at['rolls_per_hour_2_workers']:,.0f} Table I rolls an hour" in readme
    ro = rec["roll_overhead"][0]
    assert f"bare PyBullet steps in {ro['bare_stepping_s']:.3f} s" in readme
    assert f"costs {ro['ratio']:.3f}x its own bare physics steps" in readme
    cells = {(c["object"], c["plant"]): c for c in rec["twin_accuracy"]
             if c.get("figure") == "twin object error"}

    def calibrated(obj: str, plant: str) -> float:
        return max(cells[obj, plant]["calibration"]["calibrated_observer_pos_p95_mm"])

    cyl = [calibrated("cylinder", p) for p in ("default", "soft", "sloppy")]
    assert f"within {min(cyl):.2f}-{max(cyl):.2f} mm" in readme
    hexagon = max(calibrated("hexagon", p) for p in ("default", "sloppy"))
    square = max(calibrated("square", p) for p in ("default", "sloppy"))
    assert f"hexagon stays within {hexagon:.2f} mm" in readme
    assert f"square within {square:.2f} mm" in readme
    soft = (calibrated("hexagon", "soft"), calibrated("square", "soft"))
    assert f"({soft[0]:.2f} and {soft[1]:.2f} mm)" in readme
    tick = next(x for x in rec["control_tick"] if x["baud"] == 1_000_000
                and x["layout"] == "compact")
    assert (f"takes p99 {tick['tick_p99_ms']:.2f} ms on the official dynamixel-sdk, with "
            f"{tick['missed_deadlines']} missed deadlines in {tick['ticks']:,} ticks") in readme
    loop = next(x for x in rec["twin_loop"] if x["figure"] == "tick_twin_ms")
    assert f"compute is p99 {loop['p99']:.2f} ms with the observer" in readme
