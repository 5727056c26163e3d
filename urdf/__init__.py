"""E-TRoll descriptions: the documented dimensions (:mod:`urdf.spec`) and the URDFs generated
from them (:mod:`urdf.build`). :func:`path` finds a generated file whether the package is
installed editable or not."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path


def path(name: str) -> Path:
    """Absolute path of a generated description, e.g. ``path("etroll.urdf")``."""
    p = Path(str(files("urdf").joinpath(name)))
    if not p.exists():
        raise FileNotFoundError(f"no generated description {name!r} in {p.parent}")
    return p
