"""The ``ems`` command line: :func:`main`, the entry point (the parser is :mod:`experiments.cli.parser`, each
command's work :mod:`experiments.cli.commands`).

Exit status 0 on success; 2 with one line ``error: ...`` on stderr for bad input or usage, never a
traceback for a user mistake (SPEC 6).

The parser is built from light modules only (no torch, TorchRL, Numba or NumPy): ``--help``, ``--version``
and a usage error answer at once, and a command imports what it needs when it runs.
"""

from __future__ import annotations

import errno
import logging
import os
import sys
import warnings

from ems.errors import InputError, NumericalError
from experiments.cli.parser import COMMANDS, build_parser

__all__ = ["COMMANDS", "build_parser", "main", "resolve_controller", "train_config"]


def __getattr__(name: str):
    # experiments.cli.commands imports torch: its names are read from it on first use
    if name in COMMANDS or name in ("resolve_controller", "train_config"):
        import experiments.cli.commands

        return getattr(experiments.cli.commands, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def main(argv: list[str] | None = None) -> int:
    held: list[warnings.WarningMessage] = []  # warnings of the command, shown after it
    show_held = True
    verbose = False
    try:
        args = build_parser().parse_args(argv)
        verbose = args.verbose
        logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(message)s")
        if sys.stdout is None or getattr(sys.stdout, "closed", False):  # `ems ... >&-`
            raise InputError("stdout is closed; redirect it to a file or to /dev/null instead")
        stdout, sys.stdout = sys.stdout, _NamedStdout(sys.stdout)
        try:
            with warnings.catch_warnings(record=True) as held:
                rc = int(args.func(args) or 0)
            sys.stdout.flush()  # a full disk or a closed pipe on stdout shows here, not at the interpreter's exit
        finally:
            sys.stdout = stdout
        return rc
    except (InputError, NumericalError) as exc:
        # one line for a user's mistake: the warnings its handling raised on the way (NumPy's, torch's) are
        # dropped, or shown after it with --verbose
        print(f"error: {exc}", file=sys.stderr)
        show_held = verbose
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (`ems ... --json | head -c 10`): stop quietly, as Unix tools do
        _silence_stdout()
        return 141
    except OSError as exc:  # a full or read-only disk, a permission, a device: one line, never a traceback
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"error: {where}{exc.strerror or exc}", file=sys.stderr)
        if exc.filename == "stdout":
            _silence_stdout()
        return 2
    finally:
        if show_held:
            for w in held:
                warnings.showwarning(w.message, w.category, w.filename, w.lineno, w.file, w.line)


class _NamedStdout:
    """stdout whose write errors name it (``error: stdout: No space left on device``); a closed pipe stays a
    :class:`BrokenPipeError`, which :func:`main` turns into a quiet exit."""

    def __init__(self, stream):
        self._stream = stream

    def _call(self, method, *args):
        try:
            return getattr(self._stream, method)(*args)
        except BrokenPipeError:
            raise
        except OSError as exc:
            raise OSError(exc.errno, exc.strerror, "stdout") from None
        except ValueError:  # closed under the command (``sys.stdout.close()``)
            if getattr(self._stream, "closed", False):
                raise OSError(errno.EBADF, os.strerror(errno.EBADF), "stdout") from None
            raise

    def write(self, text):
        return self._call("write", text)

    def flush(self):
        return self._call("flush")

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _silence_stdout() -> None:
    """Point the process's stdout at /dev/null, so that the interpreter's own flush at exit cannot fail again
    (only when stdout is the process's own: a caller that replaced ``sys.stdout`` keeps its stream)."""
    if sys.stdout is not sys.__stdout__:
        return
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass
