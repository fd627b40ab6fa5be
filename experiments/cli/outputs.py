"""The files a command writes where its user says (``--trace``, ``--plot``, ``export --out``): all of them
checked before any work, each written atomically, none over something the command does not own.

A target is refused, in one ``error:`` line naming it (exit 2), when it is a device, FIFO, socket or
folder (a symlink judged by what it points to), a dangling or unresolvable symlink, an input of the same
command, another of its outputs or its own stdout/stderr (the same path or the same inode), or an
existing regular file without ``--overwrite``. A symlink to a regular file is written through: the file
it resolves to is replaced atomically and the link stays a link.

[decision] Devices and FIFOs are refused, not written to directly: ``--trace /dev/stdout`` would mix the
trace with the command's own output, and a rename must never replace a device node. Run folders
(``runs/...``) are the project's own and are written by :mod:`experiments.training.io` directly.
"""

from __future__ import annotations

import os
import stat
import sys
from pathlib import Path

from ems.errors import InputError
from experiments.training.io import atomic_write_bytes

_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"))


def shown(path) -> str:
    """``path`` for a one-line message: control and unprintable characters escaped (``\\n``)."""
    return "".join(c if c.isprintable() else ascii(c)[1:-1] for c in str(path))


def _kind(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "a special file")


def input_file(spec: str | Path | None, policy: bool = False) -> Path | None:
    """The file behind an input argument (a cycle path; with ``policy`` a ``PATH[@RUN]``, a folder meaning
    its ``policy.pt``), or ``None`` for a built-in name or a missing path (the command refuses that itself)."""
    if spec is None:
        return None
    path = Path(str(spec).partition("@")[0] if policy else spec)
    if policy and path.is_dir():
        path = path / "policy.pt"
    return path if path.is_file() else None


def policy_input(controller: str | None) -> Path | None:
    """The policy file of a ``policy:PATH[@RUN]`` controller spec."""
    if not controller or not controller.startswith("policy:"):
        return None
    return input_file(controller[len("policy:"):], policy=True)


class Outputs:
    """The user-named outputs of one command. :meth:`claim` each (before the work), then :meth:`write`."""

    def __init__(self, *, overwrite: bool = False, inputs: list[tuple[str, Path | None]] = ()):
        """``inputs``: ``(flag, file)`` pairs of the command's input files (``None`` for none)."""
        self.overwrite = overwrite
        self._inputs = [(flag, Path(p), os.stat(p)) for flag, p in inputs if p is not None]
        self._claimed: dict[Path, tuple[str, Path, os.stat_result | None]] = {}  # given path -> flag, target

    def claim(self, path: str | Path, flag: str) -> Path:
        """Check ``path`` as the output of ``flag``; raise :class:`InputError` where it may not be written."""
        path = Path(path)
        fail = lambda message: InputError(message, source=shown(path), field=flag)  # noqa: E731
        try:
            link = stat.S_ISLNK(os.lstat(path).st_mode)
        except OSError:
            link = False  # absent, or not reachable (a file as a folder): the write names it
        try:
            info = os.stat(path)
        except FileNotFoundError:
            if link:
                raise fail(f"is a symbolic link to a missing file ({shown(os.readlink(path))}); not followed") from None
            info = None
        except OSError as exc:
            if link:
                raise fail(f"is a symbolic link that cannot be resolved ({exc.strerror})") from None
            info = None
        target = Path(os.path.realpath(path))
        if info is not None:
            if not stat.S_ISREG(info.st_mode):
                raise fail(f"is {_kind(info.st_mode)}, not a regular file; not replaced")
            if link and not (target.exists() and os.path.samestat(os.stat(target), info)):
                raise fail("is a symbolic link whose target cannot be named; not followed")
            for other, src, known in self._inputs:
                if os.path.samestat(info, known):
                    raise fail(f"is an input of this command ({other} {shown(src)}); not overwritten")
            for name, stream in (("stdout", sys.stdout), ("stderr", sys.stderr)):
                try:
                    same = os.path.samestat(info, os.fstat(stream.fileno()))
                except (AttributeError, OSError, ValueError):
                    same = False
                if same:
                    raise fail(f"is this command's {name}; give the file its own path")
        for given, (other, known, known_info) in self._claimed.items():
            if known == target or (info is not None and known_info is not None
                                   and os.path.samestat(info, known_info)):
                raise fail(f"is also this command's {other} output ({shown(given)}); give each output its own path")
        if info is not None and not self.overwrite:
            raise fail("exists; add --overwrite to replace it")
        self._claimed[path] = (flag, target, info)
        return path

    def write(self, path: str | Path, data: bytes | str) -> Path:
        """Write ``data`` to the claimed ``path`` atomically (through a symlink to its regular file); a path
        that appeared since its claim is not replaced without ``--overwrite``."""
        path = Path(path)
        if path not in self._claimed:
            raise ValueError(f"{path} was not claimed")  # a programming error, not a user's
        _, target, info = self._claimed[path]
        atomic_write_bytes(target if info is not None else path, data.encode("utf-8") if isinstance(data, str)
                           else data, exclusive=info is None)
        return path
