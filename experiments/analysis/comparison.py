"""Tabular against neural learners on common seeds: the analysis of ``notebooks/03_tabular_vs_dqn``.

A :class:`Comparison` holds the plain per-seed numbers of one run of the notebook (training curves, greedy
OEC and end SoC, wall times, the DP optimum and the thermostat). Everything the notebook concludes is a pure
function of it: the per-method summaries, the results table and the conclusion's Markdown. The notebook
records the comparison in its last cell's outputs (:meth:`Comparison.mimebundle`), so that
``tests/test_notebooks.py`` rebuilds the conclusion from the committed numbers and checks the README's quote
of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from experiments.analysis.stats import Paired, Summary, paired, summarize
from experiments.analysis.tables import md_table

RECORD_MIME = "application/vnd.ems.comparison+json"  # the output that carries a recorded comparison
YARDSTICK = "EXD paper reward"  # a reference point only: never the "best tabular" learner
# the pairs the conclusion states, each (A, B): A against B
LIKE_FOR_LIKE = ("DQN", "EXD")  # the same EXD schedule and random draws, a network against a table
RESOLUTION = ("EXD 20 bins", "EXD")  # the paper's 20 demand bins against 80
REWARD = (YARDSTICK, "EXD")  # the paper's reward against the priced one
SIGNIFICANCE = 0.05  # two-sided paired t-test level for "closer to the optimum"
REACHED = 0.95  # sample efficiency: the first episode at this fraction of the run's final efficiency
LAST_EPISODES = 5  # a run's final efficiency: the mean of its last episodes (fewer if it has fewer)


@dataclass(frozen=True)
class MethodRuns:
    """One method's runs on the common seeds, as training left them."""

    efficiency: np.ndarray  # [episodes, seeds] energy efficiency (fraction) of each training episode
    greedy_oec_MJ: np.ndarray  # [seeds] OEC of the trained greedy policy on one pass of the cycle
    greedy_end_soc: np.ndarray  # [seeds] its end SoC (fraction)
    wall_s: float  # wall time of training all seeds as one batch
    neural: bool = False  # whether a DQN takes part
    engine: str = ""  # the engine that trained it (fused, general, compiled); "" when not recorded

    def __post_init__(self):
        eff, oec, soc = (np.asarray(x) for x in (self.efficiency, self.greedy_oec_MJ, self.greedy_end_soc))
        if eff.ndim != 2 or eff.shape[0] < 1 or oec.shape != (eff.shape[1],) or soc.shape != oec.shape:
            raise ValueError(f"need efficiency [episodes, seeds] and greedy values [seeds], got "
                             f"{eff.shape}, {oec.shape}, {soc.shape}")

    @classmethod
    def from_result(cls, result, neural: bool = False) -> MethodRuns:
        """From an ``experiments.training.TrainResult`` that evaluated its greedy policies."""
        if not result.greedy:
            raise ValueError("the training did not evaluate its greedy policies")
        return cls(efficiency=result.history["energy_efficiency"].numpy(),
                   greedy_oec_MJ=np.array([g["oec_MJ"] for g in result.greedy]),
                   greedy_end_soc=np.array([g["end_soc"] for g in result.greedy]),
                   wall_s=float(result.wall_s), neural=neural, engine=result.engine)


@dataclass(frozen=True)
class MethodSummary:
    """One method's figures: percentages of the DP optimum and of efficiency, and env steps per run."""

    pct_dp: np.ndarray  # [seeds] greedy OEC as a percentage of the DP optimum
    pct_dp_summary: Summary
    final: Summary  # final training efficiency (%)
    first: float  # mean efficiency of the first episode (%)
    end_soc: float  # mean greedy end SoC (fraction)
    steps95: Summary  # env steps to reach REACHED of the run's final efficiency
    wall_s: float


@dataclass(frozen=True)
class Verdict:
    """A against B in percentage points of DP, paired over the common seeds."""

    text: str
    test: Paired

    @property
    def significant(self) -> bool:
        return bool(np.isfinite(self.test.p_value) and self.test.p_value < SIGNIFICANCE)


