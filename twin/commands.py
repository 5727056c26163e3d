"""The simulation's commands: ``etroll roll``, ``etroll palm-study``, ``etroll snapshot``.

Registered by the application layer (:mod:`etroll.cli`); they parse, check outputs before the
work, and wire twin's own functions.
"""

from __future__ import annotations

import argparse
import json
import math

from common.cli import (
    CliError,
    finite_float,
    nonneg_int,
    output_path,
    print_summary,
    whole_number,
    wrote,
)

#: The largest frame side, pixels, of a strip or an animation: TinyRenderer allocates its
#: buffers per frame, and 100000 x 100000 aborted with std::bad_alloc after 53 s.
MAX_FRAME_PX = 4096

def register(sub: argparse._SubParsersAction) -> None:
    _add_roll(sub)
    _add_palm_study(sub)
    _add_snapshot(sub)
    from twin.sensorfit import register as register_sensor

    register_sensor(sub)


def _add_pose_args(p: argparse.ArgumentParser) -> None:
    from twin.controllers import PALM_CONTROLLERS
    from urdf.spec import ALL_OBJECTS

    p.add_argument("--object", default="cylinder", choices=list(ALL_OBJECTS))
    p.add_argument("--seed", type=nonneg_int, default=0,
                   help="random seed (>= 0): initial pose and sensor noise")
    p.add_argument("--index", type=nonneg_int, default=0,
                   help="roll index within the seed: `etroll roll --seed S --index I` is roll I "
                   "of `etroll augment --seed S` (same settings, same traces)")
    p.add_argument("--x-mm", type=finite_float, default=None,
                   help="initial object centre along the strip from the array midpoint, mm "
                   "(default: drawn from the seed, within +-10 mm)")
    p.add_argument("--angle-deg", type=finite_float, default=None,
                   help="initial rotation about the prism axis, deg (default: drawn from the "
                   "seed)")
    p.add_argument("--palm", default="dynamic", choices=list(PALM_CONTROLLERS))
    p.add_argument("--force", action="store_true", help="replace existing output files")


def _config(args: argparse.Namespace):
    from twin.roll import RollConfig, initial_pose

    x0, a0 = initial_pose(args.object, args.seed, args.index)
    config = RollConfig(object_name=args.object, seed=args.seed, index=args.index, palm=args.palm,
                        x0_m=x0 if args.x_mm is None else args.x_mm * 1e-3,
                        angle0_rad=a0 if args.angle_deg is None else math.radians(args.angle_deg))
    try:
        config.validate()
    except ValueError as e:
        raise CliError(str(e)) from None
    return config


# ---------------------------------------------------------------------------- roll
def _add_roll(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("roll", help="simulate one Table I roll",
                       description="Simulate one roll of the paper's Table I procedure and sense "
                       "it with the taxel model.")
    _add_pose_args(p)
    p.add_argument("--out", default=None, help="write the roll to this HDF5 file")
    p.add_argument("--plot", default=None, help="draw the paper's Fig. 10 for this roll (PNG)")
    p.add_argument("--params", default=None,
                   help="parameters fitted by etroll calibrate (TOML): the fitted strip instead "
                   "of the default unit, and the [contact] frictions when the file has them")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_roll)


def cmd_roll(args: argparse.Namespace) -> int:
    config = _config(args)
    output_path(args.out, force=args.force, suffixes=(".h5", ".hdf5"))
    output_path(args.plot, force=args.force, suffixes=(".png",))
    from twin.roll import run_roll
    from twin.taxels import sense_roll

    array = calibration = None
    if args.params:
        from dataclasses import replace

        from twin.params import apply_params_to_unit, load_contact

        try:
            array, calibration = apply_params_to_unit(args.params)
            contact = load_contact(args.params)  # {strip_friction, rubber_friction: (v, sd)}
        except (ValueError, OSError) as e:
            raise CliError(str(e)) from None
        if contact:
            physics = replace(config.physics, **{k: v for k, (v, _sd) in contact.items()})
            config = replace(config, physics=physics)
    roll = run_roll(config)
    traces = sense_roll(roll, array, calibration)
    summary = {**roll.summary(), **traces.summary()}
    written = []
    if args.out:
        from twin.io import save_roll

        written.append(save_roll(roll, args.out, taxels=traces, force=args.force))
    if args.plot:
        from twin.plots import fig10

        summary["plot_channels"] = [c + 1 for c in fig10(roll, traces, args.plot,
                                                          force=args.force)]
        written.append(args.plot)
    print_summary(summary, args.json)
    if not args.json:
        for path in written:
            wrote(path)
    return 0


