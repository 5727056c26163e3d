"""DIRECT-mode pictures of a world: with :mod:`twin.world`, the only module that imports pybullet.

Two renderers. PyBullet's TinyRenderer (CPU, always there, headless) makes every picture unless
EGL hardware rendering is on offer: pybullet's ``eglRenderer`` plugin found and loaded, a GPU
device node present (``/dev/dri/renderD*`` or ``/dev/nvidia*``) and an OpenGL renderer that is
not a software rasteriser. Through Mesa's llvmpipe (software EGL, as on this project's machine)
EGL made the same picture at 20-26 ms a frame against TinyRenderer's 4-15 ms, and its context
costs 0.12-0.2 s, so ``auto`` takes TinyRenderer there; ``egl`` asks for EGL all the same. The
plugin must be on the physics client before the world's bodies are loaded, so a framed roll
(:class:`RendererSession`) hands the next :class:`twin.world.SimWorld` an EGL client; any
failure falls back to TinyRenderer without a word. Every picture says which renderer made it.
"""

from __future__ import annotations

import contextlib
import functools
import glob
import importlib.util
import os
import re
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from twin._quiet import quiet_fds
from twin.world import SimWorld, pb

#: Where the default camera looks: the fingers' working region, above the palm, around the
#: taxel array's midpoint, m (base frame).
FINGER_TARGET_M = (0.0, 0.0, 0.07)

#: The two finger surfaces as the frames label them.
FINGER_LABELS = {"sensing": "sensing finger (taxels)", "rubber": "rubber finger"}


def _camera(world: SimWorld, width: int, height: int, distance_m: float, yaw_deg: float,
            pitch_deg: float, target_m: tuple[float, float, float]) -> tuple[list, list]:
    c = world.client
    view = pb.computeViewMatrixFromYawPitchRoll(cameraTargetPosition=target_m,
                                                distance=distance_m, yaw=yaw_deg,
                                                pitch=pitch_deg, roll=0.0, upAxisIndex=2,
                                                physicsClientId=c)
    proj = pb.computeProjectionMatrixFOV(fov=45.0, aspect=width / height, nearVal=0.01,
                                         farVal=2.0, physicsClientId=c)
    return list(view), list(proj)


def project(points_m: np.ndarray, view: list, proj: list, width: int, height: int
            ) -> np.ndarray:
    """Pixel coordinates (K, 2) (column, row from the top left) of world points (K, 3) under
    PyBullet's column-major view and projection matrices."""
    pts = np.atleast_2d(np.asarray(points_m, dtype=float))
    v = np.asarray(view).reshape(4, 4).T
    q = np.asarray(proj).reshape(4, 4).T
    h = np.c_[pts, np.ones(len(pts))] @ (q @ v).T
    ndc = h[:, :2] / h[:, 3:4]
    return np.c_[(ndc[:, 0] + 1) * 0.5 * width, (1 - ndc[:, 1]) * 0.5 * height]


def finger_pixels(world: SimWorld, view: list, proj: list, width: int, height: int
                  ) -> dict[str, tuple[float, float]]:
    """Where the sensing strip's and the rubber pad's surface midpoints appear in the image."""
    from twin.gripper import Finger

    pts = np.array([world.finger_surface_pose(Finger.SENSING)[0],
                    world.finger_surface_pose(Finger.RUBBER)[0]])
    px = project(pts, view, proj, width, height)
    return {"sensing": tuple(px[0]), "rubber": tuple(px[1])}


@functools.lru_cache(maxsize=16)
def font(size: int):
    """Pillow's default font at ``size`` pixels (the fixed bitmap font before Pillow 10.1)."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        return ImageFont.load_default()


def label_fingers(image: np.ndarray, pixels: dict[str, tuple[float, float]],
                  ring: bool = True, size: int | None = None) -> np.ndarray:
    """The image with each finger marked (a ring at the given point, by default its surface
    midpoint; a dot without ``ring``) and named in the top corner on its side, joined by a
    leader line (Pillow, which matplotlib requires)."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.ascontiguousarray(image))
    draw_finger_labels(ImageDraw.Draw(img), img.size, pixels, ring, size)
    return np.asarray(img, dtype=np.uint8)


