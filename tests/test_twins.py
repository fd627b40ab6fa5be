"""Every scalar twin the fused kernel runs, checked against its tensor original step by step on random states.

The twins are taken compiled, as the kernel runs them (``agents.fused.TWINS``), and compared with their
originals exactly (float32 values, the sign of a zero aside as in ``torch.equal``: a -0.0 EGU command, which the
kernel never gives, comes out as -0.0 in the twin and +0.0 in the original; int64 indices, 32-bit hashes): the
physics step, reward, SoC
reference and metric terms in both reward modes; the state index at and between bin edges, with the
deviation feature and time bins; the hash chain; the LAM for 1-4 learners and 5-21 levels, every method,
the weighted one with and without its lookup table; the greedy argmax; the Q update under both rules.
"""

from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents import fused, rng
from agents.lam import LamMethod, combine, snap_to_level, weighted_table
from agents.schedules import BatchedSchedule, ScheduleSpec
from agents.tabular import TabularLearners
from ems.metrics import METRIC_SUMS, N_SUMS, MetricAccumulator
from ems.params import RewardParams, TractorParams
from ems.physics import Powertrain
from ems.physics_scalar import K_DT_S, step_constants
from envs.spaces import StateGrid, egu_levels_kw

TWIN = {name.rsplit(".", 1)[1]: fn for name, fn in fused.TWINS.items()}
ORIGINALS = {  # twin -> its tensor original, whose docstring names it
    "agents.rng.mix32_scalar": rng.mix32, "agents.rng.absorb_scalar": rng._absorb,
    "agents.rng.seed_hash_scalar": rng.seed_hash, "agents.rng.uniform_scalar": rng.to_uniform,
    "agents.rng.index_scalar": rng.to_index, "envs.spaces.state_index_scalar": StateGrid.index,
    "ems.physics_scalar.cell_tables_scalar": Powertrain.cell_tables,
    "ems.physics_scalar.pack_power_limits_scalar": Powertrain.pack_power_limits_kw,
    "ems.physics_scalar.fuel_power_scalar": Powertrain.fuel_power_kw, "ems.physics_scalar.step_scalar": Powertrain.step,
    "ems.physics_scalar.reward_scalar": Powertrain.reward,
    "ems.physics_scalar.soc_reference_scalar": Powertrain.soc_reference,
    "ems.metrics.step_sums_scalar": MetricAccumulator.add, "agents.lam.snap_to_level_scalar": snap_to_level,
    "agents.lam.combine_scalar": combine, "agents.tabular.first_argmax_scalar": TabularLearners.propose,
    "agents.tabular.q_update_scalar": TabularLearners.learn,
}
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
f32 = np.float32


def sc(t: torch.Tensor) -> np.float32:
    """A one-element float32 tensor as the NumPy scalar the kernel sees (a 0-d array would compile another twin)."""
    return f32(t.item())


def same(a, b) -> bool:
    """Equal as float32 values (one rounding apart is a difference; NaN never equals)."""
    return bool(np.float32(a) == np.asarray(b, dtype=np.float32))


def test_every_twin_is_checked_here_and_it_and_its_original_name_each_other():
    assert set(ORIGINALS) == set(fused.TWINS), "a twin of the kernel without its original here (or the reverse)"
    for name, original in ORIGINALS.items():
        assert name.rsplit(".", 1)[1] in original.__doc__, f"{original.__qualname__}'s docstring does not name {name}"
        assert original.__name__ in fused.TWINS[name].py_func.__doc__, f"{name}'s docstring does not name its original"


def test_the_metric_sums_are_the_accumulators_and_the_kernels():
    acc = MetricAccumulator(Powertrain(), (1,))
    assert acc.sums.shape[0] == N_SUMS == len(METRIC_SUMS) == fused.N_SUMS
    assert [float(getattr(acc, name)) for name in METRIC_SUMS] == [0.0] * N_SUMS


# ---- hash ----------------------------------------------------------------------------------------------------------

u32 = st.integers(0, 2**32 - 1)


@SETTINGS
@given(seed=u32, episode=st.integers(0, 2**31 - 1), step=st.integers(0, 2**31 - 1),
       purpose=st.sampled_from([int(p) for p in rng.Purpose]), lane=st.integers(0, 7), n=st.integers(1, 1 << 20))
