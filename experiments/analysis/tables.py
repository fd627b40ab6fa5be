"""Markdown tables: the one builder of every table the project prints or writes (reports, ``ems`` commands,
sweep summaries, the benchmark, notebooks)."""

from __future__ import annotations


def md_table(headers: list[str], rows: list[list]) -> str:
    """A GitHub Markdown table: one header row, then one row per entry (cells formatted with ``str``; a ``None``
    cell is left blank)."""
    def line(cells) -> str:
        return "|" + "|".join(" " if c is None else f" {c} " for c in cells) + "|"

    return "\n".join([line(headers), "|" + "---|" * len(headers), *(line(row) for row in rows)])