def draw_finger_labels(draw, image_size: tuple[int, int], pixels: dict[str, tuple[float, float]],
                       ring: bool = True, size: int | None = None) -> None:
    """:func:`label_fingers` on a Pillow ``ImageDraw`` of an image of ``image_size`` (W, H)."""
    w, h = image_size
    size = size or max(11, h // 24)
    font_ = font(size)
    colours = {"sensing": (20, 60, 200), "rubber": (190, 20, 20)}
    left_first = sorted(pixels, key=lambda k: pixels[k][0])
    pad = max(4, h // 60)
    for side, key in zip(("left", "right"), left_first, strict=False):
        text = FINGER_LABELS[key]
        x0, y0, x1, y1 = draw.textbbox((0, 0), text, font=font_)
        tw, th = x1 - x0, y1 - y0
        tx = pad + 4 if side == "left" else w - pad - tw - 8
        ty = pad
        box = (tx - 4, ty - 2, tx + tw + 8, ty + th + 5)
        draw.rectangle(box, fill=(255, 255, 255), outline=colours[key])
        draw.text((tx - x0, ty - y0 + 1), text, fill=colours[key], font=font_)
        u, v = pixels[key]
        if 0 <= u < w and 0 <= v < h:
            r = max(4, h // 45) if ring else max(2, h // 120)
            anchor = (tx + tw / 2, box[3])
            draw.line([anchor, (u, v)], fill=colours[key], width=2 if ring else 1)
            if ring:
                draw.ellipse((u - r, v - r, u + r, v + r), outline=colours[key], width=2)
            else:
                draw.ellipse((u - r, v - r, u + r, v + r), fill=colours[key])


#: ``--renderer`` choices: ``auto`` (EGL where hardware rendering is on offer, else
#: TinyRenderer), ``tiny`` (always TinyRenderer), ``egl`` (EGL whenever its plugin loads, a
#: software rasteriser too; else TinyRenderer).
RENDERER_CHOICES = ("auto", "tiny", "egl")
TINY = "TinyRenderer"
#: OpenGL renderer strings of software rasterisers (no hardware behind EGL).
_SOFTWARE_GL = re.compile(r"llvmpipe|softpipe|swrast|software", re.IGNORECASE)


@dataclass(frozen=True)
class Camera:
    """A fixed camera: image size and PyBullet's column-major view and projection matrices."""

    width: int
    height: int
    view: tuple[float, ...]
    proj: tuple[float, ...]

    def project(self, points_m: np.ndarray) -> np.ndarray:
        """Pixel coordinates (K, 2), column and row from the top left, of world points (K, 3)."""
        return project(points_m, list(self.view), list(self.proj), self.width, self.height)


def camera(world: SimWorld, width: int = 480, height: int = 360, distance_m: float = 0.26,
           yaw_deg: float = 0.0, pitch_deg: float = -5.0,
           target_m: tuple[float, float, float] = FINGER_TARGET_M) -> Camera:
    """The frames' camera: the hand seen from -y (the rolling plane), aimed at the fingers."""
    if width < 16 or height < 16:
        raise ValueError(f"image size must be at least 16 x 16 pixels, got {width} x {height}")
    view, proj = _camera(world, width, height, distance_m, yaw_deg, pitch_deg, target_m)
    return Camera(width, height, tuple(view), tuple(proj))


@dataclass(frozen=True)
class _Egl:
    client: int
    plugin: int
    gl_renderer: str  # the OpenGL renderer the plugin reported, e.g. "llvmpipe (LLVM 15.0.6)"

    @property
    def hardware(self) -> bool:
        return not _SOFTWARE_GL.search(self.gl_renderer)


#: The process's EGL client, loaded at most once (None: not tried yet, False: not available).
_EGL: dict[str, _Egl | bool | None] = {"client": None}


def _gpu_device_present() -> bool:
    return bool(glob.glob("/dev/dri/renderD*") or glob.glob("/dev/nvidia[0-9]*"))


def _egl_plugin_file() -> str | None:
    try:
        spec = importlib.util.find_spec("eglRenderer")
    except (ImportError, ValueError):
        return None
    return spec.origin if spec is not None and spec.origin else None


@contextlib.contextmanager
def _captured_fds() -> Iterator[list[str]]:
    """File descriptors 1 and 2 into a temporary file for the block; its text is appended to
    the yielded list afterwards (the EGL plugin prints its OpenGL renderer there)."""
    import sys

    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(AttributeError, OSError, ValueError):
            stream.flush()
    text: list[str] = []
    saved = [os.dup(1), os.dup(2)]
    with tempfile.TemporaryFile() as tmp:
        try:
            os.dup2(tmp.fileno(), 1)
            os.dup2(tmp.fileno(), 2)
            yield text
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            tmp.seek(0)
            text.append(tmp.read().decode(errors="replace"))


def _load_egl() -> _Egl | None:
    path = _egl_plugin_file()
    if path is None:
        return None
    try:
        cid = pb.connect(pb.DIRECT)
    except pb.error:
        return None
    pid = -1
    with _captured_fds() as text:
        with contextlib.suppress(pb.error):
            pid = pb.loadPlugin(path, "_eglRendererPlugin", physicsClientId=cid)
    if pid < 0:
        _disconnect_quietly(cid)
        return None
    found = re.search(r"GL_RENDERER=(.*)", text[0] if text else "")
    egl = _Egl(cid, pid, found.group(1).strip() if found else "unknown OpenGL renderer")
    import atexit

    atexit.register(_disconnect_quietly, cid)  # its farewell line stays off stdout
    return egl


def _disconnect_quietly(cid: int) -> None:
    with quiet_fds(), contextlib.suppress(pb.error):
        if pb.isConnected(physicsClientId=cid):
            pb.disconnect(physicsClientId=cid)


def _egl(hardware_only: bool) -> _Egl | None:
    """The process's EGL client (loaded on first use, again if a world let it go)."""
    egl = _EGL["client"]
    if egl is None or (isinstance(egl, _Egl) and not pb.isConnected(physicsClientId=egl.client)):
        egl = _EGL["client"] = _load_egl() or False
    if not isinstance(egl, _Egl) or (hardware_only and not egl.hardware):
        return None
    return egl


def egl_on_offer() -> bool:
    """Whether ``auto`` renders with EGL here: a GPU device node, the plugin found and loaded,
    and a hardware OpenGL renderer behind it (never a software rasteriser)."""
    return _gpu_device_present() and _egl_plugin_file() is not None and _egl(True) is not None


class RendererSession:
    """The renderer of one framed roll. Enter it right before the roll builds its world::

        with RendererSession("auto") as r:
            run_roll(config, on_tick=lambda world, *a: r.render(world, cam))

    With EGL chosen and loaded, the next :class:`twin.world.SimWorld` of this process gets the
    EGL client (the plugin must be there before the bodies are loaded); a world on any other
    client is rendered by TinyRenderer. Rendering only reads the world."""

    def __init__(self, choice: str = "auto") -> None:
        if choice not in RENDERER_CHOICES:
            raise ValueError(f"renderer must be one of {', '.join(RENDERER_CHOICES)}, "
                             f"got {choice!r}")
        self.choice = choice
        self._egl: _Egl | None = None

    def __enter__(self) -> RendererSession:
        from twin import world as world_module

        if self.choice == "egl":
            self._egl = _egl(hardware_only=False)
        elif self.choice == "auto" and egl_on_offer():
            self._egl = _egl(hardware_only=True)
        if self._egl is not None:
            world_module._IDLE_CLIENTS.append(self._egl.client)  # taken by the next world
        return self

    def __exit__(self, *exc: object) -> None:
        from twin import world as world_module

        if self._egl is not None:
            with contextlib.suppress(ValueError):
                world_module._IDLE_CLIENTS.remove(self._egl.client)

    def _uses_egl(self, world: SimWorld) -> bool:
        return self._egl is not None and world.client == self._egl.client

    def name(self, world: SimWorld) -> str:
        """The renderer that makes this world's pictures."""
        return f"EGL ({self._egl.gl_renderer})" if self._uses_egl(world) else TINY

    def render(self, world: SimWorld, cam: Camera, segmentation: bool = False
               ) -> tuple[np.ndarray, np.ndarray | None]:
        """RGB (height, width, 3) uint8 and, with ``segmentation``, PyBullet's segmentation
        mask (height, width) of body ids (-1: background)."""
        kw = dict(viewMatrix=list(cam.view), projectionMatrix=list(cam.proj),
                  flags=0 if segmentation else pb.ER_NO_SEGMENTATION_MASK,
                  physicsClientId=world.client)
        if self._uses_egl(world):
            with quiet_fds():  # the plugin names its GL vendor on every picture
                out = pb.getCameraImage(cam.width, cam.height,
                                        renderer=pb.ER_BULLET_HARDWARE_OPENGL, **kw)
        else:
            out = pb.getCameraImage(cam.width, cam.height, renderer=pb.ER_TINY_RENDERER, **kw)
        rgb = np.asarray(out[2], dtype=np.uint8).reshape(cam.height, cam.width, 4)[..., :3]
        seg = (np.asarray(out[4], dtype=np.int32).reshape(cam.height, cam.width)
               if segmentation else None)
        return np.ascontiguousarray(rgb), seg


def snapshot(world: SimWorld, width: int = 480, height: int = 360,
             distance_m: float = 0.26, yaw_deg: float = 0.0, pitch_deg: float = -5.0,
             target_m: tuple[float, float, float] = FINGER_TARGET_M,
             labels: bool = False, renderer: RendererSession | None = None) -> np.ndarray:
    """An RGB image (height, width, 3) uint8 of the hand seen from -y (the rolling plane),
    the camera on the fingers (TinyRenderer unless ``renderer`` says otherwise); with
    ``labels``, the sensing (taxel) finger and the rubber finger are marked and named
    (:func:`label_fingers`)."""
    cam = camera(world, width, height, distance_m, yaw_deg, pitch_deg, target_m)
    image, _ = (renderer or RendererSession("tiny")).render(world, cam)
    if labels:
        image = label_fingers(image, finger_pixels(world, list(cam.view), list(cam.proj),
                                                   width, height))
    return image
