"""``etroll reproduce --out DIR``: the paper end to end on the embedded default, as one report.

Parts, each run by the project's own commands or library functions, in this order:

    palm      the palm study (Fig. 2): twin.studies.palm_study and its two rolls drawn
    snapshot  a snapshot strip of a cylinder roll (Fig. 5): ``etroll snapshot``'s frames, three
              a row (twin.snapshots, twin.strip, twin.plots.frames_figure)
    rolls     a Table I roll of the cylinder, hexagon and square with its Fig. 10: ``etroll roll``
    dataset   the paper's 90 rolls, 30 per class (``--quick``: 3 per class): ``etroll augment``
    table3    Table III beside the paper's, PCA, the confusion matrix (Fig. 13) and the peaks
              (Fig. 12): learn.models.evaluate and learn.plots, as ``etroll classify --out``
    overlay   a palm study recorded on the in-process emulated E-TRoll through the hardware path
              (real.record), mirrored by the twin (twinmode.mirror.replay) and compared
              (``etroll compare --plot``)

DIR receives ``report.html`` (self-contained: inline CSS, no script, images as files beside it,
referenced relatively), ``report.md`` (the same content), every figure and data file, and
``manifest.json``: each part's settings, their digest, its outputs and results. A rerun reuses a
part whose digest is unchanged and whose outputs are all there; ``--force`` redoes every part.
Numbers in the report are computed from the run, every one beside the paper's with its
difference said in a sentence. Ctrl-C keeps every finished part and says the command that
resumes.

The package, one module a job: :mod:`~etroll.reproduce.parts` (the parts and what each runs),
:mod:`~etroll.reproduce.command` (the command: the parts in order, the manifest, resuming),
:mod:`~etroll.reproduce.sentences` (the numbers beside the paper's, in words) and
:mod:`~etroll.reproduce.document` (the HTML and Markdown report).
"""

from __future__ import annotations

from etroll.reproduce.command import (
    MANIFEST_FORMAT,
    MANIFEST_VERSION,
    REPORT_FILES,
    Stopped,
    cmd_reproduce,
    register,
    resume_command,
)
from etroll.reproduce.document import CSS, NUMBERS_HEADER, SECTIONS, build_report
from etroll.reproduce.parts import (
    EMULATOR_SEED,
    OBJECTS,
    PAPER_MODEL,
    PLANT_SEED,
    Context,
    Part,
    PartError,
    parts_of,
    run_cli,
)
from etroll.reproduce.sentences import PAPER_DURATION_S, PAPER_FIG13, PAPER_SAMPLES

__all__ = [
    "CSS", "EMULATOR_SEED", "MANIFEST_FORMAT", "MANIFEST_VERSION", "NUMBERS_HEADER", "OBJECTS",
    "PAPER_DURATION_S", "PAPER_FIG13", "PAPER_MODEL", "PAPER_SAMPLES", "PLANT_SEED",
    "REPORT_FILES", "SECTIONS", "Context", "Part", "PartError", "Stopped", "build_report",
    "cmd_reproduce", "parts_of", "register", "resume_command", "run_cli",
]
