"""The reproduction report: ``report.md`` with PNG figures and ``results.json``, written atomically."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from agents.schedules import ScheduleSpec
from experiments.analysis.stats import paired, summarize
from experiments.analysis.tables import md_table
from experiments.training.io import atomic_write_json, atomic_write_text


def e7_lines(e7: dict) -> list[str]:
    from experiments.paper.e7 import report_lines

    return report_lines(e7)


def e8_lines(e8: dict) -> list[str]:
    from experiments.paper.e8 import report_lines

    return report_lines(e8)

PAPER = {
    "e1_sbd_minus_exd": 1.69, "e1_sbd_minus_rbd": 0.72, "e1_sbd_improvement": 6.21,
    "e2_w_minus_max": 1.06, "e2_w_minus_random": 5.06, "e3_best_mu": 0.9, "e3_best_eff": 36.98,
    "e4_w_minus_exd": 1.15, "e4_min_margin": 0.5, "e6_min_saving": 1.04, "e6_max_saving": 2.61,
}
ALPHA = 0.05


def pct(x: float, nd: int = 2) -> str:
    return f"{100 * x:.{nd}f}"


def ci_pct(s: dict, nd: int = 2) -> str:
    return f"{100 * s['ci_low']:.{nd}f} .. {100 * s['ci_high']:.{nd}f}"


def _figures(out: Path, data: dict) -> dict[str, str]:
    """The report's figures under ``out/figures`` (drawn by :mod:`experiments.analysis.plots`): file name -> link."""
    from experiments.analysis import plots

    fig_dir = out / "figures"
    e1 = data["e1"]
    singles = {k.upper(): v["curve"] for k, v in e1.items()}
    best = data["e4"]["best"]
    episodes = np.arange(1, len(e1["exd"]["curve"]) + 1)
    drawn = {
        "fig6_single_learners.png": lambda path: plots.plot_learning_curves(singles, "E1: single learners", path),
        "fig8_lam_methods.png": lambda path: plots.plot_learning_curves(
            {k: v["curve"] for k, v in data["e2"].items()}, "E2: LAM methods (A = SBD, B = EXD)", path),
        "fig9_best_vs_single.png": lambda path: plots.plot_learning_curves(
            {best["label"]: best["curve"], **singles}, "E4: best weighted vs single", path),
        "fig7_e2e.png": lambda path: plots.plot_schedules(
            episodes, {n: np.asarray(e1[n]["theta"])[:, 0] for n in ("exd", "sbd", "rbd")}, path,
            title="E2E trajectories (as run)", from_zero=False),
        "fig_e3_weights.png": lambda path: plots.plot_weight_study(data["e3"]["table"], path),
        "fig10_realtime.png": lambda path: plots.plot_realtime(
            {"EXD": data["e5"]["exd"], "weighted": data["e5"]["wbd"]},
            "E5: trained greedy policies on tow1 from SoC 50 % (mean and 95 % CI over seeds)", path),
    }
    for name, draw in drawn.items():
        draw(fig_dir / name)
    return {name: f"figures/{name}" for name in drawn}


def robustness_rows(data: dict) -> list[dict]:
    rows = []
    for cycle, d in data["e6_raw"].items():
        for i, soc in enumerate((0.3, 0.5, 0.7)):
            dp_oec = data["dp"][cycle][f"{soc:g}"]["oec_MJ"]
            for mode in ("frozen", "online"):
                exd = np.asarray(d["exd"][f"{mode}_oec_MJ"][i])
                wbd = np.asarray(d["wbd"][f"{mode}_oec_MJ"][i])
                sav = summarize((exd - wbd) / exd)
                test = paired(exd, wbd)
                exd_c = np.asarray(d["exd"][f"{mode}_oec_soc_corrected_MJ"][i])
                wbd_c = np.asarray(d["wbd"][f"{mode}_oec_soc_corrected_MJ"][i])
                sav_c = summarize((exd_c - wbd_c) / exd_c)
                rows.append({
                    "cycle": cycle, "soc0": soc, "mode": mode,
                    "exd_end_soc": float(np.mean(d["exd"][f"{mode}_end_soc"][i])),
                    "wbd_end_soc": float(np.mean(d["wbd"][f"{mode}_end_soc"][i])),
                    "exd_oec_MJ": float(exd.mean()), "wbd_oec_MJ": float(wbd.mean()),
                    "saving": sav.mean, "saving_ci_low": sav.ci_low, "saving_ci_high": sav.ci_high,
                    "saving_soc_corrected": sav_c.mean,
                    "p_value": test.p_value, "exd_pct_of_dp": 100 * float(exd.mean()) / dp_oec,
                    "wbd_pct_of_dp": 100 * float(wbd.mean()) / dp_oec, "dp_oec_MJ": dp_oec,
                })
    return rows


