"""Frames of a roll, rendered from the roll itself, and the annotation of one frame.

A :class:`FrameRecorder` joins :func:`twin.roll.run_roll` through its frame hooks (``on_tick``,
``on_finish``), which only read the world: the roll is the same, array for array, with and
without frames (``tests/test_snapshots.py``). At each chosen instant it renders the hand
(:class:`twin.render.RendererSession`) and notes what the instant was: the 45 Hz sample, time,
Table I phase, palm width, finger angles, the contact points on the taxel strip and on the
rubber pad (as PyBullet reports them, force > 0), where the taxels are along the sensing finger
and where the object is, all projected into the image.

The taxel readings are known once the roll is sensed (:func:`twin.taxels.sense_roll`, the one
way a roll is sensed; a dataset roll brings its own unit's traces), so they are drawn after the
roll: :func:`annotate` paints each taxel's calibrated reading at the frame's sample as a colour
bar along the sensing finger (one cell per taxel, 7.5 mm long, on the finger's face behind the
strip), marks the contacts and writes the time, phase, palm width and both finger angles under
the picture. The frames are laid out by :func:`twin.strip.write_strip` (a captioned strip like
the paper's Fig. 5, by default one frame at each boundary of the Table I phases) and
:func:`twin.animation.write_animation` (the whole roll as a GIF or MP4 with the taxel heatmap
growing beside the hand).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from twin.geometry import surface_frames
from twin.gripper import Finger
from twin.procedure import TABLE_I, Procedure
from twin.render import TINY, Camera, RendererSession, camera, draw_finger_labels, font
from urdf.spec import DEFAULT_GRIPPER

#: The colour map of the taxel bar and heatmap (matplotlib's; the paper's Fig. 10 is
#: similar): dark for no load, light yellow for the most the roll's taxels read.
COLORMAP = "inferno"
#: Contact point colours: on the taxel strip, on the rubber pad.
CONTACT_COLOURS = ((0, 190, 255), (60, 220, 60))
#: Where the taxel bar sits: behind the strip's surface, within the strip and finger plate
#: (3 + 4 mm thick), on the finger face the camera sees (-y), m.
BAR_DEPTH_M = (0.0005, 0.0068)
#: Finger names' leader lines end at each finger's tip (along from the array midpoint), m.
TIP_ALONG_M = DEFAULT_GRIPPER.finger_length_m - DEFAULT_GRIPPER.taxels.midpoint_along_finger_m


@dataclass
class Frame:
    """One rendered instant of a roll: the picture and what it shows, in pixels."""

    k: int  # the 45 Hz sample whose taxel readings the frame shows
    time_s: float  # the world's time at the picture
    phase: int  # index into the procedure's phases
    event: str  # "start", "end of step 1: grasp", "step 2: roll_cw_44"
    palm_width_m: float
    theta_rad: tuple[float, float]  # sensing, rubber
    image: np.ndarray  # (H, W, 3) uint8, the plain render
    camera: Camera
    renderer: str
    taxel_px: np.ndarray  # (n, 2) centre of each taxel's cell of the bar
    taxel_quads_px: np.ndarray  # (n, 4, 2) the cells' corners
    contacts_px: np.ndarray  # (m, 3) u, v, finger (0 taxel strip, 1 rubber pad)
    object_px: tuple[float, float]  # the object's link-frame origin (its axis)
    object_body: int  # the object's PyBullet body id (segmentation mask values)
    finger_px: dict[str, tuple[float, float]]  # finger tips, for the names
    segmentation: np.ndarray | None = None
    final: bool = False  # rendered after the last sample (on_finish)

    def fields(self) -> dict:
        """What the frame's text says, as data (PNG metadata)."""
        return {"sample": self.k, "time_s": round(self.time_s, 4), "phase": self.phase,
                "event": self.event, "palm_width_mm": round(self.palm_width_m * 1e3, 3),
                "sensing_deg": round(math.degrees(self.theta_rad[0]), 3),
                "rubber_deg": round(math.degrees(self.theta_rad[1]), 3),
                "renderer": self.renderer, "final": self.final}


def phase_label(index: int, names: Sequence[str]) -> str:
    return f"step {index + 1}: {names[index]}"


