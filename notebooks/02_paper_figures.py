# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # The paper's figures from a quick study
#
# The experiments E1-E6 of the paper (SPEC 5) at the budget of `ems reproduce --quick`: the 14 distinct
# configurations of E1-E3 x 5 seeds x 30 episodes on `tow1`, DP at 0.1 % SoC, the trained policies replayed on
# `tow1` (E5) and on the test cycles `tow2`..`tow4` (E6). The cells below are the steps of
# `experiments.paper.reproduce.reproduce`, one by one, and the figures are the report's own. The full-size report
# (25 seeds x 125 episodes) is `docs/report_full.md`; at this budget the curves are shorter and the intervals
# wider. `EMS_NOTEBOOK_BUDGET=small`: 2 seeds x 3 episodes on minutes 30-40 of every cycle, DP at 1 % SoC.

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
import time
from pathlib import Path

from dataclasses import replace

import torch
from IPython.display import Image, Markdown, display

import ems.cycles
from agents.schedules import ScheduleSpec
from ems import dp
from ems.simulate import simulate
from experiments.analysis.plots import plot_schedules
from experiments.paper import reproduce as rp
from experiments.paper.report import claims, md_table, robustness_rows, write_report
from experiments.sweeps.study import Study, run_study
from experiments.training import environment_info

torch.set_num_threads(1)  # tiny per-step tensors: one thread is faster than two

budget = rp.Budget(episodes=3, seeds=2, dp_step=1e-2) if SMALL else rp.Budget.of(quick=True)
out = Path(tempfile.mkdtemp(prefix="ems_paper_figures_"))
CYCLES = {name: name for name in ("tow1",) + rp.TEST_CYCLES}
if SMALL:  # minutes 30-40 of every cycle, as demand CSVs
    for name in CYCLES:
        CYCLES[name] = str(out / f"{name}.csv")
        demand = ems.cycles.load(name).power_demand_kw[1800:2400]
        Path(CYCLES[name]).write_text("time_s,power_demand_kw\n"
                                      + "".join(f"{t},{p:.3f}\n" for t, p in enumerate(demand)))
print(budget)

# %% [markdown]
# ## Fig. 7: the E2E schedules
#
# The exploration probability theta(K) of the three schedules over the paper's 125 episodes (`ems schedules`).

# %%
episodes = list(range(1, 126))
theta = {name: [ScheduleSpec.parse(name).value_at(k) for k in episodes] for name in ("exd", "sbd", "rbd")}
display(Image(filename=str(plot_schedules(episodes, theta, out / "fig7_schedules.png"))))

# %% [markdown]
# ## Train E1-E3 as one study
#
# E1: the single learners EXD, SBD, RBD. E2: SBD + EXD under the maximum, random and weighted (50/50) LAM.
# E3: the weighted LAM at nine proportions mu = 0.1 .. 0.9. Every configuration sees the same seeds.

# %%
study = rp.paper_study(budget)
study = Study(study.name, [replace(c, cycle=CYCLES["tow1"]) for c in study.configs], study.seeds)
t0 = time.perf_counter()
results = run_study(study, out / "study", progress=False)
t_train = time.perf_counter() - t0
print(f"{len(study.configs)} configurations x {len(study.seeds)} seeds x {budget.episodes} episodes "
      f"in {t_train:.1f} s")

# %% [markdown]
# ## Statistics, DP, E5 and E6
#
# Summaries and paired tests over seeds, the DP optimum on every cycle from SoC 30/50/70 % (what
# `experiments.paper.reproduce.dp_optimum` does), the best weighted ensemble and EXD replayed on the learning cycle
# (E5) and on the test cycles (E6); then the report.

# %%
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

# %% [markdown]
# ## Fig. 6: the single learners (E1)

# %%
display(Image(filename=str(figures / "fig6_single_learners.png")))

# %% [markdown]
# ## The E2E schedules as the learners ran them

# %%
display(Image(filename=str(figures / "fig7_e2e.png")))

# %% [markdown]
# ## Fig. 8: the LAM methods (E2)

# %%
display(Image(filename=str(figures / "fig8_lam_methods.png")))

# %% [markdown]
# ## Table 3: the weighted LAM's proportions (E3)

# %%
display(Image(filename=str(figures / "fig_e3_weights.png")))
display(Markdown(md_table(
    ["A (SBD)", "B (EXD)", "final efficiency (%)", "95 % CI (%)", "greedy OEC (MJ)"],
    [[f"{100 * r['mu']:.0f} %", f"{100 * (1 - r['mu']):.0f} %", f"{100 * r['final']['mean']:.3f}",
      f"{100 * r['final']['ci_low']:.3f} .. {100 * r['final']['ci_high']:.3f}", f"{r['greedy_oec_MJ']['mean']:.2f}"]
     for r in data["e3"]["table"]])))

# %% [markdown]
# ## Fig. 9: the best weighted ensemble against the single learners (E4)

# %%
display(Image(filename=str(figures / "fig9_best_vs_single.png")))

# %% [markdown]
# ## Fig. 10: the trained policies in a real-time run on the learning cycle (E5)

# %%
display(Image(filename=str(figures / "fig10_realtime.png")))

# %% [markdown]
# ## The paper's claims at this budget
#
# Each claim of the paper with ours beside it (p-values: paired t-tests over common seeds). The README's
# table is the full-size version.

# %%
table = claims(data, robustness_rows(data))
display(Markdown(md_table(["claim", "paper", "ours", "supported"],
                          [[c["claim"], c["paper"], c["ours"], "yes" if c["supported"] else "no"] for c in table])))
print(f"training {data['timing_s']['training']:.0f} s, everything {data['timing_s']['total']:.0f} s")
