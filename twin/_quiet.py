"""Silence C-level output while importing pybullet (it prints a build-time banner on stderr),
so that ``--json`` output and one-line error messages stay clean."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator


@contextlib.contextmanager
def quiet_fds() -> Iterator[None]:
    """Point file descriptors 1 and 2 at /dev/null for the duration of the block."""
    fds = []
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
            fds.append(stream.fileno())
        except (AttributeError, OSError, ValueError):  # not a real file (e.g. captured)
            pass
    saved = [os.dup(fd) for fd in fds]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(null, fd)
        yield
    finally:
        for fd, s in zip(fds, saved, strict=True):
            os.dup2(s, fd)
            os.close(s)
        os.close(null)
