"""Physics, drive cycles, metrics and non-learning controllers of the series-hybrid towing tractor.

This package is the domain layer: it imports nothing from ``envs``, ``agents`` or ``experiments``.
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
from ems.physics import PowerFlow, Powertrain, traction_demand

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
