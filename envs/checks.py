"""The inputs of the three envs (Gymnasium, its vector env, TorchRL), checked in one place with one message each.

Every refusal is an :class:`~ems.errors.InputError` (a ``ValueError``) naming its field, so the same bad value
gets the same words from every env. Rules:

* ``soc0``: a finite real number in :data:`SOC_RANGE`, or one per vehicle; no bool, no string.
* ``cycle_offset``: a whole number of steps (any sign, it wraps), or one per vehicle.
* an action: a whole number in ``0 .. n_actions - 1``: a Python int, a NumPy or torch integer scalar or 0-d
  array. Floats are refused even when integral (``2.0``), as Gymnasium's ``Discrete.contains`` does; so are
  bools and strings: truncating ``2.7`` to level 2 would hide the caller's mistake.
* reset options: the env's known keys only.
* ``num_envs``: a whole number >= 1 (no bool, no ``2.5``).
"""

from __future__ import annotations

import operator
from collections.abc import Mapping

import numpy as np
import torch

from ems.errors import InputError

# The SoC the physics allows: the cell tables of ems.params.BatteryParams span SoC 0..1, ems.physics clamps the
# next SoC to [0, 1], and the observation spaces bound it there.
SOC_RANGE = (0.0, 1.0)
RESET_OPTIONS = ("soc0", "cycle_offset")  # the vector env also takes "reset_mask"


def _show(value) -> str:
    """``repr`` of a value, as a Python scalar where it is a 0-d array or tensor (``2.7``, not ``tensor(2.7000)``),
    kept short."""
    if isinstance(value, (torch.Tensor, np.ndarray, np.generic)) and np.ndim(value) == 0:
        value = value.item()
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _kind(value) -> str:
    """NumPy's kind letter of a scalar or array: ``b`` bool, ``i``/``u`` integer, ``f`` float, else other."""
    if isinstance(value, torch.Tensor):
        d = value.dtype
        return "b" if d == torch.bool else "c" if d.is_complex else "f" if d.is_floating_point else "i"
    if isinstance(value, (np.ndarray, np.generic)):
        return value.dtype.kind
    return "b" if isinstance(value, bool) else "i" if isinstance(value, int) else "f" if isinstance(
        value, float) else "O"


def _array(value) -> np.ndarray | None:
    """``value`` as a NumPy array, ``None`` where it is none (a string, a ragged list, an object)."""
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu()
        return (t.double() if t.dtype.is_floating_point else t).numpy()  # bfloat16 has no NumPy twin
    if isinstance(value, (str, bytes)):
        return None
    try:
        a = np.asarray(value)
    except (ValueError, TypeError):
        return None
    return a if a.dtype.kind in "biuf" else None


def _per_vehicle(a: np.ndarray, n: int, field: str) -> np.ndarray:
    flat = a.reshape(-1)
    if flat.size not in (1, n):
        raise InputError(f"expected one value or {n}, got {flat.size}", field=field)
    return flat


def soc0_values(value, n: int = 1) -> np.ndarray:
    """The initial SoC of ``n`` vehicles (float64 ``[n]``, fraction) from one number or one per vehicle."""
    a = _array(value)
    lo, hi = SOC_RANGE
    if a is None or a.dtype.kind not in "iuf":
        raise InputError(f"initial SoC must be a number in [{lo:g}, {hi:g}], got {_show(value)}", field="soc0")
    a = _per_vehicle(a, n, "soc0")
    bad = np.flatnonzero(~((a >= lo) & (a <= hi)))  # NaN-safe
    if bad.size:
        i = int(bad[0])
        where = f" (vehicle {i})" if a.size > 1 else ""
        raise InputError(f"initial SoC must lie in [{lo:g}, {hi:g}], got {a[i].item()!r}{where}", field="soc0")
    return np.broadcast_to(a.astype(np.float64), (n,)).copy()


def offset_values(value, n: int = 1) -> np.ndarray:
    """The cycle offsets (steps, int64 ``[n]``) of ``n`` vehicles from one whole number or one per vehicle."""
    a = _array(value)
    if a is None or a.dtype.kind not in "iu":
        raise InputError(f"cycle offset must be a whole number of steps, got {_show(value)}", field="cycle_offset")
    return np.broadcast_to(_per_vehicle(a, n, "cycle_offset").astype(np.int64), (n,)).copy()


def mask_values(value, n: int) -> np.ndarray:
    """A reset mask: bool ``[n]`` from one bool or one per vehicle."""
    a = _array(value)
    if a is None or a.dtype.kind != "b":
        raise InputError(f"reset mask must be booleans, got {_show(value)}", field="reset_mask")
    return np.broadcast_to(_per_vehicle(a, n, "reset_mask"), (n,)).copy()


def _bad_action(value, n_actions: int, where: str = "") -> InputError:
    return InputError(f"action {_show(value)}{where} is not in 0..{n_actions - 1} (an EGU level index, a whole "
                      "number)", field="action")


def action_index(action, n_actions: int) -> int:
    """One vehicle's action as a Python int in ``0 .. n_actions - 1``."""
    if _kind(action) in "iu" and np.ndim(action) == 0:
        a = operator.index(action)
        if 0 <= a < n_actions:
            return a
    raise _bad_action(action, n_actions)


def action_indices(actions, n_actions: int, n: int) -> np.ndarray:
    """The actions of ``n`` vehicles (int64 ``[n]``), one each."""
    a = actions.detach().cpu().numpy() if isinstance(actions, torch.Tensor) else np.asarray(actions)
    if a.shape != (n,):
        raise InputError(f"actions of shape {a.shape} are not in the action space: expected one per vehicle, "
                         f"shape ({n},)", field="action")
    i = 0
    if a.dtype.kind in "iu":
        bad = np.flatnonzero((a < 0) | (a >= n_actions))
        if not bad.size:
            return a.astype(np.int64, copy=False)
        i = int(bad[0])
    raise _bad_action(a[i], n_actions, f" (vehicle {i})" if n > 1 else "")


def action_tensor(action, n_actions: int) -> torch.Tensor:
    """A batch of actions as an integer tensor in range (one device sync, for the range test)."""
    if not isinstance(action, torch.Tensor):
        raise _bad_action(action, n_actions)
    flat = action.reshape(-1)
    i = 0
    if _kind(action) == "i":
        bad = (flat < 0) | (flat >= n_actions)
        if not bool(bad.any()):
            return action
        i = int(bad.nonzero()[0, 0])
    raise _bad_action(flat[i], n_actions, f" (vehicle {i})" if flat.numel() > 1 else "")


def reset_options(options, known: tuple[str, ...] = RESET_OPTIONS) -> dict:
    """The options of a reset as a new dict, refusing a key the env does not know."""
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise InputError(f"reset options must be a dict, got {type(options).__name__}", field="options")
    for key in options:
        if key not in known:
            raise InputError(f"unknown reset option {key!r}; known: {', '.join(known)}", field="options")
    return dict(options)


def num_envs(value) -> int:
    """The number of vehicles of a batched env: a whole number >= 1."""
    if _kind(value) in "iu" and np.ndim(value) == 0:
        k = operator.index(value)
        if k >= 1:
            return k
    raise InputError(f"num_envs must be a whole number >= 1, got {_show(value)}", field="num_envs")