class FrameRecorder:
    """Frame hooks for :func:`twin.roll.run_roll` (use as a context manager around the roll,
    which picks the renderer for its world).

    ``times_s`` None: one frame at the start and one at each boundary of the procedure's
    phases (the end of each, the last after the final sample); else one frame at the first
    sample at or after each time (times past the end show the final pose). ``every_s``: also an
    animation track, one frame at the first sample at or after each multiple of ``every_s``
    (``animation_size`` (W, H) renders, default the strip's size)."""

    def __init__(self, times_s: Sequence[float] | None = None, *, width: int = 480,
                 height: int = 360, every_s: float | None = None,
                 animation_size: tuple[int, int] | None = None,
                 procedure: Procedure = TABLE_I, renderer: str | RendererSession = "auto",
                 segmentation: bool = False) -> None:
        if times_s is not None and any(not math.isfinite(t) or t < 0 for t in times_s):
            raise ValueError("frame times must be finite and >= 0 s")
        if every_s is not None and not (math.isfinite(every_s) and every_s > 0):
            raise ValueError(f"animation interval must be > 0 s, got {every_s!r}")
        self.times_s = None if times_s is None else sorted(float(t) for t in times_s)
        self.size = (int(width), int(height))
        self.every_s = every_s
        self.animation_size = animation_size or self.size
        self.phase_names = tuple(p.name for p in procedure.phases)
        self.session = (renderer if isinstance(renderer, RendererSession)
                        else RendererSession(renderer))
        self.segmentation = segmentation
        self.frames: list[Frame] = []
        self.animation: list[Frame] = []
        self._pending = list(self.times_s or [])
        self._last_phase = -1
        self._last_k = -1
        self._cameras: dict[tuple[int, int], Camera] = {}

    # ------------------------------------------------------------------ context
    def __enter__(self) -> FrameRecorder:
        self.session.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.session.__exit__(*exc)

    @property
    def renderer(self) -> str:
        """The renderer that made the frames (TinyRenderer before any frame)."""
        made = self.frames or self.animation
        return made[0].renderer if made else TINY

    # ------------------------------------------------------------------ hooks
    def on_tick(self, world, k: int, state, phase: int) -> None:
        t = state.time_s
        cache: dict[tuple[int, int], Frame] = {}

        def grab(size: tuple[int, int], event: str) -> Frame:
            if size not in cache:
                cache[size] = self._grab(world, k, t, phase, state.theta_rad,
                                         state.palm_width_m, size, event)
                return cache[size]
            return _relabel(cache[size], event)

        if self.times_s is None:
            if k == 0:
                self.frames.append(grab(self.size, "start"))
            elif phase != self._last_phase and self._last_phase >= 0:
                self.frames.append(grab(self.size, "end of "
                                        + phase_label(self._last_phase, self.phase_names)))
        else:
            while self._pending and t >= self._pending[0] - 1e-9:
                self._pending.pop(0)
                self.frames.append(grab(self.size, phase_label(phase, self.phase_names)))
        if self.every_s is not None:
            while t >= len(self.animation) * self.every_s - 1e-9:
                self.animation.append(grab(self.animation_size,
                                           phase_label(phase, self.phase_names)))
        self._last_phase, self._last_k = phase, k

    def on_finish(self, world) -> None:
        if self._last_k < 0:
            return
        state = world.state()
        names = self.phase_names
        if self.times_s is None:
            event = "end of " + phase_label(self._last_phase, names)
            self.frames.append(self._grab(world, self._last_k, state.time_s, self._last_phase,
                                          state.theta_rad, state.palm_width_m, self.size, event,
                                          final=True))
        elif self._pending:
            f = self._grab(world, self._last_k, state.time_s, self._last_phase, state.theta_rad,
                           state.palm_width_m, self.size, "end of the roll", final=True)
            self.frames.extend(f if i == 0 else _relabel(f, f.event)
                               for i in range(len(self._pending)))
            self._pending.clear()

    # ------------------------------------------------------------------ one picture
    def _grab(self, world, k: int, t: float, phase: int, theta, width_m: float,
              size: tuple[int, int], event: str, final: bool = False) -> Frame:
        cam = self._cameras.get(size)
        if cam is None:
            cam = self._cameras[size] = camera(world, *size)
        image, seg = self.session.render(world, cam, self.segmentation)
        theta = (float(theta[0]), float(theta[1]))
        contacts = [c for c in world.raw_contacts() if c[0] in (0, 1) and c[5] > 0]
        if contacts:
            c = np.asarray(contacts, dtype=float)
            contacts_px = np.c_[cam.project(c[:, 1:4]), c[:, 0]]
        else:
            contacts_px = np.zeros((0, 3))
        obj = cam.project(np.asarray(world.object_pose_raw()[0]))[0]
        quads, centres = taxel_cells(theta[0], width_m, cam)
        return Frame(k=k, time_s=float(t), phase=int(phase), event=event,
                     palm_width_m=float(width_m), theta_rad=theta, image=image, camera=cam,
                     renderer=self.session.name(world), taxel_px=centres,
                     taxel_quads_px=quads, contacts_px=contacts_px,
                     object_px=(float(obj[0]), float(obj[1])), object_body=int(world.body),
                     finger_px=finger_tips(theta, width_m, cam), segmentation=seg,
                     final=final)


