"""Frozen parameter sets of the series-hybrid aircraft-towing tractor.

Every value carries its unit in its name. ``[paper]`` marks values taken from the source paper,
``[decision]`` values chosen in ``shared/SPEC.md`` where the paper is silent. All are overridable
with :func:`dataclasses.replace`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

FUEL_TABLE_POINTS = (
    # (P_egu kW, fuel rate L/h): the paper's Table 2 at 50 / 75 / 100 % load [paper]
    (43.10, 13.00),
    (64.65, 18.60),
    (86.20, 24.10),
)


@dataclass(frozen=True)
class VehicleParams:
    """Longitudinal dynamics of the tractor (backward-facing, quasi-static)."""

    tractor_mass_kg: float = 16_000.0  # [paper]
    frontal_area_m2: float = 6.8  # [paper]
    drag_coefficient: float = 0.8  # [paper]
    rolling_friction: float = 0.02  # [paper]
    gear_ratio: float = 25.0  # [paper]
    wheel_radius_m: float = 0.55  # [decision]
    driveline_efficiency: float = 0.97  # [decision]
    rotating_inertia_kg_m2: float = 0.0  # [decision] total wheel inertia of all wheels; 0 for the tractor
    air_density_kg_per_m3: float = 1.2
    gravity_m_per_s2: float = 9.81
    rotating_inertia_kg_m2: float = 0.0  # [decision] total wheel inertia of all wheels; 0 for the tractor
    dt_s: float = 1.0  # [decision] cycle sample step


@dataclass(frozen=True)
class MotorParams:
    """TM4 traction motor: ``P_loss = k0 + k1*|T| + k2*T^2`` [paper form, coefficients decision].

    Derivation of the defaults: with ``x = T / T_rated`` at rated speed, ``loss = 3.42 + 17.88 x^2`` kW
    gives 92.0 % efficiency at rated torque and a 94.0 % peak at x = 0.44 (SPEC 1).
    """

    rated_power_kw: float = 245.0  # [paper]
    rated_speed_rpm: float = 2000.0  # [decision]
    loss_k0_kw: float = 3.42
    loss_k1_kw_per_nm: float = 0.0
    loss_k2_kw_per_nm2: float = 17.88 / (245.0 * 9550.0 / 2000.0) ** 2

    @property
    def rated_torque_nm(self) -> float:
        return self.rated_power_kw * 9550.0 / self.rated_speed_rpm


def _fit_fuel_quadratic(points=FUEL_TABLE_POINTS, fuel_density_kg_per_L=0.87, fuel_lhv_J_per_kg=44e6):
    """Exact quadratic ``P_ef = b2 P^2 + b1 P + b0`` (kW) through the three table points."""
    xs = [p for p, _ in points]
    ys = [rate * fuel_density_kg_per_L * fuel_lhv_J_per_kg / 3600.0 / 1000.0 for _, rate in points]
    (x0, x1, x2), (y0, y1, y2) = xs, ys
    d01 = (y1 - y0) / (x1 - x0)
    d12 = (y2 - y1) / (x2 - x1)
    b2 = (d12 - d01) / (x2 - x0)
    b1 = d01 - b2 * (x0 + x1)
    b0 = y0 - b1 * x0 - b2 * x0 * x0
    return b2, b1, b0


_B2, _B1, _B0 = _fit_fuel_quadratic()


@dataclass(frozen=True)
class EGUParams:
    """JCB engine-generator unit. ``egu_power_kw == 0`` means the engine is off and burns nothing."""

    max_power_kw: float = 86.20  # [paper]
    fuel_density_kg_per_L: float = 0.87  # [paper]
    fuel_lhv_J_per_kg: float = 44e6  # [paper]
    tank_L: float = 285.0  # [paper]
    # fuel power P_ef (kW) = b2 P^2 + b1 P + b0 for P > 0, fitted exactly to Table 2 [paper]
    fuel_b2_per_kw: float = _B2
    fuel_b1: float = _B1
    fuel_b0_kw: float = _B0

    def fuel_power_kw(self, egu_power_kw: float) -> float:
        """Fuel power of one operating point (scalar helper; the batched version is in physics)."""
        if egu_power_kw <= 0.0:
            return 0.0
        p = egu_power_kw
        return self.fuel_b2_per_kw * p * p + self.fuel_b1 * p + self.fuel_b0_kw

    @property
    def kw_per_L_per_h(self) -> float:
        """Fuel power (kW) of a fuel rate of 1 L/h."""
        return self.fuel_density_kg_per_L * self.fuel_lhv_J_per_kg / 3600.0 / 1000.0

    @property
    def best_efficiency(self) -> float:
        """Highest electrical efficiency over (0, max_power_kw], on a 0.1 % grid of the power range.

        For the paper's fit it is the full-power point (33.6 %).
        """
        grid = (self.max_power_kw * k / 1000.0 for k in range(1, 1001))
        return max(p / self.fuel_power_kw(p) for p in grid)


# NCR-18650-like open-circuit voltage and internal resistance on an 11-point uniform SoC grid [decision].
_SOC_GRID_POINTS = 11
_OCV_V = (3.00, 3.30, 3.45, 3.53, 3.60, 3.67, 3.76, 3.86, 3.96, 4.07, 4.18)
_RESISTANCE_OHM = (0.090, 0.070, 0.060, 0.055, 0.052, 0.050, 0.050, 0.051, 0.052, 0.054, 0.056)


@dataclass(frozen=True)
class BatteryParams:
    """Pack of Panasonic NCR-18650 cells, Rint model per cell.

    ``ocv_V`` and ``resistance_ohm`` are tables over SoC = 0, 0.1, ..., 1.0 (linear interpolation).
    """

    n_cells: int = 8200  # [paper]
    cell_capacity_Ah: float = 2.450  # [paper]
    ocv_V: tuple[float, ...] = _OCV_V
    resistance_ohm: tuple[float, ...] = _RESISTANCE_OHM
    max_discharge_c_rate: float = 3.0  # [decision]
    max_charge_c_rate: float = 1.0  # [decision]

    def __post_init__(self):
        if len(self.ocv_V) != len(self.resistance_ohm) or len(self.ocv_V) < 2:
            raise ValueError("BatteryParams: ocv_V and resistance_ohm need the same length (>= 2)")
        if any(r <= 0 for r in self.resistance_ohm) or any(v <= 0 for v in self.ocv_V):
            raise ValueError("BatteryParams: voltages and resistances must be positive")

    def ocv_at(self, soc: float) -> float:
        n = len(self.ocv_V) - 1
        x = min(max(soc, 0.0), 1.0) * n
        i = min(int(math.floor(x)), n - 1)
        f = x - i
        return self.ocv_V[i] * (1 - f) + self.ocv_V[i + 1] * f

    def kJ_per_soc(self, soc: float) -> float:
        """The pack's chemical energy (kJ) per unit of SoC at the open-circuit voltage of ``soc``."""
        return self.n_cells * self.cell_capacity_Ah * 3.6 * self.ocv_at(soc)

    def chemical_energy_MJ(self, soc_from: float, soc_to: float, samples: int = 200) -> float:
        """Chemical energy (MJ) released by the pack going from ``soc_from`` down to ``soc_to``."""
        total = 0.0
        for k in range(samples):
            s = soc_from + (soc_to - soc_from) * (k + 0.5) / samples
            total += self.ocv_at(s)
        mean_v = total / samples
        return (soc_from - soc_to) * self.cell_capacity_Ah * 3600.0 * mean_v * self.n_cells / 1e6


