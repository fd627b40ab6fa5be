"""A trained ensemble as a :class:`~ems.controllers.Controller` (greedy, no exploration, no learning).

Saved as ``policy.pt`` (:mod:`agents.policy_data`: tensors and plain data only, checked on load like an
input): :func:`load_policy` gives a :class:`TabularEnsemblePolicy` for tabular ensembles, an
:class:`EnsembleController` over frozen learners (:mod:`agents.frozen`) for ensembles with DQN learners.
Either carries the file's ``vehicle`` record, its ``vehicle_params`` and, as provenance, the run's ``config``.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import torch
from torch import Tensor

from agents import rng
from agents.lam import combine
from ems.controllers import ControlInput
from agents.policy_data import MAX_TENSOR_FILE_BYTES, PolicyData, read_policy_file
from ems.errors import InputError, check_input_file
from envs.spaces import StateGrid

GREEDY_EPISODE = 0  # the episode key of the random LAM's draws when a policy is evaluated
# inputs beyond this magnitude bin as infinities (past every paper-grid edge; float32 would overflow near 3.4e38)
_FINITE_INPUT = 1e30


class EnsembleController:
    """Any trained ensemble (tabular, DQN or mixed) as a greedy controller: vehicle ``b`` is run ``b``.

    The LAM's random method draws from the same ``GREEDY_EPISODE`` stream as :class:`TabularEnsemblePolicy`.
    """

    def __init__(self, agent, grid: StateGrid, seeds: Tensor, name: str = "ensemble", run: int | None = None):
        self.agent, self.grid, self.seeds, self.name, self.run = agent, grid, seeds, name, run
        self.config: dict | None = None  # the training configuration, when loaded from a policy file
        self.learners: tuple[str, ...] = ()
        self.vehicle: dict | None = None  # {name, sha256} of the vehicle it was trained for (a policy file's)
        self.vehicle_params = None  # that vehicle's TractorParams (a policy file's)

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        if self.run is None and batch_size != self.seeds.numel():
            raise InputError(f"a batch of {batch_size} vehicles for an ensemble of {self.seeds.numel()} runs",
                             field="--controller")

    @torch.no_grad()
    def __call__(self, obs: ControlInput) -> Tensor:
        if self.run is None:
            return self._act(obs.power_demand_kw, obs.soc, obs.soc_reference, obs.progress, obs.step)
        # every vehicle drives run ``run``: each one's state is given to all runs, and run ``run`` answers
        r, n = self.run, self.seeds.numel()
        out = torch.empty_like(obs.soc)
        for b in range(obs.soc.numel()):
            pick = lambda x: None if x is None else x.reshape(-1)[b].expand(n) if x.dim() else x  # noqa: E731
            out[b] = self._act(pick(obs.power_demand_kw), pick(obs.soc), pick(obs.soc_reference), pick(obs.progress),
                               obs.step.reshape(-1)[b].expand(n))[r]
        return out

    def _act(self, p_dem, soc, ref, prog, step) -> Tensor:
        from agents.ensemble import AgentState

        levels = self.agent.levels_kw
        dev, dtype = levels.device, levels.dtype
        out_dtype, out_device = soc.dtype, soc.device
        p_dem, soc = p_dem.to(dev, dtype), soc.to(dev, dtype)
        ref = ref.to(dev, dtype) if ref is not None else None
        prog = prog.to(dev, dtype) if prog is not None else None
        state = AgentState(self.grid.index(p_dem, soc, ref, prog), p_dem, soc, ref, prog)
        y = rng.uniform(self.seeds, GREEDY_EPISODE, step.to(dev), rng.Purpose.LAM, 0, dtype=torch.float64)
        action, _ = self.agent.act(state, None, None, None, y)
        return levels[action].to(out_dtype).to(out_device)


class TabularEnsemblePolicy:
    """Greedy LAM ensemble over tabular Q-tables ``q[run, learner, state, action]``.

    With ``run=None`` vehicle ``b`` of a batch uses run ``b`` (the batch must have one vehicle per run);
    with ``run=i`` every vehicle uses run ``i``.
    """

    def __init__(self, q: Tensor, levels_kw: Tensor, grid: StateGrid, lam_method: Tensor, weights: Tensor,
                 threshold: Tensor, seeds: Tensor, run: int | None = None, name: str = "policy"):
        self.q, self.levels_kw, self.grid = q, levels_kw, grid
        self.lam_method, self.weights, self.threshold, self.seeds = lam_method, weights, threshold, seeds
        self.run = run
        self.name = name
        self.config: dict | None = None  # the training configuration, when loaded from a policy file
        self.learners: tuple[str, ...] = ()
        self.vehicle: dict | None = None  # {name, sha256} of the vehicle it was trained for (a policy file's)
        self.vehicle_params = None  # that vehicle's TractorParams (a policy file's)
        self._select = None

    @property
    def n_runs(self) -> int:
        return self.q.shape[0]

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        dev = self.q.device
        if self.run is None:
            if batch_size != self.n_runs:
                raise InputError(f"a batch of {batch_size} vehicles for a policy of {self.n_runs} runs; "
                                 f"pick one run with policy:PATH@RUN", field="--controller")
            self._select = torch.arange(self.n_runs, device=dev)
        else:
            self._select = torch.full((batch_size,), self.run, dtype=torch.long, device=dev)

    def __call__(self, obs: ControlInput) -> Tensor:
        sel = self._select
        dtype = self.q.dtype
        ref = obs.soc_reference.to(dtype) if obs.soc_reference is not None else None
        prog = obs.progress.to(dtype) if obs.progress is not None else None
        if self.grid.needs_reference and (ref is None or prog is None):
            raise ValueError("this policy's state needs the SoC reference and the cycle's progress")
        state = self.grid.index(obs.power_demand_kw.to(dtype), obs.soc.to(dtype), ref, prog).to(self.q.device)
        q_s = self.q[sel.unsqueeze(-1), torch.arange(self.q.shape[1], device=sel.device).unsqueeze(0),
                     state.unsqueeze(-1)]  # [B, L, A]
        proposals = q_s.argmax(-1)
        proposal_q = q_s.gather(-1, proposals.unsqueeze(-1)).squeeze(-1)
        y = rng.uniform(self.seeds[sel], GREEDY_EPISODE, obs.step.to(sel.device), rng.Purpose.LAM, 0,
                        dtype=torch.float64)
        action = combine(self.lam_method[sel], proposals, proposal_q, self.levels_kw, self.weights[sel],
                         self.threshold[sel], y)
        return self.levels_kw[action].to(obs.soc.dtype).to(obs.soc.device)

def policy_path(spec_path: str) -> tuple[Path, int, bool]:
    """``PATH[@RUN]`` as ``(policy file, run, whether RUN was given)``; a folder means its ``policy.pt``."""
    path_text, _, run_text = spec_path.partition("@")
    path = Path(path_text)
    if path.is_dir():
        path = path / "policy.pt"
    run = 0
    if run_text:
        try:
            run = int(run_text)
        except ValueError:
            raise InputError(f"expected policy:PATH@RUN with a whole-number RUN, got {spec_path!r}",
                             field="--controller") from None
    check_input_file(path, max_bytes=MAX_TENSOR_FILE_BYTES, what="policy file")
    return path, run, bool(run_text)


def load_policy(spec_path: str, device=None):
    """``PATH`` (a policy.pt, or a training folder holding one) with an optional ``@RUN`` suffix, as a greedy
    controller: a :class:`TabularEnsemblePolicy` or an :class:`EnsembleController` (neural learners)."""
    path, run, explicit = policy_path(spec_path)
    data = read_policy_file(path, device=device)
    source = str(path)
    if not 0 <= run < data.n_runs:
        raise InputError(f"run {run} is not in this policy ({data.n_runs} runs)", source=source)
    if not explicit and data.n_runs > 1:
        logging.getLogger("ems.policy").warning("%s holds %d runs; using run 0 (pick another with policy:PATH@RUN)",
                                                path, data.n_runs)
    return controller_of(data, run, source)


def controller_of(data: PolicyData, run: int, source: str = "policy"):
    """The greedy controller of a checked policy file's run ``run``."""
    from agents.ensemble import EnsembleAgent

    if len(data.groups) == 1 and data.groups[0].kind == "tabular":
        ctl = TabularEnsemblePolicy(data.groups[0].q, data.levels_kw, data.grid, data.lam_method,
                                    data.weights.to(data.levels_kw.dtype), data.threshold, data.seeds, run=run,
                                    name=f"policy:{source}@{run}")
    else:
        agent = EnsembleAgent(data.groups, data.lam_method, data.weights.to(data.levels_kw.dtype), data.threshold,
                              data.levels_kw)
        ctl = EnsembleController(agent, data.grid, data.seeds, run=run, name=f"policy:{source}@{run}")
    ctl.config, ctl.learners = data.configs[run], data.learners
    ctl.vehicle, ctl.vehicle_params = data.vehicle, data.vehicle_params
    return ctl


