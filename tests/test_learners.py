import pytest
import torch

from agents import rng
from agents.lam import LamMethod, combine
from agents.schedules import BatchedSchedule, ScheduleSpec
from agents.tabular import TabularLearners
from ems.errors import InputError


@pytest.mark.parametrize("k", [1, 10, 60, 125])
def test_schedules_equal_the_spec_formulas_at_paper_defaults(k):
    a1, f, d, rd = 0.8, 0.8, 10.0, 1.0
    expected = {
        "exd": a1 ** k,
        "sbd": a1 * f ** __import__("math").floor((1 + k) / d + 0.5),
        "rbd": a1 / (1 + rd * k),
        "constant:0.25": 0.25,
    }
    for name, value in expected.items():
        assert ScheduleSpec.parse(name).value_at(k) == pytest.approx(value, rel=1e-12)
    # the paper's figures: SBD still explores at K=60 while EXD has stopped
    assert ScheduleSpec.parse("sbd").value_at(60) == pytest.approx(0.8 * 0.8**6)


def test_one_batch_mixes_schedules():
    specs = [ScheduleSpec.parse(n) for n in ("exd", "sbd", "rbd", "constant:0.7")]
    sched = BatchedSchedule(specs, shape=(2, 2))
    theta = sched(10)
    assert theta.shape == (2, 2)
    assert theta.flatten().tolist() == pytest.approx([s.value_at(10) for s in specs])


def test_bad_schedule_names_are_user_errors():
    for bad in ("linear", "constant:2", "constant:x", "exd:3"):
        with pytest.raises(InputError):
            ScheduleSpec.parse(bad)


def _learners(n_runs=1, n_learners=1, update="executed"):
    sched = BatchedSchedule([ScheduleSpec()] * (n_runs * n_learners), shape=(n_runs, n_learners))
    return TabularLearners(sched, n_states=4, n_actions=3, update=update, dtype=torch.float64)


def test_q_update_equals_a_hand_computed_example():
    tl = _learners()
    tl.q[0, 0] = torch.tensor([[1.0, 2.0, 3.0], [0.5, -1.0, 4.0], [0.0, 0.0, 0.0], [9.0, 9.0, 9.0]])
    # s=0, executed a=1, r=-2, s'=1: target = -2 + 0.9 * max(0.5, -1, 4) = 1.6; Q <- 2 + 0.5 (1.6 - 2) = 1.8
    tl.learn(torch.tensor([0]), torch.tensor([1]), torch.tensor([-2.0]), torch.tensor([1]), torch.tensor([0.5]),
             torch.tensor([0.9]), torch.tensor([[2]]))
    assert float(tl.q[0, 0, 0, 1]) == pytest.approx(1.8)
    assert tl.q[0, 0, 0].tolist() == pytest.approx([1.0, 1.8, 3.0])  # only the executed action moved


def test_literal_update_writes_at_the_own_proposal_with_the_executed_error():
    tl = _learners(update="literal")
    tl.q[0, 0, 0] = torch.tensor([1.0, 2.0, 3.0])
    tl.q[0, 0, 1] = torch.tensor([0.5, -1.0, 4.0])
    # own proposal 2, executed 1: Q(s,2) <- 3 + 0.5 * (-2 + 0.9*4 - Q(s,1)=2) = 3 - 0.2
    tl.learn(torch.tensor([0]), torch.tensor([1]), torch.tensor([-2.0]), torch.tensor([1]), torch.tensor([0.5]),
             torch.tensor([0.9]), torch.tensor([[2]]))
    assert tl.q[0, 0, 0].tolist() == pytest.approx([1.0, 2.0, 2.8])


def test_table_lookup_is_the_linear_q_function_of_the_one_hot_state():
    g = torch.Generator().manual_seed(0)
    tl = _learners(n_runs=3, n_learners=2)
    tl.q.copy_(torch.randn(tl.q.shape, generator=g, dtype=torch.float64))
    state = torch.tensor([2, 0, 3])
    one_hot = torch.nn.functional.one_hot(state, 4).to(torch.float64)
    for r in range(3):
        for l in range(2):
            assert torch.equal(tl.values(state)[r, l], one_hot[r] @ tl.q[r, l])


LEVELS = torch.tensor([0.0, 10.0, 20.0, 30.0])


def _combine(method, proposals, q, weights=(0.5, 0.5), threshold=0.5, y=0.3):
    r = len(proposals)
    return combine(torch.full((r,), int(method)), torch.tensor(proposals), torch.tensor(q, dtype=torch.float32),
                   LEVELS, torch.tensor([weights] * r), torch.full((r,), threshold, dtype=torch.float64),
                   torch.full((r,), y, dtype=torch.float64))


def test_lam_maximum_takes_the_proposal_with_the_highest_own_value():
    assert _combine(LamMethod.MAXIMUM, [[0, 3], [1, 2]], [[-5.0, -1.0], [2.0, 1.0]]).tolist() == [3, 1]
    assert _combine(LamMethod.MAXIMUM, [[0, 3]], [[1.0, 1.0]]).tolist() == [0]  # ties: learner A