@dataclass(frozen=True)
class Comparison:
    """The numbers of one run of the comparison: every method on the same seeds and cycle."""

    methods: dict[str, MethodRuns]
    dp_oec_MJ: float  # the DP optimum's OEC from the same SoC
    thermostat_oec_MJ: float
    thermostat_end_soc: float
    thermostat_efficiency: float
    cycle_steps: int  # env steps of one episode
    soc0: float  # start SoC (fraction)

    def __post_init__(self):
        shapes = {np.asarray(m.efficiency).shape for m in self.methods.values()}
        if len(shapes) != 1:
            raise ValueError(f"every method needs the same episodes and seeds, got {sorted(shapes)}")

    @classmethod
    def from_results(cls, results: dict, neural, dp_oec_MJ: float, thermostat: dict, cycle_steps: int,
                     soc0: float) -> Comparison:
        """From the notebook's ``TrainResult`` per method name; ``neural``: the names with a DQN."""
        return cls({n: MethodRuns.from_result(r, n in neural) for n, r in results.items()}, float(dp_oec_MJ),
                   float(thermostat["oec_MJ"]), float(thermostat["end_soc"]), float(thermostat["energy_efficiency"]),
                   int(cycle_steps), float(soc0))

    @property
    def episodes(self) -> int:
        return int(np.asarray(next(iter(self.methods.values())).efficiency).shape[0])

    @property
    def seeds(self) -> int:
        return int(np.asarray(next(iter(self.methods.values())).efficiency).shape[1])

    @property
    def thermostat_pct_dp(self) -> float:
        return 100 * self.thermostat_oec_MJ / self.dp_oec_MJ

    def summary(self, name: str) -> MethodSummary:
        m = self.methods[name]
        eff = np.asarray(m.efficiency)
        final = eff[-min(LAST_EPISODES, eff.shape[0]):].mean(0)
        reached = (eff >= REACHED * final).argmax(0) + 1  # first episode at REACHED of the run's final
        pct = 100 * np.asarray(m.greedy_oec_MJ) / self.dp_oec_MJ
        return MethodSummary(pct, summarize(pct), summarize(100 * final), float(100 * eff[0].mean()),
                             float(np.mean(m.greedy_end_soc)), summarize(reached * self.cycle_steps), m.wall_s)

    def summaries(self) -> dict[str, MethodSummary]:
        return {name: self.summary(name) for name in self.methods}

    def compare(self, a: str, b: str) -> Verdict:
        """How ``a``'s greedy OEC stands against ``b``'s, in percentage points of DP."""
        t = paired(self.summary(a).pct_dp, self.summary(b).pct_dp)
        if np.isfinite(t.p_value):
            p = f"p = {t.p_value:.2g}"
        else:
            p = "too few seeds for a t-test" if t.n < 2 else "no t-test: every seed differs by the same"
        side = "above" if t.mean_diff > 0 else "below"
        return Verdict(f"{a} is {abs(t.mean_diff):.2f} percentage points of DP {side} {b} ({p}, paired over seeds)", t)

    def best(self, neural: bool) -> str:
        """The method of that kind nearest the DP optimum (mean over seeds); the yardstick never counts."""
        names = [n for n, m in self.methods.items() if m.neural == neural and n != YARDSTICK]
        if not names:
            raise ValueError(f"no {'neural' if neural else 'tabular'} method to compare")
        return min(names, key=lambda n: self.summary(n).pct_dp_summary.mean)

    def to_dict(self) -> dict:
        """Plain JSON values. The methods are a list, since notebook files sort the keys of their JSON and the
        order is the table's; the efficiency's dtype is kept, so that a reload computes the same figures."""
        methods = [{"name": n, "efficiency": np.asarray(m.efficiency).tolist(),
                    "efficiency_dtype": str(np.asarray(m.efficiency).dtype),
                    "greedy_oec_MJ": np.asarray(m.greedy_oec_MJ, dtype=np.float64).tolist(),
                    "greedy_end_soc": np.asarray(m.greedy_end_soc, dtype=np.float64).tolist(),
                    "wall_s": float(m.wall_s), "neural": bool(m.neural), "engine": m.engine}
                   for n, m in self.methods.items()]
        return {"methods": methods, "dp_oec_MJ": self.dp_oec_MJ, "thermostat_oec_MJ": self.thermostat_oec_MJ,
                "thermostat_end_soc": self.thermostat_end_soc, "thermostat_efficiency": self.thermostat_efficiency,
                "cycle_steps": self.cycle_steps, "soc0": self.soc0}

    @classmethod
    def from_dict(cls, data: dict) -> Comparison:
        methods = {m["name"]: MethodRuns(np.asarray(m["efficiency"], dtype=m["efficiency_dtype"]),
                                         np.asarray(m["greedy_oec_MJ"], dtype=np.float64),
                                         np.asarray(m["greedy_end_soc"], dtype=np.float64), float(m["wall_s"]),
                                         bool(m["neural"]), str(m.get("engine", ""))) for m in data["methods"]}
        return cls(methods, float(data["dp_oec_MJ"]), float(data["thermostat_oec_MJ"]),
                   float(data["thermostat_end_soc"]), float(data["thermostat_efficiency"]), int(data["cycle_steps"]),
                   float(data["soc0"]))

    def mimebundle(self) -> dict:
        """For ``IPython.display.display(..., raw=True)``: a one-line text and the numbers as JSON."""
        text = f"<recorded comparison: {len(self.methods)} methods x {self.seeds} seeds x {self.episodes} episodes>"
        return {"text/plain": text, RECORD_MIME: self.to_dict()}


