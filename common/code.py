"""Digests of the project's own code: what a result was computed by."""

from __future__ import annotations

import hashlib
import importlib
from pathlib import Path

_SOURCES: dict[str, str] = {}


def package_digest(pkg: str) -> str:
    """The sha256 of a project package's sources (its .py and .urdf files, by relative path),
    computed once per process."""
    if pkg not in _SOURCES:
        root = Path(importlib.import_module(pkg).__file__).parent
        h = hashlib.sha256()
        for path in sorted(root.rglob("*")):
            if path.suffix in (".py", ".urdf") and "__pycache__" not in path.parts:
                h.update(path.relative_to(root).as_posix().encode() + b"\0")
                h.update(path.read_bytes() + b"\0")
        _SOURCES[pkg] = h.hexdigest()
    return _SOURCES[pkg]


def code_digest(packages: tuple[str, ...]) -> str:
    """One short digest of several packages' sources."""
    h = hashlib.sha256()
    for pkg in packages:
        h.update(pkg.encode() + b"\0" + package_digest(pkg).encode() + b"\0")
    return h.hexdigest()[:16]


def modules_digest(modules: tuple[str, ...], extra: str = "") -> str:
    """One short digest of the sources of several modules (their files, by module name), and
    ``extra`` (library versions, say): for a result that depends on a few modules only."""
    h = hashlib.sha256()
    for name in modules:
        path = Path(importlib.import_module(name).__file__)
        h.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(extra.encode())
    return h.hexdigest()[:16]
