import json
import re

import pytest

from experiments.cli import main


def parse_tables(markdown: str) -> dict[str, list[dict]]:
    """Every pipe table under a ``### Title`` heading, as a list of row dicts."""
    tables, title, rows, head = {}, None, None, None
    for line in markdown.splitlines() + [""]:
        if line.startswith("#"):
            title = line[4:].strip() if line.startswith("### ") else None
            continue
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if head is None:
                head = cells
            elif not set("".join(cells)) <= set("-"):
                rows.append(dict(zip(head, cells)))
            if rows is None:
                rows = []
            continue
        if head is not None and title is not None:
            tables[title] = rows or []
        head, rows = None, None
    return tables


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    assert main(["reproduce", "--quick", "--out", str(out), "--quiet"]) == 0
    return out


def test_quick_reproduction_writes_a_complete_report(quick_report):
    report = (quick_report / "report.md").read_text()
    for fig in ("fig6_single_learners", "fig7_e2e", "fig8_lam_methods", "fig9_best_vs_single", "fig10_realtime",
                "fig_e3_weights"):
        assert f"figures/{fig}.png" in report
        assert (quick_report / "figures" / f"{fig}.png").read_bytes()[:4] == b"\x89PNG"
    assert "## Claims" in report and "| claim | paper | ours | supported |" in report
    assert (quick_report / "study" / "tb").is_dir()


def test_report_tables_parse_and_every_number_comes_from_the_run(quick_report):
    tables = parse_tables((quick_report / "report.md").read_text())
    results = json.loads((quick_report / "results.json").read_text())
    t3 = tables["Table 3"]
    assert len(t3) == 9
    for row, ref in zip(t3, results["e3"]["table"]):
        assert row["A (SBD)"] == f"{100 * ref['mu']:.0f} %"
        assert float(row["final efficiency (%)"]) == pytest.approx(100 * ref["final"]["mean"], abs=6e-4)
        lo, hi = (float(x) for x in row["95 % CI (%)"].split(".."))
        assert lo == pytest.approx(100 * ref["final"]["ci_low"], abs=6e-4)
        assert hi == pytest.approx(100 * ref["final"]["ci_high"], abs=6e-4)
    t4 = tables["Table 4"]
    assert len(t4) == 3 * 3 * 2  # cycles x SoC0 x modes
    for row, ref in zip(t4, results["table4"]):
        assert row["cycle"] == ref["cycle"] and row["mode"] == ref["mode"]
        assert float(row["EXD OEC (MJ)"]) == pytest.approx(ref["exd_oec_MJ"], abs=6e-3)
        assert float(row["saving (%)"]) == pytest.approx(100 * ref["saving"], abs=6e-3)
        assert float(row["WBD % of DP"]) == pytest.approx(ref["wbd_pct_of_dp"], abs=6e-3)
    claims = tables["Claims"] if "Claims" in tables else None
    assert claims is None or len(claims) >= 8
    dp_rows = tables["Table DP"]
    assert len(dp_rows) == 12
    for row in dp_rows:
        cycle, soc = row["cycle"], f"{int(row['SoC0'].rstrip(' %')) / 100:g}"
        assert float(row["DP OEC (MJ)"]) == pytest.approx(results["dp"][cycle][soc]["oec_MJ"], abs=6e-3)
    assert re.search(r"E1: SBD ends above EXD", (quick_report / "report.md").read_text())


