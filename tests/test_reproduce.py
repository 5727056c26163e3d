"""``etroll reproduce``: the paper as one report. One ``--quick`` run (module fixture) is checked
for every figure and table it promises, in the HTML and the Markdown; reruns reuse its parts;
a changed setting or a missing output redoes only its part; bad output directories are one line
and exit 2; and the page renders in a real browser (headless Chromium) to a non-blank image."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from etroll.cli import main
from learn.models import PAPER_PCA_COMPONENTS, PAPER_TABLE_III

PARTS = ("palm", "snapshot", "rolls", "dataset", "table3", "overlay")
FIGURES = {"palm_study.png", "snapshot.png", "fig10_cylinder.png", "fig10_hexagon.png",
           "fig10_square.png", "confusion.png", "peaks.png", "compare.png"}
PNG = b"\x89PNG\r\n\x1a\n"


class _Page(HTMLParser):
    """Images, links, scripts and tables (as rows of cell text) of an HTML page."""

    def __init__(self) -> None:
        super().__init__()
        self.images: list[str] = []
        self.refs: list[str] = []  # every href / src
        self.tags: set[str] = set()
        self.tables: list[list[list[str]]] = []
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.add(tag)
        if tag == "img":
            self.images.append(a.get("src", ""))
        for key in ("src", "href"):
            if key in a:
                self.refs.append(a[key] or "")
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self.tables[-1][-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


def parse(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text())
    return page


def manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


def run(argv: list[str], capsys) -> tuple[int, str]:
    capsys.readouterr()
    code = main(argv)
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """The quick report, made once through the installed command (a fresh process)."""
    out = tmp_path_factory.mktemp("reproduce") / "report"
    res = subprocess.run([sys.executable, "-m", "etroll", "reproduce", "--out", str(out),
                          "--quick"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    return {"out": out, "stderr": res.stderr, "stdout": res.stdout}


def copy_of(report, tmp_path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(report["out"], dst, symlinks=True)
    return dst


def test_quick_report_says_each_part(report):
    lines = [ln for ln in report["stderr"].splitlines() if re.search(r"\[\d/6\]", ln)]
    assert len(lines) == len(PARTS), report["stderr"]
    assert all(ln.startswith("etroll reproduce: [") and "done in" in ln for ln in lines)
    assert f"written to {report['out'] / 'report.html'}" in report["stdout"]
    m = manifest(report["out"])
    assert list(m["parts"]) == list(PARTS)
    assert {p["status"] for p in m["parts"].values()} == {"done"}


def test_every_image_exists_and_is_a_png(report):
    out = report["out"]
    page = parse(out / "report.html")
    assert set(page.images) >= FIGURES, sorted(FIGURES - set(page.images))
    for src in page.images:
        assert "://" not in src and not src.startswith("/"), src  # relative, beside the page
        path = out / src
        data = path.read_bytes()
        assert data[:8] == PNG and len(data) > 1000, src
        import matplotlib.image as mpimg

        img = mpimg.imread(path)
        assert img.ndim == 3 and min(img.shape[:2]) > 50 and np.ptp(img[..., :3]) > 0.2, src


def test_page_is_self_contained(report):
    page = parse(report["out"] / "report.html")
    assert not page.tags & {"script", "link", "iframe"}
    assert all("://" not in ref for ref in page.refs)
    text = (report["out"] / "report.html").read_text()
    assert "<style>" in text and "@import" not in text and "url(" not in text


def test_table3_beside_the_paper(report):
    page = parse(report["out"] / "report.html")
    tables = [t for t in page.tables if t and t[0][:3] == ["model", "ours", "paper"]]
    assert len(tables) == 1
    rows = {r[0]: r for r in tables[0][1:]}
    assert set(rows) == set(PAPER_TABLE_III)
    for name, acc in PAPER_TABLE_III.items():
        assert rows[name][2] == f"{acc:.1%}"
        assert re.fullmatch(r"\d+\.\d%", rows[name][1])
        assert "points" in rows[name][3] or rows[name][3].startswith("the same")
    pca = [r for t in page.tables for r in t if r and r[0].startswith("PCA components")]
    assert len(pca) == 1 and pca[0][2] == str(PAPER_PCA_COMPONENTS)
    m = manifest(report["out"])["parts"]["table3"]["result"]
    assert pca[0][1] == str(m["pca_components"])
    confusion = [t for t in page.tables if t and t[0][0].startswith("true")]
    assert len(confusion) == 1 and confusion[0][0][1:] == ["cylinder", "hexagon", "square"]
    assert "(paper 30)" in confusion[0][1][1]  # Fig. 13 beside ours


def test_every_number_beside_the_paper(report):
    page = parse(report["out"] / "report.html")
    rows = {r[0]: r for t in page.tables if t and t[0][:3] == ["quantity", "ours", "paper"]
            for r in t[1:]}
    assert rows["object rotation, fixed 68.5 mm palm"][2] == "36.4 deg"
    assert rows["object rotation, dynamic palm (eq. 5)"][2] == "86.6 deg"
    assert rows["contact arc increase, dynamic over fixed"][2] == "+62.9 %"
    assert rows["roll duration over the dataset"][2] == "32.6-33.8 s"
    assert rows["samples per roll"][2] == "1500 +- 50"
    assert "palm width, dynamic palm" in rows
    m = manifest(report["out"])["parts"]
    ours = m["palm"]["result"]["dynamic"]["rotation_deg"]
    assert rows["object rotation, dynamic palm (eq. 5)"][1] == f"{ours:.1f} deg"
    for quantity, row in rows.items():  # each difference said in a sentence, from the run
        assert len(row[3]) > 20, quantity
    sentence = rows["object rotation, dynamic palm (eq. 5)"][3]
    assert f"{abs(ours - 86.6):.1f} deg less" in sentence or "more" in sentence


def test_markdown_has_the_same_images_and_tables(report):
    out = report["out"]
    md = (out / "report.md").read_text()
    images = re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", md)
    assert set(images) == set(parse(out / "report.html").images)
    for name, acc in PAPER_TABLE_III.items():
        assert re.search(rf"^\| {re.escape(name)} \| [\d.]+% \| {acc:.1%} \|", md, re.M), name


def test_rerun_reuses_every_part(report, tmp_path, capsys):
    out = copy_of(report, tmp_path)
    before = (out / "report.html").stat().st_mtime_ns
    code, err = run(["reproduce", "--out", str(out), "--quick"], capsys)
    assert code == 0, err
    assert {k: p["status"] for k, p in manifest(out)["parts"].items()} == \
        dict.fromkeys(PARTS, "reused")
    assert err.count(": reused") == len(PARTS)
    assert (out / "report.html").stat().st_mtime_ns > before
    assert "6 of 6 parts reused" in (out / "report.html").read_text()


def test_a_changed_setting_redoes_only_its_part(report, tmp_path, capsys):
    out = copy_of(report, tmp_path)
    code, err = run(["reproduce", "--out", str(out), "--quick", "--cv", "2", "--no-progress"],
                    capsys)
    assert code == 0, err
    status = {k: p["status"] for k, p in manifest(out)["parts"].items()}
    assert status == {**dict.fromkeys(PARTS, "reused"), "table3": "done"}
    assert manifest(out)["parts"]["table3"]["result"]["cv"] == 2
    assert "2-fold" in (out / "report.md").read_text()


def test_a_missing_output_redoes_only_its_part(report, tmp_path, capsys):
    out = copy_of(report, tmp_path)
    (out / "fig10_square.png").unlink()
    code, err = run(["reproduce", "--out", str(out), "--quick", "--no-progress"], capsys)
    assert code == 0, err
    status = {k: p["status"] for k, p in manifest(out)["parts"].items()}
    assert status == {**dict.fromkeys(PARTS, "reused"), "rolls": "done"}
    assert (out / "fig10_square.png").stat().st_size > 0


@pytest.mark.parametrize("case", ["file", "under_a_file", "foreign_report", "report_is_a_dir",
                                  "bad_cv", "unwritable", "missing_parents"])
def test_bad_out_is_one_line_exit_2(case, tmp_path, capsys):
    target = tmp_path / "rep"
    argv_extra: list[str] = []
    if case == "file":
        target.write_text("x")
    elif case == "under_a_file":
        (tmp_path / "f").write_text("x")
        target = tmp_path / "f" / "rep"
    elif case == "foreign_report":  # a directory with someone's report.html and no manifest
        target.mkdir()
        (target / "report.html").write_text("mine")
    elif case == "report_is_a_dir":
        target.mkdir()
        (target / "report.html").mkdir()
    elif case == "bad_cv":
        argv_extra = ["--cv", "4"]  # 3 rolls per class with --quick
    elif case == "unwritable":
        target = Path("/proc/etroll_reproduce_test")
    elif case == "missing_parents":  # as every other command: DIR may be new, not its parents
        target = tmp_path / "no" / "such" / "rep"
    listing = sorted(p.name for p in tmp_path.rglob("*"))
    code, err = run(["reproduce", "--out", str(target), "--quick", *argv_extra], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("etroll reproduce: error: "), err
    assert sorted(p.name for p in tmp_path.rglob("*")) == listing  # nothing written
    if case == "foreign_report":
        assert "--force" in err and (target / "report.html").read_text() == "mine"
    if case == "missing_parents":
        assert f"{target.parent}: no such directory" in err and not (tmp_path / "no").exists()


def test_an_interrupted_run_names_the_command_that_resumes(report, tmp_path, capsys,
                                                           monkeypatch):
    """Ctrl-C in a part: one line saying the command to rerun and how many parts it keeps;
    rerunning that command redoes the interrupted part and reuses the rest."""
    import shlex

    import twin.snapshots

    out = copy_of(report, tmp_path)
    (out / "snapshot.png").unlink()  # the snapshot part (2 of 6) runs again

    def ctrl_c(*args, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(twin.snapshots, "snapshot_roll", ctrl_c)
    code, err = run(["reproduce", "--out", str(out), "--quick", "--no-progress"], capsys)
    assert code == 130
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("etroll reproduce: interrupted; rerun `etroll reproduce --out "), err
    assert lines[0].endswith(" to resume from 5 finished parts of 6"), err
    command = shlex.split(lines[0].split("`")[1])
    assert command == ["etroll", "reproduce", "--out", str(out), "--quick", "--no-progress"]
    assert manifest(out)["parts"]["snapshot"]["status"] == "running"
    monkeypatch.undo()
    code, err = run(command[1:], capsys)
    assert code == 0, err
    status = {k: p["status"] for k, p in manifest(out)["parts"].items()}
    assert status == {**dict.fromkeys(PARTS, "reused"), "snapshot": "done"}


def test_the_snapshot_strip_reads_at_page_width(report):
    """Fig. 5's frames at most three a row: five in one row were 2400 px wide, their text a
    third of its size in the page (max-width 1180 px)."""
    import matplotlib.image as mpimg

    h, w = mpimg.imread(report["out"] / "snapshot.png").shape[:2]
    assert w <= 3 * 480 and h > 2 * 360, (w, h)


def test_the_twin_section_scores_only_loaded_taxels(report):
    """The medians are over the loaded taxels (twinmode.trace_metrics.loaded, as etroll
    compare); the taxels the object never pressed are listed apart, with their r."""
    o = manifest(report["out"])["parts"]["overlay"]["result"]
    loaded = [row for row in o["per_channel"] if row["loaded"]]
    silent = [row for row in o["per_channel"] if not row["loaded"]]
    assert loaded and [row["channel"] for row in loaded] == o["loaded_channels"]
    page = parse(report["out"] / "report.html")
    table = [t for t in page.tables if t and t[0][0].startswith("metric (median over")]
    assert len(table) == 1
    assert table[0][0][0] == f"metric (median over the {len(loaded)} loaded taxels)"
    r = {row[0]: row[1] for row in table[0][1:]}["Pearson r"]
    assert r == f"{np.median([row['r'] for row in loaded]):.3f}"
    md = (report["out"] / "report.md").read_text()
    section = md.split("## 6. ")[1].split("## Redo it")[0]
    for row in silent:
        assert re.search(rf"taxel {row['taxel']} \(r {row['r']:.3f}", section), section


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        if shutil.which(name):
            return shutil.which(name)
    return None


def test_page_renders_in_a_real_browser(report, tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("headless Chromium not installed (Debian: apt-get install -y chromium; "
                    ".ci/run installs it when it can)")
    shot = tmp_path / "page.png"
    res = subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                          f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,1600",
                          f"--screenshot={shot}",
                          (report["out"] / "report.html").resolve().as_uri()],
                         capture_output=True, text=True, timeout=180)
    assert shot.is_file() and shot.stat().st_size > 0, res.stderr[-2000:]
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)[..., :3]
    assert img.shape[:2] == (1600, 1200)
    grey = img.mean(axis=2)
    assert grey.var() > 0.005, "the screenshot is blank"
    # the palm-study figure is on the first screen: a good share of non-white pixels
    assert (grey < 0.9).mean() > 0.05
