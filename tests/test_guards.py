import pytest
import torch

from ems.controllers import ControlInput
from ems.errors import NumericalError
from ems.physics import Powertrain
from ems.simulate import simulate
from experiments.training import RunBatch, TrainConfig, Trainer


class NaNAfter:
    name = "nan-after"

    def __init__(self, step, vehicle):
        self.step, self.vehicle = step, vehicle

    def reset(self, batch_size, device=None, dtype=torch.float32):
        pass

    def __call__(self, obs: ControlInput):
        out = torch.full_like(obs.soc, 20.0)
        if int(obs.step[0]) == self.step:
            out[self.vehicle] = float("nan")
        return out


def test_a_nan_command_stops_the_simulation_naming_vehicle_step_and_quantity(demand_cycle):
    cycle = demand_cycle([30.0] * 50)
    with pytest.raises(NumericalError) as err:
        simulate(cycle, NaNAfter(17, 2), torch.full((4,), 0.5), record_traces=False)
    e = err.value
    assert (e.run, e.step) == (2, 17) and "EGU command" in e.quantity
    assert "run 2" in str(e) and "step 17" in str(e)


@pytest.mark.parametrize("engine", ["general", "fused"])
def test_a_nan_in_the_physics_stops_training_before_it_reaches_the_tables(demand_cycle, engine):
    demand = [30.0] * 40
    cycle = demand_cycle(demand)
    cfg = TrainConfig(learners=("exd",), episodes=1, cycle="tow1")
    tr = Trainer(RunBatch.build([cfg] * 3, [5, 6, 7]), engine=engine)
    tr.stepper.cycle = cycle
    bad = cycle.demand_tensor(dtype=tr.dtype)
    bad[11] = float("inf")
    tr.stepper.demand_kw, tr.stepper.cycle_steps = bad, len(cycle)
    with pytest.raises(NumericalError) as err:
        tr.train_episode()
    assert err.value.episode == 1
    assert err.value.step == 11 and err.value.seed == 5 and err.value.run == 0
    assert tr.episodes_done == 0  # the failed episode is not booked


def test_the_step_itself_stays_finite_on_extreme_but_valid_inputs():
    pt = Powertrain(dtype=torch.float32)
    soc = torch.tensor([0.0, 1.0, 0.0, 1.0])
    flow = pt.step(soc, torch.tensor([253.0, 0.0, 0.0, 253.0]), torch.tensor([0.0, 86.2, 86.2, 86.2]))
    for name, v in flow._asdict().items():
        if v.dtype.is_floating_point:
            assert bool(torch.isfinite(v).all()), name
