"""Run folders: one job at a time in a folder (an ``flock``), never a folder that is not ours, and never a
folder of another kind (a training run, a sweep, a reproduction)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from ems.errors import InputError

RUN_MARKER = ".ems-run"  # in every folder this project writes into; a non-empty folder without it is refused
FOLDER_KINDS = {"training": "ems train", "sweep": "ems sweep", "reproduce": "ems reproduce"}


class RunLock:
    """Exclusive use of a run folder, so two jobs never write into the same one, and no job writes into a
    folder that is not ours.

    The lock is an ``fcntl.flock`` on the folder itself (a descriptor of the directory, held open for the
    job's lifetime), so removing any file in it cannot free it; the kernel releases it when its holder exits
    in any way (SIGKILL included), so there is no stale lock to guess about. ``.lock`` holds the holder's PID,
    for people. A folder that exists, holds files and has neither our marker (``.ems-run``) nor a checkpoint of
    ours is refused untouched; the marker records the folder's ``kind`` (:data:`FOLDER_KINDS`), and a folder of
    another kind is refused too.
    """

    def __init__(self, folder: Path, kind: str = "training"):
        if kind not in FOLDER_KINDS:
            raise ValueError(f"unknown run folder kind {kind!r}")
        self.folder = Path(folder)
        self.kind = kind
        self.path = self.folder / ".lock"
        self._fd: int | None = None
        self._dir_fd: int | None = None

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
            check_kind(self.folder, self.kind)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            dir_fd = os.open(self.folder, os.O_RDONLY | os.O_DIRECTORY)
        except OSError as exc:
            self._fail("cannot write into this folder", exc)
        try:
            fcntl.flock(dir_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(dir_fd)
            self._fail("another job is writing into this folder")
        except OSError as exc:
            os.close(dir_fd)
            self._fail("cannot lock this folder", exc)
        self._dir_fd = dir_fd
        try:
            check_kind(self.folder, self.kind)  # again, now that no other job can be writing it
            self._fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
            os.ftruncate(self._fd, 0)
            os.write(self._fd, str(os.getpid()).encode())  # for people: who holds it
            marker = self.folder / RUN_MARKER
            if read_kind(self.folder) != self.kind:
                marker.write_text(json.dumps({"kind": self.kind}) + "\n", encoding="ascii")
        except IsADirectoryError:
            self.__exit__()
            self._fail(".lock is a folder; remove it")
        except InputError:
            self.__exit__()
            raise
        except OSError as exc:
            self.__exit__()
            self._fail("cannot write into this folder", exc)
        return self

    def __exit__(self, *exc):
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if self._dir_fd is not None:
            os.close(self._dir_fd)  # releases the flock
            self._dir_fd = None
        return False


def read_kind(folder: Path) -> str | None:
    """The kind a run folder's marker records; ``None`` for an empty marker (written before kinds were recorded)
    or none at all, or for a marker that is not ours to read."""
    try:
        text = (Path(folder) / RUN_MARKER).read_text(encoding="ascii")[:4096]
        kind = json.loads(text).get("kind") if text.strip() else None
    except (OSError, ValueError, AttributeError):
        return None
    return kind if kind in FOLDER_KINDS else None


def _guess_kind(folder: Path) -> str | None:
    """The kind of a folder written before kinds were recorded, from what it holds."""
    names = {p.name for p in folder.iterdir()}
    if "checkpoint.pt" in names or "policy.pt" in names:
        return "training"
    if "report.md" in names or "study" in names:
        return "reproduce"
    if "batches" in names or "summary.md" in names:
        return "sweep"
    return None


def check_kind(folder: Path, kind: str, flag: str = "--out") -> None:
    """Refuse, in one line, a run folder that another kind of command wrote (``ems sweep --out`` a training
    folder, ``ems train --resume`` a sweep folder)."""
    folder = Path(folder)
    if not folder.is_dir():
        return
    found = read_kind(folder) or _guess_kind(folder)
    if found is not None and found != kind:
        raise InputError(f"is a {found} folder (written by {FOLDER_KINDS[found]}), not a {kind} folder; "
                         f"{FOLDER_KINDS[kind]} needs its own: choose another {flag}", source=str(folder))


def require_run_folder(folder: Path | None, kind: str = "training") -> None:
    """``--resume`` continues a run: refuse it where ``folder`` is not given, missing, or holds no run of ours, or
    one of another ``kind`` (training, sweep)."""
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
    check_kind(folder, kind)
