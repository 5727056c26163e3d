"""Every benchmark script runs (a tiny smoke run), so none of them rots, and prints the fields
its docs figures come from, its target and whether the target was met. The figures belong in
docs/performance.md, not in assertions."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent.parent / "benchmarks"
#: name: (quick-mode arguments, fields every JSON line must have)
SMOKE = {
    "roll_overhead.py": (["--repeat", "1"],
                         {"roll_s", "bare_stepping_s", "us_per_step", "ratio"}),
    "sensor_read.py": (["--repeat", "1", "--read-repeat", "200"],
                       {"samples", "run_roll_s", "sense_roll_s", "sense_us_per_sample",
                        "sense_per_physics", "target_sense_per_physics", "read"}),
    "scale_projection.py": (["--rolls", "1", "--tasks", "20", "--write-rolls", "4"],
                            {"kind", "rate_rolls_per_s_per_core", "scaling_2_cores", "ray",
                             "driver", "projection", "driver_binds_from_nodes", "assumptions",
                             "target_hours_64_nodes"}),
    "solver_iterations.py": (["--iterations", "150", "--objects", "cylinder",
                              "--contact-breaking", "0.002", "--x0-mm", "0"],
                             {"iterations", "contact_breaking_m", "max_slip_mm",
                              "target_max_slip_mm"}),
    "augment_throughput.py": (["--per-class", "1", "--workers", "1", "--shard-size", "3"],
                              {"one_roll_s", "rolls_per_hour_1_workers",
                               "target_rolls_per_hour"}),
    "augment_memory.py": (["--small", "3", "--large", "6", "--workers", "1"],
                          {"peak_rss_mb_3", "peak_rss_mb_6", "ratio_large_to_small",
                           "target_ratio"}),
    "world_choices.py": ([], {"implicit_cylinder", "hull_cylinder", "connect_ms",
                              "load_both_urdfs_ms", "target_arc_vs_travel_mm"}),
    "startup.py": (["--repeat", "1"],
                   {"roll_process_s", "minimal_process_s", "ratio", "target_ratio",
                    "minimal_stepping_s", "roll_stepping_s", "python_start_s",
                    "import_numpy_pybullet_s", "import_project_s",
                    "import_scipy_at_run_time_s"}),
    "mirror_drive.py": ([], {"ticks", "current", "compliant", "chosen"}),
    "collect_emulated_rolls.py": (["--quick"], {"recorded", "failed", "seconds"}),
    "control_tick.py": (["--quick"],
                        {"ticks", "tick_p50_ms", "tick_p99_ms", "tick_max_ms",
                         "tick_histogram_ms", "missed_deadlines", "taxel_received",
                         "taxel_expected", "object_lost", "target_p99_ms",
                         "target_missed_deadlines"}),
    "twin_loop.py": (["--quick"], {"figure", "run", "command"}),
    "calibration_payoff.py": (["--quick"], set()),
    "compression_filters.py": (["--per-class", "1"], {"array", "kb_per_roll",
                                                       "generator_vs_smallest"}),
    "physics_bands.py": (["--per-class", "3", "--cv-seeds", "1"], set()),
    "augment_startup.py": (["--rolls", "30", "3000", "--window", "5", "--workers", "1"],
                           {"rolls_requested", "target_met"}),
    "dataset_bytes.py": (["--per-class", "1", "--workers", "1"],
                         {"rolls", "kb_per_roll", "kb_per_roll_by_dataset"}),
    "snapshot_overhead.py": (["--repeat", "1"], {"roll_s", "roll_with_frames_s", "ratio",
                                                 "frames", "renderer", "same_arrays"}),
    "reader_throughput.py": (["--per-class", "1", "--objects", "cylinder", "hexagon",
                              "--shard-size", "1", "--workers", "1", "--batch-sizes", "1", "2",
                              "--repeat", "1"],
                             {"rolls", "load_rolls_per_s", "reader_rolls_per_s",
                              "ratio_to_load", "getitem_rolls_per_s", "peak_rss_mb_calibrated",
                              "rss_over_baseline_mb_calibrated", "baseline_rss_mb_calibrated",
                              "target_ratio_to_load"}),
    "twin_accuracy.py": (["--sessions", "1", "--objects", "cylinder", "--plants", "default"],
                         {"figure"}),
    "edge_radius.py": (["--objects", "hexagon", "--seeds", "301"],
                       {"object", "observer_edge_mm", "pos_p95_mm", "angle_p95_deg",
                        "target_met"}),
    "features_throughput.py": (["--per-class", "3"],
                               {"rolls", "features_rolls_per_s_1", "features_rolls_per_s_all",
                                "features_peak_rss_mb_1", "classify_stored_s",
                                "classify_traces_s", "classify_stored_peak_rss_mb",
                                "classify_traces_peak_rss_mb", "same_results",
                                "target_classify_stored"}),
}
#: twin_loop.py prints one line per figure, each with its own target
TWIN_LOOP_FIGURES = {
    "tick_twin_ms": {"p50", "p90", "p99", "max", "parts", "target_p99_ms"},
    "tick_whole_ms": {"p50", "p90", "p99", "max", "parts", "target_p99_ms"},
    "missed_deadlines_100hz": {"missed", "by_cause", "target_missed_deadlines"},
    "taxel_samples_45hz": {"received", "sent_while_listening", "missed", "reader_dropped",
                           "target_missed"},
    "replay": {"duration_s", "replay_s", "times_real_time", "target_times_real_time"},
}


def test_every_benchmark_has_a_smoke_run():
    # record.py runs the others (test_record_writes_what_the_benchmark_printed)
    assert sorted(p.name for p in BENCH.glob("*.py")) == sorted({*SMOKE, "record.py"})


def test_record_writes_what_the_benchmark_printed(tmp_path):
    """benchmarks/record.py keeps a benchmark's JSON lines with the command as run, its date,
    duration, machine and load, in DIR/NAME.json; the lines have the fields a direct run prints
    (the values are timings: they differ from run to run)."""
    import datetime
    import os

    res = subprocess.run([sys.executable, str(BENCH / "record.py"), "world_choices.py",
                          "--out-dir", str(tmp_path)], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["world_choices.json"]
    rec = json.loads((tmp_path / "world_choices.json").read_text())
    assert set(rec) == {"benchmark", "command", "date", "seconds", "machine", "load_average",
                        "lines"}
    assert rec["benchmark"] == "world_choices.py"
    assert rec["command"] == "python benchmarks/world_choices.py"
    start = datetime.datetime.fromisoformat(rec["date"])
    assert start.utcoffset() == datetime.timedelta(0)
    assert abs(datetime.datetime.now(datetime.UTC) - start).total_seconds() < 600
    assert 0 < rec["seconds"] < 600
    assert f"{os.cpu_count()} logical cores" in rec["machine"] and "GiB" in rec["machine"]
    assert [len(x) for x in rec["load_average"]] == [3, 3]
    direct = subprocess.run([sys.executable, str(BENCH / "world_choices.py")],
                            capture_output=True, text=True, timeout=600, check=True)
    lines = [json.loads(ln) for ln in direct.stdout.splitlines() if ln.strip()]

    def keys(x):
        return {k: keys(v) for k, v in x.items()} if isinstance(x, dict) else None

    assert [keys(x) for x in rec["lines"]] == [keys(x) for x in lines]
    assert all(isinstance(x["target_met"], bool) for x in rec["lines"])


def test_record_keeps_nothing_of_a_failed_run(tmp_path):
    """A benchmark that fails, or prints what is not a JSON object, is not recorded; a
    destination that is not a regular file is refused before the run."""
    sys.path.insert(0, str(BENCH))
    import record

    assert record.parse_lines('{"a": 1}\n\n{"b": 2}\n') == [{"a": 1}, {"b": 2}]
    for bad in ('{"a": 1}\nrolls done\n', "[1, 2]\n", ""):
        with pytest.raises(ValueError):
            record.parse_lines(bad)
    name, args, out = record.parse_args(["--out-dir", "D", "collect_emulated_rolls.py",
                                         "--out-dir", "rolls"])
    assert (name, args, str(out)) == ("collect_emulated_rolls.py", ["--out-dir", "rolls"], "D")
    assert record.parse_args(["dataset_bytes.py", "--per-class", "3", "--out-dir", "D"])[1:] \
        == (["--per-class", "3"], Path("D"))
    (tmp_path / "world_choices.json").mkdir()  # not a regular file: refused, nothing run
    res = subprocess.run([sys.executable, str(BENCH / "record.py"), "world_choices.py",
                          "--out-dir", str(tmp_path)], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 1 and "nothing recorded" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    failing = subprocess.run([sys.executable, str(BENCH / "record.py"), "mirror_drive.py",
                              "--no-such-option", "--out-dir", str(tmp_path / "new")],
                             capture_output=True, text=True, timeout=300)
    assert failing.returncode == 1
    assert failing.stderr.strip().splitlines()[-1].startswith("record.py: nothing recorded")
    assert not (tmp_path / "new").exists()


@pytest.fixture(scope="module")
def smoke_runs() -> dict[str, subprocess.CompletedProcess]:
    """Every smoke run, two at a time (they are separate processes, most of them on one core:
    the pair takes the machine's two), so the module costs about half their sum."""
    from concurrent.futures import ThreadPoolExecutor

    def run(name: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, str(BENCH / name), *SMOKE[name][0]],
                              capture_output=True, text=True, timeout=900)

    # the longest first (measured, 2 cores: 24-30 s each), so that neither worker is left
    # with a long one at the end while the other idles
    slow = ["physics_bands.py", "twin_loop.py", "twin_accuracy.py", "calibration_payoff.py"]
    order = [n for n in slow if n in SMOKE] + sorted(set(SMOKE) - set(slow))
    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip(order, pool.map(run, order), strict=True))


