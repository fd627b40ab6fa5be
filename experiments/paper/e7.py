"""E7, beyond the paper: the paper's reward against the equivalent-fuel (priced) reward, with ECMS beside.

Every learner is trained on ``tow1`` from SoC0 50 % (one batch of seeds per configuration) and judged by its
greedy (frozen) policy's *charged* OEC (:mod:`ems.metrics`: the OEC of the shift followed by a standstill
recharge to SoC_ref, no credit above it, unmet demand priced as fuel at the EGU's best efficiency) as a
percentage of DP's, DP minimizing that same charged OEC on a converged SoC grid: on ``tow1`` itself, and on the
unseen cycles ``tow2``..``tow4`` from SoC0 30 / 50 / 70 %. Paired tests compare
configurations on common seeds. The tuned ECMS (hindsight: its factor fitted per cycle and SoC0) and the
adaptive ECMS (no hindsight) stand beside them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

import ems.cycles
from ems import ecms
from ems.simulate import simulate
from experiments.analysis.stats import paired, summarize
from experiments.analysis.tables import md_table
from experiments.paper.studies import builtin_study
from experiments.training import RunBatch, TrainConfig, Trainer, frozen_greedy

LEARN_CYCLE = "tow1"
UNSEEN_CYCLES = ("tow2", "tow3", "tow4")
SOCS = (0.3, 0.5, 0.7)
# E7's configurations are its study file's (paper/studies/e7_priced.toml), as E1-E3's are theirs. Two of its sets
# are used elsewhere too: the priced reward's best tabular set-up found on tow1 (gamma 0, the SoC's deviation from
# the reference, 80 demand bins) and the DQN's learning rate falling linearly from 1e-3 to 1e-4; why each, there
STUDY = "e7_priced"
PRICED_TABULAR, DQN_LEARNING = (builtin_study(STUDY).sets[name] for name in ("priced", "dqn"))
# issue 18's goals for a learned configuration: % of DP on the learning cycle, and frozen on every unseen one
LEARN_GOAL_PCT, UNSEEN_GOAL_PCT = 100.5, 101.0


@dataclass(frozen=True)
class Entry:
    key: str
    label: str
    config: TrainConfig
    seeds: int
    episodes: int


def entries(episodes: int, seeds: int, dqn_episodes: int, dqn_seeds: int, paper_dqn: bool = False) -> list[Entry]:
    """E7's configurations at a budget: the tabular ones at ``episodes`` x ``seeds``, those with a DQN at
    ``dqn_episodes`` x ``dqn_seeds`` (none at 0 seeds; the DQN on the paper's reward only with ``paper_dqn``)."""
    study = builtin_study(STUDY)
    out = []
    for key, label, config in zip(study.names, study.labels, study.configs):
        if config.has_dqn and (dqn_seeds <= 0 or (config.reward == "paper" and not paper_dqn)):
            continue
        n_seeds, n_episodes = (dqn_seeds, dqn_episodes) if config.has_dqn else (seeds, episodes)
        out.append(Entry(key, label, replace(config, episodes=n_episodes), n_seeds, n_episodes))
    return out


def charged_oec(rows: list[dict]) -> np.ndarray:
    """The charged OEC (``charged_oec_MJ``, :mod:`ems.metrics`: DP's own objective) of metric rows."""
    return np.array([r["charged_oec_MJ"] for r in rows])


def _greedy_elsewhere(trainer: Trainer, entry: Entry, cycle: str, socs: tuple[float, ...]) -> list[dict]:
    """The trained runs' frozen greedy policies on ``cycle`` from each SoC0: rows ``[socs * seeds]``."""
    return frozen_greedy(trainer, entry.config, cycle, socs)


def _dp_table(dp_results: dict, cycle: str, soc: float) -> float:
    """DP's charged OEC (the yardstick) of one cell."""
    return dp_results[cycle][f"{soc:g}"]["charged_oec_MJ"]


def _dp_raw(dp_results: dict, cycle: str, soc: float) -> float:
    """DP's raw OEC (its replay's fuel and battery energy, before the charges) of one cell."""
    return dp_results[cycle][f"{soc:g}"]["oec_MJ"]


def run_e7(dp_results: dict, *, episodes: int, seeds: int, dqn_episodes: int, dqn_seeds: int, paper_dqn: bool = False,
           ecms_rounds: int = 2, progress: bool = False) -> dict:
    """Train every entry, evaluate it frozen everywhere, and compare with DP and both ECMS."""
    from tqdm.auto import tqdm

    out: dict = {"entries": {}, "ecms": {}, "pairs": {}, "ecms_rounds": ecms_rounds}
    oec_by_key: dict[str, dict] = {}
    todo = entries(episodes, seeds, dqn_episodes, dqn_seeds, paper_dqn)
    for e in tqdm(todo, desc="E7", disable=not progress, leave=False):
        tr = Trainer(RunBatch.build([e.config] * e.seeds, list(range(e.seeds))))
        for _ in range(e.episodes):
            tr.train_episode()
        cells = {}
        for cycle in (LEARN_CYCLE,) + UNSEEN_CYCLES:
            rows = _greedy_elsewhere(tr, e, cycle, SOCS)
            raw = np.array([r["oec_MJ"] for r in rows]).reshape(len(SOCS), e.seeds)
            charged = charged_oec(rows).reshape(len(SOCS), e.seeds)
            end = np.array([r["end_soc"] for r in rows]).reshape(len(SOCS), e.seeds)
            for i, s in enumerate(SOCS):
                dp_oec = _dp_table(dp_results, cycle, s)
                cells[f"{cycle}@{s:g}"] = {
                    "pct_of_dp": summarize(100 * raw[i] / _dp_raw(dp_results, cycle, s)).to_dict(),
                    "charged_pct_of_dp": summarize(100 * charged[i] / dp_oec).to_dict(),
                    "end_soc": summarize(end[i]).to_dict(), "charged_MJ": charged[i].tolist(),
                    "dp_charged_MJ": dp_oec}
        out["entries"][e.key] = {"label": e.label, "config": e.config.to_dict(), "seeds": e.seeds,
                                 "episodes": e.episodes, "cells": cells,
                                 "engine": tr.engine}
        oec_by_key[e.key] = cells
    for a, b in (("priced_exd", "paper_exd"), ("priced_wbd", "paper_wbd"), ("priced_wbd", "priced_exd"),
                 ("priced_max", "priced_exd"), ("priced_dqn", "paper_dqn"), ("priced_exd", "priced_dqn")):
        if a in oec_by_key and b in oec_by_key:
            n = min(len(oec_by_key[a]["tow1@0.5"]["charged_MJ"]), len(oec_by_key[b]["tow1@0.5"]["charged_MJ"]))
            out["pairs"][f"{a}-{b}"] = {
                cell: paired(np.array(oec_by_key[a][cell]["charged_MJ"][:n]),
                             np.array(oec_by_key[b][cell]["charged_MJ"][:n])).to_dict()
                for cell in ("tow1@0.5", "tow2@0.5", "tow3@0.5", "tow4@0.5")}
    socs = torch.tensor(SOCS, dtype=torch.float64)
    for cycle in (LEARN_CYCLE,) + UNSEEN_CYCLES:
        cyc = ems.cycles.load(cycle)
        s, tuned_metrics = ecms.tune_metrics(cyc, socs, rounds=ecms_rounds)
        tuned = tuned_metrics.rows()
        adaptive = simulate(cyc, ecms.AdaptiveECMSController(), socs, record_traces=False).metrics.rows()
        for name, rows in (("tuned", tuned), ("adaptive", adaptive)):
            charged = charged_oec(rows)
            for i, soc in enumerate(SOCS):
                dp_oec = _dp_table(dp_results, cycle, soc)
                out["ecms"].setdefault(name, {})[f"{cycle}@{soc:g}"] = {
                    "pct_of_dp": 100 * rows[i]["oec_MJ"] / _dp_raw(dp_results, cycle, soc),
                    "charged_pct_of_dp": 100 * charged[i] / dp_oec, "unmet_demand_kWh": rows[i]["unmet_demand_kWh"],
                    "end_soc": rows[i]["end_soc"], **({"s": float(s[i])} if name == "tuned" else {})}
    return out


def best_entry(e7: dict) -> str:
    """The learned configuration with the lowest mean charged OEC on tow1 at SoC0 50 %."""
    return min(e7["entries"], key=lambda k: e7["entries"][k]["cells"]["tow1@0.5"]["charged_pct_of_dp"]["mean"])


def goal_entries(e7: dict, learn_goal: float = LEARN_GOAL_PCT, unseen_goal: float = UNSEEN_GOAL_PCT) -> list[str]:
    """The learned configurations whose mean charged OEC at SoC0 50 % is within ``learn_goal`` % of DP on tow1 and
    within ``unseen_goal`` % frozen on every unseen cycle (issue 18's goals), in E7's order."""
    def mean(key, cycle):
        return e7["entries"][key]["cells"][f"{cycle}@0.5"]["charged_pct_of_dp"]["mean"]
    return [k for k in e7["entries"] if mean(k, LEARN_CYCLE) <= learn_goal
            and all(mean(k, c) <= unseen_goal for c in UNSEEN_CYCLES)]


def _dqn_sentence(e7: dict) -> str:
    """What the report says of its DQN rows' network and learning rate, read from their configurations."""
    configs = [TrainConfig.from_dict(e["config"]) for e in e7["entries"].values()]
    dqn = next((c for c in configs if c.has_dqn), None)
    if dqn is None:
        return ""
    rate = (f"falling linearly from {dqn.dqn_lr:g} to {dqn.dqn_lr_end:g} over the episodes "
            "(`--dqn-lr-schedule linear`)" if dqn.dqn_lr_schedule == "linear" else f"at {dqn.dqn_lr:g} throughout")
    optimizer = "Adam" if dqn.dqn_optimizer == "adam" else "SGD"
    return (f" The DQN rows: a {'-'.join(map(str, dqn.dqn_hidden)) or 'linear'} network on the normalized demand, "
            f"SoC (and, priced, the SoC's deviation from the target), {optimizer} with its learning rate {rate}.")


def lowest(e7: dict, dp_cells: list[str]) -> tuple[float, str, str] | None:
    """The lowest charged OEC % of DP of any single run (every seed of every entry) or ECMS row in any cell:
    ``(pct, label, cell)``. Below 100 would mean a controller beat the yardstick."""
    found = []
    for e in e7["entries"].values():
        for c in dp_cells:
            d = e["cells"][c]
            if d.get("charged_MJ") and "dp_charged_MJ" in d:  # the per-seed figures (older results lack them)
                found.append((100 * min(d["charged_MJ"]) / d["dp_charged_MJ"], e["label"], c))
    for name, d in e7["ecms"].items():
        found += [(d[c]["charged_pct_of_dp"], f"ECMS {name}", c) for c in dp_cells if c in d]
    return min(found) if found else None


def lowest_line(e7: dict, dp_cells: list[str]) -> str:
    found = lowest(e7, dp_cells)
    if found is None:
        return ""
    pct, label, cell = found
    return (f"Lowest charged OEC of any single run or rule in the table: {pct:.3f} % of DP ({label}, {cell}); "
            + ("no controller is below DP." if pct >= 100.0 else "**below DP: the yardstick is not converged here.**"))


def report_lines(e7: dict) -> list[str]:
    """The E7 section of report.md."""
    cells = [f"{c}@{s:g}" for c in (LEARN_CYCLE,) + UNSEEN_CYCLES for s in SOCS]

    def fmt(d: dict) -> str:
        if d["n"] > 1 and np.isfinite(d["ci_low"]):
            return f"{d['mean']:.2f} ({d['ci_low']:.2f}..{d['ci_high']:.2f})"
        return f"{d['mean']:.2f}"

    rows = []
    for key, e in e7["entries"].items():
        rows.append([e["label"], f"{e['seeds']} x {e['episodes']}"] + [fmt(e["cells"][c]["charged_pct_of_dp"])
                                                                      for c in cells])
    for name, d in e7["ecms"].items():
        rows.append([f"ECMS {name}", "-"] + [f"{d[c]['charged_pct_of_dp']:.2f}" for c in cells])
    best = best_entry(e7)
    b = e7["entries"][best]["cells"]
    lines = [
        "## E7: beyond the paper, a reward that prices battery energy",
        "",
        "The paper's reward prices a kJ of battery energy at par with a kJ of fuel, so every learner ends at "
        "battery first, then the guard. The equivalent-fuel reward (`--reward equivalent-fuel`) prices it at "
        "`s(t) = s0 + k (SoC_target(t) - SoC)` kJ of fuel (s0 = 2.85, k = 5, SoC_target falling linearly from SoC0 "
        "to 28 %). Trained on tow1 from SoC0 50 %, judged frozen (greedy) everywhere. Cells: the charged OEC (the "
        "OEC of the shift followed by a standstill recharge to 28 % with the guard's charge, no credit above 28 %, "
        "unmet demand priced as fuel at the EGU's best efficiency) as % of DP's, DP minimizing that same charged "
        "OEC (section DP optimum), mean and 95 % CI over seeds. The tuned ECMS fits its "
        f"factor per cycle and SoC0 in hindsight ({e7.get('ecms_rounds', 2)} round(s) of a 41-factor grid, "
        "`ems.ecms.tune`); the adaptive one needs no hindsight." + _dqn_sentence(e7),
        "",
        md_table(["method", "seeds x episodes"] + cells, rows),
        "",
        f"Best learned configuration on tow1 at SoC0 50 %: **{e7['entries'][best]['label']}**, "
        f"{fmt(b['tow1@0.5']['charged_pct_of_dp'])} % of DP; frozen at SoC0 50 % on tow2 "
        f"{fmt(b['tow2@0.5']['charged_pct_of_dp'])}, tow3 {fmt(b['tow3@0.5']['charged_pct_of_dp'])}, tow4 "
        f"{fmt(b['tow4@0.5']['charged_pct_of_dp'])} %.",
        "",
        f"Within {LEARN_GOAL_PCT:g} % of DP on tow1 and within {UNSEEN_GOAL_PCT:g} % frozen on every unseen cycle "
        "(means at SoC0 50 %): "
        + ("; ".join(f"**{e7['entries'][k]['label']}** (" + ", ".join(
            f"{c} {fmt(e7['entries'][k]['cells'][f'{c}@0.5']['charged_pct_of_dp'])}"
            for c in (LEARN_CYCLE,) + UNSEEN_CYCLES) + ")" for k in goal_entries(e7)) or "none") + ".",
        "",
        "Paired differences of the charged OEC (MJ, A - B, common seeds):",
        "",
        md_table(["A - B", "cell", "mean (MJ)", "95 % CI", "p (t)", "p (Wilcoxon)"],
                 [[pair, cell, f"{d['mean_diff']:.3f}", f"{d['ci_low']:.3f} .. {d['ci_high']:.3f}",
                   f"{d['p_value']:.3g}", f"{d['p_wilcoxon']:.3g}"]
                  for pair, by_cell in e7["pairs"].items() for cell, d in by_cell.items()]),
        "",
        lowest_line(e7, dp_cells=cells),
        "",
        "Raw OEC % of DP and mean end SoC of each cell are in `results.json` (`e7`); where a policy ends below "
        "28 % (on the heavier tow3 and tow4 the guard cannot hold it), its raw OEC falls under DP's, which is why the charged "
        "figure is the one compared.",
        "",
    ]
    return lines