@dataclass(frozen=True)
class SupervisorParams:
    """Vehicle-level limits applied before the power flow: the SoC guard [paper]."""

    soc_ref: float = 0.28  # [paper] below it the EGU is forced on
    guard_power_kw: float = 86.20  # [decision] full power while guarded
    max_demand_kw: float = 253.0  # [paper] DC-link demand range


REWARD_MODES = ("paper", "equivalent-fuel")
SOC_REFERENCES = ("linear", "distance", "constant", "energy", "budget")


@dataclass(frozen=True)
class RewardParams:
    """The merit function of a step (kW units), in one of two modes.

    ``paper`` [paper]: ``r = r_ini - P_loss - mu_soc*|SoC_ref - SoC|`` (penalty only below SoC_ref), with
    ``P_loss = L_eng + L_batt``. Since ``L_eng + L_batt = P_fuel + P_chem - P_dem`` and ``P_dem`` does not
    depend on the action, this prices a kJ of battery energy at par with a kJ of fuel (an ECMS with
    equivalence factor 1), when recharging it costs about ``1 / eta_EGU ~ 2.9`` kJ of fuel: its per-step
    optimum is battery first, then the guard.

    ``equivalent-fuel`` [decision, beyond the paper]: ``r = r_ini - (P_fuel + s(t) * P_chem)
    - mu_soc*|SoC_ref - SoC| (below SoC_ref)``, with an adaptive equivalence factor
    ``s(t) = equivalence_s0 + equivalence_k * (SoC_target(t) - SoC)`` around a reference trajectory
    ``SoC_target(t)`` (``soc_reference``): ``linear`` falls from SoC0 to SoC_ref with the time fraction of the
    cycle, ``distance`` with the distance fraction (time where the cycle has no speed trace), ``energy`` with the
    demand energy delivered so far over the shift's expected demand (``expected_demand_kw`` times the shift's
    duration: causal, it assumes the duration and the vehicle's typical demand known, and stops at SoC_ref once
    that much is delivered), ``constant`` stays at SoC_ref, and ``budget`` holds above SoC_ref the pack charge of
    ``budget_share`` of the demand expected over the rest of the shift (the expected demand rate, a blend of
    ``expected_demand_kw`` with the mean seen so far, times the time left: :meth:`ems.cycles.Cycle.expected_demand_left_kJ`;
    it assumes what ``energy`` does, does not depend on SoC0, and falls to SoC_ref at the shift's end).

    ``unmet_penalty`` (kW of reward per kW of unmet demand) is an addition of ours in both modes [decision]:
    without it the reward would prefer leaving demand unmet.
    """

    r_ini_kw: float = 0.0  # [decision]
    mu_soc_kw: float = 1000.0  # [decision] kW of penalty per unit of SoC below SoC_ref
    unmet_penalty: float = 5.0  # [decision]
    mode: str = "paper"
    equivalence_s0: float = 2.85  # [decision] about 1 / eta_EGU at full power, less the pack's own losses
    equivalence_k: float = 5.0  # [decision] SoC feedback gain (per unit of SoC)
    soc_reference: str = "linear"
    # [decision] the ``energy`` reference's expected DC-link demand rate: 0.8 x tow1's mean demand (30.5 kW), the
    # factor chosen on tow1..tow4 from SoC0 30/50/70 % with the adaptive ECMS (docs/causal_rule.md)
    expected_demand_kw: float = 24.4
    # [decision] the ``budget`` reference's share of the expected remaining demand held in the pack, the tractor's:
    # with gain ``equivalence_k`` 10, the lowest mean % of DP of the adaptive ECMS over tow1..tow4 (a vehicle file
    # gives its own, energy_management.budget_share; docs/causal_rule.md, "A budget reference")
    budget_share: float = 0.4

    def __post_init__(self):
        if self.mode not in REWARD_MODES:
            raise ValueError(f"reward mode must be one of {REWARD_MODES}, got {self.mode!r}")
        if self.soc_reference not in SOC_REFERENCES:
            raise ValueError(f"SoC reference must be one of {SOC_REFERENCES}, got {self.soc_reference!r}")
        if not self.budget_share > 0.0:
            raise ValueError(f"the budget reference's share must be > 0, got {self.budget_share!r}")

    @property
    def progress_axis(self) -> str:
        """The clock of the SoC reference, for :meth:`ems.cycles.Cycle.progress`: ``distance``, ``energy``,
        ``budget`` (not a fraction: the SoC above SoC_ref that the reference holds) or ``time``."""
        return self.soc_reference if self.soc_reference in ("distance", "energy", "budget") else "time"

    @property
    def priced(self) -> bool:
        """Whether the reward needs the step's SoC reference (the equivalent-fuel mode)."""
        return self.mode == "equivalent-fuel"


@dataclass(frozen=True)
class TractorParams:
    """Every parameter set of the tractor in one frozen bundle."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    motor: MotorParams = field(default_factory=MotorParams)
    egu: EGUParams = field(default_factory=EGUParams)
    battery: BatteryParams = field(default_factory=BatteryParams)
    supervisor: SupervisorParams = field(default_factory=SupervisorParams)
    reward: RewardParams = field(default_factory=RewardParams)