# ---------------------------------------------------------------------------- palm study
def _add_palm_study(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("palm-study", help="reproduce the fixed vs dynamic palm study (Fig. 2)",
                       description="Roll the 30 mm cylinder with the right finger from "
                       "perpendicular to 44 deg, with a fixed 68.5 mm palm and with the eq. (5) "
                       "palm controller, and compare object rotation and contact arc with the "
                       "paper's.")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_palm_study)


def cmd_palm_study(args: argparse.Namespace) -> int:
    from common.cli import clean
    from twin.studies import palm_study

    result = clean(palm_study())
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    paper = result["paper"]
    print(f"{'':10} {'rotation (deg)':>22} {'contact arc (mm)':>22}")
    print(f"{'':10} {'ours':>10} {'paper':>11} {'ours':>10} {'paper':>11}")
    for mode in ("fixed", "dynamic"):
        r, q = result[mode], paper[mode]
        print(f"{mode:10} {r['rotation_deg']:>10.1f} {q['rotation_deg']:>11.1f} "
              f"{r['contact_arc_mm']:>10.1f} {q['contact_arc_mm']:>11.1f}")
    print(f"arc increase: {result['arc_increase_pct']:+.1f} % (paper "
          f"{paper['arc_increase_pct']:+.1f} %)")
    print(result["explanation"])
    return 0


# ---------------------------------------------------------------------------- snapshot
def _size(text: str) -> tuple[int, int]:
    """An argparse type: WxH in pixels."""
    import re

    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"expected WxH in pixels, e.g. 720x300, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _add_snapshot(sub: argparse._SubParsersAction) -> None:
    from twin.render import RENDERER_CHOICES

    p = sub.add_parser("snapshot", help="render frames or an animation of a roll (headless)",
                       description="Run a Table I roll in DIRECT mode (the same roll as etroll "
                       "roll: frames never change it) and render the hand: a strip of frames "
                       "(--out), by default at the start and at the end of each Table I step "
                       "as in the paper's Fig. 5, and/or the whole roll as an animation with "
                       "the taxel heatmap growing beside it (--gif). Each frame shows every "
                       "taxel's calibrated reading as a colour bar along the sensing finger, "
                       "the contact points, the time, phase, palm width and finger angles.")
    _add_pose_args(p)
    p.set_defaults(object="hexagon")
    p.add_argument("--times", type=finite_float, nargs="+", default=None,
                   help="frame times, seconds from the start of the procedure (default: the "
                   "start and the end of each Table I step)")
    p.add_argument("--width", type=whole_number(16), default=None,
                   help="strip frame width, pixels (default 480)")
    p.add_argument("--height", type=whole_number(16), default=None,
                   help="strip frame height, pixels (default 360)")
    p.add_argument("--out", default=None, help="PNG to write: the strip of frames")
    p.add_argument("--gif", default=None, metavar="ANIMATION",
                   help="write the whole roll as an animation: .gif, or .mp4 with "
                   "imageio-ffmpeg installed (pip install 'etroll-twin[anim]')")
    p.add_argument("--fps", type=finite_float, default=None,
                   help="animation frames per second (default 10; at most 45, the roll's "
                   "sample rate); a frame every SPEED/FPS s of roll time")
    p.add_argument("--speed", type=finite_float, default=None,
                   help="roll seconds per second of animation (default 1: the roll in real "
                   "time; a GIF rounds each frame's delay to 0.01 s, the printed speed-up says "
                   "by how much)")
    p.add_argument("--size", type=_size, default=None, metavar="WxH",
                   help="animation size in pixels, hand and heatmap side by side "
                   "(default 720x300)")
    p.add_argument("--renderer", choices=list(RENDERER_CHOICES), default="auto",
                   help="auto: EGL where hardware rendering is on offer, else TinyRenderer; "
                   "tiny: TinyRenderer; egl: EGL whenever its plugin loads (a software "
                   "rasteriser too), else TinyRenderer")
    p.set_defaults(func=cmd_snapshot)


