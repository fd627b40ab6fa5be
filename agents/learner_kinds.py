"""What an ensemble member is, typed: its kind (a Q-table or a DQN) and the schedule it explores by.

A learner is named on the command line, in study files and in ``config.json`` as text: ``exd``, ``sbd``,
``rbd``, ``constant:EPS`` (tabular learners), ``dqn`` or ``dqn:SCHEDULE`` (a DQN exploring by that schedule;
``dqn`` explores by exd). :meth:`Learner.parse` reads that text once; everything downstream asks the typed value
(``learner.kind``, ``learner.schedule``) instead of taking the name apart again. The module loads no torch: the
command line's parser uses it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from ems.errors import InputError

DQN_PREFIX = "dqn:"


class LearnerKind(enum.StrEnum):
    """The two kinds of member. A ``str``, so the kinds read and serialise as their names."""

    TABULAR = "tabular"
    DQN = "dqn"


@dataclass(frozen=True)
class Learner:
    """One ensemble member: its ``kind`` and the text of its exploration schedule (``exd``, ``constant:0.1``, ...;
    checked by :meth:`agents.schedules.ScheduleSpec.parse` when the configuration is validated)."""

    kind: LearnerKind
    schedule: str

    @classmethod
    def parse(cls, name: str) -> Learner:
        """The learner a name stands for (the spellings in the module docstring)."""
        if not isinstance(name, str) or not name:
            raise InputError(f"a learner is named by text such as exd or dqn:sbd, got {name!r}", field="learners")
        if name == "dqn":
            return cls(LearnerKind.DQN, "exd")
        if name.startswith(DQN_PREFIX):
            return cls(LearnerKind.DQN, name[len(DQN_PREFIX):])
        return cls(LearnerKind.TABULAR, name)

    @property
    def name(self) -> str:
        """The text this learner is written as (``parse(learner.name) == learner``)."""
        return self.schedule if self.kind is LearnerKind.TABULAR else f"{DQN_PREFIX}{self.schedule}"


def parse_learners(names) -> tuple[Learner, ...]:
    """Every name of a configuration's ``learners``, parsed (the one place learner names are read)."""
    return tuple(Learner.parse(n) for n in names)


def stretches(kinds) -> list[tuple[LearnerKind, int, int]]:
    """``(kind, start, stop)`` of each run of consecutive members of one kind: the ensemble's groups (tabular
    members of a stretch share one table, DQN members one loss), as the trainer builds them and policy files
    store them."""
    out: list[tuple[LearnerKind, int, int]] = []
    for i, kind in enumerate(kinds):
        if out and out[-1][0] == kind:
            out[-1] = (kind, out[-1][1], i + 1)
        else:
            out.append((LearnerKind(kind), i, i + 1))
    return out
