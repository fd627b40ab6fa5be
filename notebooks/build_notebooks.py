"""Writes the notebooks of this folder from the cell lists below, and executes them through a Jupyter kernel.

    python notebooks/build_notebooks.py                 # build and execute all three at full size, save with outputs
    python notebooks/build_notebooks.py 03_tabular_vs_dqn
    EMS_NOTEBOOK_BUDGET=small python notebooks/build_notebooks.py --no-save   # smoke run, nothing written
    python notebooks/build_notebooks.py --build-only    # cells only, no outputs

The notebooks only import from the package (``ems``, ``envs``, ``agents``, ``experiments``) and plot.
``EMS_NOTEBOOK_BUDGET=small`` (set by ``tests/test_notebooks.py``) shrinks seeds, episodes, the cycle and
the DP grid so that each notebook runs in seconds; without it they run at the sizes stated in their cells.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
BUDGET_VAR = "EMS_NOTEBOOK_BUDGET"

SETUP = '''import os
SMALL = os.environ.get("EMS_NOTEBOOK_BUDGET") == "small"  # the test suite's smoke budget
# Numba's OpenMP workers spin after each fused-kernel call and slow every torch op that follows ~10x on a
# 2-core machine; passive waiting (read when the OpenMP runtime loads, so before any import) avoids it
os.environ.setdefault("OMP_WAIT_POLICY", "passive")

import logging
import warnings
warnings.filterwarnings("ignore", message="IProgress not found")  # no ipywidgets: plain progress bars
logging.getLogger("ray.widgets.util").setLevel(logging.WARNING)  # torchrl imports ray where it is installed
'''

# the learning cycle: tow1, or ten busy minutes of it at the small budget (written as a demand CSV)
CYCLE_CELL = '''if SMALL:  # minutes 30-40 of tow1
    CYCLE = str(Path(tempfile.mkdtemp(prefix="ems_nb_")) / "tow1_30-40min.csv")
    demand = ems.cycles.load("tow1").power_demand_kw[1800:2400]
    Path(CYCLE).write_text("time_s,power_demand_kw\\n" + "".join(f"{t},{p:.3f}\\n" for t, p in enumerate(demand)))
else:
    CYCLE = "tow1"
cycle = ems.cycles.load(CYCLE)
'''

# the per-step tensors of training are tiny: one thread beats two that wait on each other (on a shared
# 2-core machine the DQN pipeline ran 10x slower with two)
THREADS = "torch.set_num_threads(1)  # tiny per-step tensors: one thread is faster than two\n"


def md(text: str):
    return new_markdown_cell(text.strip("\n"))


def code(text: str):
    return new_code_cell(text.strip("\n"))


# --- 01: quickstart ---------------------------------------------------------------------------------------
QUICKSTART = [
    md("""
# Quickstart: simulate, train, plot

The series-hybrid towing tractor on its learning cycle `tow1` (one hour of synthetic towing work). We run
two controllers that need no learning, a thermostat rule and the dynamic-programming (DP) optimum, then
train a small tabular ensemble (two Q-learners combined by a LAM) and compare its greedy policy with both.

Full size: 10 seeds x 125 episodes and DP at 0.01 % SoC (about a minute on 2 cores). The test suite sets
`EMS_NOTEBOOK_BUDGET=small` for a smoke run: 3 seeds x 10 episodes on minutes 30-40 of `tow1`, DP at 1 % SoC.
"""),
    code(SETUP + '''
import tempfile
from pathlib import Path

import numpy as np
import matplotlib.pyplot as plt
import torch

import ems.cycles
from ems import dp
from ems.controllers import ThermostatController
from ems.simulate import simulate
from experiments.config import TrainConfig
from experiments.stats import band, summarize
from experiments.trainer import train

%matplotlib inline
''' + THREADS + '''
SOC0 = 0.5
SEEDS = list(range(3 if SMALL else 10))
EPISODES = 10 if SMALL else 125
DP_SOC_STEP = 1e-2 if SMALL else 1e-4  # DP's SoC grid step (0.01 % at full size, as in the README)
''' + CYCLE_CELL + '''print(f"budget: {len(SEEDS)} seeds x {EPISODES} episodes of {len(cycle)} steps, DP at {100 * DP_SOC_STEP:g} % SoC")
'''),
    md("## The learning cycle"),
    code('''
t_min = cycle.time_s / 60
fig, ax = plt.subplots(figsize=(10, 2.6))
ax.plot(t_min, cycle.power_demand_kw, lw=0.5, color="tab:red")
ax.set(xlabel="time (min)", ylabel="DC-link demand (kW)",
       title=f"{cycle.name}: {cycle.duration_s / 60:.0f} min, {cycle.demand_energy_MJ:.1f} MJ of demand")
plt.show()
'''),
    md("""
