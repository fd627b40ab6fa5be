"""Batched physics of the tractor: traction demand, EGU, Rint battery pack, SoC guard, merit function.

One time step is an ordered chain of named sub-steps (FASTSim style):

1. supervisor limits: the SoC guard overrides the EGU command below ``soc_ref``;
2. battery limits: the cell current limits (3C discharge, 1C charge, and the SoC range) bound the pack power;
3. power flow: the DC link ``P_egu + P_batt = P_dem - unmet`` closes; demand the pack cannot cover is
   *unmet*, EGU output the pack cannot absorb is *surplus* and curtailed (the EGU delivers, and burns
   fuel for, only what the link takes). Both are recorded and flag the step, never hidden.

Every function works on torch tensors of any batch shape, dtype and device. Their one-vehicle float32 twins,
which the fused training kernel compiles, are in :mod:`ems.physics_scalar` (tested step by step against these);
the float64 step of the DP kernels and the scalar simulator is in :mod:`ems.physics_scalar64`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from ems.params import MotorParams, TractorParams, VehicleParams

RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)


def _exact_sqrt(x: Tensor) -> Tensor:
    """Correctly rounded square root. torch's vectorized float32 sqrt is not always correctly rounded, so a
    batched run could differ from the same run alone; the float64 root rounded back to float32 is exact."""
    if x.dtype == torch.float64:
        return torch.sqrt(x)
    return torch.sqrt(x.double()).to(x.dtype)


def lookup(table: Tensor, index: Tensor) -> Tensor:
    """``table[index]`` for a 1-D table and an integer index of any shape.

    ``index_select`` on the flattened index is several times faster than advanced indexing on the CPU.
    """
    return table.index_select(0, index.reshape(-1)).view(index.shape)


class FiniteWatch:
    """Remembers, per vehicle, the first step where a watched quantity stopped being finite.

    ``observe`` costs a few float tensor ops and never syncs with the device (no boolean tensors: their
    CPU kernels are many times slower than float ones); ``check`` (once per episode) raises
    :class:`~ems.errors.NumericalError` naming the first bad vehicle, step and quantity.
    """

    def __init__(self, names: tuple[str, ...], batch: int, device=None):
        self.names = names
        # first bad step of each quantity, +inf while it has stayed finite (float32 holds steps exactly to 2**24)
        self.first_step = torch.full((len(names), batch), float("inf"), device=device)

    def observe(self, step: int, *values: Tensor) -> None:
        for k, v in enumerate(values):
            # x - x is 0 for a finite x and NaN otherwise; + inf turns those into inf and NaN
            probe = (v - v).to(self.first_step.dtype).add_(float("inf"))
            torch.minimum(self.first_step[k], probe.nan_to_num_(nan=float(step), posinf=float("inf")),
                          out=self.first_step[k])

    def check(self, seeds=None, episode: int | None = None) -> None:
        first = self.first_step.amin(0)
        bad = torch.nonzero(torch.isfinite(first))
        if bad.numel():
            i = int(bad[0])
            step = float(first[i])
            # on a tie the quantity observed first at that step is named
            k = next(k for k in range(len(self.names)) if float(self.first_step[k, i]) == step)
            from ems.errors import NumericalError

            raise NumericalError(i, int(step), self.names[k], episode,
                                 seed=int(seeds[i]) if seeds is not None else None)


class TractionDemand(NamedTuple):
    """Per-sample traction chain of a speed trace (all kW except where named)."""

    wheel_power_kw: Tensor
    trm_power_kw: Tensor
    trm_speed_rpm: Tensor
    trm_torque_nm: Tensor
    trm_loss_kw: Tensor
    power_demand_kw: Tensor


def traction_demand(
    speed_mps: Tensor,
    towed_mass_kg: Tensor,
    grade_pct: Tensor,
    vehicle: VehicleParams = VehicleParams(),
    motor: MotorParams = MotorParams(),
) -> TractionDemand:
    """DC-link demand of a speed trace sampled every ``vehicle.dt_s`` seconds (backward-facing).

    Sample ``t`` covers the interval from ``t-1`` to ``t``: acceleration is the backward difference,
    speed the interval mean (the first sample has zero acceleration). The wheel power adds the wheels'
    rotating inertia (:func:`wheel_inertia_power_kw`) where ``vehicle.rotating_inertia_kg_m2`` is not 0.
    Negative wheel power goes to the friction brakes (no regeneration [paper]), so it gives zero demand.
    """
    dt = vehicle.dt_s
    prev = torch.cat([speed_mps[..., :1], speed_mps[..., :-1]], dim=-1)
    accel = (speed_mps - prev) / dt
    v_mean = 0.5 * (speed_mps + prev)
    mass = vehicle.tractor_mass_kg + towed_mass_kg
    alpha = torch.atan(grade_pct / 100.0)
    g = vehicle.gravity_m_per_s2
    force_n = (
        mass * accel
        + mass * g * vehicle.rolling_friction * torch.cos(alpha)
        + 0.5 * vehicle.air_density_kg_per_m3 * vehicle.drag_coefficient * vehicle.frontal_area_m2 * v_mean**2
        + mass * g * torch.sin(alpha)
    )
    wheel_power_kw = force_n * v_mean / 1000.0
    inertia = vehicle.rotating_inertia_kg_m2
    if inertia != 0.0:  # skipped at 0 (the tractor), so every tractor figure stays the same to the bit
        wheel_power_kw = wheel_power_kw + wheel_inertia_power_kw(speed_mps, prev, vehicle)
    traction = wheel_power_kw > 0.0
    trm_power_kw = torch.where(traction, wheel_power_kw / vehicle.driveline_efficiency, torch.zeros_like(wheel_power_kw))
    trm_speed_rpm = v_mean / vehicle.wheel_radius_m * vehicle.gear_ratio * RPM_PER_RAD_S
    safe_rpm = torch.where(trm_speed_rpm > 0.0, trm_speed_rpm, torch.ones_like(trm_speed_rpm))
    trm_torque_nm = torch.where(traction, trm_power_kw * 9550.0 / safe_rpm, torch.zeros_like(trm_power_kw))
    trm_loss_kw = torch.where(
        traction,
        motor.loss_k0_kw + motor.loss_k1_kw_per_nm * trm_torque_nm.abs() + motor.loss_k2_kw_per_nm2 * trm_torque_nm**2,
        torch.zeros_like(trm_power_kw),
    )
    return TractionDemand(
        wheel_power_kw=wheel_power_kw,
        trm_power_kw=trm_power_kw,
        trm_speed_rpm=trm_speed_rpm,
        trm_torque_nm=trm_torque_nm,
        trm_loss_kw=trm_loss_kw,
        power_demand_kw=trm_power_kw + trm_loss_kw,
    )


def wheel_inertia_power_kw(speed_mps: Tensor, prev_mps: Tensor, vehicle: VehicleParams) -> Tensor:
    """Power (kW) that spins the wheels up over each step: the change of their kinetic energy over ``dt``.

    Written as FASTSim writes it (``pwr_whl_inertia`` in FASTSim 3's ``set_pwr_prop_for_speed``, where its
    per-wheel inertia times the wheel count is our total ``rotating_inertia_kg_m2``)::

        0.5 * J * ((v / r)**2 - (v_prev / r)**2) / dt

    which equals an equivalent mass ``J / r**2`` on the acceleration, times the interval-mean speed.
    """
    r = vehicle.wheel_radius_m
    omega2 = (speed_mps / r) ** 2 - (prev_mps / r) ** 2
    return 0.5 * vehicle.rotating_inertia_kg_m2 * omega2 / vehicle.dt_s / 1000.0


class PowerFlow(NamedTuple):
    """Everything one step did, per vehicle. Powers in kW (means over the step), energies in kJ."""

    soc_next: Tensor
    egu_request_kw: Tensor  # after the SoC guard, before curtailment
    egu_power_kw: Tensor  # delivered to the DC link
    fuel_power_kw: Tensor
    engine_loss_kw: Tensor
    batt_power_kw: Tensor  # pack terminal power, discharge positive
    batt_chem_power_kw: Tensor  # V_oc * I of the pack, discharge positive
    batt_loss_kw: Tensor
    batt_cell_current_a: Tensor
    demand_met_kw: Tensor
    unmet_demand_kw: Tensor
    egu_surplus_kw: Tensor
    guard_active: Tensor  # bool
    flagged: Tensor  # bool: unmet demand or curtailed surplus this step
    guard_mask: Tensor | None = None  # guard_active as 1.0 / 0.0 in the physics dtype (for sums and selects)
    flagged_mask: Tensor | None = None  # flagged as 1.0 / 0.0


def _mask(x: Tensor) -> Tensor:
    """1.0 where ``x > 0`` and 0.0 elsewhere (NaN too), in ``x``'s dtype.

    Comparisons that write booleans, and ``torch.where`` on them, are several times slower on the CPU than
    float arithmetic, so the step selects with 0/1 float masks, which is exact for finite values.
    """
    return torch.gt(x, 0.0, out=torch.empty_like(x))


class Powertrain:
    """The tractor's EGU, pack and supervisor as tensors on one device and dtype.

    ``step`` is the single batched step function shared by every controller, environment and learner.
    """

    def __init__(self, params: TractorParams = TractorParams(), device=None, dtype=torch.float32):
        self.params = params
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype
        bat = params.battery
        kw = dict(device=self.device, dtype=dtype)
        self._ocv_V = torch.tensor(bat.ocv_V, **kw)
        self._resistance_ohm = torch.tensor(bat.resistance_ohm, **kw)
        self._grid_intervals = len(bat.ocv_V) - 1
        # per grid interval: (ocv at its start, ocv step, resistance at its start, resistance step), so that a
        # step reads both cell tables with one lookup; the steps are the same float differences as b - a
        ocv, res = self._ocv_V, self._resistance_ohm
        self._interval_table = torch.stack((ocv[:-1], ocv[1:] - ocv[:-1], res[:-1], res[1:] - res[:-1]), -1)
        self.cell_capacity_As = bat.cell_capacity_Ah * 3600.0
        self.pack_capacity_MJ_nominal = bat.chemical_energy_MJ(1.0, 0.0)

    def to(self, device=None, dtype=None) -> "Powertrain":
        return Powertrain(self.params, device or self.device, dtype or self.dtype)

    def cell_table_points(self) -> tuple[Tensor, Tensor]:
        """The cell's open-circuit voltage (V) and internal resistance (ohm) at the table's evenly spaced SoC points
        ``0, 1/n, ..., 1``, in this powertrain's dtype (what :meth:`cell_tables` interpolates)."""
        return self._ocv_V, self._resistance_ohm

    def cell_tables(self, soc: Tensor) -> tuple[Tensor, Tensor]:
        """Open-circuit voltage (V) and internal resistance (ohm) of one cell at ``soc``.
        Twin: :func:`ems.physics_scalar.cell_tables_scalar`."""
        n = self._grid_intervals
        x = soc.clamp(0.0, 1.0) * n
        i = x.floor().clamp(max=n - 1)
        f = x - i  # a NaN SoC stays NaN here (and is caught by FiniteWatch) but never indexes out of range
        i = torch.nan_to_num(i, nan=0.0).to(torch.int32)  # an int32 index: int64 arithmetic is slow on the CPU
        # explicit a + f * (b - a) rather than torch.lerp, whose vector and scalar paths may round differently
        rows = self._interval_table.index_select(0, i.reshape(-1)).view(*i.shape, 4)
        ocv = rows[..., 0] + f * rows[..., 1]
        res = rows[..., 2] + f * rows[..., 3]
        return ocv, res

    def fuel_power_kw(self, egu_power_kw: Tensor) -> Tensor:
        """Fuel power (kW) of the EGU; zero when it is off. Twin: :func:`ems.physics_scalar.fuel_power_scalar`."""
        egu = self.params.egu
        p = egu_power_kw
        fuel = (egu.fuel_b2_per_kw * p + egu.fuel_b1) * p + egu.fuel_b0_kw
        return fuel.mul_(_mask(p))  # fuel is finite and positive, so the mask selects exactly

    def pack_power_limits_kw(self, soc: Tensor, ocv: Tensor, res: Tensor) -> tuple[Tensor, Tensor]:
        """Largest discharge and charge terminal powers (kW, both >= 0) the pack takes for one step.
        Twin: :func:`ems.physics_scalar.pack_power_limits_scalar`."""
        bat = self.params.battery
        dt = self.params.vehicle.dt_s
        cap = self.cell_capacity_As
        # clamp(max=c) is minimum(c, x), NaN included
        i_dis = (soc.clamp(min=0.0) * cap / dt).clamp(max=bat.max_discharge_c_rate * bat.cell_capacity_Ah)
        i_dis = torch.minimum(i_dis, ocv / (2.0 * res))  # never past the Rint maximum-power point
        i_chg = ((1.0 - soc).clamp(min=0.0) * cap / dt).clamp(max=bat.max_charge_c_rate * bat.cell_capacity_Ah)
        scale = bat.n_cells / 1000.0
        p_dis = (ocv * i_dis - res * i_dis * i_dis) * scale
        p_chg = (ocv * i_chg + res * i_chg * i_chg) * scale
        return p_dis, p_chg

    def step(self, soc: Tensor, power_demand_kw: Tensor, egu_command_kw: Tensor) -> PowerFlow:
        """Advance every vehicle of the batch by one step of ``dt_s`` seconds.
        Twin: :func:`ems.physics_scalar.step_scalar` (one vehicle, in the fused kernel)."""
        p = self.params
        bat = p.battery
        sup = p.supervisor
        dt = p.vehicle.dt_s

        # 1. supervisor: SoC guard, then the EGU's own range
        guard = torch.lt(soc, sup.soc_ref, out=torch.empty_like(soc))  # 1.0 where the guard runs
        # the guard's power where it runs, else the command (exact for a finite command; a non-finite one is
        # the controller's error, caught by FiniteWatch)
        egu_request = (egu_command_kw * (1.0 - guard)).add_(guard * sup.guard_power_kw)
        egu_request = egu_request.clamp(0.0, p.egu.max_power_kw)

        # 2. battery limits
        ocv, res = self.cell_tables(soc)
        p_dis_max, p_chg_max = self.pack_power_limits_kw(soc, ocv, res)

        # 3. power flow at the DC link
        batt_request = power_demand_kw - egu_request
        batt_power = torch.minimum(torch.maximum(batt_request, -p_chg_max), p_dis_max)
        unmet = (batt_request - p_dis_max).clamp(min=0.0)
        surplus = (-p_chg_max - batt_request).clamp(min=0.0)
        egu_power = egu_request - surplus

        # Rint cell: P = V I - R I^2, solved in the cancellation-free form I = 2P / (V + sqrt(V^2 - 4RP))
        p_cell_w = batt_power * (1000.0 / bat.n_cells)
        disc = (ocv * ocv - 4.0 * res * p_cell_w).clamp(min=0.0)
        current = 2.0 * p_cell_w / (ocv + _exact_sqrt(disc))
        soc_next = (soc - current * dt / self.cell_capacity_As).clamp(0.0, 1.0)

        scale = bat.n_cells / 1000.0
        batt_chem = ocv * current * scale
        batt_loss = res * current * current * scale
        fuel_power = self.fuel_power_kw(egu_power)
        flagged = _mask(unmet + surplus)  # both are >= 0, so their sum is > 0 exactly when one is
        return PowerFlow(
            soc_next=soc_next,
            egu_request_kw=egu_request,
            egu_power_kw=egu_power,
            fuel_power_kw=fuel_power,
            engine_loss_kw=fuel_power - egu_power,
            batt_power_kw=batt_chem - batt_loss,
            batt_chem_power_kw=batt_chem,
            batt_loss_kw=batt_loss,
            batt_cell_current_a=current,
            demand_met_kw=power_demand_kw - unmet,
            unmet_demand_kw=unmet,
            egu_surplus_kw=surplus,
            guard_active=guard.bool(),
            flagged=flagged.bool(),
            guard_mask=guard,
            flagged_mask=flagged,
        )

    def reward(self, soc: Tensor, flow: PowerFlow, soc_reference: Tensor | None = None) -> Tensor:
        """Merit function of the step that started at ``soc`` (kW units), in the mode of ``params.reward``
        (:class:`~ems.params.RewardParams`). The equivalent-fuel mode needs the step's ``soc_reference``
        (:meth:`soc_reference`). Twin: :func:`ems.physics_scalar.reward_scalar`."""
        rp = self.params.reward
        soc_ref = self.params.supervisor.soc_ref
        below = (soc_ref - soc).clamp(min=0.0)
        if rp.priced:
            if soc_reference is None:
                raise ValueError("the equivalent-fuel reward needs the step's SoC reference")
            s = rp.equivalence_s0 + rp.equivalence_k * (soc_reference - soc)
            cost = flow.fuel_power_kw + s * flow.batt_chem_power_kw
        else:
            cost = flow.engine_loss_kw + flow.batt_loss_kw
        return rp.r_ini_kw - cost - rp.mu_soc_kw * below - rp.unmet_penalty * flow.unmet_demand_kw

    def soc_reference(self, soc0: Tensor, progress: Tensor | float) -> Tensor:
        """The SoC reference trajectory of the equivalent-fuel reward at a fraction ``progress`` of the cycle
        (time or distance, see :meth:`ems.cycles.Cycle.progress`): from ``soc0`` down to SoC_ref, linearly,
        or SoC_ref throughout (``constant``), or SoC_ref plus the clock whatever SoC0 (``budget``, whose clock,
        :meth:`ems.cycles.Cycle.reference_progress`, is the SoC it holds). Twin:
        :func:`ems.physics_scalar.soc_reference_scalar`."""
        target = self.params.supervisor.soc_ref
        if self.params.reward.soc_reference == "constant":
            return torch.full_like(soc0, target)
        if self.params.reward.soc_reference == "budget":  # its clock is the SoC it holds above SoC_ref
            held = torch.as_tensor(progress, dtype=soc0.dtype, device=soc0.device) + target
            return held.expand_as(soc0).contiguous()
        return soc0 + (target - soc0) * progress

    def fuel_L(self, fuel_power_kw: Tensor) -> Tensor:
        """Fuel volume (L) burnt over one step at ``fuel_power_kw``."""
        return fuel_power_kw * self.params.vehicle.dt_s / 3600.0 / self.params.egu.kw_per_L_per_h
