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