## Two controllers that need no learning

The thermostat runs the engine-generator (EGU) at full power below 30 % SoC and stops it above 34 %. DP knows
the whole cycle in advance and minimizes the overall energy consumption (OEC: fuel plus chemical battery
energy) subject to ending at or above SoC_ref = 28 %. Both run through the same step function, whose SoC
guard forces the EGU on below 28 %.
"""),
    code('''
solution = dp.solve(cycle, soc_step=DP_SOC_STEP)
runs = {"thermostat": simulate(cycle, ThermostatController(), SOC0),
        "DP": simulate(cycle, solution.controller(), SOC0)}
for name, res in runs.items():
    m = res.metrics.row(0)
    print(f"{name:>10}: OEC {m['oec_MJ']:6.1f} MJ, fuel {m['fuel_L']:5.2f} L, "
          f"efficiency {100 * m['energy_efficiency']:5.2f} %, end SoC {100 * m['end_soc']:5.2f} %")
'''),
    code('''
fig, axes = plt.subplots(3, 1, figsize=(10, 6.5), sharex=True)
for ax, (name, res), color in zip(axes[1:], runs.items(), ("tab:blue", "tab:orange")):
    axes[0].plot(t_min, 100 * res.traces["soc"][:, 0].numpy(), color=color, label=name)
    ax.plot(t_min, res.traces["egu_power_kw"][:, 0].numpy(), lw=0.6, color=color)
    ax.set_ylabel(f"{name} EGU (kW)")
axes[0].axhline(28, color="k", ls="--", lw=0.8, label="SoC_ref")
axes[0].set_ylabel("SoC (%)")
axes[0].legend()
axes[-1].set_xlabel("time (min)")
plt.show()
'''),
    md("""
## Train a tabular ensemble

Two tabular Q-learners, SBD (learner A) and EXD (learner B), each with its own exploration schedule,
combined by the weighted LAM with mu = 0.9 (90 % of the decisions follow SBD). Each seed is one run, and all
runs train as one batch. After training, every run's greedy policy drives the cycle once more, without
exploration.
"""),
    code('''
config = TrainConfig(learners=("sbd", "exd"), lam="weighted", mu=0.9, episodes=EPISODES, cycle=CYCLE, soc0=SOC0)
result = train([config] * len(SEEDS), SEEDS, out_dir=None, progress=False)
print(f"{config.label()}: {len(SEEDS)} runs x {EPISODES} episodes in {result.wall_s:.1f} s "
      f"({result.env_steps / result.wall_s / 1e6:.2f} M env-steps/s, {result.backend} backend)")
'''),
    code('''
eff = 100 * result.history["energy_efficiency"].numpy()  # [episodes, seeds]
mean, low, high = band(eff)
episodes = np.arange(1, EPISODES + 1)
fig, ax = plt.subplots(figsize=(8, 4))
ax.plot(episodes, mean, label=f"{config.label()}, mean of {len(SEEDS)} seeds")
ax.fill_between(episodes, low, high, alpha=0.3, label="95 % CI")
ax.axhline(100 * result.thermostat["energy_efficiency"], color="tab:red", ls="--", label="thermostat")
ax.set(xlabel="episode", ylabel="energy efficiency (%)", title=f"Learning curve on {cycle.name} (while exploring)")
ax.grid(alpha=0.3)
ax.legend()
plt.show()
'''),
    code('''
greedy = summarize([g["oec_MJ"] for g in result.greedy])
dp_oec = runs["DP"].metrics.row(0)["oec_MJ"]
thermostat_oec = result.thermostat["oec_MJ"]
print(f"greedy ensemble: OEC {greedy.mean:.2f} MJ (95 % CI {greedy.ci_low:.2f} .. {greedy.ci_high:.2f}), "
      f"{100 * greedy.mean / dp_oec:.1f} % of DP")
print(f"thermostat:      OEC {thermostat_oec:.2f} MJ, {100 * thermostat_oec / dp_oec:.1f} % of DP")
fig, ax = plt.subplots(figsize=(6, 3.5))
ax.bar(["DP", "greedy ensemble", "thermostat"], [dp_oec, greedy.mean, thermostat_oec],
       yerr=[0, greedy.half_width, 0], capsize=4, color=["0.5", "tab:blue", "tab:red"])
ax.set(ylabel=f"OEC on {cycle.name} (MJ)", ylim=(0.9 * dp_oec, None), title=f"From SoC {100 * SOC0:.0f} %")
plt.show()
'''),
    md("""
