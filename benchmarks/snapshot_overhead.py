"""What four frames add to a roll: the same Table I roll (same seed) run and sensed without frames
and with a four-frame :class:`twin.snapshots.FrameRecorder` on its frame hook (rendered, then
annotated with the taxel bar, contacts and text), alternately, repeated. Also checks that the two
rolls are the same, array for array, and times the Fig. 5 strip's PNG apart (matplotlib; not
part of the roll). The ratio is best-of-repeats with frames over best-of-repeats without (on a
shared machine other work only ever adds time); beside it the median of the pairwise ratios, and
the time spent in the pictures themselves (the recorder's renders and the annotation, timed
inside the roll) over the roll without frames, which load on the machine disturbs least.
Target (issue 11): with / without < 1.10.

    python benchmarks/snapshot_overhead.py [--object hexagon] [--repeat 5] [--renderer auto]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import tempfile
import time

import numpy as np

#: Target: a roll with four frames / the same roll without, dimensionless (issue 11).
TARGET_RATIO = 1.10
#: The four frame times, s: the start and inside steps 2, 3 and 4 of Table I.
TIMES_S = (0.0, 9.0, 17.0, 25.0)


def main() -> None:
    from twin.render import RENDERER_CHOICES
    from twin.roll import RollConfig, initial_pose, run_roll
    from twin.snapshots import FrameRecorder, annotate, colour_lut, colour_scale_n
    from twin.strip import write_strip
    from twin.taxels import sense_roll

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--object", default="hexagon")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--renderer", choices=RENDERER_CHOICES, default="auto")
    args = ap.parse_args()
    x0, a0 = initial_pose(args.object, args.seed)
    cfg = RollConfig(args.object, x0_m=x0, angle0_rad=a0, seed=args.seed)
    lut = colour_lut()

    def without():
        roll = run_roll(cfg)
        return roll, sense_roll(roll), None

    cost: list[float] = []  # per framed roll: time in the pictures (render + annotation)

    def with_frames():
        rec = FrameRecorder(TIMES_S, width=args.width, height=args.height,
                            renderer=args.renderer)
        spent = [0.0]
        grab = rec._grab

        def timed_grab(*a, **k):
            t0 = time.perf_counter()
            try:
                return grab(*a, **k)
            finally:
                spent[0] += time.perf_counter() - t0

        rec._grab = timed_grab
        with rec:
            roll = run_roll(cfg, on_tick=rec.on_tick, on_finish=rec.on_finish)
        traces = sense_roll(roll)
        t0 = time.perf_counter()
        vmax = colour_scale_n(traces.calibrated_n)
        for f in rec.frames:
            annotate(f, traces.calibrated_n[f.k], vmax, lut=lut)
        cost.append(spent[0] + time.perf_counter() - t0)
        return roll, traces, rec

    def same_roll(a, b) -> bool:
        for f in dataclasses.fields(a[0]):
            va, vb = getattr(a[0], f.name), getattr(b[0], f.name)
            if isinstance(va, np.ndarray) and not np.array_equal(
                    va, vb, equal_nan=va.dtype.kind == "f"):  # NaN: no contact that sample
                return False
        return all(np.array_equal(getattr(a[1], n), getattr(b[1], n))
                   for n in ("raw_pa", "calibrated_n", "filtered_n"))

    without()  # warm-up: imports, the sensor unit, the physics client
    with_frames()
    plain_s, framed_s, same = [], [], True
    for _ in range(max(1, args.repeat)):  # alternately, so that load on the machine hits both
        t0 = time.perf_counter()
        a = without()
        t1 = time.perf_counter()
        b = with_frames()
        t2 = time.perf_counter()
        plain_s.append(t1 - t0)
        framed_s.append(t2 - t1)
        same = same and same_roll(a, b)
    rec = b[2]
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        write_strip(rec.frames, b[1].calibrated_n, os.path.join(d, "strip.png"))
        strip_s = time.perf_counter() - t0
    # best of the repeats for each (timeit's advice: other work only ever adds time), and the
    # median of the pairwise ratios beside it
    ratio = min(framed_s) / min(plain_s)
    pairwise = [f / p for f, p in zip(framed_s, plain_s, strict=True)]
    print(json.dumps({
        "object": args.object, "seed": args.seed, "frames": len(rec.frames),
        "frame_size": f"{args.width}x{args.height}", "renderer": rec.renderer,
        "repeat": len(plain_s), "roll_s": round(min(plain_s), 3),
        "roll_with_frames_s": round(min(framed_s), 3),
        "roll_s_median": round(statistics.median(plain_s), 3),
        "roll_with_frames_s_median": round(statistics.median(framed_s), 3),
        "ratio": round(ratio, 3), "ratio_pairwise_median": round(statistics.median(pairwise), 3),
        "frames_s": round(min(cost), 4), "ms_per_frame": round(min(cost) / len(rec.frames) * 1e3,
                                                               2),
        "ratio_from_frames_s": round(1 + min(cost) / min(plain_s), 3),
        "same_arrays": bool(same), "strip_png_s": round(strip_s, 3),
        "target_ratio": TARGET_RATIO, "target_met": bool(ratio < TARGET_RATIO and same),
    }))


if __name__ == "__main__":
    main()