def test_hash_chain_draws_and_index(seed, episode, step, purpose, lane, n):
    h = np.uint64(TWIN["seed_hash_scalar"](seed))  # Numba returns a Python int: back to the kernel's uint64
    assert int(h) == int(rng.as_uint32(rng.seed_hash(torch.tensor([seed])))[0])
    for v in (episode, step, purpose, lane):
        h = np.uint64(TWIN["absorb_scalar"](h, v))
    pattern = rng.hash_keys(torch.tensor([seed]), episode, step, purpose, lane)
    assert int(h) == int(rng.as_uint32(pattern)[0]) == rng.hash_int(seed, episode, step, purpose, lane)
    assert TWIN["uniform_scalar"](h) == float(rng.to_uniform(pattern, torch.float64)[0])
    assert TWIN["index_scalar"](h, float(n)) == int(rng.to_index(pattern, n)[0])


@SETTINGS
@given(x=u32)
def test_mix32(x):
    assert int(TWIN["mix32_scalar"](np.uint64(x))) == int(rng.as_uint32(rng.mix32(rng.as_pattern(torch.tensor([x]))))[0])


# ---- state index ---------------------------------------------------------------------------------------------------

@st.composite
def grids_and_states(draw):
    feature = draw(st.sampled_from(["soc", "deviation"]))
    p_min = draw(st.sampled_from([0.0, -12.5, 30.0]))
    grid = StateGrid(power_bins=draw(st.integers(1, 30)), soc_bins=draw(st.integers(1, 25)), power_min_kw=p_min,
                     power_max_kw=p_min + draw(st.sampled_from([253.0, 100.0, 17.3])), soc_feature=feature,
                     deviation_range=draw(st.sampled_from([0.1, 0.05, 0.37])), time_bins=draw(st.integers(1, 6)))
    lo, hi = grid.soc_axis
    edge = lambda a, b, n: st.integers(-1, n + 1).map(lambda i: a + i * (b - a) / n)  # noqa: E731 - bin edges
    power = st.one_of(edge(grid.power_min_kw, grid.power_max_kw, grid.power_bins), st.floats(-50.0, 400.0))
    x = st.one_of(edge(lo, hi, grid.soc_bins), st.floats(lo - 0.2, hi + 0.2))
    progress = st.one_of(edge(0.0, 1.0, grid.time_bins), st.floats(0.0, 1.0))
    rows = draw(st.lists(st.tuples(power, x, st.floats(0.1, 0.9), progress), min_size=1, max_size=24))
    p, x, ref, prog = (np.array(c, dtype=np.float32) for c in zip(*rows))
    soc = (x + ref).astype(np.float32) if feature == "deviation" else x  # then soc - ref lands at (or next to) the edge
    return grid, p, soc, ref, prog


@SETTINGS
@given(grids_and_states())
def test_state_index(case):
    grid, p, soc, ref, prog = case
    expected = grid.index(*(torch.from_numpy(a) for a in (p, soc, ref, prog))).tolist()
    g = grid.scalar_constants()
    got = [int(TWIN["state_index_scalar"](p[i], soc[i], ref[i], prog[i], g, grid.power_bins, grid.soc_bins))
           for i in range(p.size)]
    assert got == expected


# ---- physics -------------------------------------------------------------------------------------------------------

def _powertrain(mode: str, soc_reference: str, r_ini: float, k_eq: float) -> Powertrain:
    reward = replace(RewardParams(), mode=mode, soc_reference=soc_reference, r_ini_kw=r_ini, equivalence_k=k_eq)
    return Powertrain(replace(TractorParams(), reward=reward), dtype=torch.float32)


socs = st.one_of(st.sampled_from([0.0, 1.0, 0.28, float(np.nextafter(f32(0.28), f32(0))), 0.5, 0.2, 0.8]),
                 st.integers(0, 20).map(lambda i: i / 20), st.floats(0.0, 1.0))


@SETTINGS
@given(mode=st.sampled_from(["paper", "equivalent-fuel"]), reference=st.sampled_from(["linear", "constant", "budget"]),
       r_ini=st.sampled_from([0.0, 40.0]), k_eq=st.sampled_from([5.0, 8.0]),
       rows=st.lists(st.tuples(socs, st.one_of(st.floats(-20.0, 300.0), st.sampled_from([0.0, 253.0])),
                               st.one_of(st.floats(-10.0, 100.0), st.sampled_from([0.0, 43.1, 86.2])),
                               st.floats(0.2, 0.9), st.floats(0.0, 1.0)), min_size=1, max_size=64))
