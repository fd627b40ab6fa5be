"""benchmarks/dp_imitation_net.py with ``--planned``: the network sees what the planned budget ECMS sees, the features
it was fitted on are the features it acts on, and a saved ensemble judges as the fitted one."""

import sys
from pathlib import Path

import pytest
import torch

import ems.cycles as cycles
from ems import dp
from ems.ecms_budget import cycle_plan
from ems.params import TractorParams
from ems.simulate import simulate

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import dp_imitation as imitation  # noqa: E402 - the benchmarks import each other by their file names
import dp_imitation_net as net_module  # noqa: E402

PARAMS = TractorParams()
STARTS = (0.35, 0.6)


@pytest.fixture(scope="module")
def busy():
    """Ten minutes of tow1 whose demand passes the EGU's full power (so the planned peak is not zero)."""
    demand = cycles.load("tow1").power_demand_kw[1500:2100]
    text = "time_s,power_demand_kw\n" + "".join(f"{t},{p}\n" for t, p in enumerate(demand))
    c = cycles.parse_csv(text, source="slice", name="slice")
    assert c.demand_energy_above_MJ(PARAMS.egu.max_power_kw) > 0.0
    return c


class Recording:
    """The planned rule, recording its share of each step and the benchmark's features of the same state."""

    def __init__(self, cycle):
        self.plan = cycle_plan(cycle, PARAMS)
        self.rule = net_module.planned_rule(cycle.duration_s, self.plan, PARAMS)
        self.duration_s, self.name, self.shares, self.ratios = cycle.duration_s, "recording", [], []

    def reset(self, batch_size, device=None, dtype=torch.float32):
        from ems.physics import Powertrain

        self.rule.reset(batch_size, device, dtype)
        self.pt = Powertrain(PARAMS, device=device, dtype=dtype)
        self.demand = torch.zeros(batch_size, dtype=dtype)
        self.peak = torch.zeros(batch_size, dtype=dtype)

    def __call__(self, obs):
        t_s = obs.step.to(obs.soc.dtype) * PARAMS.vehicle.dt_s
        ratio, _, _ = imitation.planned_features(obs.soc, self.demand, self.peak, t_s, self.duration_s, self.plan,
                                                 self.pt)
        self.shares.append(self.rule.pack_share(obs))
        self.ratios.append(ratio)
        self.demand = self.demand + obs.power_demand_kw * PARAMS.vehicle.dt_s
        self.peak = self.peak + (obs.power_demand_kw - PARAMS.egu.max_power_kw).clamp(min=0.0) * PARAMS.vehicle.dt_s
        return self.rule(obs)


def test_planned_features_are_the_planned_rules_share_and_the_samples_read_them_along_the_rollout(busy):
    rec = Recording(busy)
    simulate(busy, rec, torch.tensor(STARTS, dtype=torch.float64), params=PARAMS, dtype=torch.float64)
    share, ratio = torch.stack(rec.shares), torch.stack(rec.ratios)
    assert torch.allclose(share, rec.rule.safety * ratio, rtol=1e-12, atol=0.0)
    result = dp.solve(busy, soc_step=1e-3)
    got = imitation.samples(busy, result, net_module.planned_rule(busy.duration_s, rec.plan, PARAMS), PARAMS,
                            starts=STARTS, plan=rec.plan)
    assert torch.allclose(torch.from_numpy(got[1]).reshape(share.shape), ratio, rtol=1e-12, atol=0.0)
    peak_left = torch.from_numpy(got[6]).reshape(share.shape)
    assert peak_left[0, 0] == pytest.approx(rec.plan["planned_peak_kJ"])
    assert (peak_left[1:] <= peak_left[:-1]).all() and peak_left[-1, 0] < peak_left[0, 0]
    causal = imitation.samples(busy, result, net_module.planned_rule(busy.duration_s, rec.plan, PARAMS), PARAMS,
                               starts=STARTS)
    assert (causal[6] == 0.0).all() and not torch.allclose(torch.from_numpy(causal[1]), torch.from_numpy(got[1]))