Next: `02_paper_figures.ipynb` draws the paper's figures from a quick study, and `03_tabular_vs_dqn.ipynb`
compares the tabular learners with DQN learners. From the command line the same steps are
`ems simulate`, `ems train` and `ems reproduce` (see the README).
"""),
]

# --- 02: the paper's figures -------------------------------------------------------------------------------
PAPER_FIGURES = [
    md("""
# The paper's figures from a quick study

The experiments E1-E6 of the paper (SPEC 5) at the budget of `ems reproduce --quick`: the 14 distinct
configurations of E1-E3 x 5 seeds x 30 episodes on `tow1`, DP at 0.1 % SoC, the trained policies replayed on
`tow1` (E5) and on the test cycles `tow2`..`tow4` (E6). The cells below are the steps of
`experiments.reproduce.reproduce`, one by one, and the figures are the report's own. The full-size report
(25 seeds x 125 episodes) is `docs/report_full.md`; at this budget the curves are shorter and the intervals
wider. `EMS_NOTEBOOK_BUDGET=small`: 2 seeds x 3 episodes on minutes 30-40 of every cycle, DP at 1 % SoC.
"""),
    code(SETUP + '''
import tempfile
import time
from pathlib import Path

from dataclasses import replace

import torch
from IPython.display import Image, Markdown, display

import ems.cycles
from agents.schedules import ScheduleSpec
from ems import dp
from ems.simulate import simulate
from experiments import reproduce as rp
from experiments.plots import plot_schedules
from experiments.report import claims, md_table, robustness_rows, write_report
from experiments.study import Study, run_study
from experiments.trainer import environment_info

''' + THREADS + '''
budget = rp.Budget(episodes=3, seeds=2, dp_step=1e-2) if SMALL else rp.Budget.of(quick=True)
out = Path(tempfile.mkdtemp(prefix="ems_paper_figures_"))
CYCLES = {name: name for name in ("tow1",) + rp.TEST_CYCLES}
if SMALL:  # minutes 30-40 of every cycle, as demand CSVs
    for name in CYCLES:
        CYCLES[name] = str(out / f"{name}.csv")
        demand = ems.cycles.load(name).power_demand_kw[1800:2400]
        Path(CYCLES[name]).write_text("time_s,power_demand_kw\\n"
                                      + "".join(f"{t},{p:.3f}\\n" for t, p in enumerate(demand)))
print(budget)
'''),
    md("""
## Fig. 7: the E2E schedules

The exploration probability theta(K) of the three schedules over the paper's 125 episodes (`ems schedules`).
"""),
    code('''
episodes = list(range(1, 126))
theta = {name: [ScheduleSpec.parse(name).value_at(k) for k in episodes] for name in ("exd", "sbd", "rbd")}
display(Image(filename=str(plot_schedules(episodes, theta, out / "fig7_schedules.png"))))
'''),
    md("""
## Train E1-E3 as one study