def test_lam_random_takes_a_when_y_at_least_t():
    assert _combine(LamMethod.RANDOM, [[0, 3]], [[0.0, 0.0]], threshold=0.5, y=0.5).tolist() == [0]
    assert _combine(LamMethod.RANDOM, [[0, 3]], [[0.0, 0.0]], threshold=0.5, y=0.49).tolist() == [3]
    assert _combine(LamMethod.RANDOM, [[0, 3]], [[0.0, 0.0]], threshold=0.2, y=0.3).tolist() == [0]


def test_lam_weighted_mixes_in_power_units_and_snaps():
    # 0.9 * 30 + 0.1 * 0 = 27 kW -> level 30; 0.5 * 10 + 0.5 * 20 = 15 (a tie) -> the lower level 10
    assert _combine(LamMethod.WEIGHTED, [[3, 0]], [[0.0, 0.0]], weights=(0.9, 0.1)).tolist() == [3]
    assert _combine(LamMethod.WEIGHTED, [[1, 2]], [[0.0, 0.0]], weights=(0.5, 0.5)).tolist() == [1]
    assert _combine(LamMethod.WEIGHTED, [[1, 3]], [[0.0, 0.0]], weights=(0.3, 0.7)).tolist() == [2]  # 24 -> 20


def test_lam_weighted_with_mu_1_is_learner_a():
    g = torch.Generator().manual_seed(3)
    props = torch.randint(0, 4, (500, 2), generator=g)
    out = combine(torch.full((500,), int(LamMethod.WEIGHTED)), props, torch.zeros(500, 2), LEVELS,
                  torch.tensor([[1.0, 0.0]] * 500), torch.full((500,), 0.5, dtype=torch.float64),
                  torch.rand(500, generator=g, dtype=torch.float64))
    assert torch.equal(out, props[:, 0])


def test_lam_works_for_three_learners_and_per_run_methods():
    props = torch.tensor([[0, 1, 3], [0, 1, 3], [0, 1, 3]])
    q = torch.tensor([[0.0, 5.0, 1.0]] * 3)
    method = torch.tensor([int(LamMethod.MAXIMUM), int(LamMethod.RANDOM), int(LamMethod.WEIGHTED)])
    out = combine(method, props, q, LEVELS, torch.tensor([[1 / 3, 1 / 3, 1 / 3]] * 3),
                  torch.full((3,), 0.5, dtype=torch.float64), torch.tensor([0.0, 0.9, 0.0], dtype=torch.float64))
    assert out.tolist() == [1, 3, 1]  # max -> learner 2's action 1; random y=0.9 -> learner 3; weighted 13.3 -> 10


def test_counter_based_draws_are_pure_functions_of_their_key():
    seeds = torch.tensor([0, 1, 2, 3, 99])
    block = rng.step_block(seeds, 7, 0, 50, torch.tensor([[1, 0], [2, 1], [3, 0]]))
    for t in (0, 13, 49):
        for k, (purpose, lane) in enumerate([(1, 0), (2, 1), (3, 0)]):
            assert torch.equal(block[t, :, k], rng.hash_keys(seeds, 7, t, purpose, lane))
    # a seed's numbers do not depend on its neighbours
    assert torch.equal(rng.step_block(seeds[2:3], 7, 0, 50, torch.tensor([[1, 0]]))[..., 0], block[:, 2:3, 0])
    # the tensors equal the plain-integer reference, including seeds past 2**31
    big = torch.tensor([2**31 - 1, 2**31, 2**32 - 1])
    for t in (0, 49):
        got = rng.as_uint32(rng.hash_keys(big, 7, t, 2, 1)).tolist()
        assert got == [rng.hash_int(s, 7, t, 2, 1) for s in big.tolist()]
    assert rng.as_uint32(block[13, 4, 1]).item() == rng.hash_int(99, 7, 13, 2, 1)
    u = rng.to_uniform(block)
    assert float(u.min()) >= 0.0 and float(u.max()) < 1.0
    assert 0.45 < float(rng.uniform(torch.arange(20000), 1, 2, 1).mean()) < 0.55
    assert not torch.equal(block[:, 0], block[:, 1])


def _reference_step(q, state, executed, reward, next_state, lr, gamma, proposals, literal):
    """The Q-learning update written out cell by cell (q is [R, L, S, A], float64)."""
    q = q.clone()
    n_runs, n_learners = proposals.shape
    for r in range(n_runs):
        for l in range(n_learners):
            s, s2, a = int(state[r]), int(next_state[r]), int(executed[r])
            cell = int(proposals[r, l]) if literal else a
            target = float(reward[r]) + float(gamma[r]) * float(q[r, l, s2].max())
            q[r, l, s, cell] = q[r, l, s, cell] + float(lr[r]) * (target - float(q[r, l, s, a]))
    return q


