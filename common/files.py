"""Output files: checked before the computation, written atomically, regular files only.

A user's output path may be new, or an existing regular file (replaced atomically: written to a
temporary file in the same directory, fsynced and renamed over it). A symlink is followed to its
target, which must itself be a regular file or new. Devices, fifos, sockets and directories are
refused with one clear message and never replaced.
"""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any


class OutputError(OSError):
    """An output path that cannot or must not be written; the message is one line."""


def check_output(path: str | os.PathLike[str], *, force: bool = True) -> Path:
    """Check that ``path`` may be written, before any work is done, and return the path that
    will really be written (a symlink resolved to its target).

    Raises :class:`OutputError` for a directory, a device, a fifo or a socket, a missing or
    unwritable parent directory, an unwritable file, and (with ``force=False``) an existing file.
    """
    p = Path(path)
    if str(path) == "":
        raise OutputError("empty output path")
    if p.is_symlink():
        p = Path(os.path.realpath(p))
    try:
        st = os.stat(p)
    except FileNotFoundError:
        st = None
    except OSError as e:
        raise OutputError(f"{path}: {e.strerror}") from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{path} is a directory")
        if not stat.S_ISREG(st.st_mode):
            raise OutputError(f"{path} is not a regular file (a device, fifo or socket); "
                              "refusing to replace it")
        if not force:
            raise OutputError(f"{path} exists; pass --force to replace it")
        if not os.access(p, os.W_OK):
            raise OutputError(f"{path} is not writable")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise OutputError(f"directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"directory {parent} is not writable")
    # /proc, /sys and the like accept no new files although access() says yes: try one.
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".probe", dir=parent)
    except OSError as e:
        raise OutputError(f"cannot create files in {parent}: {e.strerror}") from None
    os.close(fd)
    os.unlink(probe)
    return p


def check_output_dir(path: str | os.PathLike[str], names: Iterable[str] = (), *,
                     force: bool = True) -> Path:
    """Check, before any work and without creating anything, that the directory ``path`` may
    receive the files ``names``: an existing directory whose files ``names`` pass
    :func:`check_output`, or a new one whose nearest existing ancestor is a directory where
    directories can be created. Raises :class:`OutputError`."""
    d = Path(path)
    if str(path) == "":
        raise OutputError("empty output directory")
    if d.exists() or d.is_symlink():
        if not d.is_dir():
            raise OutputError(f"{path} exists and is not a directory")
        for name in names:
            check_output(d / name, force=force)
        return d
    ancestor = d.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputError(f"{ancestor} is not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise OutputError(f"directory {ancestor} is not writable")
    try:  # /proc and the like refuse new entries although access() says yes: try one
        probe = tempfile.mkdtemp(prefix=f".{d.name}.", suffix=".probe", dir=ancestor)
    except OSError as e:
        raise OutputError(f"cannot create directories in {ancestor}: {e.strerror}") from None
    os.rmdir(probe)
    return d


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: Every file this process has written through :func:`write_atomically`, resolved, in order
#: (what an interrupted command reports as written: :func:`common.cli.interrupted_outputs`).
WRITTEN: list[Path] = []


def write_atomically(path: str | os.PathLike[str], fill: Callable[[str], Any], *,
                     force: bool = True) -> Path:
    """Create or replace the regular file at ``path`` through ``fill(tmp_path)``, which writes the
    whole content to ``tmp_path``. The temporary file lives beside the target, is fsynced and
    renamed into place, so a crash never leaves a half-written file; it gets the permissions a
    new file would get under the umask (0666 & ~umask), or the replaced file's mode."""
    p = check_output(path, force=force)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    os.close(fd)
    try:
        fill(tmp)
        try:
            mode = stat.S_IMODE(os.stat(p).st_mode)
        except FileNotFoundError:
            mode = 0o666 & ~_umask()
        os.chmod(tmp, mode)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)  # the data are on disk before the name points at them
        finally:
            os.close(fd)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    WRITTEN.append(p.resolve())
    return p


def write_hdf5_atomically(path: str | os.PathLike[str], fill: Callable[[Any], None], *,
                          force: bool = True, libver: Any = None) -> Path:
    """:func:`write_atomically` for an HDF5 file: ``fill(h5py.File)`` (``libver``: h5py's file
    format bounds, default the most compatible)."""
    import h5py

    def _fill(tmp: str) -> None:
        with h5py.File(tmp, "w", libver=libver) as f:
            fill(f)

    return write_atomically(path, _fill, force=force)


def write_text_atomically(path: str | os.PathLike[str], text: str, *, force: bool = True) -> Path:
    return write_atomically(path, lambda tmp: Path(tmp).write_text(text), force=force)


def input_problem(path: str | os.PathLike[str]) -> str | None:
    """Why ``path`` cannot be read as an input file, in words (None: it can be opened): it
    must exist, be a regular file (a fifo would block its reader for ever, a directory or a
    device is not data) and be readable."""
    p = os.fspath(path)
    if not os.path.exists(p):
        return "no such file"
    if os.path.isdir(p):
        return "a directory, not a file"
    if not os.path.isfile(p):
        return "not a regular file (a fifo, socket or device)"
    if not os.access(p, os.R_OK):
        return "permission denied"
    return None


def open_hdf5(path: str | os.PathLike[str], error: type[Exception] = ValueError) -> Any:
    """Open an HDF5 file for reading (an ``h5py.File``), or raise ``error`` in one line saying
    why not: :func:`input_problem`, or "not an HDF5 file (truncated or foreign)". The one
    open-and-check of every reader of the project's HDF5 files."""
    import errno

    import h5py

    why = input_problem(path)
    if why is None:
        try:
            return h5py.File(path, "r")
        except OSError as e:
            why = ("permission denied" if isinstance(e, PermissionError)
                   or e.errno == errno.EACCES else "not an HDF5 file (truncated or foreign)")
    raise error(f"{os.fspath(path)}: {why}")
