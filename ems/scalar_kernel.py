"""The scalar simulator's loop (:func:`ems.scalar_loop.run_cycles`) compiled with Numba, its twins compiled for
inlining and the DP replay's lookahead (:func:`ems.dp_replay.lookahead_choice`) in place of the stand-in."""

from __future__ import annotations

from ems import dp, dp_replay, physics_scalar, physics_scalar64, scalar_loop
from ems.jit import numba as nb
from ems.jit import stamp_dependencies, with_globals

_flow64 = nb.njit(inline="always")(physics_scalar64.flow64)
_point_tables64 = nb.njit(inline="always")(physics_scalar64.point_tables64)

_budget_factor = nb.njit(inline="always")(with_globals(scalar_loop._budget_factor, point_tables64=_point_tables64))

run_cycles = nb.njit(cache=True, nogil=True)(with_globals(
    scalar_loop.run_cycles, flow64=_flow64, point_tables64=_point_tables64,
    lookahead_choice=dp_replay.lookahead_choice, _budget_factor=_budget_factor))

stamp_dependencies((run_cycles,), (scalar_loop, physics_scalar, physics_scalar64, dp, dp_replay))