ENGINE_WORDS = {"fused": "a fused Numba kernel", "general": "the general PyTorch pipeline",
                "compiled": "the general pipeline under torch.compile"}


def _engines(c: Comparison, tab: str, net: str) -> str:
    """Which engine trained each side of the wall-time ratio, when the run recorded it."""
    words = [ENGINE_WORDS.get(c.methods[n].engine) for n in (tab, net)]
    if None in words:
        return "engines not recorded"
    if words[0] == words[1]:
        return f"both in {words[0]}"
    return f"the tables in {words[0]}, the DQN in {words[1]}"


def table_markdown(comparison: Comparison) -> str:
    """The results table, one row per method and one for the thermostat."""
    rows = [[name, f"{r.first:.2f}", f"{r.final.mean:.2f}", f"{r.pct_dp_summary.mean:.2f}",
             f"{r.pct_dp_summary.ci_low:.2f} .. {r.pct_dp_summary.ci_high:.2f}", f"{100 * r.end_soc:.2f}",
             f"{r.steps95.mean:,.0f}", f"{r.wall_s:.2f}"] for name, r in comparison.summaries().items()]
    rows.append(["thermostat", None, None, f"{comparison.thermostat_pct_dp:.2f}", None,
                 f"{100 * comparison.thermostat_end_soc:.2f}", None, None])
    return md_table(["method", "first episode (%)", "final training efficiency (%)", "greedy OEC (% of DP)", "95 % CI",
                     "greedy end SoC (%)", "env steps to 95 % of final (per run)", "training wall time (s)"], rows)


def _against_thermostat(comparison: Comparison, name: str) -> str:
    """Whether ``name``'s 95 % CI of greedy OEC lies below, above or across the thermostat's (to two decimals)."""
    s, thermo, tol = comparison.summary(name).pct_dp_summary, comparison.thermostat_pct_dp, 0.005
    if (s.ci_high if np.isfinite(s.ci_high) else s.mean) < thermo - tol:
        return "beats it"
    if (s.ci_low if np.isfinite(s.ci_low) else s.mean) > thermo + tol:
        return "is worse than it"
    return "is level with it"


def conclusion_markdown(comparison: Comparison) -> str:
    """The notebook's conclusion, written from the numbers of the run."""
    c, rows = comparison, comparison.summaries()
    missing = {n for pair in (LIKE_FOR_LIKE, RESOLUTION, REWARD) for n in pair} - set(rows)
    if missing:
        raise ValueError(f"the conclusion needs the methods {sorted(missing)}")
    best = c.compare(c.best(neural=True), c.best(neural=False))
    if best.significant:
        verdict = f"the {'tabular' if best.test.mean_diff > 0 else 'DQN-based'} learners end closer to the optimum"
    else:
        verdict = "the best tabular and the best DQN-based learner end level within the noise"
    like, bins, reward = (c.compare(*pair).text for pair in (LIKE_FOR_LIKE, RESOLUTION, REWARD))
    net, tab = LIKE_FOR_LIKE
    curves = {n: 100 * np.asarray(c.methods[n].efficiency).mean(1) for n in LIKE_FOR_LIKE}
    curve_gap = float(np.abs(curves[net] - curves[tab]).max())
    wall_ratio = rows[net].wall_s / rows[tab].wall_s
    steps = ", ".join(f"{n} {r.steps95.mean / 1e3:.1f} k" for n, r in rows.items())
    pct_list = ", ".join(f"{n} {r.pct_dp_summary.mean:.2f} %" for n, r in rows.items())
    dqn_vs_thermo = _against_thermostat(c, net)
    budget = f"{c.seeds} seeds x {c.episodes} episodes of {c.cycle_steps} steps, from SoC {100 * c.soc0:.0f} %"
    return f"""**Conclusion ({budget}, priced reward).**
On this budget {verdict}: of the best of each kind, {best.text}. Like for like (the same EXD
exploration schedule and random draws), {like}; table resolution: {bins}; the reward:
{reward}; their training curves differ by at most
{curve_gap:.2f} percentage points of efficiency in any episode. Greedy OEC as a percentage of the DP optimum
({c.dp_oec_MJ:.1f} MJ): {pct_list}; the thermostat is at {c.thermostat_pct_dp:.2f} %, and the DQN alone {dqn_vs_thermo}.
Training the DQN took {rows[net].wall_s:.1f} s against {rows[tab].wall_s:.2f} s for EXD
({wall_ratio:.0f} x; {_engines(c, tab, net)}).
Env steps per run to reach 95 % of the final training efficiency: {steps}."""
