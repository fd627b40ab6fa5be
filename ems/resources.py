"""Memory preflight: an estimate of what a command will allocate, checked before any work starts.

A size that parses but cannot fit (10^9 runs, a DP grid step of 1e-9, a huge replay buffer) would otherwise
end in an allocation traceback, or in the kernel's out-of-memory killer minutes into the work. Each command
that allocates in proportion to its inputs adds up its large arrays (:class:`Need`) and calls
:func:`require`, which compares the total with the memory the machine has available now and refuses with
one ``error:`` line naming the input to blame, the largest item and both figures, e.g.
``--runs 1000000000: the Q-tables alone need 88 GB; this machine has 21 GB available``.

The estimates count the arrays that grow with the inputs (tables, buffers, histories, grids), not the
interpreter or the libraries: they are a floor, so a refusal is always sound, and ``--force`` (where a
command offers it) skips the check for a user who knows the machine better (swap, overcommit).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from ems.errors import InputError

HEADROOM = 0.9  # [decision] refuse when the arrays alone would take more than 90 % of the available memory


@dataclass(frozen=True)
class Need:
    """One large allocation: what it is, its size, and the input (a flag or field) that drives it."""

    what: str  # e.g. "the Q-tables"
    nbytes: float
    culprit: str  # e.g. "--runs 1000000000"


def available_memory_bytes() -> int:
    """Memory available to a new allocation now (Linux ``MemAvailable``; physical memory elsewhere)."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 1 << 62  # unknown: never refuse on a guess


def format_bytes(n: float) -> str:
    """``8.8 TB``, ``21 GB``, ``512 MB``: decimal units, two significant figures (three below 10)."""
    for unit, scale in (("EB", 1e18), ("PB", 1e15), ("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            v = n / scale
            return f"{v:.1f} {unit}" if v < 10 else f"{v:.0f} {unit}"
    return f"{n:.0f} B"


def require(needs: list[Need], *, force: bool = False, available: int | None = None,
            force_flag: str | None = "--force") -> None:
    """Refuse (``InputError``) when the arrays of ``needs`` would not fit in the available memory."""
    if force or not needs:
        return
    total = sum(n.nbytes for n in needs)
    avail = available_memory_bytes() if available is None else available
    if total <= HEADROOM * avail:
        return
    big = max(needs, key=lambda n: n.nbytes)
    need = "need" if big.what.endswith("s") else "needs"
    share = (f"{big.what} alone {need} {format_bytes(big.nbytes)}" if big.nbytes >= 0.5 * total
             else f"{big.what} {need} {format_bytes(big.nbytes)} of {format_bytes(total)} in all")
    hint = f" (at your own risk: {force_flag})" if force_flag else ""
    raise InputError(f"{big.culprit}: {share}; this machine has {format_bytes(avail)} available{hint}")