def _relabel(f: Frame, event: str) -> Frame:
    from dataclasses import replace

    return replace(f, event=event)


def _on_finger(finger: Finger, theta_rad: float, width_m: float, along_m: np.ndarray,
               depth_m: np.ndarray) -> np.ndarray:
    """World points (K, 3) on a finger's face towards the camera (-y): ``along_m`` from the
    array midpoint, ``depth_m`` behind the finger's contact surface."""
    origin, rot = surface_frames(np.array([theta_rad]), np.array([width_m]), finger)
    inward = 1.0 if finger == Finger.SENSING else -1.0  # the frame's x into the gap (sensing)
    local = np.stack([-inward * np.asarray(depth_m, float),
                      np.full(len(along_m), -DEFAULT_GRIPPER.finger_width_m / 2),
                      np.asarray(along_m, float)], axis=1)
    return origin[0] + local @ rot[0].T


def taxel_cells(theta_sensing_rad: float, width_m: float, cam: Camera
                ) -> tuple[np.ndarray, np.ndarray]:
    """The taxel bar's cells in pixels: corners (n, 4, 2) and centres (n, 2), one cell per
    taxel (its package centre +- half the pitch along the strip), behind the strip surface."""
    lay = DEFAULT_GRIPPER.taxels
    centres = lay.centers_along_strip()
    n, half = len(centres), lay.pitch_m / 2
    d0, d1 = BAR_DEPTH_M
    # corners in order (base, front), (tip, front), (tip, back), (base, back), then the centres
    along = np.concatenate([centres - half, centres + half, centres + half, centres - half,
                            centres])
    depth = np.repeat([d0, d0, d1, d1, (d0 + d1) / 2], n)
    px = cam.project(_on_finger(Finger.SENSING, theta_sensing_rad, width_m, along, depth))
    quads = np.stack([px[i * n:(i + 1) * n] for i in range(4)], axis=1)
    return quads, px[4 * n:]


def finger_tips(theta_rad: tuple[float, float], width_m: float, cam: Camera
                ) -> dict[str, tuple[float, float]]:
    """Where each finger's tip appears (its names' leader lines end there)."""
    out = {}
    for key, finger in (("sensing", Finger.SENSING), ("rubber", Finger.RUBBER)):
        p = _on_finger(finger, theta_rad[finger], width_m, np.array([TIP_ALONG_M]),
                       np.array([0.003]))
        u, v = cam.project(p)[0]
        out[key] = (float(u), float(v))
    return out


# ---------------------------------------------------------------------------- drawing
def colour_lut(name: str = COLORMAP) -> np.ndarray:
    """(256, 3) uint8 colours of a matplotlib colour map."""
    from matplotlib import colormaps

    return (colormaps[name](np.linspace(0, 1, 256))[:, :3] * 255).round().astype(np.uint8)


def colour_index(values_n: np.ndarray, vmax_n: float) -> np.ndarray:
    """Readings to colour-map indices 0-255: 0 N (or less) darkest, ``vmax_n`` lightest."""
    x = np.clip(np.nan_to_num(np.asarray(values_n, float)) / max(vmax_n, 1e-9), 0.0, 1.0)
    return np.round(x * 255).astype(np.int64)


def colour_scale_n(calibrated_n: np.ndarray) -> float:
    """The top of the colour scale: the most any taxel reads in the roll (N, at least 0.01)."""
    c = np.asarray(calibrated_n, float)
    return float(max(np.nanmax(c) if c.size and np.isfinite(c).any() else 0.0, 0.01))


def font_px(width: int, height: int) -> int:
    return int(max(9, min(15, round(min(width / 34, height / 24)))))


def band_height(size_px: int) -> int:
    """The text band under a frame: three lines."""
    return 3 * (size_px + 4) + 8


