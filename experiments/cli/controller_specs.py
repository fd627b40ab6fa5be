"""The controller grammar of the command line: ``--controller SPEC`` to a :class:`~ems.controllers.Controller`.

Each spec is ``NAME[:ARGS]``; :func:`resolve_controller` lists them. A malformed spec raises
:class:`ems.errors.InputError` naming ``--controller``.
"""

from __future__ import annotations

import sys

from ems.controllers import Controller, parse_rule_controller
from ems.errors import InputError
from ems.params import TractorParams


def resolve_controller(spec: str, cycle=None, soc0=None, params: TractorParams = TractorParams()) -> Controller:
    """A controller from its command-line spec.

    ``thermostat[:LOW,HIGH[,KW]]``, ``follower[:LOW,HIGH]``, ``constant:KW``, ``policy:PATH[@RUN]``,
    ``dp[:GRID_STEP]`` (solved for ``cycle``), ``ecms[:TARGET_SOC]`` (its factor tuned for ``cycle`` and each
    ``soc0``), ``ecms-fixed:S`` (a given factor), ``ecms-adaptive[:S0,K[,budget[=SHARE]]]`` (SoC feedback on the
    vehicle's time-linear SoC target, or with ``budget`` on the budget reference, no hindsight) and
    ``ecms-budget[:PRIOR_KW,SAFETY[,lowest]][,planned[=KWH[:PEAK_KWH]]]`` (the pack's share of the shift left, no hindsight:
    it knows the shift's duration, here ``cycle``'s, and a prior demand rate; ``lowest``:
    :data:`ems.ecms_budget.FULL_PACK`; ``planned``, also alone as ``ecms-budget:planned``: it is also told the
    shift's demand energy ``KWH`` and, with ``PEAK_KWH``, its part above the EGU's full power, as a tow plan would
    give them; bare, ``cycle``'s own two totals, known in hindsight).
    """
    name, _, arg = spec.partition(":")
    if name == "policy":
        from experiments.training import load_policy_file

        return load_policy_file(arg)
    if name == "dp":
        from ems import dp

        step = _float_arg(arg, 1e-4, "dp:GRID_STEP")
        result = dp.solve(cycle, params=params, soc_step=step, progress=sys.stderr.isatty())
        if soc0 is not None:
            result.require_consistent(soc0, cycle.name)
        return result.controller()
    if name == "ecms":
        from ems import ecms

        target = _float_arg(arg, params.supervisor.soc_ref, "ecms:TARGET_SOC")
        if not 0.0 < target < 1.0:
            raise InputError(f"the target SoC must lie in (0, 1), got {target:g}", field="--controller")
        s, _ = ecms.tune(cycle, soc0, target_soc=target, params=params)
        return ecms.ECMSController(s, params=params, name="ecms" if not arg else f"ecms:{target:g}")
    if name == "ecms-fixed":
        from ems import ecms

        s = _float_arg(arg, float("nan"), "ecms-fixed:S")
        if not 0.0 <= s <= 100.0:
            raise InputError(f"expected ecms-fixed:S with a factor S in [0, 100], got {arg!r}", field="--controller")
        return ecms.ECMSController(s, params=params)
    if name == "ecms-adaptive":
        from ems import ecms

        parts = arg.split(",") if arg else [params.reward.equivalence_s0, params.reward.equivalence_k]
        reference = parts.pop() if len(parts) == 3 else None
        try:
            s0, k = (float(x) for x in parts)
            if reference is not None:
                params = _budget_reference(params, reference)
        except ValueError:
            raise InputError(f"cannot read {arg!r}; expected ecms-adaptive[:S0,K[,budget[=SHARE]]] with SHARE in "
                             "(0, 10]", field="--controller") from None
        if not (0.0 <= s0 <= 100.0 and abs(k) <= 1000.0):
            raise InputError(f"expected S0 in [0, 100] and |K| <= 1000, got {arg!r}", field="--controller")
        return ecms.AdaptiveECMSController(s0, k, params=params)
    if name == "ecms-budget":
        from ems import ecms_budget

        form = "ecms-budget[:PRIOR_KW,SAFETY[,lowest]][,planned[=KWH[:PEAK_KWH]]] (or ecms-budget:planned[=...])"
        parts = arg.split(",") if arg else []
        plan = {}
        if parts and parts[-1].partition("=")[0] == "planned":
            plan = _planned(parts.pop(), cycle, params, form)
        parts = parts or [params.reward.expected_demand_kw, 1.5]
        full = parts.pop() if len(parts) == 3 and parts[2] in ecms_budget.FULL_PACK else "highest"
        try:
            prior, safety = (float(x) for x in parts)
        except ValueError:
            raise InputError(f"cannot read {arg!r}; expected {form}", field="--controller") from None
        if not (0.0 < prior <= 1e4 and 0.0 < safety <= 100.0):
            raise InputError(f"expected PRIOR_KW in (0, 1e4] and SAFETY in (0, 100], got {arg!r}", field="--controller")
        return ecms_budget.BudgetECMSController(len(cycle) * params.vehicle.dt_s, prior_kw=prior, safety=safety,
                                                params=params, full_pack=full, **plan)
    return parse_rule_controller(spec, params.egu)