def safe_load(path: Path) -> dict:
    """``torch.load`` with ``weights_only=True``: tensors and plain data only, never pickled code."""
    check_input_file(path, max_bytes=MAX_TENSOR_FILE_BYTES, what="policy or checkpoint file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a refusal
        text = str(exc)
        found = re.search(r"(?:unsupported|Unsupported global:) GLOBAL ([\w.]+)", text)
        why = (f"it holds a pickled object ({found.group(1)}), not only tensors and plain data" if found
               else f"not a readable tensor checkpoint ({exc.__class__.__name__})")
        raise InputError(f"refused to load: {why}", source=str(path)) from None
    if not isinstance(state, dict):
        raise InputError("refused to load: the file does not hold a dictionary", source=str(path))
    return state


class SingleVehiclePolicy:
    """One vehicle's greedy decision in plain Python, for real-time use (microseconds, no tensors).

    The frozen policy's choice depends only on the state for the maximum and weighted LAMs, so it is a
    table ``action[state]``; the random LAM keeps each learner's greedy action and draws its ``Y`` with the
    same counter-based hash. Decisions equal :class:`TabularEnsemblePolicy`'s (tested).
    """

    def __init__(self, policy: TabularEnsemblePolicy, run: int = 0):
        import numpy as np

        from agents.lam import LamMethod

        g = policy.grid
        if g.needs_reference:
            raise ValueError("the single-vehicle policy reads the paper's (demand, SoC) state only")
        n_states = g.n_states
        states = torch.arange(n_states, device=policy.q.device)
        q = policy.q[run]  # [L, S, A]
        greedy = q.argmax(-1)  # [L, S]
        self._greedy = greedy.T.tolist()  # [S][L]
        props = greedy.T  # [S, L]
        pq = q.gather(-1, greedy.unsqueeze(-1)).squeeze(-1).T
        rep = lambda t: t.expand(n_states, *t.shape)  # noqa: E731
        self.method = int(policy.lam_method[run])
        action = combine(rep(policy.lam_method[run]), props, pq, policy.levels_kw, rep(policy.weights[run]),
                         rep(policy.threshold[run]), torch.zeros(n_states, dtype=torch.float64))
        self._table = action.tolist()
        del states
        self._levels = policy.levels_kw.tolist()
        self._random = self.method == int(LamMethod.RANDOM) and q.shape[0] > 1
        self._threshold = float(policy.threshold[run])
        self._seed = int(policy.seeds[run])
        self._f32 = np.float32
        self._p = (np.float32(g.power_min_kw), np.float32(g.power_bins / (g.power_max_kw - g.power_min_kw)),
                   g.power_bins - 1)
        self._s = (np.float32(g.soc_min), np.float32(g.soc_bins / (g.soc_max - g.soc_min)), g.soc_bins - 1)
        self._soc_bins = g.soc_bins

    def action(self, power_demand_kw: float, soc: float, step: int = 0) -> int:
        """The executed EGU level (an index into the levels) for one vehicle at step ``step``.

        A NaN demand or SoC falls in the axis's first bin and an infinite one in its end bin, as
        :meth:`StateGrid.index` and the exported C header's ``ems_bin`` put them: the level is then the one the
        policy chose for that bin (the vehicle's SoC guard, downstream, still forces full power below its
        reference)."""
        # StateGrid.index of the paper's grid in float32 scalars (a copy: tests/test_copies.py checks it); calling
        # envs.spaces.state_index_scalar instead gives the same states at three to four times the latency
        state = self._bin(power_demand_kw, self._p) * self._soc_bins + self._bin(soc, self._s)
        if not self._random:
            return self._table[state]
        y = float(rng.uniform_scalar(rng.hash_int(self._seed, GREEDY_EPISODE, step, rng.Purpose.LAM, 0)))
        props = self._greedy[state]
        if len(props) == 2:
            return props[0] if y >= self._threshold else props[1]
        return props[min(int(y * len(props)), len(props) - 1)]

    def _bin(self, x: float, axis) -> int:
        low, scale, last = axis
        if -_FINITE_INPUT < x < _FINITE_INPUT:  # every ordinary value: no float32 overflow on the way
            b = int((self._f32(x) - low) * scale // 1)
            return min(max(b, 0), last)
        return last if x > 0 else 0  # +inf (or a huge value) in the end bin; -inf and NaN in bin 0

    def egu_power_kw(self, power_demand_kw: float, soc: float, step: int = 0) -> float:
        """EGU command (kW) for one vehicle at one step."""
        return self._levels[self.action(power_demand_kw, soc, step)]
