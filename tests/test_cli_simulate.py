import json

import pytest
import torch

import ems.cycles as cycles
from ems.controllers import ThermostatController
from ems.metrics import MetricAccumulator
from ems.physics import Powertrain
from ems.simulate import simulate
from experiments.cli import main


def test_simulate_json_has_the_spec_keys_and_consistent_energy(capsys, tmp_path):
    png = tmp_path / "trace.png"
    rc = main(["simulate", "--cycle", "tow2", "--soc0", "0.5", "--controller", "thermostat", "--json",
               "--plot", str(png)])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("oec_MJ", "fuel_L", "end_soc", "energy_efficiency", "traction_MJ", "unmet_demand_kWh"):
        assert isinstance(out[key], float)
    assert out["energy_efficiency"] == pytest.approx(out["traction_MJ"] / out["oec_MJ"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_constant_command_and_bad_values(capsys):
    assert main(["simulate", "--controller", "constant:20", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["controller"] == "constant:20"
    for bad in (["--controller", "constant:200"], ["--controller", "constant:x"], ["--soc0", "-0.1"],
                ["--controller", "thermostat:0.5,0.4"]):
        assert main(["simulate", *bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1


def test_compare_prints_one_row_per_cycle_controller_and_soc(capsys):
    assert main(["compare", "--cycle", "tow1", "--cycle", "tow3", "--soc0", "0.3", "--soc0", "0.7",
                 "--controller", "thermostat", "--controller", "constant:0"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| tow")]
    assert len(lines) == 2 * 2 * 2


def test_oec_is_fuel_plus_battery_chemical_energy_and_soc_correction_vanishes_at_reference():
    cycle = cycles.load("tow1")
    res = simulate(cycle, ThermostatController(), torch.tensor([0.5]), record_traces=True)
    m = res.metrics.row()
    assert m["oec_MJ"] == pytest.approx(m["fuel_MJ"] + m["batt_chem_MJ"])
    # energy balance: everything in = traction delivered + losses (+ nothing else)
    assert m["oec_MJ"] == pytest.approx(m["traction_MJ"] + m["engine_loss_MJ"] + m["batt_loss_MJ"], rel=1e-9)
    # chemical energy drawn equals the SoC swing times the pack's open-circuit energy
    pack = Powertrain().params.battery
    assert m["batt_chem_MJ"] == pytest.approx(pack.chemical_energy_MJ(0.5, m["end_soc"]), rel=2e-3)
    pt = Powertrain(dtype=torch.float64)
    acc = MetricAccumulator(pt, (1,), soc_reference=m["end_soc"])
    acc.fuel_kJ.add_(1000.0)
    acc.soc_end.fill_(m["end_soc"])
    assert float(acc.result().oec_soc_corrected_MJ) == pytest.approx(float(acc.result().oec_MJ))


def test_thermostat_keeps_its_band():
    res = simulate(cycles.load("tow2"), ThermostatController(0.4, 0.45), 0.6, record_traces=True)
    soc = res.traces["soc"][:, 0]
    on = res.traces["egu_command_kw"][:, 0] > 0
    assert not bool(on[soc > 0.45].any())
    assert bool(on[soc < 0.4].all())


def test_simulate_trace_writes_every_step_and_sums_to_the_metrics(capsys, tmp_path):
    import csv

    from experiments.cli.trace import TRACE_COLUMNS

    path = tmp_path / "trace.csv"
    assert main(["simulate", "--cycle", "tow2", "--soc0", "0.5", "--controller", "thermostat", "--json",
                 "--trace", str(path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["trace"] == str(path)
    with path.open() as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == TRACE_COLUMNS
    assert len(rows) == 4800  # one row per step of tow2
    col = {k: [float(r[k]) for r in rows] for k in TRACE_COLUMNS}
    assert col["soc"][0] == pytest.approx(0.5)
    assert {r["guard_active"] for r in rows} <= {"0", "1"} and {r["flagged"] for r in rows} <= {"0", "1"}
    # the per-step fuel rate integrates to the run's fuel, fuel and chemical battery power to its OEC (1 s steps)
    assert sum(col["fuel_rate_L_per_h"]) / 3600.0 == pytest.approx(out["fuel_L"], rel=1e-9)
    oec = sum(f + c for f, c in zip(col["fuel_power_kw"], col["batt_chem_power_kw"])) / 1000.0
    assert oec == pytest.approx(out["oec_MJ"], rel=1e-9)
    # power balance of each step: EGU plus battery meets the demand less what was unmet
    for p, e, b, u, s in zip(col["power_demand_kw"], col["egu_power_kw"], col["batt_power_kw"],
                             col["unmet_demand_kw"], col["egu_surplus_kw"]):
        assert abs(e + b - (p - u)) < 1e-6 * max(1.0, p) or s > 0


def test_simulate_trace_to_an_unwritable_place_is_one_line(capsys, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["simulate", "--cycle", "tow2", "--controller", "constant:0", "--trace", str(blocker / "t.csv")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "cannot write the trace" in err and err.count("\n") == 1


def test_json_is_strict_where_a_figure_is_undefined(capsys, tmp_path, demand_cycle):
    """A cycle with no demand: the energy efficiency is 0/0, printed as null, never NaN."""
    path = tmp_path / "idle.csv"
    path.write_text("time_s,power_demand_kw\n" + "".join(f"{t},0\n" for t in range(30)))
    assert main(["simulate", "--cycle", str(path), "--controller", "constant:0", "--json"]) == 0
    text = capsys.readouterr().out
    out = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert out["energy_efficiency"] is None and out["oec_MJ"] == 0.0


def test_both_soc_corrections_on_a_short_trace(capsys, tmp_path):
    """On a short trace from SoC0 50 % the correction to SoC_ref credits 22 % of the pack and goes negative; the
    correction to the run's own SoC0 (charge sustaining) stays positive."""
    path = tmp_path / "short.csv"
    path.write_text("time_s,power_demand_kw\n" + "".join(f"{t},{40 + (t % 7)}\n" for t in range(160)))
    assert main(["simulate", "--cycle", str(path), "--soc0", "0.5", "--controller", "constant:0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["oec_soc_corrected_MJ"] < 0 < out["oec_MJ"] < out["oec_soc0_corrected_MJ"]
    # the two corrections differ by the gap between SoC0 and SoC_ref alone
    assert main(["simulate", "--cycle", str(path), "--soc0", "0.28", "--controller", "constant:0", "--json"]) == 0
    low = json.loads(capsys.readouterr().out)
    assert low["oec_soc_corrected_MJ"] == pytest.approx(low["oec_soc0_corrected_MJ"], rel=1e-9)
