"""Datasets of rolls: the generator's driver (:mod:`augment.generate`), its rolls and shard
files (:mod:`augment.simulate`), its Ray backend (:mod:`augment.ray_backend`) and errors
(:mod:`augment.errors`), snapshot strips of stored rolls (:mod:`augment.snapshots`), the layout
(:mod:`augment.layout`) and whole-dataset reading (:mod:`augment.dataset`), and streaming at
scale (:func:`open_dataset`, :mod:`augment.reader`). Imported lazily: ``import augment`` loads
nothing else."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from augment.reader import Dataset, Selection, open_dataset

__all__ = ["Dataset", "Selection", "open_dataset"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from augment import reader

        return getattr(reader, name)
    raise AttributeError(f"module 'augment' has no attribute {name!r}")
