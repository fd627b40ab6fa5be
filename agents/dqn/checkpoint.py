"""The DQN learners' checkpoint format: nested optimizer state as flat ``prefix/key`` tensors and back.

A checkpoint holds plain tensors only (``torch.load(weights_only=True)`` reads it); :func:`flatten_into` spells a
``torch.optim`` state dict's nesting into the keys and :func:`unflatten` rebuilds it.
"""

from __future__ import annotations

import torch
from torch import Tensor


def flatten_into(out: dict, prefix: str, value) -> None:
    """Nested dicts/lists of tensors and numbers into ``out`` as ``prefix/key`` tensors."""
    if isinstance(value, dict):
        out[f"{prefix}/dict"] = torch.tensor(len(value))  # marks the dict, so an empty one comes back too
        for k, v in value.items():
            flatten_into(out, f"{prefix}/d:{k}", v)
    elif isinstance(value, (list, tuple)):
        out[f"{prefix}/n"] = torch.tensor(len(value))
        for i, v in enumerate(value):
            flatten_into(out, f"{prefix}/l:{i}", v)
    elif isinstance(value, Tensor):
        out[prefix] = value.detach().clone()
    elif isinstance(value, bool) or value is None:
        out[prefix + "/b"] = torch.tensor(-1 if value is None else int(value))
    elif isinstance(value, int):
        out[prefix + "/i"] = torch.tensor(value)
    elif isinstance(value, float):
        out[prefix + "/f"] = torch.tensor(value, dtype=torch.float64)
    else:
        raise TypeError(f"cannot store {type(value).__name__} at {prefix}")


def unflatten(state: dict, prefix: str):
    """What :func:`flatten_into` stored under ``prefix``, rebuilt (a missing entry raises ``KeyError``)."""
    keys = [k for k in state if k == prefix or k.startswith(prefix + "/")]
    if prefix in state:
        return state[prefix]
    for suffix, cast in (("/i", int), ("/f", float)):
        if prefix + suffix in state:
            return cast(state[prefix + suffix])
    if prefix + "/b" in state:
        v = int(state[prefix + "/b"])
        return None if v < 0 else bool(v)
    if prefix + "/n" in state:
        return [unflatten(state, f"{prefix}/l:{i}") for i in range(int(state[prefix + "/n"]))]
    if prefix + "/dict" not in state:
        raise KeyError(f"{prefix} is missing from the checkpoint")
    out = {}
    for k in keys:
        rest = k[len(prefix) + 1:]
        head = rest.split("/", 1)[0]
        if not head.startswith("d:"):
            continue
        name = head[2:]
        key = int(name) if name.lstrip("-").isdigit() else name
        if key not in out:
            out[key] = unflatten(state, f"{prefix}/{head}")
    return out