def cmd_snapshot(args: argparse.Namespace) -> int:
    import os
    from pathlib import Path

    if args.times is not None and any(t < 0 for t in args.times):
        raise CliError("--times must be >= 0")
    from twin.procedure import TABLE_I

    if args.times is not None and max(args.times) > TABLE_I.nominal_duration_s():
        raise CliError(f"--times {max(args.times):g}: past the end of the roll (Table I "
                       f"lasts about {TABLE_I.nominal_duration_s():.1f} s)")
    if not args.out and not args.gif:
        raise CliError("nothing to write: give --out FRAMES.png, --gif ANIMATION.gif, or both")
    if not args.gif:
        for flag in ("fps", "speed", "size"):
            if getattr(args, flag) is not None:
                raise CliError(f"--{flag} is for the animation: it needs --gif")
    if not args.out:
        for flag in ("times", "width", "height"):
            if getattr(args, flag) is not None:
                raise CliError(f"--{flag} is for the strip of frames: it needs --out (the "
                               "animation's size is --size)")
    width = 480 if args.width is None else args.width
    height = 360 if args.height is None else args.height
    if width > MAX_FRAME_PX or height > MAX_FRAME_PX:  # TinyRenderer's buffers: bad_alloc
        raise CliError(f"--width {width} --height {height}: at most {MAX_FRAME_PX} pixels a "
                       "side")
    fps = 10.0 if args.fps is None else args.fps
    speed = 1.0 if args.speed is None else args.speed
    size = args.size or (720, 300)
    from twin.animation import MAX_FPS, MP4_MISSING, AnimationLayout, mp4_available

    layout = None
    if args.gif:
        if not 0 < fps <= MAX_FPS:
            raise CliError(f"--fps must be > 0 and at most {MAX_FPS:g} (the roll's sample "
                           f"rate), got {fps:g}")
        if speed <= 0:
            raise CliError(f"--speed must be > 0, got {speed:g}")
        if fps / speed > MAX_FPS:
            raise CliError(f"--fps / --speed is {fps / speed:g} frames per roll second, more "
                           f"than the roll's {MAX_FPS:g} samples a second")
        try:
            layout = AnimationLayout.of(*size)
        except ValueError as e:
            raise CliError(f"--size {size[0]}x{size[1]}: {e}") from None
        if size[0] > MAX_FRAME_PX or size[1] > MAX_FRAME_PX:
            raise CliError(f"--size {size[0]}x{size[1]}: at most {MAX_FRAME_PX} pixels a side")
        fmt = Path(args.gif).suffix.lower()
        if fmt == ".mp4":
            if not mp4_available():
                raise CliError(MP4_MISSING)
            if size[0] % 2 or size[1] % 2:
                raise CliError(f"--size {size[0]}x{size[1]}: an MP4 (H.264, yuv420p) needs "
                               "an even width and height")
    config = _config(args)
    output_path(args.out, force=args.force, suffixes=(".png",))
    output_path(args.gif, force=args.force, suffixes=(".gif", ".mp4"))
    if args.out and args.gif and os.path.realpath(args.out) == os.path.realpath(args.gif):
        raise CliError("--out and --gif name the same file")
    from twin.animation import animation_images, playback, write_animation
    from twin.snapshots import roll_title, snapshot_roll
    from twin.strip import write_strip

    every_s = speed / fps if args.gif else None
    anim_size = (layout.hand_width, layout.render_height) if layout else None
    result = snapshot_roll(config, args.times if args.out else [], width=width,
                           height=height, every_s=every_s, animation_size=anim_size,
                           renderer=args.renderer)
    roll, traces, rec = result.roll, result.traces, result.recorder
    if args.out:
        write_strip(rec.frames, traces.calibrated_n, args.out, what=roll_title(config),
                    force=args.force)
        wrote(args.out)
    if args.gif:
        fmt = Path(args.gif).suffix.lower().lstrip(".")
        play = playback(fps, speed, fmt)
        comment = (f"etroll snapshot: {roll_title(config)}; rendered by {rec.renderer}; "
                   f"{len(rec.animation)} frames, one every {play['roll_s_per_frame']:.3g} s "
                   f"of roll time shown for {play['shown_s_per_frame']:.3g} s: "
                   f"{play['speed_up']:g}x real time")
        n = write_animation(lambda: animation_images(rec.animation, traces.calibrated_n,
                                                     roll.t_s, roll.phase, layout,
                                                     roll.phase_names),
                            args.gif, fps, force=args.force, comment=comment,
                            count=len(rec.animation))
        print(f"animation: {n} frames of {size[0]}x{size[1]}, {play['speed_up']:g}x real time "
              f"({roll.duration_s:.1f} s of roll in {n * play['shown_s_per_frame']:.1f} s), "
              f"rendered by {rec.renderer}")
        wrote(args.gif)
    return 0


# ---------------------------------------------------------------------------- calibrate
