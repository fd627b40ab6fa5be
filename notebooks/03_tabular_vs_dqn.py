# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Tabular against neural learners, on a reward that prices battery energy
#
# Under the paper's reward every learner ends at the same battery-first policy (about 104 % of DP on `tow1`),
# so a tabular learner and a neural one compare equals. Here every learner is trained on the equivalent-fuel
# reward (`reward="equivalent-fuel"`: a kJ of battery energy costs `s(t) = 2.85 + 5 (SoC_target(t) - SoC)`
# kJ of fuel, the target falling from SoC0 to 28 % over the cycle; README "Beyond the paper"), with no
# discount (`gamma = 0`) and the SoC seen as its deviation from the target: as extra table bins for the
# tabular learners, as a continuous input for the DQN. The methods: EXD with the paper's reward (where the
# paper's learners end), EXD on the priced reward with the paper's 20 demand bins and with 80 (the priced
# reward's differences between actions are a few kW, so table resolution starts to matter), SBD + EXD
# weighted at mu = 0.9, a DQN exploring by EXD, and SBD + DQN weighted at mu = 0.9, all on `tow1` from
# SoC 50 % with the same seeds. We compare
#
# * learning curves: the energy efficiency of each training episode, mean and 95 % CI over seeds;
# * the final greedy policy's OEC as a percentage of the DP optimum from the same SoC;
# * wall time of training, and sample efficiency: the env steps a run needs to reach 95 % of its final
#   training efficiency.
#
# Full size: 10 seeds x 30 episodes (3600 steps each) and DP at 0.01 % SoC; the DQN runs take most of the
# time (several minutes each on 2 cores). `EMS_NOTEBOOK_BUDGET=small`: 2 seeds x 3 episodes on minutes
# 30-40 of `tow1`, DP at 1 % SoC. The conclusion in the last cell is written from the numbers of the run.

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
from dataclasses import replace
from pathlib import Path

import numpy as np
import matplotlib.pyplot as plt
import torch
from IPython.display import Markdown, display

import ems.cycles
from ems import dp
from ems.simulate import simulate
from experiments.analysis.comparison import Comparison, conclusion_markdown, table_markdown
from experiments.analysis.stats import band
from experiments.paper.e7 import DQN_LEARNING, PRICED_TABULAR
from experiments.training import TrainConfig
from experiments.training import train

# %matplotlib inline
torch.set_num_threads(1)  # tiny per-step tensors: one thread is faster than two
logging.getLogger("torchrl").setLevel(logging.WARNING)
warnings.filterwarnings("ignore", message="To copy construct from a tensor")

SOC0 = 0.5
SEEDS = list(range(2 if SMALL else 10))
EPISODES = 3 if SMALL else 30
DP_SOC_STEP = 1e-2 if SMALL else 1e-4
if SMALL:  # minutes 30-40 of tow1
    CYCLE = str(Path(tempfile.mkdtemp(prefix="ems_nb_")) / "tow1_30-40min.csv")
    demand = ems.cycles.load("tow1").power_demand_kw[1800:2400]
    Path(CYCLE).write_text("time_s,power_demand_kw\n" + "".join(f"{t},{p:.3f}\n" for t, p in enumerate(demand)))
else:
    CYCLE = "tow1"
cycle = ems.cycles.load(CYCLE)
print(f"{len(SEEDS)} seeds x {EPISODES} episodes of {len(cycle)} steps, DP at {100 * DP_SOC_STEP:g} % SoC")

# %% [markdown]
# ## The methods
#
# Every field not named keeps its default (`experiments/training/config.py`): learning rate 0.5 for the tables; for the
# DQN a 64-64 MLP on the normalized demand, SoC and deviation from the SoC target, Adam with its learning rate
# falling linearly from 1e-3 to 1e-4 over the episodes (E7's `DQN_LEARNING`: at a constant rate the greedy
# policy keeps moving with the last minibatches), a 20 000-step replay, a minibatch of 32 every 4 steps after
# 500 warm-up steps, a soft target network (tau 0.01).
# `PRICED_TABULAR` is E7's best tabular set-up (`experiments/paper/e7.py`): the priced reward, gamma 0, the
# deviation axis over +-10 % in 12 bins, 80 demand bins.