def equivalence_info(controller) -> dict:
    """The ECMS factor a controller used, for the JSON output (empty for other controllers)."""
    from ems import ecms

    from ems import ecms_budget

    if isinstance(controller, ecms_budget.BudgetECMSController):
        planned = controller.planned_demand_kJ
        return {"ecms_prior_kw": controller.prior_kw, "ecms_safety": controller.safety,
                "ecms_full_pack": controller.full_pack,
                **({"ecms_planned_demand_kWh": planned / 3600.0,
                    "ecms_planned_source": controller.plan_source}
                   if planned is not None else {}),
                **({"ecms_planned_peak_kWh": controller.planned_peak_kJ / 3600.0,
                    "ecms_peak_reserve": controller.peak_reserve}
                   if controller.planned_peak_kJ is not None else {})}
    if isinstance(controller, ecms.AdaptiveECMSController):
        reward = controller.params.reward
        return {"ecms_s0": controller.s0, "ecms_k": controller.k, "ecms_reference": reward.soc_reference,
                **({"ecms_budget_share": reward.budget_share} if reward.soc_reference == "budget" else {})}
    if isinstance(controller, ecms.ECMSController):
        return {"ecms_equivalence": [float(x) for x in controller.equivalence]}
    return {}


def _planned(token: str, cycle, params: TractorParams, form: str) -> dict:
    """The planned budget rule's keyword arguments: ``planned=KWH[:PEAK_KWH]`` a given plan (its shift demand
    energy and, with ``PEAK_KWH``, the part above the EGU's full power), bare ``planned`` the cycle's own two totals,
    known in hindsight (:func:`ems.ecms_budget.cycle_plan`)."""
    from ems.ecms_budget import cycle_plan

    _, eq, value = token.partition("=")
    if not eq:
        if not cycle.demand_energy_MJ > 0.0:
            raise InputError(f"cycle {cycle.name!r} asks for no demand energy, so it gives the planned budget ECMS no "
                             "plan; give one as planned=KWH", field="--controller")
        return cycle_plan(cycle, params)
    total, colon, peak = value.partition(":")
    try:
        kwh, peak_kwh = float(total), (float(peak) if colon else None)
    except ValueError:
        raise InputError(f"cannot read {value!r} as the planned demand energy (kWh[:kWh above the EGU's power]); "
                         f"expected {form}", field="--controller") from None
    if not 0.0 < kwh <= 1e5 or (peak_kwh is not None and not 0.0 <= peak_kwh <= kwh):
        raise InputError(f"the planned demand energy must lie in (0, 1e5] kWh and its part above the EGU's power in "
                         f"[0, that], got {value!r}", field="--controller")
    return {"planned_demand_kJ": kwh * 3600.0, "plan_source": "given",
            "planned_peak_kJ": None if peak_kwh is None else peak_kwh * 3600.0}


def _float_arg(arg: str, default: float, form: str) -> float:
    if not arg:
        return default
    try:
        return float(arg)
    except ValueError:
        raise InputError(f"cannot read {arg!r}; expected {form}", field="--controller") from None


def _budget_reference(params: TractorParams, text: str) -> TractorParams:
    """``params`` with the budget SoC reference, from ``budget`` or ``budget=SHARE`` (ValueError otherwise)."""
    from dataclasses import replace

    name, eq, share = text.partition("=")
    if name != "budget" or (eq and not 0.0 < float(share) <= 10.0):
        raise ValueError(text)
    reward = replace(params.reward, soc_reference="budget")
    return replace(params, reward=replace(reward, budget_share=float(share)) if eq else reward)
