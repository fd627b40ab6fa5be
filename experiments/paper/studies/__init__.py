"""The paper's study files, E1-E3 (``e1_single.toml``, ``e2_lam.toml``, ``e3_weights.toml``, grids) and E7
(``e7_priced.toml``, named configurations): read by name with :func:`builtin_study`, or given to
``ems sweep --config``."""

from __future__ import annotations

from pathlib import Path

STUDY_DIR = Path(__file__).parent


def builtin_study(name: str):
    """The shipped study file ``name`` (without ``.toml``) as an :class:`experiments.sweeps.study.Study`."""
    from experiments.sweeps.study import load_study

    return load_study(STUDY_DIR / f"{name}.toml")