def annotate(frame: Frame, readings_n: np.ndarray, vmax_n: float,
             size_px: int | None = None, lut: np.ndarray | None = None) -> np.ndarray:
    """The frame with the taxel bar (``readings_n`` (n,) N, calibrated, at the frame's sample),
    the contact points, the fingers' names and, in a band under the picture, the time, phase,
    palm width and finger angles with the colour scale. Returns (H + band, W, 3) uint8."""
    from PIL import Image, ImageDraw

    h, w = frame.image.shape[:2]
    size_px = size_px or font_px(w, h)
    lut = colour_lut() if lut is None else lut
    band = band_height(size_px)
    out = Image.new("RGB", (w, h + band), (255, 255, 255))
    out.paste(Image.fromarray(frame.image), (0, 0))
    draw = ImageDraw.Draw(out)
    draw_finger_labels(draw, (w, h), frame.finger_px, ring=False, size=max(9, size_px - 1))
    idx = colour_index(readings_n, vmax_n)
    # the cells, each outlined in grey so that an unloaded (dark) cell shows on the dark strip
    for quad, i in zip(frame.taxel_quads_px, idx, strict=True):
        draw.polygon([tuple(p) for p in quad], fill=tuple(int(c) for c in lut[i]),
                     outline=(150, 150, 150))
    r = max(2.0, h / 110)
    for u, v, finger in frame.contacts_px:
        colour = CONTACT_COLOURS[int(finger)]
        draw.ellipse((u - r, v - r, u + r, v + r), fill=colour, outline=(0, 0, 0))
    f = font(size_px)
    lines = [f"t = {frame.time_s:.2f} s   {frame.event}",
             f"palm {frame.palm_width_m * 1e3:.1f} mm",
             f"sensing {math.degrees(frame.theta_rad[0]):.1f}°   "
             f"rubber {math.degrees(frame.theta_rad[1]):.1f}°"]
    y = h + 5
    for line in lines:
        draw.text((6, y), line, fill=(0, 0, 0), font=f)
        y += size_px + 4
    # the colour scale, right of the second and third lines
    lw = max(40, min(120, w // 4))
    x1 = w - 8
    x0 = x1 - lw
    top = h + 5 + size_px + 6
    bar_h = max(4, size_px // 2)
    ramp = lut[np.linspace(0, 255, lw).round().astype(int)]
    out.paste(Image.fromarray(np.repeat(ramp[None], bar_h, axis=0)), (x0, top))
    draw.rectangle((x0 - 1, top - 1, x1, top + bar_h), outline=(0, 0, 0))
    small = font(max(8, size_px - 2))
    draw.text((x0, top + bar_h + 2), "0", fill=(0, 0, 0), font=small)
    label = f"{vmax_n:.2f} N"
    tw = draw.textlength(label, font=small)
    draw.text((x1 - tw, top + bar_h + 2), label, fill=(0, 0, 0), font=small)
    name = "taxels"
    tw = draw.textlength(name, font=small)
    draw.text((x0 + (lw - tw) / 2, top - size_px - 2), name, fill=(0, 0, 0), font=small)
    return np.asarray(out, dtype=np.uint8)


# ---------------------------------------------------------------------------- one call
@dataclass
class SnapshotRoll:
    """A roll run with frames, and its sensed traces."""

    roll: object  # twin.roll.Roll
    traces: object  # twin.taxels.TaxelTraces
    recorder: FrameRecorder

    @property
    def frames(self) -> list[Frame]:
        return self.recorder.frames


def snapshot_roll(config, times_s: Sequence[float] | None = None, *, width: int = 480,
                  height: int = 360, every_s: float | None = None,
                  animation_size: tuple[int, int] | None = None,
                  procedure: Procedure = TABLE_I, renderer: str = "auto",
                  segmentation: bool = False, array=None, calibration=None) -> SnapshotRoll:
    """Run ``config``'s roll through :func:`twin.roll.run_roll` with a :class:`FrameRecorder`
    (the same roll as without one) and sense it through :func:`twin.taxels.sense_roll`."""
    from twin.roll import run_roll
    from twin.taxels import sense_roll

    rec = FrameRecorder(times_s, width=width, height=height, every_s=every_s,
                        animation_size=animation_size, procedure=procedure, renderer=renderer,
                        segmentation=segmentation)
    with rec:
        roll = run_roll(config, procedure, on_tick=rec.on_tick, on_finish=rec.on_finish)
    return SnapshotRoll(roll, sense_roll(roll, array, calibration), rec)


def roll_title(config) -> str:
    """A roll's configuration in a few words (captions)."""
    return (f"{config.object_name} roll, seed {config.seed} index {config.index}, x0 "
            f"{config.x0_m * 1e3:+.1f} mm, angle {math.degrees(config.angle0_rad):.0f}°, "
            f"{config.palm} palm")
