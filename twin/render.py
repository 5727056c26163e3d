"""DIRECT-mode snapshots of a world with PyBullet's TinyRenderer (headless, no GPU): with
:mod:`twin.world`, the only module that imports pybullet."""

from __future__ import annotations

import numpy as np

from twin.world import SimWorld, pb


def snapshot(world: SimWorld, width: int = 320, height: int = 240,
             distance_m: float = 0.30, yaw_deg: float = 0.0, pitch_deg: float = -5.0,
             target_m: tuple[float, float, float] = (0.0, 0.0, 0.07)) -> np.ndarray:
    """An RGB image (height, width, 3) uint8 of the hand seen from -y (the rolling plane)."""
    c = world.client
    view = pb.computeViewMatrixFromYawPitchRoll(cameraTargetPosition=target_m,
                                                distance=distance_m, yaw=yaw_deg,
                                                pitch=pitch_deg, roll=0.0, upAxisIndex=2,
                                                physicsClientId=c)
    proj = pb.computeProjectionMatrixFOV(fov=45.0, aspect=width / height, nearVal=0.01,
                                         farVal=2.0, physicsClientId=c)
    _, _, rgba, _, _ = pb.getCameraImage(width, height, viewMatrix=view, projectionMatrix=proj,
                                         renderer=pb.ER_TINY_RENDERER, physicsClientId=c)
    return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3]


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
        return snapshot(world, width, height, distance_m=0.25)

    def on_tick(world: SimWorld, k: int, state, phase: int) -> None:
        while len(frames) < len(wanted) and state.time_s >= wanted[len(frames)] - 1e-9:
            frames.append((state.time_s, render(world)))

    def on_finish(world: SimWorld) -> None:
        while len(frames) < len(wanted):
            frames.append((world.time_s, render(world)))

    run_roll(config, procedure or TABLE_I, on_tick=on_tick, on_finish=on_finish)
    return frames
