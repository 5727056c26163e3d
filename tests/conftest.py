"""Shared fixtures: simulated rolls are cached per session (each costs ~1 s)."""

from __future__ import annotations

import functools

import pytest

from twin.procedure import PALM_STUDY, TABLE_I
from twin.roll import RollConfig, run_roll


@functools.cache
def cached_roll(object_name: str, palm: str = "dynamic", study: bool = False, x0_m: float = 0.0,
                angle0_rad: float = 0.0):
    cfg = RollConfig(object_name, palm=palm, x0_m=x0_m, angle0_rad=angle0_rad)
    return run_roll(cfg, PALM_STUDY if study else TABLE_I)


@pytest.fixture(scope="session")
def roll_of():
    return cached_roll