def test_the_planned_network_acts_on_the_inputs_it_is_fitted_on_and_reloads_the_same(busy, tmp_path):
    net = net_module.NetEnsemble(1, 11, n_inputs=6)
    seen = []
    forward = net.forward
    net.forward = lambda x: (seen.append(x.clone()), forward(x))[1]
    plan = cycle_plan(busy, PARAMS)
    ctl = net_module.NetController(net, busy.duration_s, PARAMS, plan=plan)
    got = imitation.samples(busy, dp.solve(busy, soc_step=1e-3), ctl, PARAMS, starts=STARTS, plan=plan)
    fitted_on = net_module.net_inputs(got[0], got[1], got[2], got[4], got[5], got[6])
    assert torch.allclose(torch.cat(seen).reshape(-1, 6), fitted_on, rtol=1e-5, atol=1e-6)
    del net.forward
    torch.save(net.state_dict(), tmp_path / "net.pt")
    again = net_module.load_net(tmp_path / "net.pt")
    assert torch.equal(again(fitted_on[None, :50]), net(fitted_on[None, :50]))


def test_noisy_plans_are_the_cycles_own_without_noise_and_else_drawn_within_the_widths_the_same_every_run(busy):
    exact = cycle_plan(busy, PARAMS)
    assert imitation.noisy_plans(busy, PARAMS, (0.0, 0.0), 1, 3) == [exact]
    noisy = (0.1, 0.2)
    drawn = imitation.noisy_plans(busy, PARAMS, noisy, 1, 3)
    assert len(drawn) == imitation.PLAN_DRAWS and drawn == imitation.noisy_plans(busy, PARAMS, noisy, 1, 3)
    assert drawn != imitation.noisy_plans(busy, PARAMS, noisy, 2, 3)
    assert drawn != imitation.noisy_plans(busy, PARAMS, noisy, 1, 4)
    for plan in drawn:
        assert plan["plan_source"] == "given"
        assert abs(plan["planned_demand_kJ"] / exact["planned_demand_kJ"] - 1) <= 0.1
        assert abs(plan["planned_peak_kJ"] / exact["planned_peak_kJ"] - 1) <= 0.2
        assert plan["planned_demand_kJ"] != exact["planned_demand_kJ"]


def test_the_command_fits_saves_and_judges_again_from_the_saved_fit_told_a_wrong_plan(busy, tmp_path):
    import json

    path = tmp_path / "slice.csv"
    path.write_text("time_s,power_demand_kw\n" + "".join(f"{t},{p}\n" for t, p in enumerate(busy.power_demand_kw)))
    small = ["--planned", "--plan-noise", "0.1:0.2", "--generated", "0", "--rounds", "1", "--seeds", "2", "--steps",
             "5", "--dp-step", "1e-3", "--eval", str(path)]
    net_module.main(small + ["--out", str(tmp_path / "fit.json")])
    fitted = json.loads((tmp_path / "fit.json").read_text())
    net_module.main(small + ["--load", str(tmp_path / "fit.pt"), "--plan-errors", "1.1:1", "--out",
                             str(tmp_path / "again.json")])
    again = json.loads((tmp_path / "again.json").read_text())
    cell = f"{path}@0.5"
    assert again["cells"][cell]["pct_per_seed"] == fitted["cells"][cell]["pct_per_seed"]
    assert again["loaded"] == str(tmp_path / "fit.pt") and fitted["plan_noise"] == [0.1, 0.2]
    assert set(again["plan_errors"]) == {"1.1:1"} and len(again["plan_errors"]["1.1:1"]["cells"]) == 3
    assert all(v["network"] for v in again["cells_support"].values())  # the slice's peak is below tow1's
    for bad in (["--plan-noise", "x"], ["--plan-noise", "0.1:1.5"], ["--plan-errors", "0:1"], ["--plan-errors", "1.1"]):
        with pytest.raises(SystemExit):
            net_module.main(small[:1] + bad)
    with pytest.raises(SystemExit):
        net_module.main(small[3:] + ["--load", str(tmp_path / "fit.pt")])  # fitted with --planned, judged without
