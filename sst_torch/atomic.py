"""Crash-safe file writes: write a temporary file, fsync it, then ``os.replace``; and the
safe read of the torch files they write.

Use these helpers for anything that a killed process must never leave half-written:
simulation caches, datasets collected over hours, saved models.
"""

from __future__ import annotations

import io
import json
import math
import numbers
import os
import pickle
import tempfile
from pathlib import Path

from .errors import InputDataError

__all__ = [
    "atomic_json_dump", "atomic_torch_save", "atomic_write_bytes", "finite_or_null", "load_torch_file", "unwritable_folder",
]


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


def atomic_write_bytes(data: bytes, path: str | os.PathLike[str]) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, never a part.

    The file gets the mode a plain ``open(path, "wb")`` would give it, ``0o666 & ~umask``,
    not the ``0o600`` of :func:`tempfile.mkstemp`.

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
        os.chmod(tmp, 0o666 & ~_umask())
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


def finite_or_null(obj: object) -> object:
    """``obj`` with every NaN or infinite float (Python or numpy) in its dicts, lists and
    tuples replaced by ``None``, so that it writes as standard JSON."""
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_null(v) for v in obj]
    if isinstance(obj, numbers.Real) and not isinstance(obj, numbers.Integral):  # (numpy floats register as Real)
        value = float(obj)
        return value if math.isfinite(value) else None
    return obj


def atomic_json_dump(
    obj: object, path: str | os.PathLike[str], *, strict: bool = True, indent: int | None = None
) -> None:
    """Atomically write ``obj`` as JSON, with sorted keys.

    Args:
        obj: What to write.
        path: The file.
        strict: Write standard JSON (RFC 8259), which every reader parses: NaN and
            infinities become ``null`` (:func:`finite_or_null`). With ``False`` they are
            written as Python's bare ``NaN`` and ``Infinity`` tokens, which Python's
            ``json`` reads back as floats (the runner's cache, read only by the runner).
        indent: ``json.dumps``'s indent; None writes one line.
    """
    if strict:
        obj = finite_or_null(obj)
    atomic_write_bytes(json.dumps(obj, sort_keys=True, indent=indent, allow_nan=not strict).encode(), path)


def atomic_torch_save(obj: object, path: str | os.PathLike[str]) -> None:
    """Atomically ``torch.save`` ``obj`` (load it back with ``weights_only=True``)."""
    import torch  # (here, not at the top: the runner's workers import this module, and not torch)

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(buf.getvalue(), path)


def load_torch_file(path: str | os.PathLike[str], *, what: str, writer: str) -> object:
    """``torch.load(path, weights_only=True, map_location="cpu")``, with errors that name the file.

    Tensors come back on the CPU whatever device they were saved from, so a model fitted on
    a GPU machine loads on a CPU-only one (move it afterwards if needed).

    Args:
        path: The file.
        what: What the file should hold, for the error, e.g. ``"a saved shape space"``.
        writer: What writes such files, for the error, e.g. ``"ShapeSpace.save"``.

    Raises:
        FileNotFoundError: If there is no file at ``path``.
        InputDataError: If torch cannot read it (not a torch file, truncated, or holding
            objects other than tensors and plain containers).
    """
    import torch

    path = Path(path)
    if path.is_dir():
        raise InputDataError(f"{path} is a folder, not {what}; give the file written by {writer}.")
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except (FileNotFoundError, PermissionError, IsADirectoryError):
        raise
    # (a truncated zip can also raise OSError(EINVAL) from a seek past its end)
    except (pickle.UnpicklingError, EOFError, RuntimeError, KeyError, ValueError, AttributeError, IndexError,
            OSError) as exc:
        detail = (str(exc).strip().splitlines() or [""])[0][:200]
        raise InputDataError(
            f"{path} is not {what}: torch.load could not read it ({type(exc).__name__}: {detail}). "
            f"It may be truncated or another kind of file; write it with {writer}."
        ) from exc


def unwritable_folder(path: str | os.PathLike[str]) -> Path | None:
    """The folder that keeps this process from writing the file ``path``, or None.

    That is the nearest existing folder above ``path`` where no file can be created: no
    write or search permission, or a read-only file system. None where it can, and where a file, not a
    folder, lies above ``path`` (a different error, which the writer names). Checked
    before hours of work, so that they are not lost at the first save."""
    target = Path(os.path.abspath(path))  # (".." collapsed, as the writer's mkdir would see it)
    for folder in target.parents:
        if folder.exists():
            if not folder.is_dir() or os.access(folder, os.W_OK | os.X_OK):
                return None
            return folder
    return None
