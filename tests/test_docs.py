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
