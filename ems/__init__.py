"""Physics, drive cycles, metrics and non-learning controllers of the series-hybrid towing tractor.

This package is the domain layer: it imports nothing from ``envs``, ``agents`` or ``experiments``.
Importing it loads no torch: :mod:`ems.physics`'s names below are imported on first use, so that
``ems.errors`` and ``ems.params`` stay light (the command line's parser reads them).
"""

from ems.params import (
    BatteryParams,
    EGUParams,
    MotorParams,
    RewardParams,
    SupervisorParams,
    TractorParams,
    VehicleParams,
)

_LAZY = {"PowerFlow": "ems.physics", "Powertrain": "ems.physics", "traction_demand": "ems.physics"}

__all__ = [
    "BatteryParams",
    "EGUParams",
    "MotorParams",
    "PowerFlow",
    "Powertrain",
    "RewardParams",
    "SupervisorParams",
    "TractorParams",
    "VehicleParams",
    "traction_demand",
]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
