"""The batch engine: the agent, the physics and the per-episode history of one batch of runs.

A :class:`Trainer` runs one episode of every run at a time, on one of three engines: a fused Numba kernel
(``agents.fused`` for tabular ensembles, ``agents.dqn.engine`` with DQN learners), the general step-major tensor
pipeline, or that pipeline under ``torch.compile``. The
loop around it (checkpoints, logs, Ctrl-C) is :func:`experiments.training.loop.train`.

The loop is step-major: at every time step all runs act, step the physics and update their tables in
a handful of tensor ops. Runs never interact, and every random number is keyed by the run's own seed,
so a run gives the same numbers alone or inside any batch.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import torch

import ems.cycles
from agents.ensemble import AgentState, EnsembleAgent
from agents.learner_kinds import LearnerKind, stretches
from agents.policy import EnsembleController, TabularEnsemblePolicy
from agents.tabular import TabularLearners
from ems.errors import InputError, NumericalError
from ems.metrics import MetricAccumulator
from ems.params import TractorParams
from ems.physics import FiniteWatch
from ems.simulate import simulate
from envs.core import CycleStepper
from envs.spaces import StateGrid, egu_levels_kw
from experiments.training.batch import RunBatch
from experiments.training.config import DTYPES, ENGINES, TrainConfig
from experiments.training.cycle_draws import Course, CycleDraws
from experiments.training.results import EPISODE_KEYS

log = logging.getLogger("ems.train")


def tractor_params(config: TrainConfig, vehicle: TractorParams | None = None) -> TractorParams:
    """The parameters of a configuration: its vehicle's (``vehicle``, else the file ``config.vehicle`` loaded)
    with the configuration's reward (its ``equivalence_s0`` the vehicle's unless the configuration gives one)."""
    if vehicle is None:
        import ems.vehicles

        vehicle = ems.vehicles.load(config.vehicle)[0]
    s0 = vehicle.reward.equivalence_s0 if config.equivalence_s0 is None else config.equivalence_s0
    return replace(vehicle, reward=replace(vehicle.reward, r_ini_kw=config.r_ini_kw, mu_soc_kw=config.mu_soc_kw,
                                           mode=config.reward, equivalence_s0=s0,
                                           equivalence_k=config.equivalence_k, soc_reference=config.soc_reference,
                                           budget_share=vehicle.reward.budget_share if config.budget_share is None
                                           else config.budget_share))


def state_grid(config: TrainConfig, params: TractorParams | None = None) -> StateGrid:
    """The tabular grid of a configuration; its demand axis spans the vehicle's demand range."""
    max_kw = (params or tractor_params(config)).supervisor.max_demand_kw
    return StateGrid(power_bins=config.power_bins, soc_bins=config.soc_bins, soc_feature=config.soc_feature,
                     deviation_range=config.deviation_range, time_bins=config.time_bins, power_max_kw=max_kw)