# %%
base = TrainConfig(episodes=EPISODES, cycle=CYCLE, soc0=SOC0)
priced = replace(base, **PRICED_TABULAR)
METHODS = {
    "EXD paper reward": replace(base, learners=("exd",)),
    "EXD 20 bins": replace(priced, learners=("exd",), power_bins=20),
    "EXD": replace(priced, learners=("exd",)),
    "SBD+EXD mu=0.9": replace(priced, learners=("sbd", "exd"), lam="weighted", mu=0.9),
    "DQN": replace(priced, learners=("dqn",), **DQN_LEARNING),
    "SBD+DQN mu=0.9": replace(priced, learners=("sbd", "dqn"), lam="weighted", mu=0.9, **DQN_LEARNING),
}
NEURAL = {"DQN", "SBD+DQN mu=0.9"}

# %% [markdown]
# ## Train every method on the same seeds
#
# Two short warm-up runs first load the compiled kernels (tabular, and DQN), so that no method's wall time
# includes a compilation.

# %%
for warm_up in ("EXD", "SBD+DQN mu=0.9"):
    train([replace(METHODS[warm_up], episodes=1)], [0], out_dir=None, progress=False, evaluate=False,
          compare_thermostat=False)
results = {}
for name, config in METHODS.items():
    results[name] = res = train([config] * len(SEEDS), SEEDS, out_dir=None, progress=False)
    print(f"{name:>15}: {res.wall_s:7.1f} s, {res.env_steps / res.wall_s / 1e3:8.1f} k env-steps/s "
          f"({res.engine} engine)")

# %% [markdown]
# ## The DP optimum from the same SoC

# %%
solution = dp.solve(cycle, soc_step=DP_SOC_STEP)
dp_metrics = simulate(cycle, solution.controller(), SOC0, record_traces=False).metrics.row(0)
dp_oec = dp_metrics["oec_MJ"]
thermostat = results["EXD"].thermostat
print(f"DP: OEC {dp_oec:.2f} MJ, end SoC {100 * dp_metrics['end_soc']:.2f} %; "
      f"thermostat {100 * thermostat['oec_MJ'] / dp_oec:.2f} % of DP")

# %% [markdown]
# ## Learning curves
#
# Left: the efficiency of each training episode (still exploring), mean and 95 % CI over seeds; one episode is
# one pass through the cycle, the same number of env steps for every method. Right: the same curves against
# the wall time of training.

# %%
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

# %% [markdown]
# ## Final greedy OEC, wall time and sample efficiency
#
# Greedy OEC: every run's trained policy drives the cycle once without exploring; the percentage is of the DP
# optimum. Sample efficiency: the first episode at which a run's training efficiency reaches 95 % of its own
# final efficiency (mean of its last five episodes), in env steps. These figures, the paired tests and the
# conclusion are computed by `experiments/analysis/comparison.py` from the run's plain numbers.

# %%
comparison = Comparison.from_results(results, NEURAL, dp_oec, thermostat, len(cycle), SOC0)
rows = comparison.summaries()
display(Markdown(table_markdown(comparison)))

# %%
fig, axes = plt.subplots(1, 2, figsize=(13, 4))
names = list(rows)
colors = ["tab:orange" if n in NEURAL else "tab:blue" for n in names]
for i, n in enumerate(names):
    p = rows[n].pct_dp_summary
    axes[0].errorbar([i], [p.mean], yerr=[p.half_width], fmt="o", capsize=5, color=colors[i])
axes[0].axhline(100 * thermostat["oec_MJ"] / dp_oec, color="k", ls=":", label="thermostat")
axes[0].axhline(100, color="0.5", lw=0.8, label="DP optimum")
axes[0].set_xticks(range(len(names)), names)
axes[0].set(ylabel="greedy OEC (% of DP)", title="Final greedy policy (mean and 95 % CI over seeds)")
axes[0].grid(alpha=0.3)
axes[0].legend(loc="center left")
axes[1].bar(names, [rows[n].wall_s for n in names], color=colors)
axes[1].set(yscale="log", ylabel="training wall time (s)", title=f"{len(SEEDS)} runs x {EPISODES} episodes, one batch")
for ax in axes:
    ax.tick_params(axis="x", labelrotation=20)
plt.show()

# %% [markdown]
# ## Conclusion
#
# The cell records the run's numbers in its output (the README's quote of the conclusion is tested against
# them) and writes the conclusion from them.

# %%
display(comparison.mimebundle(), raw=True)  # the numbers, so that the README's quote can be checked against them
display(Markdown(conclusion_markdown(comparison)))