def test_physics_step_reward_reference_and_metric_terms(mode, reference, r_ini, k_eq, rows):
    pt = _powertrain(mode, reference, r_ini, k_eq)
    soc, p_dem, cmd, soc0, prog = (torch.tensor(c, dtype=torch.float32) for c in zip(*rows))
    flow = pt.step(soc, p_dem, cmd)
    ref = pt.soc_reference(soc0, prog)
    reward = pt.reward(soc, flow, ref)
    acc = MetricAccumulator(pt, (len(rows),))
    acc.add(soc, flow)
    k = step_constants(pt)
    ocv, res = (t.numpy() for t in pt.cell_table_points())
    soc_drop = (pt.params.supervisor.soc_ref - soc0).numpy()
    fields = [f for f in flow._fields if not f.endswith("_mask")]
    for i in range(len(rows)):
        s = sc(soc[i])
        twin = TWIN["step_scalar"](s, sc(p_dem[i]), sc(cmd[i]), k, ocv, res)
        for name, value in zip(fields, twin):
            want = getattr(flow, name)[i]
            if want.dtype == torch.bool:
                assert bool(value) == bool(want), name
            else:
                assert same(value, want), name
        ocv_i, res_i = TWIN["cell_tables_scalar"](s, k, ocv, res)
        assert all(same(a, t[i]) for a, t in zip((ocv_i, res_i), pt.cell_tables(soc)))
        r_ref = f32(TWIN["soc_reference_scalar"](sc(soc0[i]), soc_drop[i], sc(prog[i]), k))
        assert same(r_ref, ref[i])
        _, _, _, fuel, loss_e, _, chem, loss_b, _, met, unmet, surplus, guard, flagged = twin
        fuel, loss_e, chem, loss_b, met, unmet, surplus = (f32(v) for v in (fuel, loss_e, chem, loss_b, met, unmet,
                                                                             surplus))
        assert same(TWIN["reward_scalar"](s, r_ref, fuel, chem, loss_e, loss_b, unmet, k), reward[i])
        terms = TWIN["step_sums_scalar"](fuel, chem, met, unmet, surplus, loss_e, loss_b, guard, flagged, k[K_DT_S])
        assert list(terms) == acc.sums[:, i].tolist()


@SETTINGS
@given(soc=socs, egu=st.one_of(st.floats(-5.0, 90.0), st.sampled_from([0.0, -0.0, 1e-30])))
def test_pack_limits_and_fuel(soc, egu):
    pt = Powertrain()
    s = torch.tensor([soc])
    ocv, res = pt.cell_tables(s)
    k = step_constants(pt)
    p_dis, p_chg = TWIN["pack_power_limits_scalar"](sc(s[0]), sc(ocv[0]), sc(res[0]), k)
    assert all(same(a, t[0]) for a, t in zip((p_dis, p_chg), pt.pack_power_limits_kw(s, ocv, res)))
    e = torch.tensor([egu])
    assert same(TWIN["fuel_power_scalar"](sc(e[0]), k), pt.fuel_power_kw(e)[0])


# ---- LAM -----------------------------------------------------------------------------------------------------------

@st.composite
def lam_cases(draw):
    n_learners, n_levels, n_runs = draw(st.integers(1, 4)), draw(st.integers(5, 21)), draw(st.integers(1, 6))
    ints = st.integers(0, n_levels - 1)
    proposals = draw(st.lists(st.lists(ints, min_size=n_learners, max_size=n_learners), min_size=n_runs,
                              max_size=n_runs))
    q = draw(st.lists(st.lists(st.one_of(st.sampled_from([-1.0, 0.0, 0.5]), st.floats(-100, 100, width=32)),
                               min_size=n_learners, max_size=n_learners), min_size=n_runs, max_size=n_runs))
    weights = []
    for _ in range(n_runs):
        if n_learners == 2:
            mu = draw(st.one_of(st.sampled_from([0.0, 0.25, 0.5, 0.9, 1.0]), st.floats(0, 1)))
            weights.append((mu, 1.0 - mu))
        else:  # a uniform split, or random proportions
            raw = draw(st.one_of(st.just([1.0] * n_learners),
                                 st.lists(st.floats(0.01, 1), min_size=n_learners, max_size=n_learners)))
            weights.append(tuple(w / sum(raw) for w in raw))
    methods = draw(st.lists(st.sampled_from([int(m) for m in LamMethod]), min_size=n_runs, max_size=n_runs))
    on_grid = st.integers(0, (1 << 24) - 1).map(lambda v: v / (1 << 24))  # the draws' 24-bit grid
    y = draw(st.lists(st.one_of(on_grid, st.sampled_from([0.0, 0.25, 0.5])), min_size=n_runs, max_size=n_runs))
    threshold = draw(st.lists(st.one_of(st.floats(0, 1), st.sampled_from([0.0, 0.25, 0.5, 1.0])), min_size=n_runs,
                              max_size=n_runs))
    return (n_learners, egu_levels_kw(n_levels), torch.tensor(methods), torch.tensor(proposals),
            torch.tensor(q, dtype=torch.float32), torch.tensor(weights, dtype=torch.float32),
            torch.tensor(threshold, dtype=torch.float64), torch.tensor(y, dtype=torch.float64))


