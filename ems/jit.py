"""Numba, imported once with the project's threading layer.

Numba's OpenMP layer leaves its threads spinning after each kernel call, which slowed the torch work that
followed in the same process by up to 10x on 2 cores (DP after a study, DQN after tabular runs); the
workqueue layer runs the kernels as fast and sleeps between calls. A user's own choice is kept. Every
module with a Numba kernel (``ems.dp``, ``agents.fused``) imports numba from here.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

import numba  # noqa: E402

__all__ = ["numba"]
