"""The README's controller table: ``ems compare`` on every built-in cycle from SoC0 30/50/70 %, as markdown.

Each cell is the OEC as a percentage of the DP optimum (DP at 0.01 % SoC), with the run's end SoC and its
SoC-corrected OEC against DP's; the ECMS columns also give the factor used. Run with
``python benchmarks/compare_table.py`` (about three minutes on two cores).
"""

from __future__ import annotations

import contextlib
import io
import json

from experiments.analysis.tables import md_table
from experiments.cli import main

CONTROLLERS = ("dp", "ecms", "ecms-adaptive", "thermostat", "follower", "constant:0")
HEADS = ("ECMS tuned", "ECMS adaptive", "thermostat", "follower", "battery first (constant:0)")


def rows() -> list[dict]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["compare", "--json", *(a for c in CONTROLLERS for a in ("--controller", c))])
    if rc != 0:
        raise SystemExit(rc)
    return json.loads(buf.getvalue())


def table(data: list[dict]) -> str:
    rows = []
    keys = sorted({(r["cycle"], r["soc0"]) for r in data})
    for cycle, soc0 in keys:
        cell = [r for r in data if r["cycle"] == cycle and r["soc0"] == soc0]
        dp, others = cell[0], cell[1:]
        assert dp["controller"].startswith("dp"), dp["controller"]
        out = [cycle, f"{100 * soc0:.0f} %", f"{dp['oec_MJ']:.1f}", f"{dp['fuel_L']:.2f}"]
        for r in others:
            corr = 100 * r["oec_soc_corrected_MJ"] / dp["oec_soc_corrected_MJ"]
            factor = f", s {r['ecms_equivalence']:.2f}" if "ecms_equivalence" in r else ""
            out.append(f"{r['oec_pct_of_dp']:.1f} % (end {100 * r['end_soc']:.1f} %, corr. {corr:.1f} %{factor})")
        rows.append(out)
    return md_table(["cycle", "SoC0", "DP OEC (MJ)", "DP fuel (L)", *HEADS], rows)


if __name__ == "__main__":
    print(table(rows()))
