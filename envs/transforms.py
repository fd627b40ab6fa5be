"""TorchRL transform from the continuous observation to the tabular state index and its one-hot code."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, OneHot
from torchrl.envs.transforms import Transform

from envs.spaces import StateGrid


class TabularStateTransform(Transform):
    """Adds ``state_index`` (int64) and ``state_onehot`` (float32) computed from ``observation``.

    The tabular learner is the linear Q-function of ``state_onehot``; it reads its table with ``state_index``.
    """

    def __init__(self, grid: StateGrid = StateGrid(), in_key: str = "observation",
                 index_key: str = "state_index", onehot_key: str = "state_onehot"):
        super().__init__(in_keys=[in_key], out_keys=[index_key, onehot_key])
        self.grid = grid

    def _encode(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get(self.in_keys[0])
        index = self.grid.index(obs[..., 0], obs[..., 1])
        td.set(self.out_keys[0], index)
        td.set(self.out_keys[1], self.grid.one_hot(index))
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._encode(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._encode(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = observation_spec.shape
        device = observation_spec.device
        n = self.grid.n_states
        observation_spec[self.out_keys[0]] = Categorical(n, shape=shape, dtype=torch.long, device=device)
        observation_spec[self.out_keys[1]] = OneHot(n, shape=(*shape, n), dtype=torch.float32, device=device)
        return observation_spec
