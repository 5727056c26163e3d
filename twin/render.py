"""DIRECT-mode snapshots of a world with PyBullet's TinyRenderer (headless, no GPU): with
:mod:`twin.world`, the only module that imports pybullet."""

from __future__ import annotations

import numpy as np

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


def label_fingers(image: np.ndarray, pixels: dict[str, tuple[float, float]]) -> np.ndarray:
    """The image with each finger marked (a ring at its surface midpoint) and named in the
    top corner on its side, joined by a leader line (Pillow, which matplotlib requires)."""
    from PIL import Image, ImageDraw, ImageFont

    img = Image.fromarray(np.ascontiguousarray(image))
    draw = ImageDraw.Draw(img)
    w, h = img.size
    size = max(11, h // 24)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        font = ImageFont.load_default()
    colours = {"sensing": (20, 60, 200), "rubber": (190, 20, 20)}
    left_first = sorted(pixels, key=lambda k: pixels[k][0])
    pad = max(4, h // 60)
    for side, key in zip(("left", "right"), left_first, strict=False):
        text = FINGER_LABELS[key]
        x0, y0, x1, y1 = draw.textbbox((0, 0), text, font=font)
        tw, th = x1 - x0, y1 - y0
        tx = pad + 4 if side == "left" else w - pad - tw - 6
        ty = pad
        box = (tx - 4, ty - 2, tx + tw + 6, ty + th + 5)
        draw.rectangle(box, fill=(255, 255, 255), outline=colours[key])
        draw.text((tx - x0, ty - y0 + 1), text, fill=colours[key], font=font)
        u, v = pixels[key]
        if 0 <= u < w and 0 <= v < h:
            r = max(4, h // 45)
            anchor = (tx + tw / 2, box[3])
            draw.line([anchor, (u, v)], fill=colours[key], width=2)
            draw.ellipse((u - r, v - r, u + r, v + r), outline=colours[key], width=2)
    return np.asarray(img, dtype=np.uint8)


def snapshot(world: SimWorld, width: int = 480, height: int = 360,
             distance_m: float = 0.26, yaw_deg: float = 0.0, pitch_deg: float = -5.0,
             target_m: tuple[float, float, float] = FINGER_TARGET_M,
             labels: bool = False) -> np.ndarray:
    """An RGB image (height, width, 3) uint8 of the hand seen from -y (the rolling plane),
    the camera on the fingers; with ``labels``, the sensing (taxel) finger and the rubber
    finger are marked and named (:func:`label_fingers`)."""
    if width < 16 or height < 16:
        raise ValueError(f"image size must be at least 16 x 16 pixels, got {width} x {height}")
    view, proj = _camera(world, width, height, distance_m, yaw_deg, pitch_deg, target_m)
    _, _, rgba, _, _ = pb.getCameraImage(width, height, viewMatrix=view, projectionMatrix=proj,
                                         renderer=pb.ER_TINY_RENDERER,
                                         physicsClientId=world.client)
    image = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3]
    if labels:
        image = label_fingers(image, finger_pixels(world, view, proj, width, height))
    return image


def roll_frames(config, times_s: list[float], width: int = 320, height: int = 240,
                procedure=None) -> list[tuple[float, np.ndarray]]:
    """Run the roll of ``config`` through :func:`twin.roll.run_roll` (the same code path and
    settings as ``etroll roll``; rendering does not change the roll) and render the hand at the
    requested times; times past the end show the final pose."""
    from twin.procedure import TABLE_I
    from twin.roll import run_roll

    wanted = sorted(times_s)
    frames: list[tuple[float, np.ndarray]] = []

    def render(world: SimWorld) -> np.ndarray:
        return snapshot(world, width, height, labels=True)

    def on_tick(world: SimWorld, k: int, state, phase: int) -> None:
        while len(frames) < len(wanted) and state.time_s >= wanted[len(frames)] - 1e-9:
            frames.append((state.time_s, render(world)))

    def on_finish(world: SimWorld) -> None:
        while len(frames) < len(wanted):
            frames.append((world.time_s, render(world)))

    run_roll(config, procedure or TABLE_I, on_tick=on_tick, on_finish=on_finish)
    return frames
