"""Run folders: one job at a time in a folder (an ``flock``), and never a folder that is not ours."""

from __future__ import annotations

import os
from pathlib import Path

from ems.errors import InputError

RUN_MARKER = ".ems-run"  # in every folder this project writes into; a non-empty folder without it is refused


class RunLock:
    """Exclusive use of a run folder, so two jobs never write into the same one, and no job writes into a
    folder that is not ours.

    The lock is an ``fcntl.flock`` on the persistent file ``.lock``: the kernel releases it when its holder
    exits in any way (SIGKILL included), so there is no stale lock to guess about. A folder that exists,
    holds files and has neither our marker (``.ems-run``) nor a checkpoint of ours is refused untouched.
    """

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.path = self.folder / ".lock"
        self._fd: int | None = None

    def _fail(self, message: str, exc: OSError | None = None):
        why = f" ({exc.strerror or exc.__class__.__name__})" if exc is not None else ""
        raise InputError(message + why, source=str(self.folder)) from None

    def __enter__(self):
        import fcntl

        if self.folder.exists() and not self.folder.is_dir():
            self._fail("is not a folder")
        if self.folder.is_dir():
            try:
                names = {p.name for p in self.folder.iterdir()}
            except OSError as exc:
                self._fail("cannot read this folder", exc)
            if names - {".lock"} and not names & {RUN_MARKER, "checkpoint.pt"}:
                self._fail("holds files and is not a run folder of ours (no .ems-run marker): choose a new or "
                           "empty folder")
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
        except IsADirectoryError:
            self._fail(".lock is a folder; remove it")
        except OSError as exc:
            self._fail("cannot write into this folder", exc)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            self._fail("another job is writing into this folder")
        except OSError as exc:
            os.close(fd)
            self._fail("cannot lock this folder", exc)
        self._fd = fd
        try:
            os.ftruncate(fd, 0)
            os.write(fd, str(os.getpid()).encode())  # for people: who holds it
            (self.folder / RUN_MARKER).touch()
        except OSError as exc:
            self.__exit__()
            self._fail("cannot write into this folder", exc)
        return self

    def __exit__(self, *exc):
        if self._fd is not None:
            os.close(self._fd)  # releases the flock; the file stays (unlinking it would race a new holder)
            self._fd = None
        return False


def require_run_folder(folder: Path | None) -> None:
    """``--resume`` continues a run: refuse it where ``folder`` is not given, missing, or holds no run of ours."""
    if folder is None:
        raise InputError("continues the run in --out; give --out, the run folder to continue", field="--resume")
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("--resume continues a run, and there is no run folder here; drop --resume to start a "
                         "new run", source=str(folder))
    names = {p.name for p in folder.iterdir()}
    if not names & {RUN_MARKER, "checkpoint.pt"}:
        raise InputError("--resume continues a run, and this folder holds none of ours (no .ems-run marker or "
                         "checkpoint); drop --resume to start a new run", source=str(folder))
