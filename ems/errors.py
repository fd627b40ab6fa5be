"""The one exception type for a user's mistake: it names where the problem is."""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input (file, config field or flag). The command line turns it into ``error: ...`` and exit 2.

    ``where`` parts are joined in order, e.g. ``my.csv, line 12, column 'speed_mps'``.
    """

    def __init__(self, message: str, *, source: str | None = None, line: int | None = None,
                 column: str | None = None, field: str | None = None):
        self.message = message
        self.source = source
        self.line = line
        self.column = column
        self.field = field
        super().__init__(self.__str__())

    def __str__(self) -> str:
        where = []
        if self.source is not None:
            where.append(str(self.source))
        if self.line is not None:
            where.append(f"line {self.line}")
        if self.column is not None:
            where.append(f"column '{self.column}'")
        if self.field is not None:
            where.append(f"field '{self.field}'")
        prefix = ", ".join(where)
        return f"{prefix}: {self.message}" if prefix else self.message


class NumericalError(RuntimeError):
    """A NaN or infinity appeared in a step. Names the run, the step and the quantity."""

    def __init__(self, run: int, step: int, quantity: str, episode: int | None = None, seed: int | None = None):
        self.run, self.step, self.quantity, self.episode, self.seed = run, step, quantity, episode, seed
        where = (f"run {run}" + (f" (seed {seed})" if seed is not None else "")
                 + (f", episode {episode}" if episode is not None else "") + f", step {step}")
        super().__init__(f"numerical failure at {where}: {quantity} is not finite (NaN or infinity); "
                         "the run was stopped before it could spread into tables and reports")


MiB = 1024 * 1024


def check_input_file(path, *, max_bytes: int, what: str = "file") -> None:
    """Refuse, before any read, an input that is not a regular file or is larger than ``max_bytes``.

    A character device (``/dev/zero``), a FIFO or a socket would hang a reader or feed it without end, and a
    symlink to one is followed and judged by its target; a directory or a missing path is named as such.
    """
    import os
    import stat

    src = str(path)
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise InputError(f"no such {what}", source=src) from None
    except OSError as exc:
        raise InputError(f"cannot read the {what} ({exc.strerror or exc.__class__.__name__})", source=src) from None
    mode = info.st_mode
    if not stat.S_ISREG(mode):
        kind = ("a directory" if stat.S_ISDIR(mode) else "a character device" if stat.S_ISCHR(mode)
                else "a block device" if stat.S_ISBLK(mode) else "a FIFO (named pipe)" if stat.S_ISFIFO(mode)
                else "a socket" if stat.S_ISSOCK(mode) else "not a regular file")
        raise InputError(f"expected a regular {what}, found {kind}", source=src)
    if info.st_size > max_bytes:
        raise InputError(f"the {what} is {info.st_size / MiB:.1f} MiB, above the {max_bytes / MiB:.0f} MiB limit "
                         "for this kind of input", source=src)