@pytest.mark.parametrize("update", ["executed", "literal"])
def test_both_table_layouts_make_the_reference_updates_and_see_outside_writes(update):
    g = torch.Generator().manual_seed(1)
    n_runs, n_learners, n_states, n_actions = 5, 2, 4, 3
    sched = BatchedSchedule([ScheduleSpec()] * (n_runs * n_learners), shape=(n_runs, n_learners))
    learners = {layout: TabularLearners(sched, n_states, n_actions, update=update, layout=layout, dtype=torch.float64)
                for layout in ("run", "state")}
    q0 = torch.randn(n_runs, n_learners, n_states, n_actions, generator=g, dtype=torch.float64)
    for tl in learners.values():
        tl.q.copy_(q0)
    ref = q0.clone()
    state = torch.randint(0, n_states, (n_runs,), generator=g)
    theta = torch.full((n_runs, n_learners), 0.5, dtype=torch.float64)
    lr, gamma = torch.full((n_runs,), 0.3), torch.full((n_runs,), 0.9)
    for step in range(40):
        # next states repeat the current one often, so the patched rows are exercised
        next_state = torch.where(torch.rand(n_runs, generator=g) < 0.5, state,
                                 torch.randint(0, n_states, (n_runs,), generator=g))
        u = torch.rand(n_runs, n_learners, generator=g, dtype=torch.float64)
        random_action = torch.randint(0, n_actions, (n_runs, n_learners), generator=g)
        executed = torch.randint(0, n_actions, (n_runs,), generator=g)
        reward = torch.randn(n_runs, generator=g, dtype=torch.float64)
        rows = ref[torch.arange(n_runs).unsqueeze(-1), torch.arange(n_learners), state.unsqueeze(-1)]  # [R, L, A]
        greedy = rows.argmax(-1)
        expected = torch.where(u < theta, random_action, greedy)
        for tl in learners.values():
            proposals, own = tl.propose(state, theta, u, random_action)
            assert torch.equal(proposals, expected)
            assert torch.equal(own, rows.gather(-1, expected.unsqueeze(-1)).squeeze(-1))
            tl.learn(state, executed, reward, next_state, lr, gamma, proposals)
        ref = _reference_step(ref, state, executed, reward, next_state, lr, gamma, expected, update == "literal")
        if step == 20:  # a write from outside between steps must not be hidden by the rows the learners reuse
            ref[:, :, :, 1] += 7.0
            for tl in learners.values():
                tl.q[:, :, :, 1] += 7.0
        for tl in learners.values():
            torch.testing.assert_close(tl.q, ref, rtol=0, atol=1e-12)
        state = next_state


def test_to_index_equals_the_plain_modulo_of_the_32_bit_value():
    g = torch.Generator().manual_seed(0)
    h = torch.randint(-2**31, 2**31, (200_000,), generator=g, dtype=torch.int64).to(torch.int32)
    h[:6] = torch.tensor([-2**31, 2**31 - 1, -1, 0, 1, -2], dtype=torch.int32)
    for n in (2, 3, 11, 101, 65537):
        assert torch.equal(rng.to_index(h, n), rng.as_uint32(h) % n), n


def test_weighted_table_equals_the_snap_computed_per_step():
    from agents.lam import weighted_table

    g = torch.Generator().manual_seed(2)
    levels = torch.linspace(0.0, 120.0, 11)
    n_runs = 300
    mu = torch.rand(n_runs, generator=g)
    mu[:4] = torch.tensor([0.0, 0.5, 0.9, 1.0])
    weights = torch.stack([mu, 1 - mu], -1)
    table = weighted_table(levels, weights)
    props = torch.randint(0, 11, (n_runs, 2), generator=g)
    args = (torch.full((n_runs,), int(LamMethod.WEIGHTED)), props, torch.zeros(n_runs, 2), levels, weights,
            torch.full((n_runs,), 0.5), torch.rand(n_runs, generator=g, dtype=torch.float64))
    assert torch.equal(combine(*args, table=table), combine(*args))


def test_to_index_stays_exact_where_division_is_a_reciprocal_multiply(monkeypatch):
    # CUDA and inductor off the CPU divide by a scalar as v * (1 / n); emulate that here
    real_div = torch.div
    monkeypatch.setattr(torch, "div", lambda a, b, **kw: a * (1.0 / b) if isinstance(b, int) else real_div(a, b, **kw))
    g = torch.Generator().manual_seed(5)
    h = torch.randint(-2**31, 2**31, (300_000,), generator=g, dtype=torch.int64).to(torch.int32)
    for n in (11, 49, 98, 103, 107):
        assert torch.equal(rng.to_index(h, n), rng.as_uint32(h) % n), n


def test_a_table_made_under_inference_mode_learns_like_any_other():
    def run():
        tl = _learners(n_runs=2, n_learners=2)
        state = torch.tensor([0, 1])
        for _ in range(3):
            proposals, _ = tl.propose(state, torch.zeros(2, 2, dtype=torch.float64), torch.ones(2, 2, dtype=torch.float64),
                                      torch.zeros(2, 2, dtype=torch.int32))
            tl.learn(state, torch.tensor([1, 2]), torch.tensor([1.0, -1.0]), state, torch.full((2,), 0.5),
                     torch.full((2,), 0.9), proposals)
        return tl.q.clone()

    plain = run()
    with torch.inference_mode():
        inferred = run()
    assert torch.equal(plain, inferred) and float(plain.abs().sum()) > 0
