"""The fused DQN kernel's own numeric pieces, checked one by one against their originals on seeded random inputs.

The twins are taken compiled, as the kernel runs them (``agents.dqn.kernel.TWINS``), on several network shapes
(no hidden layer to three, with and without biases, one to 32 rows): the inputs equal the general pipeline's
bit for bit; the forward passes equal the stacked TorchRL MLP to float32 rounding (the kernel sums in another
order); the backward pass equals autograd's gradient of the same loss to rounding; one Adam or SGD step equals
one ``torch.optim`` step, weights and both moments; the TD target equals ``DQNLearners.td_target`` bit for bit.
"""

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from agents.dqn import kernel as K
from agents.dqn.engine import settings_arrays
from agents.dqn.learners import DQNLearners, make_optimizer
from agents.dqn.network import StackedLinear, make_q_network
from agents.dqn.settings import DQNSettings
from agents.ensemble import AgentState
from agents.frozen import network_input
from agents.schedules import BatchedSchedule, ScheduleSpec

TWIN = {name.rsplit(".", 1)[1]: fn for name, fn in K.TWINS.items()}
ORIGINALS = {  # twin -> its original, whose docstring names it
    "agents.dqn.kernel._features": network_input, "agents.dqn.kernel._dense": StackedLinear.forward,
    "agents.dqn.kernel._forward": make_q_network, "agents.dqn.kernel._forward_rows": make_q_network,
    "agents.dqn.kernel._backward": DQNLearners.gradient_step, "agents.dqn.kernel._optimize": make_optimizer,
    "agents.dqn.kernel._td_target": DQNLearners.td_target,
}
# (inputs, hidden widths, actions, rows, bias): a linear net, the default, and deeper or narrower ones
SHAPES = [(2, (), 3, 1, True), (4, (64, 64), 11, 32, True), (3, (8,), 5, 1, False), (2, (16, 7, 5), 9, 7, True),
          (5, (12,), 2, 3, False)]
RTOL = 1e-5  # float32 sums in another order
f32 = np.float32


def test_every_twin_is_checked_here_and_it_and_its_original_name_each_other():
    assert set(ORIGINALS) == set(K.TWINS), "a twin of the DQN kernel without its original here (or the reverse)"
    for name, original in ORIGINALS.items():
        assert name.rsplit(".", 1)[1] in original.__doc__, f"{original.__qualname__}'s docstring does not name {name}"
        assert original.__name__ in K.TWINS[name].py_func.__doc__, f"{name}'s docstring does not name its original"


def _learners(n_runs: int, settings: DQNSettings, *, extra_inputs=(), soc_range=(0.0, 1.0), deviation_range=0.1,
              demand_scale_kw=253.0, gamma=None) -> DQNLearners:
    schedule = BatchedSchedule([ScheduleSpec("exd")] * n_runs, shape=(n_runs, 1))
    gamma = torch.linspace(0.0, 0.99, n_runs) if gamma is None else gamma
    return DQNLearners(schedule, torch.arange(n_runs) + 3, 30, 11, gamma, settings,
                       extra_inputs=extra_inputs, soc_range=soc_range, deviation_range=deviation_range,
                       demand_scale_kw=demand_scale_kw)


def _layers(net) -> list[StackedLinear]:
    return [m for m in net.modules() if isinstance(m, StackedLinear)]


def _flat(pairs, run: int) -> np.ndarray:
    """One run's weights in the kernel's layout: per layer ``W`` as ``[in, out]`` row-major, then ``b``."""
    parts = []
    for w, b in pairs:
        parts.append(w[run].detach().T.reshape(-1))
        if b is not None:
            parts.append(b[run].detach())
    return np.ascontiguousarray(torch.cat(parts).numpy(), dtype=f32)


def _random_net(n_runs, n_in, hidden, n_actions, bias, seed):
    """A stacked MLP with ``nn.Linear``-like random weights, different in every run, and random inputs."""
    net = make_q_network(n_runs, n_in, n_actions, DQNSettings(hidden=hidden, bias=bias))
    g = torch.Generator().manual_seed(seed)
    for layer in _layers(net):
        for r in range(n_runs):
            layer.reset_run(r, g)
    return net, g


def _assert_close(got, expected, what):
    """Equal to float32 rounding of sums: ``RTOL`` of each value, or of the largest where terms cancel."""
    expected = np.asarray(expected, dtype=np.float64)
    scale = float(np.abs(expected).max()) if expected.size else 0.0
    np.testing.assert_allclose(np.asarray(got, dtype=np.float64), expected, rtol=RTOL, atol=RTOL * scale + 1e-12,
                               err_msg=what)


# ---- inputs --------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("extra_inputs", [(), ("deviation",), ("progress",), ("deviation", "progress")])
@pytest.mark.parametrize("seed", [0, 1])
def test_features(extra_inputs, seed):
    g = torch.Generator().manual_seed(seed)
    soc_range = ((0.0, 1.0), (0.2, 0.8))[seed]
    dqn = _learners(6, DQNSettings(hidden=(4,)), extra_inputs=extra_inputs, soc_range=soc_range,
                    deviation_range=(0.1, 0.37)[seed], demand_scale_kw=(253.0, 117.3)[seed])
    sf, si = settings_arrays(dqn)
    for _ in range(20):
        p = torch.rand(6, generator=g) * 450 - 50
        soc, ref = torch.rand(6, generator=g), torch.rand(6, generator=g) * 0.6 + 0.2
        progress = torch.rand((), generator=g)
        expected = dqn.features(AgentState(torch.zeros(6, dtype=torch.long), p, soc, ref, progress)).numpy()
        for r in range(6):
            x = np.full(dqn.in_features, np.nan, dtype=f32)
            TWIN["_features"](x, f32(p[r]), f32(soc[r]), f32(ref[r]), f32(progress), sf, si)
            assert np.array_equal(x, expected[r]), (r, x, expected[r])


# ---- forward passes ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("n_in, n_out, n_rows, bias", [(2, 64, 1, True), (64, 11, 32, True), (7, 5, 3, False)])
@pytest.mark.parametrize("relu", [False, True])
def test_dense(n_in, n_out, n_rows, bias, relu):
    layer = StackedLinear(n_in, n_out, bias, n_runs=3)
    g = torch.Generator().manual_seed(n_in * n_out + n_rows)
    for r in range(3):
        layer.reset_run(r, g)
    x = torch.randn(3, n_rows, n_in, generator=g)
    with torch.no_grad():
        expected = torch.relu(layer(x)) if relu else layer(x)
    for r in range(3):
        z = np.full((n_rows, n_out), np.nan, dtype=f32)
        TWIN["_dense"](_flat([(layer.weight, layer.bias)], r), 0, n_in, n_out, bias, x[r].numpy(), z, n_rows, relu)
        _assert_close(z, expected[r].numpy(), f"run {r}")


@pytest.mark.parametrize("n_in, hidden, n_actions, n_rows, bias", SHAPES)
def test_forward_passes(n_in, hidden, n_actions, n_rows, bias):
    """The acting pass (``_forward``, layer by layer through ``_dense``) and the minibatch pass (``_forward_rows``,
    matrix products) against the stacked TorchRL MLP."""
    net, g = _random_net(3, n_in, hidden, n_actions, bias, seed=n_in + n_rows)
    x = torch.randn(3, n_rows, n_in, generator=g) * 2
    with torch.no_grad():
        expected = net(x).numpy()
    sizes = np.array([n_in, *hidden, n_actions], dtype=np.int64)
    width, n_layers = int(sizes.max()), len(sizes) - 1
    for r in range(3):
        w = _flat([(l.weight, l.bias) for l in _layers(net)], r)
        acts = np.full((n_layers + 1, n_rows, width), np.nan, dtype=f32)
        acts[0, :, :n_in] = x[r].numpy()
        TWIN["_forward"](w, sizes, bias, acts, n_rows)
        _assert_close(acts[n_layers, :, :n_actions], expected[r], f"_forward, run {r}")
        rows = np.full((n_layers + 1, n_rows * width), np.nan, dtype=f32)
        rows[0, : n_rows * n_in] = x[r].numpy().reshape(-1)
        TWIN["_forward_rows"](w, sizes, bias, rows, n_rows)
        _assert_close(rows[n_layers, : n_rows * n_actions].reshape(n_rows, n_actions), expected[r],
                      f"_forward_rows, run {r}")


# ---- backward pass -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("n_in, hidden, n_actions, n_rows, bias", SHAPES)
def test_backward(n_in, hidden, n_actions, n_rows, bias):
    """The gradient of the DQN's objective, ``sum over runs of mean over rows of (Q(s, a) - y)^2 / 2``, by autograd
    and by the twin from the output gradient the kernel forms (``(Q - y) / B`` at the action taken)."""
    net, g = _random_net(3, n_in, hidden, n_actions, bias, seed=7 * n_in + n_rows)
    x = torch.randn(3, n_rows, n_in, generator=g)
    action = torch.randint(0, n_actions, (3, n_rows), generator=g)
    y = torch.randn(3, n_rows, generator=g)
    q_taken = net(x).gather(-1, action.unsqueeze(-1)).squeeze(-1)
    (0.5 * F.mse_loss(q_taken, y, reduction="none").mean(-1).sum()).backward()
    layers = _layers(net)
    sizes = np.array([n_in, *hidden, n_actions], dtype=np.int64)
    width, n_layers = int(sizes.max()), len(sizes) - 1
    for r in range(3):
        w = _flat([(l.weight, l.bias) for l in layers], r)
        acts = np.zeros((n_layers + 1, n_rows * width), dtype=f32)
        acts[0, : n_rows * n_in] = x[r].numpy().reshape(-1)
        TWIN["_forward_rows"](w, sizes, bias, acts, n_rows)
        q = acts[n_layers, : n_rows * n_actions].reshape(n_rows, n_actions)
        delta = np.zeros(n_rows * width, dtype=f32)
        for k in range(n_rows):
            a = int(action[r, k])
            delta[k * n_actions + a] = (q[k, a] - f32(y[r, k])) * (f32(1.0) / f32(n_rows))
        grad = np.full(w.shape[0], np.nan, dtype=f32)
        TWIN["_backward"](w, sizes, bias, acts, delta, np.empty_like(delta), grad, n_rows)
        _assert_close(grad, _flat([(l.weight.grad, l.bias.grad if bias else None) for l in layers], r), f"run {r}")


# ---- optimizer -----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("optimizer, lr", [("adam", 1e-3), ("adam", 0.05), ("sgd", 1e-2)])
@pytest.mark.parametrize("n_params", [1, 37, 4875])
def test_optimizer_step(optimizer, lr, n_params):
    """Three steps of ``make_optimizer``'s ``torch.optim`` optimizer and of the twin from the same weights and
    gradients: weights and Adam's two moments equal to rounding, its step count the twin's."""
    g = torch.Generator().manual_seed(n_params)
    p = torch.nn.Parameter(torch.randn(n_params, generator=g) * 0.3)
    opt = make_optimizer([p], DQNSettings(optimizer=optimizer, lr=lr))
    w = p.detach().numpy().copy()
    m, v = np.zeros_like(w), np.zeros_like(w)
    group = opt.param_groups[0]
    beta1, beta2 = group.get("betas", (0.9, 0.999))
    eps = group.get("eps", 1e-8)
    for step in range(1, 4):
        grad = torch.randn(n_params, generator=g) * 10 ** (step - 2)
        p.grad = grad.clone()
        opt.step()
        TWIN["_optimize"](w, m, v, grad.numpy().copy(), optimizer == "adam", float(step), lr, beta1, beta2, eps)
        _assert_close(w, p.detach().numpy(), f"weights after step {step}")
        if optimizer == "adam":
            state = opt.state[p]
            assert int(state["step"]) == step
            _assert_close(m, state["exp_avg"].numpy(), f"first moment after step {step}")
            _assert_close(v, state["exp_avg_sq"].numpy(), f"second moment after step {step}")


# ---- TD target -----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("double, target", [(False, "soft"), (True, "soft"), (False, "none"), (True, "hard")])
@pytest.mark.parametrize("n_rows", [1, 9])
def test_td_target(double, target, n_rows):
    """``DQNLearners.td_target`` on a random minibatch, its target network moved away from the online one, and the
    twin on the same networks' Q-values, transition by transition."""
    n_runs, n_actions = 4, 11
    dqn = _learners(n_runs, DQNSettings(hidden=(8,), double_dqn=double, target=target),
                    gamma=torch.tensor([0.0, 0.5, 0.9, 0.99]))
    m = dqn.members[0]
    g = torch.Generator().manual_seed(n_rows + 10 * double)
    with torch.no_grad():
        for t in m["loss"].target_value_network_params.values(True, True):
            t.add_(torch.randn(t.shape, generator=g) * 0.5)
    no = torch.zeros(n_runs, n_rows, 1, dtype=torch.bool)
    batch = TensorDict({"observation": torch.randn(n_runs, n_rows, 2, generator=g),
                        "action": torch.randint(0, n_actions, (n_runs, n_rows), generator=g),
                        "next": {"observation": torch.randn(n_runs, n_rows, 2, generator=g),
                                 "reward": -torch.rand(n_runs, n_rows, 1, generator=g), "done": no,
                                 "terminated": no.clone()}}, batch_size=[n_runs, n_rows])
    expected = dqn.td_target(m, batch).numpy()
    x_next = batch["next", "observation"]
    with torch.no_grad():
        online = m["net"](x_next).numpy()
        with m["loss"].target_value_network_params.to_module(m["actor"]):
            q_next = m["net"](x_next).numpy()
    assert target == "none" or not np.array_equal(online, q_next)  # the two networks differ here
    gamma = dqn.gamma.view(-1).numpy()
    reward = batch["next", "reward"].squeeze(-1).numpy()
    for r in range(n_runs):
        for k in range(n_rows):
            y = TWIN["_td_target"](reward[r, k], gamma[r], q_next[r, k], online[r, k] if double else q_next[r, k],
                                   n_actions)
            assert f32(y) == expected[r, k], (r, k, y, expected[r, k])