E1: the single learners EXD, SBD, RBD. E2: SBD + EXD under the maximum, random and weighted (50/50) LAM.
E3: the weighted LAM at nine proportions mu = 0.1 .. 0.9. Every configuration sees the same seeds.
"""),
    code('''
study = rp.paper_study(budget)
study = Study(study.name, [replace(c, cycle=CYCLES["tow1"]) for c in study.configs], study.seeds)
t0 = time.perf_counter()
results = run_study(study, out / "study", progress=False)
t_train = time.perf_counter() - t0
print(f"{len(study.configs)} configurations x {len(study.seeds)} seeds x {budget.episodes} episodes "
      f"in {t_train:.1f} s")
'''),
    md("""
## Statistics, DP, E5 and E6

Summaries and paired tests over seeds, the DP optimum on every cycle from SoC 30/50/70 % (what
`experiments.reproduce.dp_optimum` does), the best weighted ensemble and EXD replayed on the learning cycle
(E5) and on the test cycles (E6); then the report.
"""),
    code('''
data = rp.analyse(results, budget)
data["dp"] = {}
socs = torch.tensor(rp.TEST_SOCS, dtype=torch.float64)
for name, source in CYCLES.items():
    cycle = ems.cycles.load(source)
    solution = dp.solve(cycle, soc_step=budget.dp_step)
    m = simulate(cycle, solution.controller(), socs, record_traces=False).metrics
    data["dp"][name] = {f"{s:g}": {"oec_MJ": float(m.oec_MJ[i]), "end_soc": float(m.end_soc[i]),
                                   "value_MJ": solution.optimal_oec_MJ(s)} for i, s in enumerate(rp.TEST_SOCS)}


def find(**fields):
    return next(r for r in results if all(getattr(r.config, k) == v for k, v in fields.items()))


exd = find(learners=("exd",))
best = find(learners=("sbd", "exd"), lam="weighted", mu=data["e3"]["best_mu"])
data["e5"] = {"exd": rp.realtime_traces(exd, CYCLES["tow1"]), "wbd": rp.realtime_traces(best, CYCLES["tow1"])}
data["e6_raw"] = {c: {"exd": rp.evaluate_elsewhere(exd, CYCLES[c], rp.TEST_SOCS),
                      "wbd": rp.evaluate_elsewhere(best, CYCLES[c], rp.TEST_SOCS)} for c in rp.TEST_CYCLES}
data["timing_s"] = {"training": t_train, "total": time.perf_counter() - t0}
data["budget"] = {"episodes": budget.episodes, "seeds": budget.seeds, "dp_soc_step": budget.dp_step, "quick": True}
data["environment"] = environment_info()
write_report(out, data, results)
figures = out / "figures"
print(f"report and figures written to a temporary folder; best weighted proportion mu = {data['e3']['best_mu']:g}")
'''),
    md("## Fig. 6: the single learners (E1)"),
    code('display(Image(filename=str(figures / "fig6_single_learners.png")))'),
    md("## The E2E schedules as the learners ran them"),
    code('display(Image(filename=str(figures / "fig7_e2e.png")))'),
    md("## Fig. 8: the LAM methods (E2)"),
    code('display(Image(filename=str(figures / "fig8_lam_methods.png")))'),
    md("## Table 3: the weighted LAM's proportions (E3)"),
    code('''
display(Image(filename=str(figures / "fig_e3_weights.png")))
display(Markdown(md_table(
    ["A (SBD)", "B (EXD)", "final efficiency (%)", "95 % CI (%)", "greedy OEC (MJ)"],
    [[f"{100 * r['mu']:.0f} %", f"{100 * (1 - r['mu']):.0f} %", f"{100 * r['final']['mean']:.3f}",
      f"{100 * r['final']['ci_low']:.3f} .. {100 * r['final']['ci_high']:.3f}", f"{r['greedy_oec_MJ']['mean']:.2f}"]
     for r in data["e3"]["table"]])))
'''),
    md("## Fig. 9: the best weighted ensemble against the single learners (E4)"),
    code('display(Image(filename=str(figures / "fig9_best_vs_single.png")))'),
    md("## Fig. 10: the trained policies in a real-time run on the learning cycle (E5)"),
    code('display(Image(filename=str(figures / "fig10_realtime.png")))'),
    md("""