def test_the_e8_table_comes_from_the_run(quick_report):
    """E8 in the quick report: the car's cells (US06 and trip1 from SoC0 80 % and 50 %), DP's charged OEC, the learner
    and both ECMS as % of DP, each figure from results.json, and the target's verdict."""
    report = (quick_report / "report.md").read_text()
    e8 = json.loads((quick_report / "results.json").read_text())["e8"]
    rows = parse_tables(report)["Table E8"]
    assert [(r["cycle"], r["SoC0"]) for r in rows] == [("us06", "80 %"), ("us06", "50 %"), ("trip1", "80 %"),
                                                       ("trip1", "50 %")]
    assert sorted(e8["entries"]) == ["budget_dqn", "budget_exd", "priced_exd"]
    for row in rows:
        soc = f"{int(row['SoC0'].rstrip(' %')) / 100:g}"
        cell, dp_row = f"{row['cycle']}@{soc}", e8["dp"][row["cycle"]][soc]
        assert float(row["DP charged OEC (MJ)"]) == pytest.approx(dp_row["charged_oec_MJ"], abs=6e-4)
        for entry in e8["entries"].values():
            learned = row[f"{entry['label']} (2 x 3)"].split(" ")[0]
            assert float(learned) == pytest.approx(entry["cells"][cell]["charged_pct_of_dp"]["mean"], abs=6e-3)
        for name in ("ecms-adaptive", "ecms-adaptive-budget", "ecms-budget"):
            assert float(row[name]) == pytest.approx(e8["ecms"][name][cell]["charged_pct_of_dp"], abs=6e-3)
            assert e8["ecms"][name][cell]["charged_pct_of_dp"] >= 100.0 - 1e-9  # none below DP
    assert "## E8: a second vehicle" in report and "python -m experiments.paper.e8" in report
    assert re.search(r"within 2 % of DP \(mean\) in every cell: \*\*(met|not met)\*\*", report)


def test_report_names_the_metric_behind_each_choice_of_mu(quick_report):
    report = (quick_report / "report.md").read_text()
    results = json.loads((quick_report / "results.json").read_text())
    table3 = results["e3"]["table"]
    by_oec = min(table3, key=lambda r: r["greedy_oec_MJ"]["mean"])["mu"]
    assert results["e3"]["best_mu_by_greedy_oec"] == by_oec
    assert f"by greedy OEC (the learned policy alone, without exploration): mu = {by_oec:g}" in report
    assert "E3 by greedy OEC: the best proportion" in report
    assert "direction only" in report
    assert f"E5: weighted (mu = {results['e3']['best_mu']:g}, picked by final efficiency in E3)" in report


def test_e7_goal_line_names_only_configurations_meeting_both_goals():
    """goal_entries keeps a configuration only when tow1 is within 100.5 % and every unseen cycle within 101 %."""
    from experiments.paper.e7 import DQN_LEARNING, goal_entries, report_lines
    from experiments.training import TrainConfig

    tables = TrainConfig(learners=("exd",)).to_dict()
    dqn = TrainConfig(learners=("dqn",), dqn_hidden=(32, 16), **DQN_LEARNING).to_dict()

    def entry(label, tow1, tow2, tow3, tow4, config=tables):
        def cell(m):
            return {"charged_pct_of_dp": {"mean": m, "ci_low": m - 0.01, "ci_high": m + 0.01, "n": 25}}

        cells = {f"{c}@{s:g}": cell(m) for c, m in zip(("tow1", "tow2", "tow3", "tow4"), (tow1, tow2, tow3, tow4))
                 for s in (0.3, 0.5, 0.7)}
        return {"label": label, "seeds": 25, "episodes": 30, "cells": cells, "config": config}

    e7 = {"entries": {"a": entry("A", 100.2, 100.1, 100.2, 101.8),  # best on tow1, misses tow4
                      "b": entry("B", 100.3, 100.2, 100.5, 100.96, dqn),
                      "c": entry("C", 100.6, 100.2, 100.5, 100.9)},  # misses tow1
          "ecms": {}, "pairs": {}}
    assert goal_entries(e7) == ["b"]
    line = next(l for l in report_lines(e7) if l.startswith("Within 100.5 %"))
    assert "**B**" in line and "**A**" not in line and "tow4 100.96" in line
    assert "a 32-16 network" in "\n".join(report_lines(e7))  # the DQN sentence reads the entries' configurations
    assert "falling linearly from 0.001 to 0.0001" in "\n".join(report_lines(e7))
    e7["entries"].pop("b")
    lines = report_lines(e7)
    assert next(l for l in lines if l.startswith("Within 100.5 %")).endswith(": none.")
    assert "The DQN rows" not in "\n".join(lines)  # no DQN entry, no sentence about one
