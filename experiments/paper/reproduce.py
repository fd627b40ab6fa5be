"""``ems reproduce``: the paper's experiments E1-E6 (SPEC 5), E7 beyond the paper, E8 on a second vehicle, the DP
optimum, and the report.

Full size: 25 seeds x 125 episodes per configuration, DP (charged mode) at 0.0025 % SoC with 0.01 % and
0.005 % beside it to show the grid's convergence. ``--quick``: 5 seeds x 30 episodes, DP at 0.1 % (and 0.2 %)
SoC, the same report; its E8 trains 2 seeds x 3 episodes and judges them on US06 and trip1 alone. Every number in
the report is computed here and saved in ``results.json`` beside it.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import ems.cycles
from ems import dp
from ems.simulate import simulate
from experiments.analysis.stats import paired, summarize
from experiments.paper.studies import builtin_study
from experiments.sweeps.study import ConfigResult, Study, run_study
from experiments.training import RunLock, TrainConfig, Trainer, environment_info, frozen_trainer

log = logging.getLogger("ems.reproduce")

TEST_CYCLES = ("tow2", "tow3", "tow4")
TEST_SOCS = (0.3, 0.5, 0.7)


@dataclass(frozen=True)
class Budget:
    episodes: int
    seeds: int
    dp_step: float  # the yardstick's SoC grid step, the finest of ``dp_refinement``
    # E7's DQN learners, trained in the fused DQN kernel: the priced one (notebook 03's set-up) and, with
    # ``paper_dqn``, the same network on the paper's reward; 0 seeds leaves them out
    dqn_episodes: int = 30
    dqn_seeds: int = 25
    paper_dqn: bool = True
    ecms_rounds: int = 2  # E7's ECMS tuning: rounds of the factor grid (each a whole-cycle simulation per cycle)
    dp_refinement: tuple[float, ...] = ()  # coarser DP grids solved beside the yardstick's, to show convergence
    quick: bool = False  # E8 takes its own budget from this (experiments.paper.e8.budget)

    @classmethod
    def of(cls, quick: bool) -> "Budget":
        if quick:
            return cls(episodes=30, seeds=5, dp_step=1e-3, dqn_episodes=2, dqn_seeds=2, ecms_rounds=1,
                       dp_refinement=(2e-3,), quick=True)
        return cls(episodes=125, seeds=25, dp_step=2.5e-5, dp_refinement=(1e-4, 5e-5))


def paper_study(budget: Budget) -> Study:
    """E1, E2 and E3 as one study (duplicates removed: E2's weighted 50/50 is E3's mu = 0.5)."""
    configs: list[TrainConfig] = []
    seeds = None
    for name in ("e1_single", "e2_lam", "e3_weights"):
        s = builtin_study(name).with_budget(budget.episodes, budget.seeds)
        seeds = s.seeds
        configs += [c for c in s.configs if c not in configs]
    return Study(name="paper", configs=configs, seeds=seeds)


def _find(results: list[ConfigResult], **fields) -> ConfigResult:
    for r in results:
        if all(getattr(r.config, k) == v for k, v in fields.items()):
            return r
    raise KeyError(fields)


def _policy_trainer(result: ConfigResult, cycle: str, socs: tuple[float, ...], device=None) -> Trainer:
    """A trainer on another cycle holding the trained tables of ``result`` once per initial SoC."""
    return frozen_trainer(result.config, result.seeds, result.q, cycle, socs, device=device)


def evaluate_elsewhere(result: ConfigResult, cycle: str, socs: tuple[float, ...]) -> dict[str, np.ndarray]:
    """Frozen greedy and online-learning metrics of the trained runs on ``cycle``: arrays ``[socs, seeds]``."""
    n = len(result.seeds)
    out = {}
    tr = _policy_trainer(result, cycle, socs)
    for mode, greedy in (("frozen", True), ("online", False)):
        if greedy:
            rows = tr.evaluate_greedy()
            m = {k: np.array([r[k] for r in rows]) for k in ("oec_MJ", "end_soc", "energy_efficiency",
                                                              "oec_soc_corrected_MJ")}
        else:  # one more episode on the new cycle, still exploring by the schedule and updating the tables
            metrics = tr.train_episode()
            m = {k: metrics[k].numpy() for k in ("oec_MJ", "end_soc", "energy_efficiency", "oec_soc_corrected_MJ")}
        for k, v in m.items():
            out[f"{mode}_{k}"] = v.reshape(len(socs), n)
    return out


def realtime_traces(result: ConfigResult, cycle: str = "tow1", soc0: float = 0.5) -> dict[str, np.ndarray]:
    """E5: the trained greedy policies replayed on the learning cycle, with traces ``[T, seeds]``."""
    tr = _policy_trainer(result, cycle, (soc0,))
    res = simulate(tr.stepper.cycle, tr.policy(), tr.batch.soc0, params=tr.params, dtype=tr.dtype, record_traces=True)
    loss = (res.traces["engine_loss_kw"] + res.traces["batt_loss_kw"]).double()
    return {"time_s": np.asarray(tr.stepper.cycle.time_s), "cumulative_loss_MJ": (loss.cumsum(0) / 1000.0).numpy(),
            "soc": res.traces["soc"].double().numpy(), "oec_MJ": res.metrics.oec_MJ.numpy(),
            "total_loss_MJ": (loss.sum(0) / 1000.0).numpy()}


def dp_optimum(budget: Budget, progress: bool) -> tuple[dict, dict]:
    """DP (charged mode) for every cycle and initial SoC of the report: the yardstick at ``budget.dp_step``
    (replayed OEC, charged OEC, end SoC, value) and the refinement from the coarser grids down to it."""
    out, refinement = {}, {}
    steps = sorted(set(budget.dp_refinement) | {budget.dp_step}, reverse=True)
    for name in ("tow1",) + TEST_CYCLES:
        cycle = ems.cycles.load(name)
        refinement[name] = {f"{s:g}": [] for s in TEST_SOCS}
        for step in steps:
            sol = dp.solve(cycle, soc_step=step, progress=progress)
            rep = sol.replay(TEST_SOCS)
            for i, s in enumerate(TEST_SOCS):
                refinement[name][f"{s:g}"].append({"soc_step": step, "charged_oec_MJ": float(rep["charged_oec_MJ"][i]),
                                                   "value_MJ": sol.optimal_oec_MJ(s)})
            if step == budget.dp_step:
                out[name] = {f"{s:g}": {"oec_MJ": float(rep["oec_MJ"][i]),
                                        "charged_oec_MJ": float(rep["charged_oec_MJ"][i]),
                                        "unmet_demand_kWh": float(rep["unmet_demand_kWh"][i]),
                                        "end_soc": float(rep["end_soc"][i]), "value_MJ": sol.optimal_oec_MJ(s)}
                             for i, s in enumerate(TEST_SOCS)}
            del sol
    return out, refinement


def reproduce(out_dir: Path, *, quick: bool = False, progress: bool = True, engine: str = "auto",
              resume: bool = False) -> dict:
    """Run E1-E6 and DP, then write ``report.md`` with its figures; returns the results dictionary."""
    from experiments.paper.report import write_report

    out_dir = Path(out_dir)
    budget = Budget.of(quick)
    t0 = time.perf_counter()
    with RunLock(out_dir, kind="reproduce"):
        study = paper_study(budget)
        results = run_study(study, out_dir / "study", engine=engine, progress=progress, resume=resume)
        t_train = time.perf_counter() - t0
        data = analyse(results, budget)
        data["dp"], data["dp_refinement"] = dp_optimum(budget, progress)
        best = _find(results, learners=("sbd", "exd"), lam="weighted", mu=data["e3"]["best_mu"])
        exd = _find(results, learners=("exd",))
        data["e5"] = {"exd": realtime_traces(exd), "wbd": realtime_traces(best)}
        e6 = {}
        for cycle in TEST_CYCLES:
            e6[cycle] = {"exd": evaluate_elsewhere(exd, cycle, TEST_SOCS), "wbd": evaluate_elsewhere(best, cycle,
                                                                                                     TEST_SOCS)}
        data["e6_raw"] = e6
        from experiments.paper.e7 import run_e7

        t_e7 = time.perf_counter()
        data["e7"] = run_e7(data["dp"], episodes=budget.episodes, seeds=budget.seeds, dqn_episodes=budget.dqn_episodes,
                            dqn_seeds=budget.dqn_seeds, paper_dqn=budget.paper_dqn, ecms_rounds=budget.ecms_rounds,
                            progress=progress)
        data["e7"]["wall_s"] = time.perf_counter() - t_e7
        from experiments.paper import e8

        t_e8 = time.perf_counter()
        data["e8"] = e8.run_e8(**e8.budget(budget.quick), progress=progress)
        data["e8"]["wall_s"] = time.perf_counter() - t_e8
        data["timing_s"] = {"training": t_train, "total": time.perf_counter() - t0}
        data["budget"] = {"episodes": budget.episodes, "seeds": budget.seeds, "dp_soc_step": budget.dp_step,
                          "dp_refinement": list(budget.dp_refinement),
                          "dqn_episodes": budget.dqn_episodes, "dqn_seeds": budget.dqn_seeds,
                          "ecms_rounds": budget.ecms_rounds, "quick": quick}
        data["environment"] = environment_info()
        write_report(out_dir, data, results)
    return data


def analyse(results: list[ConfigResult], budget: Budget) -> dict:
    """Summaries, paired tests and the weight table from the trained runs."""
    singles = {n: _find(results, learners=(n,)) for n in ("exd", "sbd", "rbd")}
    lams = {m: _find(results, learners=("sbd", "exd"), lam=m, **({"mu": 0.5} if m == "weighted" else {}))
            for m in ("maximum", "random", "weighted")}
    weights = sorted((r for r in results if r.config.lam == "weighted" and r.config.learners == ("sbd", "exd")),
                     key=lambda r: r.config.mu)

    def describe(r: ConfigResult) -> dict:
        fin, first = r.final(), r.first()
        return {"label": r.config.label(), "final": summarize(fin).to_dict(), "first": summarize(first).to_dict(),
                "improvement_pct": summarize(100 * (fin - first) / first).to_dict(),
                "greedy_oec_MJ": summarize(r.greedy_values("oec_MJ")).to_dict(),
                "greedy_end_soc": summarize(r.greedy_values("end_soc")).to_dict(),
                "curve": r.history["energy_efficiency"].tolist(), "theta": r.theta[:, 0, :].tolist()}

    e1 = {n: describe(r) for n, r in singles.items()}
    e2 = {m: describe(r) for m, r in lams.items()}
    table3 = [{"mu": r.config.mu, **describe(r)} for r in weights]
    best = max(table3, key=lambda row: row["final"]["mean"])  # the paper's metric picks mu (E4, E5, E6 use it)
    best_by_oec = min(table3, key=lambda row: row["greedy_oec_MJ"]["mean"])
    best_r = next(r for r in weights if r.config.mu == best["mu"])
    e4 = {n: paired(best_r.final(), singles[n].final()).to_dict() for n in singles}
    e1_pairs = {f"sbd-{n}": paired(singles["sbd"].final(), singles[n].final()).to_dict() for n in ("exd", "rbd")}
    e2_pairs = {f"weighted-{m}": paired(lams["weighted"].final(), lams[m].final()).to_dict()
                for m in ("maximum", "random")}
    return {"e1": e1, "e1_pairs": e1_pairs, "e2": e2, "e2_pairs": e2_pairs,
            "e3": {"table": table3, "best_mu": best["mu"], "best_mu_by_greedy_oec": best_by_oec["mu"]}, "e4": {"best": describe(best_r), "pairs": e4},
            "seeds": results[0].seeds}