def claims(data: dict, rob: list[dict]) -> list[dict]:
    e1, e2, e3, e4 = data["e1"], data["e2"], data["e3"], data["e4"]
    pp = lambda a, b: 100 * (a["final"]["mean"] - b["final"]["mean"])  # noqa: E731 - percentage points
    sig = lambda key, table, m=1: table[key]["p_value"] * m < ALPHA and table[key]["mean_diff"] > 0  # noqa: E731
    n_mu = len(e3["table"])
    frozen = [r for r in rob if r["mode"] == "frozen"]
    savings = [100 * r["saving"] for r in frozen]
    best_mu = e3["best_mu"]
    best_row = next(r for r in e3["table"] if r["mu"] == best_mu)
    tied = [r["mu"] for r in e3["table"]
            if r["final"]["ci_high"] >= best_row["final"]["ci_low"]]
    impr = {n: e1[n]["improvement_pct"]["mean"] for n in e1}

    def diff_claim(claim: str, paper: float, a: dict, b: dict, pairs: dict, key: str) -> dict:
        """A claim that method ``a`` ends above method ``b``: paper's margin, ours with its paired p-value."""
        return {"claim": claim, "paper": f"+{paper}", "ours": f"{pp(a, b):+.3f} (p={pairs[key]['p_value']:.3g})",
                "supported": sig(key, pairs)}

    out = [
        diff_claim("E1: SBD ends above EXD (pp of efficiency)", PAPER["e1_sbd_minus_exd"], e1["sbd"], e1["exd"],
                   data["e1_pairs"], "sbd-exd"),
        diff_claim("E1: SBD ends above RBD (pp)", PAPER["e1_sbd_minus_rbd"], e1["sbd"], e1["rbd"], data["e1_pairs"],
                   "sbd-rbd"),
        {"claim": "E1: SBD improves most from first to last episodes (%; direction only: mechanical from the schedules, "
                  "SBD starts the most random)", "paper": f"{PAPER['e1_sbd_improvement']}",
         "ours": ", ".join(f"{n.upper()} {impr[n]:.2f}" for n in ("sbd", "exd", "rbd")),
         "supported": impr["sbd"] >= max(impr.values())},
        diff_claim("E2: weighted ends above maximum (pp)", PAPER["e2_w_minus_max"], e2["weighted"], e2["maximum"],
                   data["e2_pairs"], "weighted-maximum"),
        diff_claim("E2: weighted ends above random (pp)", PAPER["e2_w_minus_random"], e2["weighted"], e2["random"],
                   data["e2_pairs"], "weighted-random"),
        {"claim": "E3: the best proportion is 90 % SBD / 10 % EXD", "paper": "mu = 0.9",
         "ours": f"mu = {best_mu:g} (CI overlaps: {', '.join(f'{m:g}' for m in tied)})",
         "supported": best_mu == PAPER["e3_best_mu"]},
        *([{"claim": "E3 by greedy OEC: the best proportion is 90 % SBD / 10 % EXD", "paper": "mu = 0.9",
            "ours": f"mu = {e3['best_mu_by_greedy_oec']:g} (lowest mean greedy OEC)",
            "supported": e3["best_mu_by_greedy_oec"] == PAPER["e3_best_mu"]}] if "best_mu_by_greedy_oec" in e3 else []),
        {"claim": "E4: best weighted ends above EXD (pp)", "paper": f"+{PAPER['e4_w_minus_exd']}",
         "ours": f"{100 * e4['pairs']['exd']['mean_diff']:+.3f} (p={e4['pairs']['exd']['p_value']:.3g})",
         "supported": sig("exd", e4["pairs"], n_mu)},
        {"claim": "E4: best weighted beats every single learner by >= 0.5 pp", "paper": ">= 0.5",
         "ours": ", ".join(f"{n.upper()} {100 * e4['pairs'][n]['mean_diff']:+.3f}" for n in ("exd", "sbd", "rbd")),
         "supported": all(100 * e4["pairs"][n]["mean_diff"] >= PAPER["e4_min_margin"] and e4["pairs"][n]["p_value"]
                          * n_mu < ALPHA for n in ("exd", "sbd", "rbd"))},
        {"claim": f"E5: weighted (mu = {best_mu:g}, picked by final efficiency in E3) loses less energy than EXD "
                  "on the learning cycle (MJ)", "paper": "less loss",
         "ours": f"EXD {np.mean(data['e5']['exd']['total_loss_MJ']):.2f}, weighted "
                 f"{np.mean(data['e5']['wbd']['total_loss_MJ']):.2f}",
         "supported": bool(paired(data["e5"]["exd"]["total_loss_MJ"], data["e5"]["wbd"]["total_loss_MJ"]).mean_diff > 0
                           and paired(data["e5"]["exd"]["total_loss_MJ"], data["e5"]["wbd"]["total_loss_MJ"]).p_value
                           < ALPHA)},
        {"claim": "E6: weighted saves 1.04-2.61 % against EXD on every test case (frozen policy)",
         "paper": f"{PAPER['e6_min_saving']} .. {PAPER['e6_max_saving']}",
         "ours": f"{min(savings):.2f} .. {max(savings):.2f}",
         "supported": all(r["saving"] > 0 and r["p_value"] < ALPHA for r in frozen)},
        {"claim": "E6: both methods end near SoC_ref = 28 %", "paper": "28.0-28.1 %",
         "ours": f"{min(min(r['exd_end_soc'], r['wbd_end_soc']) for r in frozen) * 100:.2f} .. "
                 f"{max(max(r['exd_end_soc'], r['wbd_end_soc']) for r in frozen) * 100:.2f} %",
         "supported": all(abs(r["exd_end_soc"] - 0.28) < 0.01 and abs(r["wbd_end_soc"] - 0.28) < 0.01 for r in frozen)},
    ]
    return out


