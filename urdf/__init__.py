"""E-TRoll descriptions: the documented dimensions (:mod:`urdf.spec`) and the URDFs generated
from them (:mod:`urdf.build`). :func:`path` finds a generated file whether the package is
installed editable or not."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from urdf.spec import PrismSpec


def path(name: str) -> Path:
    """Absolute path of a generated description, e.g. ``path("etroll.urdf")``."""
    p = Path(str(files("urdf").joinpath(name)))
    if not p.exists():
        raise FileNotFoundError(f"no generated description {name!r} in {p.parent}")
    return p


def object_urdf_path(obj: PrismSpec) -> Path:
    """The URDF of ``obj``: the committed file for a built-in object (no generator imported),
    else one generated on demand by :mod:`urdf.build` into a per-spec cache directory (a
    user-supplied prism)."""
    from urdf.spec import ALL_OBJECTS

    if ALL_OBJECTS.get(obj.name) == obj:
        return path(f"{obj.name}.urdf")
    from urdf.build import generated_object_urdf

    return generated_object_urdf(obj)