@pytest.mark.parametrize("name", sorted(SMOKE))
def test_benchmark_runs_and_prints_its_figures_and_target(name, smoke_runs):
    fields = SMOKE[name][1]
    res = smoke_runs[name]
    assert res.returncode == 0, res.stderr
    lines = [json.loads(ln) for ln in res.stdout.splitlines() if ln.strip()]
    assert lines and all(isinstance(d, dict) for d in lines)
    for d in lines:
        assert fields <= set(d), fields - set(d)
        assert isinstance(d["target_met"], bool)
        assert any(k.startswith("target_") and k != "target_met" for k in d)
    if name == "twin_loop.py":
        by_figure = {d["figure"]: d for d in lines}
        assert set(by_figure) == set(TWIN_LOOP_FIGURES)
        for figure, keys in TWIN_LOOP_FIGURES.items():
            assert keys <= set(by_figure[figure]), keys - set(by_figure[figure])
    if name == "sensor_read.py":  # the secondary figure keeps its own target
        read = lines[0]["read"]
        assert {"read_us", "python_loop_us", "target_us"} <= set(read)
        assert isinstance(read["target_met"], bool)


def test_the_twin_accuracy_tables_in_the_docs_are_their_files():
    """docs/twin.md's tables are what benchmarks/twin_accuracy.py renders from the lines it
    wrote (docs/twin_accuracy.jsonl): a table edited by hand, or a file rerun without the
    table, fails here."""
    sys.path.insert(0, str(BENCH))
    from twin_accuracy import markdown

    root = BENCH.parent
    lines = [json.loads(x) for x in (root / "docs" / "twin_accuracy.jsonl").read_text()
             .splitlines() if x]
    doc = (root / "docs" / "twin.md").read_text()
    rows = [r for r in markdown(lines).splitlines() if r.startswith("| ")]
    assert len(rows) >= 2 * (12 + 2)  # both tables, every cell
    missing = [r for r in rows if r not in doc]
    assert not missing, missing[:3]