@SETTINGS
@given(lam_cases(), st.booleans())
def test_lam_every_method_with_and_without_the_weighted_table(case, with_table):
    n_learners, levels, method, proposals, q, weights, threshold, y = case
    table = weighted_table(levels, weights) if with_table and n_learners > 1 else None
    expected = combine(method, proposals, q, levels, weights, threshold, y, table=table).tolist()
    rows = table.numpy() if table is not None else np.zeros((len(method), 1), dtype=np.uint8)
    got = [int(TWIN["combine_scalar"](int(method[r]), proposals[r].numpy(), q[r].numpy(), n_learners, levels.numpy(),
                                      weights[r].numpy(), float(threshold[r]), float(y[r]), rows[r], table is not None))
           for r in range(len(method))]
    assert got == expected


@pytest.mark.parametrize("n_learners, y, threshold", [(2, 0.5, 0.5), (2, 0.0, 0.0), (2, 0.25, 0.5), (3, 2 / 3, 0.5),
                                                     (4, 0.75, 0.5), (4, 1 - 2**-24, 0.5)])
def test_lam_random_at_its_edges(n_learners, y, threshold):
    """Y equal to T takes learner A; Y on a boundary of ``floor(Y * L)`` takes the learner above it."""
    proposals = torch.tensor([[3, 1, 4, 2][:n_learners]])
    args = (proposals, torch.zeros(1, n_learners), egu_levels_kw(5), torch.full((1, n_learners), 1 / n_learners),
            torch.tensor([threshold], dtype=torch.float64), torch.tensor([y], dtype=torch.float64))
    expected = int(combine(torch.tensor([int(LamMethod.RANDOM)]), *args)[0])
    got = TWIN["combine_scalar"](int(LamMethod.RANDOM), proposals[0].numpy(), np.zeros(n_learners, np.float32),
                                 n_learners, egu_levels_kw(5).numpy(), args[3][0].numpy(), threshold, y,
                                 np.zeros(1, np.uint8), False)
    assert got == expected


@SETTINGS
@given(n_levels=st.integers(2, 21), data=st.data())
def test_snap_to_level(n_levels, data):
    levels = egu_levels_kw(n_levels)
    mid = st.integers(0, n_levels - 2).map(lambda i: float((levels[i] + levels[i + 1]) * 0.5))  # ties, to the lower
    power = data.draw(st.lists(st.one_of(st.floats(-10.0, 100.0, width=32), mid), min_size=1, max_size=16))
    p = torch.tensor(power, dtype=torch.float32)
    assert [int(TWIN["snap_to_level_scalar"](v, levels.numpy())) for v in p.numpy()] == snap_to_level(p, levels).tolist()


# ---- tabular learners ----------------------------------------------------------------------------------------------

@st.composite
def tables(draw):
    n_runs, n_learners, n_states, n_actions = (draw(st.integers(1, 3)), draw(st.integers(1, 4)), draw(st.integers(1, 4)),
                                               draw(st.integers(5, 21)))
    values = st.one_of(st.sampled_from([0.0, 1.0, -2.5]), st.floats(-50, 50, width=32))  # ties are common
    q = draw(st.lists(values, min_size=n_runs * n_learners * n_states * n_actions,
                      max_size=n_runs * n_learners * n_states * n_actions))
    return torch.tensor(q, dtype=torch.float32).reshape(n_runs, n_learners, n_states, n_actions)


def _learners(q: torch.Tensor, update: str, layout: str) -> TabularLearners:
    n_runs, n_learners, n_states, n_actions = q.shape
    sched = BatchedSchedule([ScheduleSpec()] * (n_runs * n_learners), shape=(n_runs, n_learners))
    tl = TabularLearners(sched, n_states, n_actions, update=update, layout=layout)
    tl.q.copy_(q)
    return tl


