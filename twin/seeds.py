"""Where a roll's randomness comes from (engine-free): explicit, seeded generators only."""

from __future__ import annotations

import numpy as np


def roll_streams(seed: int, index: int = 0) -> tuple[np.random.SeedSequence, ...]:
    """The independent random streams of roll ``index`` of ``seed``: (pose and physics
    parameters, sensor-unit variation, sensor noise). ``etroll roll --seed S --index I`` and roll
    I of ``etroll augment --seed S`` draw from the same streams, so they give the same roll."""
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be >= 0, got {seed}, {index}")
    return tuple(np.random.SeedSequence([seed, index]).spawn(3))
