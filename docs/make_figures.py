"""Regenerate every image in docs/ with the commands the docs name for it, so none of them is
older than the code that draws it:

    python docs/make_figures.py [--out-dir docs] [--quick] [--only NAME ...]

- fig10_hexagon.png, fig10_cylinder.png: ``etroll roll --object O --seed 0 --plot`` (the paper's
  Fig. 10 for one Table I roll; docs/sensor.md);
- snapshot_strip.png: ``etroll snapshot --object hexagon --out`` (Fig. 5's layout);
- roll.gif and animation_frame.png: ``etroll snapshot --object hexagon --gif`` and its middle
  frame (Pillow);
- compare_example.png: ``etroll compare --plot`` of a twin session of the emulated E-TRoll (a
  default-plant Table I run stepped in lockstep, mirrored with the observer; docs/twin_mode.md);
- confusion_90.png, peaks_90.png: ``etroll augment --out paper90.h5 && etroll classify paper90.h5
  --out DIR`` (the paper's 90 rolls; docs/learning.md);
- confusion_150_five_classes.png: the same with five classes (docs/learning.md);
- performance (performance.md): the table between its markers, rendered from the benchmarks'
  records (docs/benchmarks/NAME.json, written by ``python benchmarks/record.py NAME.py ARGS``)
  by docs/performance_table.py; it runs nothing (``--only performance``: a second). With
  another ``--out-dir``, docs/performance.md is copied there with the table rewritten.

``--quick`` makes the datasets 3 rolls a class (a smoke run; the figures are then not the
docs'). About 4 minutes on 2 cores without it.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FIGURES = ("fig10_hexagon.png", "fig10_cylinder.png", "snapshot_strip.png", "roll.gif",
           "animation_frame.png", "compare_example.png", "confusion_90.png", "peaks_90.png",
           "confusion_150_five_classes.png")
#: what --only chooses from: the images, and docs/performance.md's table
TARGETS = (*FIGURES, "performance")
#: the file each target writes in --out-dir
OUTPUTS = {**{name: name for name in FIGURES}, "performance": "performance.md"}


def etroll(*argv: str) -> None:
    """An etroll command in-process, its standard output kept quiet; exit on failure."""
    from etroll.cli import main

    with contextlib.redirect_stdout(io.StringIO()):
        code = main(list(argv))
    if code != 0:
        raise SystemExit(f"etroll {' '.join(argv)}: exit {code}")


def middle_frame(gif: Path, out: Path) -> None:
    from PIL import Image

    with Image.open(gif) as im:
        im.seek(im.n_frames // 2)
        im.convert("RGB").save(out)


def compare_example(out: Path, work: Path) -> None:
    import dataclasses

    from real.plant import lockstep_run
    from real.plant_params import PlantParams
    from twinmode.mirror import replay
    from twinmode.session import save_session

    rec = lockstep_run(dataclasses.replace(PlantParams(), object="cylinder"), seed=301)
    session = save_session(work / "session.h5", replay(rec), {"figure": "compare_example"})
    etroll("compare", str(session), "--plot", str(out), "--force", "--no-object-check")


def classified(objects: list[str], per_class: int, work: Path, name: str) -> Path:
    data = work / f"{name}.h5"
    etroll("augment", "--per-class", str(per_class), "--seed", "0", "--objects", *objects,
           "--out", str(data), "--no-progress")
    results = work / f"{name}_results"
    etroll("classify", str(data), "--out", str(results), "--force")
    return results


def performance_table(out: Path) -> None:
    """docs/performance.md with its table rendered from docs/benchmarks/*.json, written to
    ``out`` (atomically)."""
    sys.path.insert(0, str(ROOT / "docs"))
    import performance_table as pt

    from common.files import write_text_atomically

    page = pt.splice(pt.PAGE.read_text(), pt.render(pt.load_records()))
    write_text_atomically(out, page)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", default=str(ROOT / "docs"))
    ap.add_argument("--quick", action="store_true", help="3 rolls a class (smoke run)")
    ap.add_argument("--only", nargs="+", choices=TARGETS, default=None)
    args = ap.parse_args(argv)
    out = Path(args.out_dir)
    if not out.is_dir():
        ap.error(f"--out-dir {out}: not a directory")
    want = set(args.only or TARGETS)
    from common.files import OutputError, check_output

    for name in want:  # every destination checked before the work: regular files only
        try:
            check_output(out / OUTPUTS[name])
        except OutputError as e:
            ap.error(str(e))
    if "performance" in want:  # first: it takes no time, and a bad record stops the rest
        try:
            performance_table(out / "performance.md")
        except ValueError as e:
            raise SystemExit(f"make_figures.py: performance: {e}") from None
    per_class = 3 if args.quick else 30
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for obj in ("hexagon", "cylinder"):
            if f"fig10_{obj}.png" in want:
                etroll("roll", "--object", obj, "--seed", "0", "--plot",
                       str(out / f"fig10_{obj}.png"), "--force")
        if "snapshot_strip.png" in want:
            etroll("snapshot", "--object", "hexagon", "--out", str(out / "snapshot_strip.png"),
                   "--force")
        if want & {"roll.gif", "animation_frame.png"}:
            gif = out / "roll.gif" if "roll.gif" in want else work / "roll.gif"
            etroll("snapshot", "--object", "hexagon", "--gif", str(gif), "--force")
            if "animation_frame.png" in want:
                middle_frame(gif, out / "animation_frame.png")
        if "compare_example.png" in want:
            compare_example(out / "compare_example.png", work)
        if want & {"confusion_90.png", "peaks_90.png"}:
            res = classified(["cylinder", "hexagon", "square"], per_class, work, "paper90")
            for src, dst in (("confusion.png", "confusion_90.png"), ("peaks.png", "peaks_90.png")):
                if dst in want:
                    shutil.copyfile(res / src, out / dst)
        if "confusion_150_five_classes.png" in want:
            res = classified(["cylinder", "hexagon", "square", "triangle", "pentagon"],
                             per_class, work, "five")
            shutil.copyfile(res / "confusion.png", out / "confusion_150_five_classes.png")
    for name in sorted(want):
        print(f"written to {out / OUTPUTS[name]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