def write_report(out: Path, data: dict, results) -> None:
    out = Path(out)
    figs = _figures(out, data)
    rob = robustness_rows(data)
    cl = claims(data, rob)
    b = data["budget"]
    dp1 = data["dp"]["tow1"]["0.5"]["oec_MJ"]
    lines = [
        "# Reproduction of Shuai et al.: ensemble Q-learning with E2E ratio control",
        "",
        f"Budget: {b['seeds']} seeds x {b['episodes']} episodes per configuration"
        f"{' (quick mode)' if b['quick'] else ''}; DP at {100 * b['dp_soc_step']:g} % SoC. Cycles are this "
        "project's synthetic towing shifts, not the paper's PRDC-1..4, so the paper's numbers are a shape to "
        "compare with, not values to match. Final efficiency = mean of the last 10 episodes of a run; intervals "
        "are 95 % Student-t CIs over seeds; p-values are two-sided paired t-tests on common seeds. "
        f"Wall time {data['timing_s']['total']:.0f} s (training {data['timing_s']['training']:.0f} s).",
        "",
        "## Claims",
        "",
        md_table(["claim", "paper", "ours", "supported"],
                 [[c["claim"], c["paper"], c["ours"], "yes" if c["supported"] else "no"] for c in cl]),
        "",
        "## E1 and E2: learning curves",
        "",
        "### Table E1-E2",
        "",
        md_table(["method", "first 10 (%)", "final (%)", "final 95 % CI (%)", "improvement (%)", "greedy OEC (MJ)",
                  "greedy OEC % of DP"],
                 [[d["label"], pct(d["first"]["mean"], 3), pct(d["final"]["mean"], 3), ci_pct(d["final"], 3),
                   f"{d['improvement_pct']['mean']:.2f}", f"{d['greedy_oec_MJ']['mean']:.2f}",
                   f"{100 * d['greedy_oec_MJ']['mean'] / dp1:.2f}"]
                  for d in list(data["e1"].values()) + list(data["e2"].values())]),
        "",
        f"![E1]({figs['fig6_single_learners.png']})",
        "",
        f"![E2E]({figs['fig7_e2e.png']})",
        "",
        f"![E2]({figs['fig8_lam_methods.png']})",
        "",
        "## E3: weighted proportions (Table 3)",
        "",
        "### Table 3",
        "",
        md_table(["A (SBD)", "B (EXD)", "final efficiency (%)", "95 % CI (%)", "greedy OEC (MJ)"],
                 [[f"{100 * r['mu']:.0f} %", f"{100 * (1 - r['mu']):.0f} %", pct(r["final"]["mean"], 3),
                   ci_pct(r["final"], 3), f"{r['greedy_oec_MJ']['mean']:.2f}"] for r in data["e3"]["table"]]),
        "",
        f"Best proportion by final efficiency (the paper's metric, used by E4-E6): mu = {data['e3']['best_mu']:g}"
        + (f"; by greedy OEC (the learned policy alone, without exploration): mu = "
           f"{data['e3']['best_mu_by_greedy_oec']:g}" if "best_mu_by_greedy_oec" in data["e3"] else "") + ".",
        "",
        f"![E3]({figs['fig_e3_weights.png']})",
        "",
        "## E4: best weighted against single learners",
        "",
        "### Table E4",
        "",
        md_table(["against", "difference (pp)", "95 % CI (pp)", "p (t-test)", "p (Wilcoxon)",
                  f"p x {len(data['e3']['table'])} (selection)"],
                 [[n.upper(), f"{100 * p['mean_diff']:+.3f}", f"{100 * p['ci_low']:+.3f} .. {100 * p['ci_high']:+.3f}",
                   f"{p['p_value']:.3g}", f"{p['p_wilcoxon']:.3g}", f"{min(1.0, p['p_value'] * len(data['e3']['table'])):.3g}"]
                  for n, p in data["e4"]["pairs"].items()]),
        "",
        "The best proportion is chosen on the same seeds it is then tested on, so the plain p-values are optimistic; "
        "the last column applies a Bonferroni factor for the choice among the proportions.",
        "",
        f"![E4]({figs['fig9_best_vs_single.png']})",
        "",
        "## E5: real-time run on the learning cycle",
        "",
        f"EXD against the weighted LAM at mu = {data['e3']['best_mu']:g} (E3's pick by final efficiency).",
        "",
        f"![E5]({figs['fig10_realtime.png']})",
        "",
        "## E6: robustness on the test cycles (Table 4)",
        "",
        "`frozen`: the trained greedy policy; `online`: one more episode on the test cycle, still exploring by its "
        "schedule and updating its tables. Savings are paired over seeds, `(E_EXD - E_WBD) / E_EXD`; the "
        "SoC-corrected saving uses the OEC corrected to SoC_ref (SPEC 4), fair where end SoCs differ. `% of DP` is "
        "raw OEC against DP's (which ends at or above 28 %), so it can fall under 100 where a method ends lower.",
        "",
        "### Table 4",
        "",
        md_table(["cycle", "SoC0", "mode", "EXD end SoC (%)", "WBD end SoC (%)", "EXD OEC (MJ)", "WBD OEC (MJ)",
                  "saving (%)", "saving 95 % CI (%)", "p", "saving SoC-corr. (%)", "EXD % of DP", "WBD % of DP"],
                 [[r["cycle"], f"{100 * r['soc0']:.0f} %", r["mode"], pct(r["exd_end_soc"]), pct(r["wbd_end_soc"]),
                   f"{r['exd_oec_MJ']:.2f}", f"{r['wbd_oec_MJ']:.2f}", pct(r["saving"]),
                   f"{100 * r['saving_ci_low']:.2f} .. {100 * r['saving_ci_high']:.2f}", f"{r['p_value']:.3g}",
                   pct(r["saving_soc_corrected"]), f"{r['exd_pct_of_dp']:.2f}", f"{r['wbd_pct_of_dp']:.2f}"]
                  for r in rob]),
        "",
        *(e7_lines(data["e7"]) if "e7" in data else []),
        *(e8_lines(data["e8"]) if "e8" in data else []),
        "## DP optimum",
        "",
        "### Table DP",
        "",
        "DP minimizes the charged OEC (`ems.dp.solve`, terminal mode `charged`): the shift's fuel and battery "
        "energy plus a standstill recharge to 28 % with the guard's charge (no credit above 28 %) and unmet demand "
        "priced as fuel at the EGU's best efficiency, the same function every controller is charged by "
        f"(`charged_oec_MJ`). SoC grid {100 * b['dp_soc_step']:g} %; the replay looks one step ahead on the "
        "cost-to-go at the vehicle's own SoC.",
        "",
        md_table(["cycle", "SoC0", "DP charged OEC (MJ)", "DP OEC (MJ)", "DP end SoC (%)", "DP unmet (kWh)",
                  "DP value (MJ)"],
                 [[c, f"{100 * float(s):.0f} %", _opt(v, "charged_oec_MJ"), f"{v['oec_MJ']:.2f}", pct(v["end_soc"]),
                   _opt(v, "unmet_demand_kWh"), _opt(v, "value_MJ")]
                  for c, d in data["dp"].items() for s, v in d.items()]),
        "",
        *refinement_lines(data),
        "## Set-up",
        "",
        md_table(["item", "value"], [[k, str(v)] for k, v in data["environment"].items()]),  # not found: None
        "",
    ]
    results_json = {k: v for k, v in data.items() if k not in ("e5", "e6_raw")}
    results_json["e5"] = {m: {k: np.asarray(v).tolist() for k, v in d.items() if k in ("oec_MJ", "total_loss_MJ")}
                          for m, d in data["e5"].items()}
    results_json["table4"] = rob
    results_json["claims"] = cl
    results_json["schedules"] = {n: [ScheduleSpec.parse(n).value_at(k) for k in (1, 10, 60, 125)]
                                 for n in ("exd", "sbd", "rbd")}
    atomic_write_json(out / "results.json", _plain(results_json))
    atomic_write_text(out / "report.md", "\n".join(lines))