def test_the_calibration_payoff_table_in_the_docs_is_its_file():
    """docs/twin.md's payoff table is what benchmarks/calibration_payoff.py renders from the
    lines it printed (docs/calibration_payoff.jsonl)."""
    sys.path.insert(0, str(BENCH))
    from calibration_payoff import markdown

    root = BENCH.parent
    lines = [json.loads(x) for x in (root / "docs" / "calibration_payoff.jsonl").read_text()
             .splitlines() if x]
    table = markdown(lines[:-1], lines[-1])
    doc = (root / "docs" / "twin.md").read_text()
    rows = [r for r in table.splitlines() if r.startswith("| ")]
    assert len(rows) == 2 + 6 * (len(lines) - 1)
    missing = [r for r in rows if r not in doc]
    assert not missing, missing[:3]


def test_record_from_the_lines_an_earlier_run_kept(tmp_path):
    """An hour-long run is recorded from the lines it kept (its --json-out), with the date it
    ran and no duration or load; a bad lines file or date records nothing."""
    lines = tmp_path / "lines.jsonl"
    lines.write_text('{"x": 1, "target_x": 2, "target_met": false}\n')
    cmd = [sys.executable, str(BENCH / "record.py"), "--from-lines", str(lines), "--date",
           "2026-12-21T10:58:39Z", "--out-dir", str(tmp_path / "out"), "twin_accuracy.py",
           "--sessions", "3"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    rec = json.loads((tmp_path / "out" / "twin_accuracy.json").read_text())
    assert rec["command"] == "python benchmarks/twin_accuracy.py --sessions 3"
    assert rec["date"] == "2026-12-21T10:58:39Z" and rec["from_lines"] == str(lines)
    assert rec["seconds"] is None and rec["load_average"] is None
    assert rec["lines"] == [{"x": 1, "target_x": 2, "target_met": False}]
    for bad in (["--date", "yesterday"], ["--from-lines", str(tmp_path / "none")]):
        args = list(cmd)
        i = args.index(bad[0])
        args[i + 1] = bad[1]
        res = subprocess.run(args + ["--out-dir", str(tmp_path / "bad")], capture_output=True,
                             text=True, timeout=60)
        assert res.returncode != 0 and not (tmp_path / "bad").exists(), res.stderr