## The paper's claims at this budget

Each claim of the paper with ours beside it (p-values: paired t-tests over common seeds). The README's
table is the full-size version.
"""),
    code('''
table = claims(data, robustness_rows(data))
display(Markdown(md_table(["claim", "paper", "ours", "supported"],
                          [[c["claim"], c["paper"], c["ours"], "yes" if c["supported"] else "no"] for c in table])))
print(f"training {data['timing_s']['training']:.0f} s, everything {data['timing_s']['total']:.0f} s")
'''),
]

# --- 03: tabular against neural learners -------------------------------------------------------------------
TABULAR_VS_DQN = [
    md("""
# Tabular against neural learners, on a reward that prices battery energy

Under the paper's reward every learner ends at the same battery-first policy (about 104 % of DP on `tow1`),
so a tabular learner and a neural one compare equals. Here every learner is trained on the equivalent-fuel
reward (`reward="equivalent-fuel"`: a kJ of battery energy costs `s(t) = 2.85 + 5 (SoC_target(t) - SoC)`
kJ of fuel, the target falling from SoC0 to 28 % over the cycle; README "Beyond the paper"), with no
discount (`gamma = 0`) and the SoC seen as its deviation from the target: as extra table bins for the
tabular learners, as a continuous input for the DQN. The methods: EXD with the paper's reward (where the
paper's learners end), EXD on the priced reward with the paper's 20 demand bins and with 80 (the priced
reward's differences between actions are a few kW, so table resolution starts to matter), SBD + EXD
weighted at mu = 0.9, a DQN exploring by EXD, and SBD + DQN weighted at mu = 0.9, all on `tow1` from
SoC 50 % with the same seeds. We compare

* learning curves: the energy efficiency of each training episode, mean and 95 % CI over seeds;
* the final greedy policy's OEC as a percentage of the DP optimum from the same SoC;
* wall time of training, and sample efficiency: the env steps a run needs to reach 95 % of its final
  training efficiency.

Full size: 10 seeds x 30 episodes (3600 steps each) and DP at 0.01 % SoC; the DQN runs take most of the
time (several minutes each on 2 cores). `EMS_NOTEBOOK_BUDGET=small`: 2 seeds x 3 episodes on minutes
30-40 of `tow1`, DP at 1 % SoC. The conclusion in the last cell is written from the numbers of the run.
"""),
    code(SETUP + '''
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import matplotlib.pyplot as plt
import torch
from IPython.display import Markdown, display

import ems.cycles
from ems import dp
from ems.simulate import simulate
from experiments.beyond import PRICED_TABULAR
from experiments.config import TrainConfig
from experiments.stats import band, paired, summarize
from experiments.trainer import train

%matplotlib inline
''' + THREADS + '''logging.getLogger("torchrl").setLevel(logging.WARNING)
warnings.filterwarnings("ignore", message="To copy construct from a tensor")

SOC0 = 0.5
SEEDS = list(range(2 if SMALL else 10))
EPISODES = 3 if SMALL else 30
DP_SOC_STEP = 1e-2 if SMALL else 1e-4
''' + CYCLE_CELL + '''print(f"{len(SEEDS)} seeds x {EPISODES} episodes of {len(cycle)} steps, DP at {100 * DP_SOC_STEP:g} % SoC")
'''),
    md("""
## The methods

Every field not named keeps its default (`experiments/config.py`): learning rate 0.5 for the tables; for the
DQN a 64-64 MLP on the normalized demand, SoC and deviation from the SoC target, Adam at 1e-3, a 20 000-step
replay, a minibatch of 32 every 4 steps after 500 warm-up steps, a soft target network (tau 0.01).
`PRICED_TABULAR` is E7's best tabular set-up (`experiments/beyond.py`): the priced reward, gamma 0, the
deviation axis over +-10 % in 12 bins, 80 demand bins.
"""),
    code('''
base = TrainConfig(episodes=EPISODES, cycle=CYCLE, soc0=SOC0)
priced = replace(base, **PRICED_TABULAR)
METHODS = {
    "EXD paper reward": replace(base, learners=("exd",)),
    "EXD 20 bins": replace(priced, learners=("exd",), power_bins=20),
    "EXD": replace(priced, learners=("exd",)),
    "SBD+EXD mu=0.9": replace(priced, learners=("sbd", "exd"), lam="weighted", mu=0.9),
    "DQN": replace(priced, learners=("dqn",)),
    "SBD+DQN mu=0.9": replace(priced, learners=("sbd", "dqn"), lam="weighted", mu=0.9),
}
NEURAL = {"DQN", "SBD+DQN mu=0.9"}
'''),
    md("""
## Train every method on the same seeds

One short warm-up run first loads the compiled tabular kernel, so that no method's wall time includes it.
"""),
    code('''
train([replace(METHODS["EXD"], episodes=1)], [0], out_dir=None, progress=False, evaluate=False,
      compare_thermostat=False)
results = {}
for name, config in METHODS.items():
    results[name] = res = train([config] * len(SEEDS), SEEDS, out_dir=None, progress=False)
    print(f"{name:>15}: {res.wall_s:7.1f} s, {res.env_steps / res.wall_s / 1e3:8.1f} k env-steps/s "
          f"({res.backend} backend)")
'''),
    md("## The DP optimum from the same SoC"),
    code('''
solution = dp.solve(cycle, soc_step=DP_SOC_STEP)
dp_metrics = simulate(cycle, solution.controller(), SOC0, record_traces=False).metrics.row(0)
dp_oec = dp_metrics["oec_MJ"]
thermostat = results["EXD"].thermostat
print(f"DP: OEC {dp_oec:.2f} MJ, end SoC {100 * dp_metrics['end_soc']:.2f} %; "
      f"thermostat {100 * thermostat['oec_MJ'] / dp_oec:.2f} % of DP")
'''),
    md("""
## Learning curves

Left: the efficiency of each training episode (still exploring), mean and 95 % CI over seeds; one episode is
one pass through the cycle, the same number of env steps for every method. Right: the same curves against
the wall time of training.
"""),
    code('''
fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
episodes = np.arange(1, EPISODES + 1)
for name, res in results.items():
    mean, low, high = band(100 * res.history["energy_efficiency"].numpy())
    style = "--" if name in NEURAL else "-"
    axes[0].plot(episodes, mean, style, label=name)
    axes[0].fill_between(episodes, low, high, alpha=0.2)
    axes[1].plot(episodes * res.wall_s / EPISODES, mean, style, label=name)
axes[0].set(xlabel=f"episode ({len(cycle)} env steps per run each)", ylabel="energy efficiency (%)",
            title="Training efficiency (mean and 95 % CI over seeds)")
axes[1].set(xscale="log", xlabel="wall time of training (s, all seeds in one batch)",
            ylabel="energy efficiency (%)", title="Against wall time")
for ax in axes:
    ax.axhline(100 * thermostat["energy_efficiency"], color="k", ls=":", lw=1, label="thermostat")
    ax.grid(alpha=0.3)
axes[0].legend(fontsize=8)
plt.show()
'''),
    md("""
## Final greedy OEC, wall time and sample efficiency

Greedy OEC: every run's trained policy drives the cycle once without exploring; the percentage is of the DP
optimum. Sample efficiency: the first episode at which a run's training efficiency reaches 95 % of its own
final efficiency (mean of its last five episodes), in env steps.
"""),
    code('''
LAST = min(5, EPISODES)
rows = {}
for name, res in results.items():
    eff = res.history["energy_efficiency"].numpy()  # [episodes, seeds]
    final = eff[-LAST:].mean(0)
    reached = (eff >= 0.95 * final).argmax(0) + 1  # first episode at 95 % of the run's final efficiency
    oec = np.array([g["oec_MJ"] for g in res.greedy])
    rows[name] = {"oec": oec, "pct_dp": summarize(100 * oec / dp_oec), "final": summarize(100 * final),
                  "first": float(100 * eff[0].mean()), "end_soc": float(np.mean([g["end_soc"] for g in res.greedy])),
                  "steps95": summarize(reached * len(cycle)), "wall_s": res.wall_s}
lines = ["| method | first episode (%) | final training efficiency (%) | greedy OEC (% of DP) | 95 % CI | "
         "greedy end SoC (%) | env steps to 95 % of final (per run) | training wall time (s) |", "|" + "---|" * 8]
for name, r in rows.items():
    lines.append(f"| {name} | {r['first']:.2f} | {r['final'].mean:.2f} | {r['pct_dp'].mean:.2f} | "
                 f"{r['pct_dp'].ci_low:.2f} .. {r['pct_dp'].ci_high:.2f} | {100 * r['end_soc']:.2f} | "
                 f"{r['steps95'].mean:,.0f} | {r['wall_s']:.2f} |")
lines.append(f"| thermostat | | | {100 * thermostat['oec_MJ'] / dp_oec:.2f} | | {100 * thermostat['end_soc']:.2f} | | |")
display(Markdown("\\n".join(lines)))
'''),
    code('''
fig, axes = plt.subplots(1, 2, figsize=(13, 4))
names = list(rows)
colors = ["tab:orange" if n in NEURAL else "tab:blue" for n in names]
for i, n in enumerate(names):
    p = rows[n]["pct_dp"]
    axes[0].errorbar([i], [p.mean], yerr=[p.half_width], fmt="o", capsize=5, color=colors[i])
axes[0].axhline(100 * thermostat["oec_MJ"] / dp_oec, color="k", ls=":", label="thermostat")
axes[0].axhline(100, color="0.5", lw=0.8, label="DP optimum")
axes[0].set_xticks(range(len(names)), names)
axes[0].set(ylabel="greedy OEC (% of DP)", title="Final greedy policy (mean and 95 % CI over seeds)")
axes[0].grid(alpha=0.3)
axes[0].legend(loc="center left")
axes[1].bar(names, [rows[n]["wall_s"] for n in names], color=colors)
axes[1].set(yscale="log", ylabel="training wall time (s)", title=f"{len(SEEDS)} runs x {EPISODES} episodes, one batch")
for ax in axes:
    ax.tick_params(axis="x", labelrotation=20)
plt.show()
'''),
    md("## Conclusion"),
    code('''
def compare(a, b):
    """How a's greedy OEC stands against b's, in percentage points of DP, paired over the common seeds."""
    t = paired(100 * rows[a]["oec"] / dp_oec, 100 * rows[b]["oec"] / dp_oec)
    p = f"p = {t.p_value:.2g}" if np.isfinite(t.p_value) else "too few seeds for a t-test"
    side = "above" if t.mean_diff > 0 else "below"
    text = f"{a} is {abs(t.mean_diff):.2f} percentage points of DP {side} {b} ({p}, paired over seeds)"
    return text, t.mean_diff, bool(np.isfinite(t.p_value) and t.p_value < 0.05)


tab = min((n for n in rows if n not in NEURAL | {"EXD paper reward"}), key=lambda n: rows[n]["pct_dp"].mean)
net = min((n for n in rows if n in NEURAL), key=lambda n: rows[n]["pct_dp"].mean)
best_text, diff, significant = compare(net, tab)
if significant:
    verdict = f"the {'tabular' if diff > 0 else 'DQN-based'} learners end closer to the optimum"
else:
    verdict = "the best tabular and the best DQN-based learner end level within the noise"
like_text, _, _ = compare("DQN", "EXD")
bins_text, _, _ = compare("EXD 20 bins", "EXD")
reward_text, _, _ = compare("EXD paper reward", "EXD")
curve = {n: 100 * results[n].history["energy_efficiency"].numpy().mean(1) for n in ("DQN", "EXD")}
curve_gap = float(np.abs(curve["DQN"] - curve["EXD"]).max())
thermo_pct = 100 * thermostat["oec_MJ"] / dp_oec
d, tol = rows["DQN"]["pct_dp"], 0.005  # tol: the two decimals shown
if (d.ci_high if np.isfinite(d.ci_high) else d.mean) < thermo_pct - tol:
    dqn_vs_thermo = "beats it"
elif (d.ci_low if np.isfinite(d.ci_low) else d.mean) > thermo_pct + tol:
    dqn_vs_thermo = "is worse than it"
else:
    dqn_vs_thermo = "is level with it"
wall_ratio = rows["DQN"]["wall_s"] / rows["EXD"]["wall_s"]
steps = ", ".join(f"{n} {rows[n]['steps95'].mean / 1e3:.1f} k" for n in rows)
pct_list = ", ".join(f"{n} {rows[n]['pct_dp'].mean:.2f} %" for n in rows)
conclusion = f"""**Conclusion ({len(SEEDS)} seeds x {EPISODES} episodes of {len(cycle)} steps, from SoC {100 * SOC0:.0f} %, priced reward).**
On this budget {verdict}: of the best of each kind, {best_text}. Like for like (the same EXD
exploration schedule and random draws), {like_text}; table resolution: {bins_text}; the reward:
{reward_text}; their training curves differ by at most
{curve_gap:.2f} percentage points of efficiency in any episode. Greedy OEC as a percentage of the DP optimum
({dp_oec:.1f} MJ): {pct_list}; the thermostat is at {thermo_pct:.2f} %, and the DQN alone {dqn_vs_thermo}.
Training the DQN took {rows['DQN']['wall_s']:.1f} s against {rows['EXD']['wall_s']:.2f} s for EXD
({wall_ratio:.0f} x; the tables run in the fused Numba kernel, the DQN in the general PyTorch pipeline).
Env steps per run to reach 95 % of the final training efficiency: {steps}."""
display(Markdown(conclusion))
'''),
]

NOTEBOOKS = {
    "01_quickstart": QUICKSTART,
    "02_paper_figures": PAPER_FIGURES,
    "03_tabular_vs_dqn": TABULAR_VS_DQN,
}


def build(name: str):
    """The notebook ``name`` without outputs."""
    nb = new_notebook(cells=[nbformat.from_dict(c) for c in NOTEBOOKS[name]])
    for i, cell in enumerate(nb.cells):
        cell.id = f"cell-{i:02d}"  # stable ids: a rebuild changes only what changed
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3 (ipykernel)", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    return nb


def execute(nb, timeout: int | None = None):
    """Run every cell of ``nb`` in a fresh kernel of this interpreter, from the repository root (in place).

    The kernel is ``python3`` resolved to ``sys.executable`` (ipykernel's own spec), whatever kernelspecs
    the user has installed; it inherits this process's environment, and so ``EMS_NOTEBOOK_BUDGET``.
    """
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import AsyncKernelManager
    from nbclient import NotebookClient

    with tempfile.TemporaryDirectory() as empty:
        ksm = KernelSpecManager(kernel_dirs=[empty])  # no installed specs: python3 is this interpreter
        km = AsyncKernelManager(kernel_name="python3", kernel_spec_manager=ksm)
        NotebookClient(nb, km=km, timeout=timeout, kernel_name="python3",
                       resources={"metadata": {"path": str(ROOT)}}).execute()
    return nb


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("names", nargs="*", help=f"notebooks to build (default: all of {', '.join(NOTEBOOKS)})")
    parser.add_argument("--build-only", action="store_true", help="write the cells without executing them")
    parser.add_argument("--no-save", action="store_true", help="execute without writing the notebooks")
    parser.add_argument("--timeout", type=int, default=None, help="seconds per cell (default: no limit)")
    args = parser.parse_args(argv)
    names = args.names or list(NOTEBOOKS)
    budget = os.environ.get(BUDGET_VAR) or "full"
    for name in names:
        nb = build(name)
        if not args.build_only:
            t0 = time.perf_counter()
            execute(nb, args.timeout)
            wall = time.perf_counter() - t0
            nb.metadata["ems"] = {"budget": budget, "wall_s": round(wall, 1)}
            print(f"{name}: executed at the {budget} budget in {wall:.1f} s", file=sys.stderr)
        if not args.no_save:
            nbformat.write(nb, HERE / f"{name}.ipynb")
    return 0


if __name__ == "__main__":
    sys.exit(main())
