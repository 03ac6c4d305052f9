"""Atomic file writes: what every lensd writer uses.

The daemon hot-loads maps from a watched directory and users drop recordings beside
running tools, so no reader may ever see half a file: bytes go to a hidden temporary file
in the same directory (same filesystem, so the rename is atomic), are fsynced, and only
then renamed over the target; the directory is fsynced so the rename survives a power cut.
A crash leaves at worst a stray ``.<name>.*.tmp``, which the map watcher ignores.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable


def atomic_write(path: str | os.PathLike[str], write: Callable[[BinaryIO], object] | bytes, mode: int = 0o644) -> None:
    """Write ``path`` atomically from ``bytes`` or a ``write(fileobj)`` callback."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            if isinstance(write, (bytes, bytearray, memoryview)):
                f.write(write)
            else:
                write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable where possible
        dfd = os.open(p.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
