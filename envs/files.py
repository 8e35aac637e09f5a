"""Files that envs writes: atomic replacement and the per-user cache folder.

Every file this package writes (demonstrations, mesh decompositions, the convex pieces
PyBullet reads) goes through :func:`atomic_write`: a temporary file in the same folder,
flushed and fsynced, then renamed over the target, so that a reader (another worker
process, or a later run after a crash) sees the old file or the new one, never part of
one, and no temporary file is left behind. The file gets the mode a plain ``open`` would
give it (``0o666 & ~umask``), not the ``0o600`` of :func:`tempfile.mkstemp`.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_write", "default_cache_dir"]


def _umask() -> int:
    """The process's umask, read from ``/proc/self/status`` where there is one (no change, thread-safe).

    Elsewhere it is set and restored, which another thread creating a file at that moment could see.
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


def default_cache_dir() -> Path:
    """``$SST_CACHE_DIR`` (``~`` expanded; empty counts as unset) or ``~/.cache/sst``: where
    decompositions and convex pieces are kept."""
    value = os.environ.get("SST_CACHE_DIR", "").strip()
    return Path(value).expanduser() if value else Path.home() / ".cache" / "sst"


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[Any]], object], *, binary: bool = False) -> None:
    """Call ``write(handle)`` on a temporary file beside ``path``, then rename it to ``path``.

    Args:
        path: The file to (re)place; its folder is created if needed.
        write: Writes the content to the open handle.
        binary: Open the handle in binary mode (else text).
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp_", suffix=os.path.splitext(path)[1])
    try:
        with os.fdopen(fd, "wb" if binary else "w") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    try:  # make the rename itself durable
        dfd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)
