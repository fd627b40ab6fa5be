# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Quickstart: simulate, train, plot
#
# The series-hybrid towing tractor on its learning cycle `tow1` (one hour of synthetic towing work). We run
# two controllers that need no learning, a thermostat rule and the dynamic-programming (DP) optimum, then
# train a small tabular ensemble (two Q-learners combined by a LAM) and compare its greedy policy with both.
#
# Full size: 10 seeds x 125 episodes and DP at 0.01 % SoC (about a minute on 2 cores). The test suite sets
# `EMS_NOTEBOOK_BUDGET=small` for a smoke run: 3 seeds x 10 episodes on minutes 30-40 of `tow1`, DP at 1 % SoC.

# %%
import os
SMALL = os.environ.get("EMS_NOTEBOOK_BUDGET") == "small"  # the test suite's smoke budget
# Numba's OpenMP workers spin after each fused-kernel call and slow every torch op that follows ~10x on a
# 2-core machine; passive waiting (read when the OpenMP runtime loads, so before any import) avoids it
os.environ.setdefault("OMP_WAIT_POLICY", "passive")

import logging
import warnings
warnings.filterwarnings("ignore", message="IProgress not found")  # no ipywidgets: plain progress bars
logging.getLogger("ray.widgets.util").setLevel(logging.WARNING)  # torchrl imports ray where it is installed

import tempfile
from pathlib import Path

import numpy as np
import matplotlib.pyplot as plt
import torch

import ems.cycles
from ems import dp
from ems.controllers import ThermostatController
from ems.simulate import simulate
from experiments.training import TrainConfig
from experiments.analysis.stats import band, summarize
from experiments.training import train

# %matplotlib inline
torch.set_num_threads(1)  # tiny per-step tensors: one thread is faster than two

SOC0 = 0.5
SEEDS = list(range(3 if SMALL else 10))
EPISODES = 10 if SMALL else 125
DP_SOC_STEP = 1e-2 if SMALL else 1e-4  # DP's SoC grid step (0.01 % at full size, as in the README)
if SMALL:  # minutes 30-40 of tow1
    CYCLE = str(Path(tempfile.mkdtemp(prefix="ems_nb_")) / "tow1_30-40min.csv")
    demand = ems.cycles.load("tow1").power_demand_kw[1800:2400]
    Path(CYCLE).write_text("time_s,power_demand_kw\n" + "".join(f"{t},{p:.3f}\n" for t, p in enumerate(demand)))
else:
    CYCLE = "tow1"
cycle = ems.cycles.load(CYCLE)
print(f"budget: {len(SEEDS)} seeds x {EPISODES} episodes of {len(cycle)} steps, DP at {100 * DP_SOC_STEP:g} % SoC")

# %% [markdown]
# ## The learning cycle

# %%
t_min = cycle.time_s / 60
fig, ax = plt.subplots(figsize=(10, 2.6))
ax.plot(t_min, cycle.power_demand_kw, lw=0.5, color="tab:red")
ax.set(xlabel="time (min)", ylabel="DC-link demand (kW)",
       title=f"{cycle.name}: {cycle.duration_s / 60:.0f} min, {cycle.demand_energy_MJ:.1f} MJ of demand")
plt.show()

# %% [markdown]
# ## Two controllers that need no learning
#
# The thermostat runs the engine-generator (EGU) at full power below 30 % SoC and stops it above 34 %. DP knows
# the whole cycle in advance and minimizes the overall energy consumption (OEC: fuel plus chemical battery
# energy) subject to ending at or above SoC_ref = 28 %. Both run through the same step function, whose SoC
# guard forces the EGU on below 28 %.

# %%
solution = dp.solve(cycle, soc_step=DP_SOC_STEP)
runs = {"thermostat": simulate(cycle, ThermostatController(), SOC0),
        "DP": simulate(cycle, solution.controller(), SOC0)}
for name, res in runs.items():
    m = res.metrics.row(0)
    print(f"{name:>10}: OEC {m['oec_MJ']:6.1f} MJ, fuel {m['fuel_L']:5.2f} L, "
          f"efficiency {100 * m['energy_efficiency']:5.2f} %, end SoC {100 * m['end_soc']:5.2f} %")

# %%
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

# %% [markdown]
# ## Train a tabular ensemble
#
# Two tabular Q-learners, SBD (learner A) and EXD (learner B), each with its own exploration schedule,
# combined by the weighted LAM with mu = 0.9 (90 % of the decisions follow SBD). Each seed is one run, and all
# runs train as one batch. After training, every run's greedy policy drives the cycle once more, without
# exploration.

# %%
config = TrainConfig(learners=("sbd", "exd"), lam="weighted", mu=0.9, episodes=EPISODES, cycle=CYCLE, soc0=SOC0)
result = train([config] * len(SEEDS), SEEDS, out_dir=None, progress=False)
print(f"{config.label()}: {len(SEEDS)} runs x {EPISODES} episodes in {result.wall_s:.1f} s "
      f"({result.env_steps / result.wall_s / 1e6:.2f} M env-steps/s, {result.engine} engine)")

# %%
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

# %%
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

# %% [markdown]
# Next: `02_paper_figures.ipynb` draws the paper's figures from a quick study, and `03_tabular_vs_dqn.ipynb`
# compares the tabular learners with DQN learners. From the command line the same steps are
# `ems simulate`, `ems train` and `ems reproduce` (see the README).