class Trainer:
    """The agent, the physics and the per-episode history of one batch of runs."""

    def __init__(self, batch: RunBatch, device=None, engine: str = "auto"):
        cfg = batch.base
        self.batch = batch
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = DTYPES[cfg.dtype]
        import ems.vehicles

        vehicle, self.vehicle = ems.vehicles.load(cfg.vehicle)
        self.params = tractor_params(cfg, vehicle)
        self.stepper = CycleStepper(cfg.cycle, self.params, n_levels=cfg.n_levels, device=self.device,
                                    dtype=self.dtype)
        self.grid = state_grid(cfg, self.params)
        # the cycles training episodes draw (cycle_draw), and a training episode's own while it trains (None: the
        # stepper's cycle, which the greedy evaluation drives)
        self.cycles = (CycleDraws(cfg.cycle_draw, self.params, self.device, self.dtype, by=cfg.cycle_draw_by)
                       if cfg.cycle_draw else None)
        self.episode_cycles = None
        if (self.cycles is not None and cfg.has_dqn and cfg.cycle_draw_by == "run"
                and len(set(self.cycles.steps.values())) > 1):
            raise InputError("DQN learners need drawn cycles of one length (a batch's runs fill their replay memories "
                             f"step for step); got {', '.join(f'{k} {v}' for k, v in self.cycles.steps.items())} "
                             "steps; give --cycle-draw-by episode to drive one drawn cycle in all runs of each "
                             "episode", field="--cycle")
        self.engine = self._choose_engine(engine)
        groups = self._learner_groups(batch)
        # the one stacked table of an all-tabular ensemble (the fused kernel and policy files use it)
        self.learners = groups[0] if len(groups) == 1 and groups[0].kind == "tabular" else None
        self.agent = EnsembleAgent(groups, batch.lam_method, batch.weights.to(self.dtype), batch.threshold,
                                   self.stepper.egu_levels_kw)
        if self.engine == "compiled":
            self.stepper.compile()
            self.agent.compile()
        self.episodes_done = 0
        self.history: dict[str, list[torch.Tensor]] = {k: [] for k in EPISODE_KEYS}
        self.theta_history: list[torch.Tensor] = []

    @property
    def n_runs(self) -> int:
        return self.batch.n_runs

    def _learner_groups(self, batch: RunBatch) -> list:
        """One group per stretch of learners of one kind: tabular learners share a table, DQN learners a loss."""
        cfg = batch.base
        groups = []
        for kind, start, stop in stretches(cfg.learner_kinds):
            schedule = batch.schedule.select(start, stop)
            if kind is LearnerKind.TABULAR:
                # the fused kernel walks one run at a time, the general pipeline one step of all runs
                layout = "run" if self.engine == "fused" else "state"
                groups.append(TabularLearners(schedule, self.grid.n_states, self.stepper.n_actions, lane_offset=start,
                                              update=cfg.update, layout=layout, device=self.device, dtype=self.dtype))
            else:
                from agents.dqn.learners import DQNLearners
                from agents.dqn.settings import dqn_extra_inputs

                groups.append(DQNLearners(schedule, batch.seeds, self.grid.n_states, self.stepper.n_actions,
                                          batch.gamma, cfg.dqn_settings(), lane_offset=start,
                                          demand_scale_kw=self.grid.power_max_kw,
                                          extra_inputs=dqn_extra_inputs(self.grid),
                                          deviation_range=self.grid.deviation_range, episodes=cfg.episodes,
                                          device=self.device))
        return groups

    def _choose_engine(self, engine: str) -> str:
        if engine not in ENGINES:
            raise InputError(f"unknown engine {engine!r}; expected one of {', '.join(ENGINES)}", field="--engine")
        if engine in ("general", "compiled"):
            return engine
        ok, why = self._fused_support()
        if engine == "fused" and not ok:
            raise InputError(f"the fused path cannot run this configuration: {why}", field="--engine")
        if not ok:
            log.info("general pipeline: %s", why)
        return "fused" if ok else "general"

    def _fused_support(self) -> tuple[bool, str]:
        """Whether a fused kernel runs this batch: the tabular one (:mod:`agents.fused`) or, with DQN learners, the
        DQN one (:mod:`agents.dqn.engine`); and why not."""
        from agents import fused

        cfg = self.batch.base
        kinds = cfg.learner_kinds
        ok, why = fused.supported(self.device, self.dtype, [k for k in kinds if k is LearnerKind.TABULAR])
        if ok and LearnerKind.DQN in kinds:
            from agents.dqn import engine as dqn_engine

            ok, why = dqn_engine.supported([kind for kind, _, _ in stretches(kinds)], cfg.dqn_settings())
        return ok, why

    def kernel_batch(self, episode0: int, n_episodes: int = 1, cycles=None):
        """The fused kernel's inputs (:class:`agents.fused.KernelBatch`) for ``n_episodes`` episodes from 1-based
        ``episode0``, sharing this trainer's Q-tables, on the stepper's cycle or on ``cycles``
        (:class:`envs.core.EpisodeCycles`)."""
        from agents import fused

        b = self.batch
        return fused.kernel_batch(self.agent, self.stepper, self.grid, b.seeds, b.soc0, b.gamma, b.lr_schedule, episode0,
                                  n_episodes, cycles)

    def _metrics_of(self, sums: torch.Tensor, soc_end: torch.Tensor):
        """Whole-cycle metrics from the fused kernel's ``[R, 9]`` sums and end SoCs (the same formulas as the loop)."""
        acc = MetricAccumulator(self.stepper.powertrain, (self.n_runs,), device=self.device,
                                soc0=self.batch.soc0.double())
        acc.sums.copy_(sums.T)
        acc.soc_end.copy_(soc_end)
        return acc.result()

    def _metrics_from_sums(self, sums: torch.Tensor, soc_end: torch.Tensor, reward: torch.Tensor) -> dict:
        m = self._metrics_of(sums, soc_end)
        out = {k: getattr(m, k) for k in EPISODE_KEYS if k != "reward_sum"}
        out["reward_sum"] = reward.clone()
        return out

    def run_episode(self, episode: int, explore: bool = True, learn: bool = True) -> dict[str, torch.Tensor]:
        """One pass through the cycle for every run (a training episode's drawn cycles while it trains: runs whose
        cycle ends first wait, unchanged); ``episode`` is 1-based (it keys schedules and draws)."""
        b = self.batch
        stepper, grid, agent = self.stepper, self.grid, self.agent
        n_runs = self.n_runs
        course = Course(stepper, self.episode_cycles, n_runs)
        n_steps = course.steps
        soc = b.soc0.clone()
        seeds = b.seeds
        lr = b.lr_schedule(episode).to(self.dtype)
        gamma = b.gamma
        acc = MetricAccumulator(stepper.powertrain, (n_runs,), device=self.device, soc0=b.soc0.double())
        reward_sum = torch.zeros(n_runs, dtype=torch.float64, device=self.device)
        # the SoC reference (priced reward, deviation feature) and the time fraction (time bins) of each step
        with_ref = stepper.priced or grid.needs_reference

        def observe(t: int, soc_now) -> tuple[AgentState, torch.Tensor | None]:
            p_dem, progress = course.at(t)
            ref = stepper.powertrain.soc_reference(b.soc0, progress) if with_ref else None
            return AgentState(grid.index(p_dem, soc_now, ref, progress), p_dem, soc_now, ref, progress), ref

        state, ref = observe(0, soc)
        theta = agent.theta(episode).to(self.device) if explore else None
        watch = FiniteWatch(("soc", "reward"), n_runs, self.device)
        block = max(1, min(n_steps, (1 << 18) // max(1, n_runs * (2 * agent.n_learners + 1))))
        for t in range(n_steps):
            if t % block == 0:
                draws = agent.draws(seeds, episode, t, min(t + block, n_steps))
            k = t % block
            action, proposals = agent.act(state, theta, draws.explore_u[k], draws.random_action[k], draws.lam_y[k])
            p_dem = state.power_demand_kw
            flow, reward, executed = stepper.transition(soc, p_dem, action, ref if stepper.priced else None)
            soc_next = flow.soc_next
            active = course.active(t)  # None, or the runs whose cycle has not ended
            if active is not None:
                soc_next, reward = torch.where(active, soc_next, soc), torch.where(active, reward, 0.0)
            next_state, next_ref = observe(t + 1, soc_next)
            if learn:
                agent.learn(state, executed, reward, next_state, lr, gamma, proposals, episode=episode, step=t,
                            active=active)
            acc.add(soc, flow, active)
            watch.observe(t, soc_next, reward)
            reward_sum += reward
            soc, state, ref = soc_next, next_state, next_ref
        watch.check(b.seeds.tolist(), episode)
        m = acc.result()
        out = {k: getattr(m, k) for k in EPISODE_KEYS if k != "reward_sum"}
        out["reward_sum"] = reward_sum
        return out

    def train_episode(self) -> dict[str, torch.Tensor]:
        episode = self.episodes_done + 1
        evaluation_soc0 = self.batch.soc0
        # every engine reads the runs' initial SoC from the batch and their cycles from the trainer: the episode's
        # draws while it trains
        self.batch.soc0 = self.batch.start_soc(episode)
        self.episode_cycles = self.cycles.episodes(self.batch.seeds, episode) if self.cycles is not None else None
        try:
            return self._train_episode(episode)
        finally:
            self.batch.soc0 = evaluation_soc0
            self.episode_cycles = None

    def _train_episode(self, episode: int) -> dict[str, torch.Tensor]:
        if self.engine == "fused":
            from agents import fused

            if self.learners is None:  # DQN learners among them
                from agents.dqn import engine as dqn_engine

                sums, soc_end, reward = dqn_engine.run_episodes(self, episode)
            else:
                sums, soc_end, reward = fused.run_episodes(self.kernel_batch(episode, cycles=self.episode_cycles))
            metrics = self._metrics_from_sums(sums[0], soc_end[0], reward[0])
        else:
            metrics = self.run_episode(episode)
        self._check_learners(episode)
        metrics.update(self.agent.take_episode_stats())  # DQN loss, TD error, ...: for the logs, not the history
        for k in EPISODE_KEYS:
            self.history[k].append(metrics[k].cpu())
        self.theta_history.append(self.agent.theta(episode).cpu())
        self.episodes_done = episode
        return metrics

    def _check_learners(self, episode: int) -> None:
        """Stop at the first run whose tables or network weights stopped being finite (a diverging DQN, say),
        before they reach a checkpoint, a policy or a report."""
        run = self.agent.first_nonfinite_run()
        if run is not None:
            raise NumericalError(run, self.stepper.cycle_steps - 1, "a learner's Q-table or network weights",
                                 episode, seed=int(self.batch.seeds[run]))

    def history_tensors(self) -> dict[str, torch.Tensor]:
        return {k: torch.stack(v) if v else torch.empty(0, self.n_runs) for k, v in self.history.items()}

    def policy(self, run: int | None = None):
        """The greedy controller: a :class:`TabularEnsemblePolicy` for tabular ensembles, else an
        :class:`EnsembleController` over the live learners (one vehicle per run)."""
        if self.learners is None:
            return EnsembleController(self.agent, self.grid, self.batch.seeds)
        return tabular_policy(self.batch, self.learners.q, run=run)

    def evaluate_greedy(self, *, kernel: bool = False) -> list[dict]:
        """Frozen greedy policy of every run (no exploration, no learning), one pass through the cycle.

        The fused kernel and :func:`ems.simulate.simulate` with :meth:`policy` give the same numbers (tested);
        the kernel is used when it can run the batch. A batch with DQN learners is evaluated through
        :meth:`policy` (so that the OEC equals what ``ems simulate`` gives its ``policy.pt`` to 1e-6), or, with
        ``kernel``, in the fused DQN kernel: much faster, and equal to float rounding only (the kernel's sums
        run in another order, which can flip a near-tie between two actions), as frozen studies use it.
        """
        if self.engine == "fused" and (self.learners is not None or kernel):
            from agents.policy import GREEDY_EPISODE

            if self.learners is not None:
                from agents import fused

                sums, soc_end, _ = fused.run_episodes(self.kernel_batch(GREEDY_EPISODE), explore=False, learn=False)
            else:
                from agents.dqn import engine as dqn_engine

                sums, soc_end, _ = dqn_engine.run_episodes(self, GREEDY_EPISODE, explore=False, learn=False)
            return self._metrics_of(sums[0], soc_end[0]).rows()
        res = simulate(self.stepper.cycle, self.policy(), self.batch.soc0, params=self.params, device=self.device,
                       dtype=self.dtype, record_traces=False)
        return res.metrics.rows()

    def checkpoint_state(self) -> dict:
        """Everything a resume needs (:mod:`experiments.training.checkpoint`)."""
        from experiments.training.checkpoint import checkpoint_state

        return checkpoint_state(self)

    def load_checkpoint_state(self, state: dict, source: str) -> None:
        """Continue from ``state``, refused in one line when it does not fit this batch."""
        from experiments.training.checkpoint import restore_checkpoint

        restore_checkpoint(self, state, source)


def tabular_policy(batch: RunBatch, q: torch.Tensor, run: int | None = None) -> TabularEnsemblePolicy:
    """The greedy policy of trained tables ``q`` ``[R, L, S, A]`` of ``batch``: no :class:`Trainer` needed."""
    cfg = batch.base
    dtype = DTYPES[cfg.dtype]
    params = tractor_params(cfg)
    levels = egu_levels_kw(cfg.n_levels, params.egu.max_power_kw, device=q.device, dtype=dtype)
    return TabularEnsemblePolicy(q, levels, state_grid(cfg, params), batch.lam_method.to(q.device),
                                 batch.weights.to(device=q.device, dtype=dtype), batch.threshold.to(q.device),
                                 batch.seeds.to(q.device), run=run)


def frozen_trainer(config: TrainConfig, seeds: list[int], q: torch.Tensor | None, cycle: str, socs: tuple[float, ...],
                   device=None, *, agent_state: dict | None = None) -> Trainer:
    """A trainer on ``cycle`` holding trained tables ``q`` ``[seeds, L, S, A]`` once per initial SoC (runs
    ordered SoC-major), as if it had trained its ``config.episodes`` episodes there: the fused kernel then
    evaluates the frozen policies on a cycle they never saw. Any other ensemble (DQN learners) passes its
    ``agent_state`` (``experiments.training.learner_weights``: the weights without replay or optimizer) instead
    of ``q``; its weights and tables are repeated the same way."""
    configs = [replace(config, cycle=cycle, soc0=s) for s in socs for _ in seeds]
    tr = Trainer(RunBatch.build(configs, [seed for _ in socs for seed in seeds], device=device), device=device)
    if agent_state is None:
        tr.learners.q.copy_(q.repeat(len(socs), 1, 1, 1))
    else:
        def per_soc(v: torch.Tensor) -> torch.Tensor:  # every per-run tensor leads with the run axis
            return v.repeat(len(socs), *([1] * (v.dim() - 1))) if v.dim() >= 1 and v.shape[0] == len(seeds) else v

        tr.agent.load_weights({g: {k: per_soc(v) for k, v in state.items()} for g, state in agent_state.items()})
    tr.episodes_done = config.episodes
    return tr


def learner_weights(trainer) -> dict:
    """The learners' weights of a batch (``{group: {key: tensor}}``, per-run tensors first along runs):
    replay memories and optimizer moments stay in the checkpoint."""
    return {k: {kk: vv.detach().cpu().clone() for kk, vv in v.items() if "/rb/" not in kk and "/opt/" not in kk}
            for k, v in trainer.agent.state_dict().items()}


def frozen_greedy(trained: Trainer, config: TrainConfig, cycle: str, socs: tuple[float, ...]) -> list[dict]:
    """The greedy policies of ``trained`` (a batch of ``config``) frozen on ``cycle`` from each SoC0: metric rows
    ``[socs x seeds]``, SoC-major. Tables and DQN weights trained in the fused kernels run in a
    :func:`frozen_trainer` (its draws of cycles and starts dropped: one cycle and SoC0 a run); any other ensemble
    drives the cycle, loaded for the batch's vehicle, as a controller."""
    seeds = trained.batch.seeds.tolist()
    config = replace(config, cycle_draw=(), soc0_draw="", cycle_draw_by="run")
    if trained.learners is not None:
        return frozen_trainer(config, seeds, trained.learners.q, cycle, socs).evaluate_greedy()
    if trained.engine == "fused":
        frozen = frozen_trainer(config, seeds, None, cycle, socs, agent_state=learner_weights(trained))
        return frozen.evaluate_greedy(kernel=frozen.engine == "fused")
    cyc = ems.cycles.load(cycle, vehicle=trained.params)
    rows = []
    for s in socs:  # the live ensemble as a controller, one vehicle per run
        res = simulate(cyc, trained.policy(), torch.full((len(seeds),), s, dtype=trained.dtype),
                       params=trained.params, dtype=trained.dtype, record_traces=False)
        rows += res.metrics.rows()
    return rows
