"""Atomic file output: write to a temporary file beside the target, then rename over it."""

from __future__ import annotations

import errno
import io
import json
import math
import os
import stat
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()


def atomic_write_bytes(path: str | Path, data: bytes, *, exclusive: bool = False) -> Path:
    """Write ``data`` to a temporary file beside ``path``, then rename it over ``path``.

    A symlink to a regular file is written through (the file it resolves to is replaced, the link stays);
    a dangling symlink and a target that is not a regular file (a device such as ``/dev/null``, a FIFO, a
    folder) are refused: the rename would replace the link or the device node itself, as root. With
    ``exclusive`` the new file is linked into place only if ``path`` still does not exist.
    """
    path = Path(path)
    try:
        is_link = stat.S_ISLNK(os.lstat(path).st_mode)
    except OSError:
        is_link = False
    try:
        mode = os.stat(path).st_mode
    except OSError:
        mode = None  # absent: a new file
    if is_link and mode is None:
        raise OSError(errno.EEXIST, "is a symbolic link to a missing file: not followed, not replaced", str(path))
    if mode is not None and not stat.S_ISREG(mode):
        raise OSError(errno.EEXIST, "exists and is not a regular file (a device, FIFO or folder): not replaced",
                      str(path))
    target = Path(os.path.realpath(path)) if is_link else path
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        os.fchmod(fd, _FILE_MODE)  # mkstemp makes 0600 files; give the usual permissions
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if exclusive:
            _link_new(tmp, target)
        else:
            os.replace(tmp, target)
    except BaseException as exc:
        if os.path.lexists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, BrokenPipeError) and exc.filename is None:
            raise OSError(exc.errno, exc.strerror, str(path)) from None  # say which file could not be written
        raise
    return path


def _link_new(tmp: str, target: Path) -> None:
    """Put ``tmp`` at ``target`` only if nothing is there (a hard link fails on any existing entry)."""
    try:
        os.link(tmp, target)
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
            raise OSError(exc.errno, exc.strerror, str(target)) from None
        if os.path.lexists(target):  # a file system without hard links: check, then rename
            raise OSError(errno.EEXIST, os.strerror(errno.EEXIST), str(target)) from None
        os.replace(tmp, target)
        return
    os.unlink(tmp)


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def finite_json(obj):
    """``obj`` with every float that is NaN or infinite replaced by ``None``: JSON has no NaN (our users'
    parsers reject it), so an undefined figure (an efficiency of a cycle with no energy, say) is ``null``."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    return obj


def dumps(obj, **kwargs) -> str:
    """Strict JSON (:func:`finite_json`, then ``allow_nan=False``) for every ``--json`` output and result file."""
    return json.dumps(finite_json(obj), allow_nan=False, **kwargs)


def atomic_write_json(path: str | Path, obj) -> Path:
    return atomic_write_text(path, dumps(obj, indent=2, sort_keys=True) + "\n")


def atomic_write_torch(path: str | Path, obj) -> Path:
    """``torch.save`` of ``obj`` (tensors and plain data: checkpoints, policies, shards), written atomically."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write_bytes(path, buf.getvalue())


def atomic_savefig(fig, path: str | Path, dpi: int = 120, write=None) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return (write or atomic_write_bytes)(path, buf.getvalue())
