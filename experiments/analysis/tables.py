"""Markdown tables for reports, README sections and notebooks."""

from __future__ import annotations


def md_table(headers: list[str], rows: list[list]) -> str:
    """A GitHub Markdown table: one header row, then one row per entry (cells formatted with ``str``)."""
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)