def _opt(row: dict, key: str) -> str:
    """``row[key]`` to three decimals, or "-" where a caller's DP rows leave it out (notebook 02's)."""
    return f"{row[key]:.3f}" if key in row else "-"


def refinement_lines(data: dict) -> list[str]:
    """The DP grid refinement: the replayed charged OEC (MJ) of every cell at each SoC grid step, and the change
    (%) from the previous, coarser step."""
    ref = data.get("dp_refinement")
    if not ref:
        return []
    steps = [r["soc_step"] for r in next(iter(next(iter(ref.values())).values()))]
    rows, worst = [], 0.0
    for cycle, by_soc in ref.items():
        for soc, runs in by_soc.items():
            cells = [f"{runs[0]['charged_oec_MJ']:.3f}"]
            for prev, cur in zip(runs, runs[1:]):
                change = 100 * (cur["charged_oec_MJ"] - prev["charged_oec_MJ"]) / prev["charged_oec_MJ"]
                cells.append(f"{cur['charged_oec_MJ']:.3f} ({change:+.4f} %)")
                if cur is runs[-1]:
                    worst = max(worst, abs(change))
            rows.append([cycle, f"{100 * float(soc):.0f} %", *cells])
    head = ["cycle", "SoC0"] + [f"{100 * s:g} % SoC" for s in steps]
    return ["### DP grid refinement", "",
            "DP's replayed charged OEC (MJ) at each SoC grid step, with the change from the next coarser step. "
            f"The last halving changes no cell by more than {worst:.4f} %.", "", md_table(head, rows), ""]


def _plain(obj):
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj
