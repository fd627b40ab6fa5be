"""The DQN's Q-network: ``R`` runs' MLPs as one TorchRL :class:`~torchrl.modules.MLP` of stacked layers.

:class:`StackedLinear` holds ``R`` independent layers as one ``[R, out, in]`` weight (a ``layer_class`` for
TorchRL's MLP); :func:`make_q_network` builds the network from :class:`~agents.dqn.settings.DQNSettings`. The fused
kernel's twins of its forward pass are ``agents.dqn.kernel._dense``, ``_forward`` and ``_forward_rows``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torchrl.modules import MLP

from agents.dqn.settings import DQNSettings


class StackedLinear(nn.Module):
    """``R`` independent linear layers: ``x [R, B, in] -> [R, B, out]`` in one batched matrix product.

    A drop-in ``layer_class`` for :class:`torchrl.modules.MLP`.
    """

    def __init__(self, in_features: int, out_features: int, bias: bool = True, device=None, dtype=None, *,
                 n_runs: int):
        super().__init__()
        self.in_features, self.out_features, self.n_runs = in_features, out_features, n_runs
        kw = dict(device=device, dtype=dtype)
        self.weight = nn.Parameter(torch.zeros(n_runs, out_features, in_features, **kw))
        self.bias = nn.Parameter(torch.zeros(n_runs, out_features, **kw)) if bias else None

    def reset_run(self, run: int, generator: torch.Generator) -> None:
        """``nn.Linear``'s initialization for one run, from that run's generator."""
        bound = 1.0 / math.sqrt(self.in_features) if self.in_features > 0 else 0.0
        with torch.no_grad():
            w = torch.empty(self.out_features, self.in_features, dtype=torch.float64)
            w.uniform_(-bound, bound, generator=generator)
            self.weight[run].copy_(w)
            if self.bias is not None:
                b = torch.empty(self.out_features, dtype=torch.float64).uniform_(-bound, bound, generator=generator)
                self.bias[run].copy_(b)

    def forward(self, x: Tensor) -> Tensor:
        """``x @ W^T + b`` per run; the fused kernel's twin of one run's layer is ``agents.dqn.kernel._dense``."""
        y = torch.bmm(x, self.weight.transpose(1, 2))
        return y if self.bias is None else y + self.bias.unsqueeze(1)

    def extra_repr(self) -> str:
        return f"runs={self.n_runs}, in={self.in_features}, out={self.out_features}, bias={self.bias is not None}"


def make_q_network(n_runs: int, in_features: int, n_actions: int, settings: DQNSettings, device=None) -> MLP:
    """TorchRL's MLP with stacked layers: ``[R, B, in] -> [R, B, A]``, ReLU between the layers.

    Twins in the fused kernel: ``_forward`` (one input, the acting pass) and ``_forward_rows`` (a minibatch, by
    matrix products), both layer by layer through ``_dense`` / a BLAS product (``tests/test_dqn_twins.py``)."""
    return MLP(in_features=in_features, out_features=n_actions, num_cells=list(settings.hidden),
               activation_class=nn.ReLU, layer_class=StackedLinear,
               layer_kwargs={"n_runs": n_runs, "bias": settings.bias}, bias_last_layer=settings.bias,
               device=device)
