"""Crash-safe file writes: write a temporary file, fsync it, then ``os.replace``.

Use these helpers for anything that a killed process must never leave half-written:
simulation caches, datasets collected over hours, saved models.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path

import torch

__all__ = ["atomic_json_dump", "atomic_torch_save", "atomic_write_bytes"]


def atomic_write_bytes(data: bytes, path: str | os.PathLike[str]) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, never a part.

    Args:
        data: The file's new content.
        path: The destination; its folder is created if missing.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)


def atomic_json_dump(obj: object, path: str | os.PathLike[str]) -> None:
    """Atomically write ``obj`` as JSON (``allow_nan=True``, so NaN costs survive)."""
    atomic_write_bytes(json.dumps(obj, sort_keys=True).encode(), path)


def atomic_torch_save(obj: object, path: str | os.PathLike[str]) -> None:
    """Atomically ``torch.save`` ``obj`` (load it back with ``weights_only=True``)."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(buf.getvalue(), path)
