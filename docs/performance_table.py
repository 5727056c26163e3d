"""docs/performance.md's table, rendered from the benchmarks' records (docs/benchmarks/NAME.json,
written by ``python benchmarks/record.py NAME.py ARGS``): one row per benchmark, its figures
formatted from the JSON lines it printed, never typed in. ``python docs/make_figures.py --only
performance`` writes it between the markers; tests/test_docs.py checks the page against its
records.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

DOCS = Path(__file__).resolve().parent
RECORDS = DOCS / "benchmarks"
PAGE = DOCS / "performance.md"
BEGIN = ("<!-- benchmarks: begin (docs/make_figures.py --only performance writes this table "
         "from docs/benchmarks/*.json) -->")
END = "<!-- benchmarks: end -->"
NONE = "—"

Lines = list[dict]


@dataclass(frozen=True)
class Row:
    """One benchmark's row: what it measures, its figure and target texts from its lines, the
    command to run when there is no record yet, and which of its lines carry a target of their
    own (a summary restating its cells' is left out of the count)."""

    what: str
    figures: Callable[[Lines], tuple[str, str]]
    command: str
    counts: Callable[[dict], bool] = lambda line: True


# -- formatting helpers -------------------------------------------------------------------------

def met_word(ok: bool) -> str:
    return "met" if ok else "**not met**"


def span(values: list[float], fmt: str = ".2f") -> str:
    """``a-b`` for a range of values, one value when they agree."""
    lo, hi = min(values), max(values)
    return format(lo, fmt) if format(lo, fmt) == format(hi, fmt) else \
        f"{lo:{fmt}}-{hi:{fmt}}"


def rate(x: float) -> str:
    """A rate with three significant figures or more: 10,035 / 950 / 31.4 / 5.32."""
    return f"{x:,.0f}" if abs(x) >= 100 else f"{x:.1f}" if abs(x) >= 10 else f"{x:.2f}"


def plural(n: int, word: str) -> str:
    return f"{n:,} {word}{'' if n == 1 else 's'}"


def by_key(lines: Lines, key: str) -> dict:
    return {line[key]: line for line in lines if key in line}


# -- one formatter a benchmark: (figure, target) from its lines -----------------------------------

def twin_accuracy(lines: Lines) -> tuple[str, str]:
    cells = [x for x in lines if x.get("figure") == "twin object error"]
    objects = list(dict.fromkeys(c["object"] for c in cells))

    def per_object(value: Callable[[dict], float | None]) -> str:
        parts = []
        for o in objects:
            vals = [v for c in cells if c["object"] == o and (v := value(c)) is not None]
            if vals:
                parts.append(f"{o} {span(vals)} mm")
        return ", ".join(parts)

    default = per_object(lambda c: max(c["observer_pos_p95_mm"]))
    calibrated = per_object(lambda c: max(c["calibration"]["calibrated_observer_pos_p95_mm"])
                            if "calibration" in c else None)
    met = sum(c["target_met"] for c in cells)
    c = cells[0]

    def calibrated_met(x: dict) -> bool:
        cal = x.get("calibration") or {}
        pos, ang = (cal.get("calibrated_observer_pos_p95_mm"),
                    cal.get("calibrated_observer_angle_p95_deg"))
        return bool(pos and ang) and (max(pos) <= x["target_pos_p95_mm"]
                                      and max(ang) <= x["target_angle_p95_deg"])

    fig = (f"position p95, worst session over {plural(len({c['plant'] for c in cells}), 'plant')}"
           f": default twin {default} ({met} of {len(cells)} cells met)")
    if calibrated:
        cal_met = [x for x in cells if calibrated_met(x)]
        fig += (f"; calibrated {calibrated} ({len(cal_met)} of {len(cells)} cells met: "
                + (", ".join(f"{x['object']} {x['plant']}" for x in cal_met) or "none") + ")")
    return fig, (f"p95 <= {c['target_pos_p95_mm']:g} mm and {c['target_angle_p95_deg']:g} deg, "
                 "every cell")


def twin_loop(lines: Lines) -> tuple[str, str]:
    f = by_key(lines, "figure")
    tw, wh = f["tick_twin_ms"], f["tick_whole_ms"]
    md, tx, rp = f["missed_deadlines_100hz"], f["taxel_samples_45hz"], f["replay"]
    fig = (f"twin compute p99 {tw['p99']:.2f} ms (p50 {tw['p50']:.2f}), whole tick p99 "
           f"{wh['p99']:.2f} ms; {md['missed']:,} missed 100 Hz deadlines; taxels "
           f"{tx['received']:,} of {tx['sent_while_listening']:,} ({tx['missed']:,} missed)")
    if rp.get("times_real_time") is not None:
        fig += f"; replay {rp['times_real_time']:.1f}x real time"
    return fig, (f"p99 < {tw['target_p99_ms']:g} ms, {md['target_missed_deadlines']} missed "
                 f"deadlines, {tx['target_missed']} missed taxels, replay > "
                 f"{rp['target_times_real_time']:g}x")


def calibration_payoff(lines: Lines) -> tuple[str, str]:
    plants = [x for x in lines if "plant" in x]
    best = plants[0]["target_calibrated_at_least_default"]
    parts = [f"{p['plant']} " + " / ".join(f"{p['accuracy'][s][best]:.3f}"
                                            for s in ("default", "calibrated", "randomised")
                                            if s in p["accuracy"]) for p in plants]
    return (f"{best}, trained default / calibrated / randomised: " + "; ".join(parts),
            "calibrated >= default, every plant")


def roll_overhead(lines: Lines) -> tuple[str, str]:
    x = lines[0]
    return (f"{x['object']}: {x['ratio']:.2f}x ({x['roll_s']:.2f} s vs "
            f"{x['bare_stepping_s']:.2f} s of stepping, {x['us_per_step']:.0f} us a step)",
            f"<= {x['target_ratio']:g}x")


def world_choices(lines: Lines) -> tuple[str, str]:
    x = lines[0]
    return (f"contact travel vs touched arc: implicit cylinder "
            f"{x['implicit_cylinder']['arc_vs_travel_mm']:.2f} mm, URDF hull "
            f"{x['hull_cylinder']['arc_vs_travel_mm']:.2f} mm; a DIRECT connection "
            f"{x['connect_ms']:.1f} ms, loading both URDFs {x['load_both_urdfs_ms']:.1f} ms",
            f"implicit cylinder within {x['target_arc_vs_travel_mm']:g} mm")


def is_setting(line: dict) -> bool:
    return "rolls" in line and "cpu_s" in line


def solver_iterations(lines: Lines) -> tuple[str, str]:
    settings = [x for x in lines if is_setting(x)]
    breaking = min(x["contact_breaking_m"] for x in settings)
    mine = [x for x in settings if x["contact_breaking_m"] == breaking]
    fig = (f"max slip at {breaking * 1e3:g} mm contact breaking, by solver iterations: "
           + ", ".join(f"{x['iterations']}: {x['max_slip_mm']:.2f} mm" for x in mine))
    cpu = [x["cpu_vs_pybullet_default"] for x in mine if "cpu_vs_pybullet_default" in x]
    if cpu:
        fig += f"; CPU {span(cpu)}x PyBullet's 20 mm"
    return fig, f"slip <= {settings[0]['target_max_slip_mm']:g} mm, every object"


def augment_throughput(lines: Lines) -> tuple[str, str]:
    x = lines[0]
    w = x["target_measured_with_workers"]
    fig = f"{x[f'rolls_per_hour_{w}_workers']:,.0f} rolls/hour with {plural(w, 'worker')}"
    if "scaling_efficiency_1_to_2" in x:
        fig += (f"; scaling 1 -> 2 workers {x['scaling_efficiency_1_to_2']:.3f} (machine "
                f"ceiling {x['machine_ceiling_1_to_2']:.3f}; "
                f"{met_word(x['scaling_target_met'])})")
    fig += f"; one roll {x['one_roll_s']:.2f} s in-process"
    target = f">= {x['target_rolls_per_hour']:,} rolls/hour"
    if "target_scaling_1_to_2" in x:
        target += f"; scaling >= {x['target_scaling_1_to_2']:g}"
    return fig, target


def augment_memory(lines: Lines) -> tuple[str, str]:
    x = lines[0]
    sizes = sorted(int(k.rsplit("_", 1)[1]) for k in x if k.startswith("peak_rss_mb_"))
    return (" against ".join(f"{x[f'peak_rss_mb_{n}']:.1f} MB for {n:,} rolls" for n in sizes)
            + f": {x['ratio_large_to_small']:.3f}x", f"<= {x['target_ratio']:g}x")


def augment_startup(lines: Lines) -> tuple[str, str]:
    runs = [x for x in lines if isinstance(x["rolls_requested"], int)]
    total = next(x for x in lines if isinstance(x["rolls_requested"], list))

    def first(x: dict) -> str:
        return "none" if x["first_roll_s"] is None else f"{x['first_roll_s']:.2f} s"

    asked = " / ".join(f"{x['rolls_requested']:,}" for x in runs)
    return (f"first roll after {' / '.join(first(x) for x in runs)} for {asked} rolls "
            f"requested; peak RSS in the first {total['window_s']:g} s "
            f"{' / '.join(f'{m:.1f}' for m in total['peak_rss_mb_in_window'])} MB: "
            f"{total['memory_ratio_largest_to_smallest_in_window']:.3f}x",
            f"first roll <= {runs[0]['target_first_roll_s']:g} s; memory in the window <= "
            f"{total['target_memory_ratio_in_window']:g}x")


def sensor_read(lines: Lines) -> tuple[str, str]:
    x = lines[0]
    r = x["read"]
    return (f"{x['sense_roll_s'] * 1e3:.0f} ms a roll, {x['sense_us_per_sample']:.0f} us a "
            f"sample: {x['sense_per_physics']:.3f} of its physics ({x['run_roll_s']:.2f} s); "
            f"one read of {r['points']} point loads {r['read_us']:.1f} us "
            f"({met_word(r['target_met'])})",
            f"< {x['target_sense_per_physics']:g} of the physics; a read < {r['target_us']:g} us")


def startup(lines: Lines) -> tuple[str, str]:
    x = lines[0]
    return (f"{x['roll_process_s']:.2f} s vs {x['minimal_process_s']:.2f} s: {x['ratio']:.2f}x "
            f"(median of {x['repeat']}); imports: the project {x['import_project_s']:.2f} s, "
            f"scipy at run time {x['import_scipy_at_run_time_s']:.2f} s",
            f"<= {x['target_ratio']:g}x")


def mirror_drive(lines: Lines) -> tuple[str, str]:
    x = lines[0]

    def drive(name: str) -> str:
        d = x[name]
        return (f"{name}: median grip {d['median_grip_n']:.2f} N, jitter {d['jitter_n']:.3f} N, "
                f"no contact on {d['ticks_without_contact'] * 100:.0f} % of grasped ticks")

    others = [k for k in x if isinstance(x[k], dict) and k != x["chosen"]]
    return ("; ".join(drive(k) for k in [x["chosen"], *others]),
            f"{x['chosen']}: contact always, jitter < {x['target_jitter_n']:g} N")


def snapshot_overhead(lines: Lines) -> tuple[str, str]:
    x = lines[0]
    return (f"{x['frames']} frames at {x['frame_size']}: {x['ratio']:.2f}x (best of "
            f"{x['repeat']}), {x['ms_per_frame']:.0f} ms a frame; "
            f"{'identical' if x['same_arrays'] else '**different**'} arrays",
            f"< {x['target_ratio']:g}x, identical arrays")


def dataset_bytes(lines: Lines) -> tuple[str, str]:
    x = lines[0]
    parts = list(x["kb_per_roll_by_dataset"].items())[:2]
    return (f"{x['rolls']:,} rolls in {x['total_mb']:.1f} MB: {x['kb_per_roll']:.1f} KB a roll ("
            + ", ".join(f"{k} {v:.1f} KB" for k, v in parts) + ")",
            f"<= {x['target_kb_per_roll']:g} KB a roll")


def compression_filters(lines: Lines) -> tuple[str, str]:
    own = "gzip4+shuffle (generator)"
    parts = [f"{x['array']} {x['kb_per_roll'][own]:.1f} KB ({x['generator_vs_smallest']:.2f}x)"
             for x in lines]
    return (f"{own} a roll, against the smallest filter: " + ", ".join(parts),
            f"<= {lines[0]['target_ratio']:g}x the smallest, every array")


def physics_bands(lines: Lines) -> tuple[str, str]:
    settings = by_key(lines, "contact_breaking_m")
    cmp = next(x for x in lines if "compare" in x)
    fast, base = min(settings), max(settings)
    held = [k for k, ok in cmp["checks"].items() if ok]
    failed = [k.replace("_", " ") for k, ok in cmp["checks"].items() if not ok]
    fig = (f"CPU a dataset roll {settings[fast]['cpu_s_per_roll']:.3f} s at {fast * 1e3:g} mm "
           f"against {settings[base]['cpu_s_per_roll']:.3f} s at {base * 1e3:g} mm "
           f"({cmp['cpu_ratio']:.2f}x); {len(held)} of {len(cmp['checks'])} bands hold")
    if failed:
        fig += " (not: " + ", ".join(failed) + ")"
    return fig, f"every band; CPU <= {cmp['target_cpu_ratio']:g}x; no failed roll"


def reader_throughput(lines: Lines) -> tuple[str, str]:
    x = lines[0]
    big = str(max(x["batch_sizes"]))
    cal = "calibrated"
    peak = x["peak_rss_mb_calibrated"]
    return (f"{x['rolls']:,} rolls, {cal}: {rate(x['reader_rolls_per_s'][cal][big])} rolls/s in "
            f"batches of {big} ({x['ratio_to_load'][cal][big]:.2f}x load's "
            f"{rate(x['load_rolls_per_s'][cal])}) at a {peak['reader'][big]:.1f} MB peak RSS "
            f"against load's {peak['load']:.1f} MB; worst field set "
            f"{min(r[big] for r in x['ratio_to_load'].values()):.2f}x",
            f">= {x['target_ratio_to_load']:g}x load at batch {big}, every field set")


def features_throughput(lines: Lines) -> tuple[str, str]:
    x = lines[0]
    return (f"{x['rolls']:,} rolls: features {rate(x['features_rolls_per_s_all'])} rolls/s "
            f"({x['workers_all']} workers); classify from the stored features "
            f"{x['classify_stored_s']:.1f} s at {x['classify_stored_peak_rss_mb']:.0f} MB against "
            f"{x['classify_traces_s']:.1f} s at {x['classify_traces_peak_rss_mb']:.0f} MB from "
            f"the traces; {'the same' if x['same_results'] else '**different**'} results",
            x["target_classify_stored"])


def scale_projection(lines: Lines) -> tuple[str, str]:
    x = lines[0]
    parts = [f"{p['nodes']} node{'s' if p['nodes'] != 1 else ''} {p['wall_h']:.1f} h "
             f"({p['binding']})" for p in x["projection"]]
    return ("a projection, not a measurement: " f"{x['rolls']:,} rolls: " + ", ".join(parts)
            + "; the driver binds from "
            f"{x['driver_binds_from_nodes']:.0f} nodes (rate {x['rate_rolls_per_s_per_core']:.3f}"
            f" rolls/s a core, scaling {x['scaling_2_cores']:.3f})",
            f"<= {x['target_hours_64_nodes']:g} h on {x['target_projected_with_nodes']} nodes")


def collect_emulated_rolls(lines: Lines) -> tuple[str, str]:
    x = lines[0]
    return (f"{plural(x['recorded'], 'roll')} recorded, {x['failed']} failed, in "
            f"{x['seconds']:.0f} s",
            f"{x['target_failed']} failed")


def control_tick(lines: Lines) -> tuple[str, str]:
    x = lines[0]  # 1 Mbaud, the compact tick: the one the targets are for
    if "baud" not in x:  # a record from before the per-baud lines
        head = ""
        others = ""
    else:
        head = (f"at {x['baud']:,} baud, {x['layout']} tick ({x['bytes_per_tick']['p50']:.0f} "
                f"bytes, wire {x['wire_ms']['p50']:.2f} ms; p99 host {x['host_ms']['p99']:.2f} "
                f"ms, transport {x['transport_ms']['p99']:.2f} ms): ")
        others = "".join(
            f"; {y['baud']:,} {y['layout']}: p99 {y['tick_p99_ms']:.2f} ms, "
            f"{y['missed_deadlines']} missed" for y in lines[1:])
    return (f"{head}{x['ticks']:,} ticks: p50 {x['tick_p50_ms']:.2f} ms, p99 "
            f"{x['tick_p99_ms']:.2f} ms, {x['missed_deadlines']} missed deadlines; taxels "
            f"{x['taxel_received']:,} of {x['taxel_expected']:,}; "
            f"{plural(x['object_lost'], 'object')} lost{others}",
            f"at 1 Mbaud: p99 < {x['target_p99_ms']:g} ms, {x['target_missed_deadlines']} "
            "missed deadlines")


def edge_radius(lines: Lines) -> tuple[str, str]:
    parts = []
    for obj in dict.fromkeys(x["object"] for x in lines):
        mine = [x for x in lines if x["object"] == obj]
        sharp = [x for x in mine if x["observer_edge_mm"] == 0]
        told = [x for x in mine if x["observer_edge_mm"] > 0]

        def span(xs, key):
            v = [x[key] for x in xs]
            if key == "pos_p95_mm" and max(v) > 100.0:  # the twin's object left the hand
                return f"{min(v):.2f} mm-lost ({sum(y > 100.0 for y in v)} of {len(v)})"
            return f"{min(v):.2f}-{max(v):.2f}" + (" mm" if key == "pos_p95_mm" else "")

        parts.append(f"{obj} (edges {mine[0]['plant_edge_mm']:g} mm, {len(sharp)} sessions): "
                     f"p95 {span(sharp, 'pos_p95_mm')} / {span(sharp, 'angle_p95_deg')} deg "
                     f"taken for sharp, {span(told, 'pos_p95_mm')} / "
                     f"{span(told, 'angle_p95_deg')} deg told the radius")
    x = lines[0]
    return "; ".join(parts), (f"p95 <= {x['target_pos_p95_mm']:g} mm and "
                              f"{x['target_angle_p95_deg']:g} deg")


#: every benchmark's row, in the table's order
ROWS: dict[str, Row] = {
    "twin_accuracy.py": Row(
        "twin mode's observer against the lockstep plant's ground truth (objects x plants, "
        "Table I sessions)", twin_accuracy, "python benchmarks/twin_accuracy.py",
        counts=lambda x: x.get("figure") == "twin object error"),
    "edge_radius.py": Row(
        "twin mode's observer on a prism with rounded edges, taken for the twin's sharp one or "
        "told the radius (`etroll twin --object-edge-mm`)", edge_radius,
        "python benchmarks/edge_radius.py", counts=lambda x: x["observer_edge_mm"] > 0),
    "calibration_payoff.py": Row(
        "the calibration payoff: Table III trained on default, calibrated and randomised data, "
        "tested on lockstep Table I rolls of each emulated plant", calibration_payoff,
        "python benchmarks/calibration_payoff.py", counts=lambda x: "plant" in x),
    "twin_loop.py": Row(
        "the 100 Hz twin loop against `etroll emulate` in its own process, and the replay",
        twin_loop, "python benchmarks/twin_loop.py --minutes 10"),
    "control_tick.py": Row(
        "hardware control tick at 45 Hz on `HardwareGripper` and dynamixel-sdk against "
        "`etroll emulate`", control_tick, "python benchmarks/control_tick.py --minutes 2",
        counts=lambda x: x.get("target_applies", True)),
    "mirror_drive.py": Row(
        "twin mode's drive: the pushing finger torque-driven against both fingers "
        "position-driven with a compliant rubber", mirror_drive,
        "python benchmarks/mirror_drive.py"),
    "collect_emulated_rolls.py": Row(
        "Table I rolls recorded on the emulated E-TRoll through the hardware path",
        collect_emulated_rolls,
        "python benchmarks/collect_emulated_rolls.py --per-class 10 --out-dir emulated_rolls"),
    "roll_overhead.py": Row(
        "whole Table I roll vs its own bare `stepSimulation` calls", roll_overhead,
        "python benchmarks/roll_overhead.py --object cylinder --repeat 5"),
    "world_choices.py": Row(
        "the world's implicit cylinder against PyBullet's URDF hull (palm study), and a "
        "world's set-up costs", world_choices, "python benchmarks/world_choices.py"),
    "solver_iterations.py": Row(
        "solver iterations and contact-breaking threshold vs slip and cost", solver_iterations,
        "python benchmarks/solver_iterations.py", counts=is_setting),
    "physics_bands.py": Row(
        "the 2 mm contact-breaking threshold against PyBullet's 0.02 m: the paper's study "
        "with both in one run", physics_bands, "python benchmarks/physics_bands.py"),
    "sensor_read.py": Row(
        "sensing one whole roll (`sense_roll`) vs that roll's physics (`run_roll`)", sensor_read,
        "python benchmarks/sensor_read.py"),
    "startup.py": Row(
        "start-up: the whole `python -m etroll roll` process vs a minimal pybullet-only script",
        startup, "python benchmarks/startup.py --repeat 7"),
    "snapshot_overhead.py": Row(
        "four snapshot frames in a Table I roll vs the same roll without", snapshot_overhead,
        "python benchmarks/snapshot_overhead.py --repeat 9"),
    "augment_throughput.py": Row(
        "augmentation throughput, local workers", augment_throughput,
        "python benchmarks/augment_throughput.py --per-class 100"),
    "augment_startup.py": Row(
        "generator start-up and memory vs the rolls requested (each run stopped with SIGTERM)",
        augment_startup, "python benchmarks/augment_startup.py"),
    "augment_memory.py": Row(
        "a whole generator run's peak memory, small against large", augment_memory,
        "python benchmarks/augment_memory.py"),
    "dataset_bytes.py": Row(
        "dataset bytes per Table I roll, master and shards", dataset_bytes,
        "python benchmarks/dataset_bytes.py --per-class 334"),
    "compression_filters.py": Row(
        "HDF5 filters for the stored arrays: the generator's against the others",
        compression_filters, "python benchmarks/compression_filters.py"),
    "reader_throughput.py": Row(
        "streaming reader (`augment.open_dataset(...).batches`) against `augment.dataset.load`",
        reader_throughput, "python benchmarks/reader_throughput.py --dataset rolls10k.h5"),
    "features_throughput.py": Row(
        "features once: `etroll features`, and `etroll classify` from the stored features "
        "against from the traces", features_throughput,
        "python benchmarks/features_throughput.py --dataset rolls10k.h5"),
    "scale_projection.py": Row(
        "10^6 rolls on a Ray cluster of nodes like this one, projected", scale_projection,
        "python benchmarks/scale_projection.py --rate 1.606 --scaling 0.868"),
}


# -- the table ----------------------------------------------------------------------------------

def met(lines: Lines, counts: Callable[[dict], bool] = lambda line: True) -> str:
    """"met" when every counted line met its target, "**not met**" when none did, else
    "met k of n"."""
    flags = [bool(x["target_met"]) for x in lines if "target_met" in x and counts(x)]
    if not flags:
        return NONE
    if all(flags):
        return "met"
    if not any(flags):
        return "**not met**"
    return f"met {sum(flags)} of {len(flags)}"


def short_machine(description: str) -> str:
    """"2 cores, 24 GiB" from benchmarks/record.py's description (the whole of it otherwise)."""
    cores = re.search(r"(\d+) logical cores?", description)
    ram = re.search(r"([\d.]+) GiB", description)
    if not (cores and ram):
        return description
    return f"{cores.group(1)} cores, {float(ram.group(1)):.0f} GiB"


def cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def render(records: list[dict]) -> str:
    """The table (one row per benchmark of :data:`ROWS`, those without a record saying so) and
    the machines it was measured on (and the load, 1-minute average, at the run's start and
    end), as markdown; ValueError for a record of no known
    benchmark, two records of one, or a record whose lines lack what its row needs."""
    by_name: dict[str, dict] = {}
    for rec in records:
        name = rec.get("benchmark")
        if name not in ROWS:
            raise ValueError(f"a record of {name!r}, which has no row in docs/performance_table.py")
        if name in by_name:
            raise ValueError(f"two records of {name}")
        missing = {"command", "date", "machine", "lines"} - set(rec)
        if missing:
            raise ValueError(f"the record of {name} lacks {', '.join(sorted(missing))}")
        by_name[name] = rec
    machines: list[str] = []
    out = ["| what | figure | target | met | date | machine | command |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, row in ROWS.items():
        rec = by_name.get(name)
        if rec is None:
            out.append(f"| {cell(row.what)} | not recorded yet | {NONE} | {NONE} | {NONE} | "
                       f"{NONE} | `{row.command}` |")
            continue
        try:
            figure, target = row.figures(rec["lines"])
            verdict = met(rec["lines"], row.counts)
        except (KeyError, IndexError, TypeError, ValueError, StopIteration) as e:
            raise ValueError(f"docs/benchmarks/{Path(name).stem}.json: its lines lack what "
                             f"its row needs ({type(e).__name__}: {e})") from None
        if rec["machine"] not in machines:
            machines.append(rec["machine"])
        m = machines.index(rec["machine"]) + 1
        date = f"[{rec['date'][:10]}](benchmarks/{Path(name).stem}.json)"
        load = rec.get("load_average")  # the 1-minute load at the start and at the end
        busy = (f", load {load[0][0]:.1f}-{load[1][0]:.1f}" if load else
                ", from its kept lines" if rec.get("from_lines") else "")
        out.append(f"| {cell(row.what)} | {cell(figure)} | {cell(target)} | {verdict} | {date} "
                   f"| {cell(short_machine(rec['machine']))} (m{m}{busy}) | "
                   f"`{cell(rec['command'])}` |")
    if machines:
        out += ["", "Machines:", ""]
        out += [f"- m{i}: {cell(d)}" for i, d in enumerate(machines, 1)]
    return "\n".join(out)


def load_records(directory: Path = RECORDS) -> list[dict]:
    """Every record in ``directory`` (NAME.json), in name order; none when it does not exist."""
    if not directory.is_dir():
        return []
    return [json.loads(p.read_text()) for p in sorted(directory.glob("*.json"))]


def block(page: str) -> str:
    """The text between the markers (without the newlines next to them); ValueError when the
    markers are missing or out of order."""
    start, end = page.find(BEGIN), page.find(END)
    if start < 0 or end < start or page.count(BEGIN) != 1 or page.count(END) != 1:
        raise ValueError("docs/performance.md: the table's markers are missing or repeated")
    return page[start + len(BEGIN):end].removeprefix("\n").removesuffix("\n")


def splice(page: str, table: str) -> str:
    """``page`` with ``table`` between its markers."""
    block(page)  # the markers are there, once each
    start, end = page.find(BEGIN) + len(BEGIN), page.find(END)
    return page[:start] + "\n" + table + "\n" + page[end:]