@SETTINGS
@given(q=tables(), layout=st.sampled_from(["run", "state"]), data=st.data())
def test_greedy_argmax(q, layout, data):
    n_runs, n_learners, n_states, n_actions = q.shape
    state = torch.tensor(data.draw(st.lists(st.integers(0, n_states - 1), min_size=n_runs, max_size=n_runs)))
    greedy, _ = _learners(q, "executed", layout).propose(state)
    got = [[TWIN["first_argmax_scalar"](q[r, l, state[r]].numpy(), n_actions) for l in range(n_learners)]
           for r in range(n_runs)]
    assert got == greedy.tolist()


@SETTINGS
@given(q=tables(), update=st.sampled_from(["executed", "literal"]), layout=st.sampled_from(["run", "state"]),
       data=st.data())
def test_q_update(q, update, layout, data):
    n_runs, n_learners, n_states, n_actions = q.shape
    runs = dict(min_size=n_runs, max_size=n_runs)
    state, next_state = (torch.tensor(data.draw(st.lists(st.integers(0, n_states - 1), **runs))) for _ in range(2))
    executed = torch.tensor(data.draw(st.lists(st.integers(0, n_actions - 1), **runs)))
    proposals = torch.tensor(data.draw(st.lists(st.lists(st.integers(0, n_actions - 1), min_size=n_learners,
                                                         max_size=n_learners), **runs)))
    # with lr, gamma and reward at 0 or 1 too, a written value often ties the next row's maximum exactly
    reward, lr, gamma = (torch.tensor(data.draw(st.lists(st.one_of(st.floats(lo, hi, width=32), st.sampled_from(ends)),
                                                         **runs)), dtype=torch.float32)
                         for lo, hi, ends in ((-300, 100, [0.0, 1.0]), (0, 1, [0.0, 1.0]), (0, 1, [0.0, 1.0])))
    tl = _learners(q, update, layout)
    tl.learn(state, executed, reward, next_state, lr, gamma, proposals)
    mine = q.numpy().copy()
    for r in range(n_runs):
        for l in range(n_learners):
            nbest = TWIN["q_update_scalar"](mine[r], l, int(state[r]), int(next_state[r]), int(executed[r]),
                                            int(proposals[r, l]), sc(reward[r]), sc(gamma[r]), sc(lr[r]),
                                            update == "literal")
            assert nbest == int(tl.q[r, l, next_state[r]].max(-1).indices)  # the learner's next greedy action
    assert torch.equal(torch.from_numpy(mine), tl.q)


@pytest.mark.parametrize("row, executed, reward, lr, gamma", [
    ([-2.5, 0.0, 0.0, -1.0, -2.0], 0, 0.0, 1.0, 0.5),  # the write ties the maximum at a lower index: it becomes first
    ([0.0, 1.0, 1.0, -1.0, 0.5], 1, -4.0, 0.5, 0.9),  # the first maximum itself drops: the next one leads
    ([0.0, 1.0, 1.0, -1.0, 0.5], 4, 9.0, 1.0, 0.0),  # a write above the maximum
    ([3.0] * 9, 6, 3.0, 0.25, 0.0),  # a row of ties stays led by its first action
])
@pytest.mark.parametrize("update", ["executed", "literal"])
def test_q_update_keeps_the_first_argmax_where_the_write_lands_in_the_next_row(row, executed, reward, lr, gamma, update):
    q = torch.tensor(row, dtype=torch.float32).reshape(1, 1, 1, -1)
    tl = _learners(q, update, "run")
    one = lambda v: torch.tensor([v], dtype=torch.float32)  # noqa: E731
    state, proposal = torch.tensor([0]), torch.tensor([[executed]])
    tl.learn(state, torch.tensor([executed]), one(reward), state, one(lr), one(gamma), proposal)
    mine = q.numpy().copy()
    nbest = TWIN["q_update_scalar"](mine[0], 0, 0, 0, executed, executed, f32(reward), f32(gamma), f32(lr),
                                    update == "literal")
    assert torch.equal(torch.from_numpy(mine), tl.q)
    assert nbest == int(tl.q[0, 0, 0].max(-1).indices)


@pytest.mark.parametrize("name", sorted(TWIN))
def test_each_compiled_twin_is_its_plain_python(name):
    """The kernel compiles these very functions (no second copy): the compiled twin's code is the source's."""
    source = {n.rsplit(".", 1)[1]: n for n in fused.TWINS}[name]
    module, _, attr = source.rpartition(".")
    original = getattr(__import__(module, fromlist=[attr]), attr)
    assert TWIN[name].py_func.__code__ is original.__code__
