"""Batched training of tabular LAM ensembles: many runs (seeds x configurations) in one tensor batch.

The loop is step-major: at every time step all runs act, step the physics and update their tables in
a handful of tensor ops. Runs never interact, and every random number is keyed by the run's own seed,
so a run gives the same numbers alone or inside any batch.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from tqdm.auto import tqdm

from agents.ensemble import AgentState, EnsembleAgent
from agents.policy import EnsembleController, TabularEnsemblePolicy, safe_load
from agents.tabular import TabularLearners
from ems.controllers import ThermostatController
from ems.errors import InputError, NumericalError
from ems.metrics import MetricAccumulator
from ems.params import RewardParams, TractorParams
from ems.physics import FiniteWatch
from ems.simulate import simulate
from envs.core import CycleStepper
from envs.spaces import StateGrid
from experiments.config import DTYPES, ENGINES, RunBatch, TrainConfig
from experiments.io import atomic_write_bytes, atomic_write_json
from experiments.io import dumps as strict_dumps

log = logging.getLogger("ems.train")

CHECKPOINT_FORMAT = "ems-train-checkpoint-v1"
RNG_SCHEME = "lowbias32-chain-v1"
EPISODE_KEYS = ("energy_efficiency", "oec_MJ", "oec_soc_corrected_MJ", "end_soc", "fuel_L", "unmet_demand_kWh",
                "reward_sum")


def tractor_params(config: TrainConfig) -> TractorParams:
    return replace(TractorParams(), reward=replace(RewardParams(), r_ini_kw=config.r_ini_kw, mu_soc_kw=config.mu_soc_kw,
                                                   mode=config.reward, equivalence_s0=config.equivalence_s0,
                                                   equivalence_k=config.equivalence_k, soc_reference=config.soc_ref))


def state_grid(config: TrainConfig) -> StateGrid:
    return StateGrid(power_bins=config.power_bins, soc_bins=config.soc_bins, soc_feature=config.soc_feature,
                     deviation_range=config.deviation_range, time_bins=config.time_bins)


@dataclass
class TrainResult:
    batch: RunBatch
    history: dict[str, torch.Tensor]  # each [episodes, R]
    theta: torch.Tensor  # [episodes, R, L]
    greedy: list[dict] = field(default_factory=list)
    thermostat: dict | None = None
    wall_s: float = 0.0
    env_steps: int = 0
    backend: str = ""
    first_episode_s: float = 0.0  # wall time of the first episode of this call (it holds any kernel compilation)
    episodes_run: int = 0  # episodes trained by this call (fewer than the history's after a resume)

    @property
    def env_steps_per_s_after_first(self) -> float | None:
        """Env-steps per second over the episodes after the first (None with one episode): the steady speed."""
        n = self.episodes_run
        steps_after = self.env_steps - (self.env_steps // n if n else 0)
        rest = self.wall_s - self.first_episode_s
        return steps_after / rest if n > 1 and steps_after > 0 and rest > 0 else None

    def to_json(self) -> dict:
        runs = []
        for i, seed in enumerate(self.batch.seeds.tolist()):
            eps = [{k: float(self.history[k][e, i]) for k in ("energy_efficiency", "oec_MJ", "end_soc", "fuel_L")}
                   for e in range(self.history["oec_MJ"].shape[0])]
            run = {"seed": seed, "config": self.batch.configs[i].label(), "episodes": eps}
            if self.greedy:
                run["greedy"] = self.greedy[i]
            runs.append(run)
        out = {"config": self.batch.base.to_dict(), "runs": runs}
        if self.thermostat is not None:
            out["thermostat"] = self.thermostat
        out["backend"] = self.backend
        out["wall_s"] = self.wall_s
        out["env_steps_per_s"] = self.env_steps / self.wall_s if self.wall_s > 0 else None
        out["env_steps_per_s_after_first"] = self.env_steps_per_s_after_first
        return out


class Trainer:
    """The agent, the physics and the per-episode history of one batch of runs."""

    def __init__(self, batch: RunBatch, device=None, backend: str = "auto"):
        cfg = batch.base
        self.batch = batch
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = DTYPES[cfg.dtype]
        self.params = tractor_params(cfg)
        self.stepper = CycleStepper(cfg.cycle, self.params, n_levels=cfg.n_levels, device=self.device,
                                    dtype=self.dtype)
        self.grid = state_grid(cfg)
        self.backend = self._choose_backend(backend)
        groups = self._learner_groups(batch)
        # the one stacked table of an all-tabular ensemble (the fused kernel and policy files use it)
        self.learners = groups[0] if len(groups) == 1 and groups[0].kind == "tabular" else None
        self.agent = EnsembleAgent(groups, batch.lam_method, batch.weights.to(self.dtype), batch.threshold,
                                   self.stepper.egu_levels_kw)
        if self.backend == "compiled":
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
        kinds = cfg.learner_kinds
        groups, start = [], 0
        while start < len(kinds):
            stop = start
            while stop < len(kinds) and kinds[stop] == kinds[start]:
                stop += 1
            schedule = batch.schedule.select(start, stop)
            if kinds[start] == "tabular":
                # the fused kernel walks one run at a time, the general pipeline one step of all runs
                layout = "run" if self.backend == "fused" else "state"
                groups.append(TabularLearners(schedule, self.grid.n_states, self.stepper.n_actions, lane_offset=start,
                                              update=cfg.update, layout=layout, device=self.device, dtype=self.dtype))
            else:
                from agents.dqn import DQNLearners, dqn_extra_inputs

                groups.append(DQNLearners(schedule, batch.seeds, self.grid.n_states, self.stepper.n_actions,
                                          batch.gamma, cfg.dqn_settings(), lane_offset=start,
                                          demand_scale_kw=self.grid.power_max_kw,
                                          extra_inputs=dqn_extra_inputs(self.grid),
                                          deviation_range=self.grid.deviation_range, device=self.device))
            start = stop
        return groups

    def _choose_backend(self, backend: str) -> str:
        if backend not in ENGINES:
            raise InputError(f"unknown backend {backend!r}; expected one of {', '.join(ENGINES)}", field="--backend")
        if backend in ("general", "compiled"):
            return backend
        from agents import fused

        ok, why = fused.supported(self)
        if backend == "fused" and not ok:
            raise InputError(f"the fused path cannot run this configuration: {why}", field="--backend")
        if not ok:
            log.info("general pipeline: %s", why)
        return "fused" if ok else "general"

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
        """One pass through the cycle for every run; ``episode`` is 1-based (it keys schedules and draws)."""
        b = self.batch
        stepper, grid, agent = self.stepper, self.grid, self.agent
        demand = stepper.demand_kw
        n_steps = stepper.cycle_steps
        n_runs = self.n_runs
        soc = b.soc0.clone()
        seeds = b.seeds
        lr = b.lr_schedule(episode).to(self.dtype)
        gamma = b.gamma
        acc = MetricAccumulator(stepper.powertrain, (n_runs,), device=self.device, soc0=b.soc0.double())
        reward_sum = torch.zeros(n_runs, dtype=torch.float64, device=self.device)
        # the SoC reference (priced reward, deviation feature) and the time fraction (time bins) of each step
        with_ref = stepper.priced or grid.needs_reference
        progress = stepper.progress

        def observe(t: int, p_dem, soc_now) -> tuple[AgentState, torch.Tensor | None]:
            ref = stepper.powertrain.soc_reference(b.soc0, progress[t]) if with_ref else None
            return AgentState(grid.index(p_dem, soc_now, ref, progress[t]), p_dem, soc_now, ref, progress[t]), ref

        p_dem = demand[0].expand(n_runs)
        state, ref = observe(0, p_dem, soc)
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
            p_next = demand[(t + 1) % n_steps].expand(n_runs)
            next_state, next_ref = observe((t + 1) % n_steps, p_next, soc_next)
            if learn:
                agent.learn(state, executed, reward, next_state, lr, gamma, proposals, episode=episode, step=t)
            acc.add(soc, flow)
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
        if self.backend == "fused":
            from agents import fused

            sums, soc_end, reward = fused.run_episodes(self, episode, 1)
            metrics = self._metrics_from_sums(sums[0], soc_end[0], reward[0])
        else:
            metrics = self.run_episode(episode)
        self._check_learners(episode)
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
        b = self.batch
        if self.learners is None:
            return EnsembleController(self.agent, self.grid, b.seeds)
        return TabularEnsemblePolicy(self.learners.q, self.stepper.egu_levels_kw, self.grid, b.lam_method,
                                     b.weights.to(self.dtype), b.threshold, b.seeds, run=run)

    def evaluate_greedy(self) -> list[dict]:
        """Frozen greedy policy of every run (no exploration, no learning), one pass through the cycle.

        The fused kernel and :func:`ems.simulate.simulate` with :meth:`policy` give the same numbers (tested);
        the kernel is used when it can run the batch.
        """
        if self.backend == "fused":
            from agents import fused
            from agents.policy import GREEDY_EPISODE

            sums, soc_end, _ = fused.run_episodes(self, GREEDY_EPISODE, 1, explore=False, learn=False)
            return self._metrics_of(sums[0], soc_end[0]).rows()
        res = simulate(self.stepper.cycle, self.policy(), self.batch.soc0, params=self.params, device=self.device,
                       dtype=self.dtype, record_traces=False)
        return res.metrics.rows()

    # --- checkpoints: tensors and plain data only (weights_only=True) ---------------------------------
    def checkpoint_state(self) -> dict:
        return {
            "format": CHECKPOINT_FORMAT,
            "configs": [c.to_dict() for c in self.batch.configs],
            "seeds": self.batch.seeds.cpu(),
            "episodes_done": self.episodes_done,
            "rng": {"scheme": RNG_SCHEME, "next_episode": self.episodes_done + 1},
            "agent": {k: {kk: vv.cpu() for kk, vv in v.items()} for k, v in self.agent.state_dict().items()},
            "history": {k: torch.stack(v) if v else torch.empty(0) for k, v in self.history.items()},
            "theta": torch.stack(self.theta_history) if self.theta_history else torch.empty(0),
        }

    def load_checkpoint_state(self, state: dict, source: str) -> None:
        if state.get("format") != CHECKPOINT_FORMAT:
            raise InputError("not an ems training checkpoint", source=source)
        if state.get("rng", {}).get("scheme") != RNG_SCHEME:
            raise InputError("checkpoint uses another random-number scheme", source=source)
        mine = [c.to_dict() for c in self.batch.configs]
        if state["configs"] != mine or not torch.equal(state["seeds"], self.batch.seeds.cpu()):
            raise InputError("checkpoint was made with another configuration or other seeds; "
                             "resume with the same arguments or use another --out", source=source)
        try:
            self.agent.load_state_dict({k: {kk: vv.to(self.device) for kk, vv in v.items()}
                                        for k, v in state["agent"].items()})
        except (KeyError, ValueError, RuntimeError, TypeError, AttributeError) as exc:
            raise InputError(f"checkpoint's learners do not fit this configuration ({exc})", source=source) from None
        bad = self.agent.first_nonfinite_run()
        if bad is not None:
            raise InputError(f"checkpoint's learners hold NaN or infinite values (run {bad}); it cannot be "
                             "resumed", source=source)
        done = state.get("episodes_done")
        episodes = self.batch.base.episodes
        if not isinstance(done, int) or isinstance(done, bool) or not 0 <= done <= episodes:
            raise InputError(f"checkpoint claims {done!r} episodes done; expected a whole number in [0, {episodes}]",
                             source=source)
        history, theta = state.get("history"), state.get("theta")
        want = (done, self.n_runs)

        def fits(v) -> bool:  # [episodes done, runs] (an empty tensor before the first episode)
            return isinstance(v, torch.Tensor) and (tuple(v.shape[:2]) == want or (done == 0 and v.numel() == 0))

        if not (isinstance(history, dict) and set(history) == set(EPISODE_KEYS)
                and all(fits(v) and (v.dim() == 2 or v.numel() == 0) for v in history.values()) and fits(theta)):
            raise InputError(f"checkpoint's history does not match its {done} episodes x {self.n_runs} runs",
                             source=source)
        self.episodes_done = done
        self.history = {k: list(v.unbind(0)) if v.numel() else [] for k, v in history.items()}
        self.theta_history = list(theta.unbind(0)) if theta.numel() else []


def save_checkpoint(trainer: Trainer, path: Path) -> None:
    import io

    buf = io.BytesIO()
    torch.save(trainer.checkpoint_state(), buf)
    atomic_write_bytes(path, buf.getvalue())


def save_policy(trainer: Trainer, path: Path) -> None:
    import io

    buf = io.BytesIO()
    configs = [c.to_dict() for c in trainer.batch.configs]
    if trainer.learners is not None:
        state = trainer.policy().to_state(configs)
    else:
        from agents.policy import ENSEMBLE_POLICY_FORMAT

        # the learners' weights only: replay memories and optimizer moments stay in the checkpoint
        state = {"format": ENSEMBLE_POLICY_FORMAT, "configs": configs, "seeds": trainer.batch.seeds.cpu(),
                 "agent": {k: {kk: vv.cpu() for kk, vv in v.items() if "/rb/" not in kk and "/opt/" not in kk}
                           for k, v in trainer.agent.state_dict().items()}}
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_policy_file(spec: str, device=None):
    """``PATH[@RUN]`` (a ``policy.pt`` or a training folder holding one) as a greedy controller, tabular or
    neural: a :class:`~agents.policy.TabularEnsemblePolicy`, or for ensembles with DQN learners an
    :class:`~agents.policy.EnsembleController` over the rebuilt learners with the saved weights."""
    from agents.policy import ENSEMBLE_POLICY_FORMAT, EnsembleController, load_policy, policy_path, safe_load

    path, run, explicit = policy_path(spec)
    state = safe_load(path)
    if state.get("format") != ENSEMBLE_POLICY_FORMAT:
        return load_policy(spec, device=device)
    source = str(path)
    try:
        configs = [TrainConfig.from_dict(c, source=source) for c in state["configs"]]
        seeds = [int(x) for x in state["seeds"].tolist()]
        trainer = Trainer(RunBatch.build(configs, seeds, device=device), device=device)
        trainer.agent.load_weights({k: {kk: vv.to(trainer.device) for kk, vv in v.items()}
                                    for k, v in state["agent"].items()})
    except InputError:
        raise
    except (KeyError, ValueError, RuntimeError, TypeError, AttributeError) as exc:
        raise InputError(f"not a loadable ems ensemble policy ({exc.__class__.__name__}: {exc})",
                         source=source) from None
    bad = trainer.agent.first_nonfinite_run()
    if bad is not None:
        raise InputError(f"the learners hold NaN or infinite values (run {bad})", source=source)
    if not 0 <= run < len(seeds):
        raise InputError(f"run {run} is not in this policy ({len(seeds)} runs)", source=source)
    if not explicit and len(seeds) > 1:
        log.warning("%s holds %d runs; using run 0 (pick another with policy:PATH@RUN)", path, len(seeds))
    ctl = EnsembleController(trainer.agent, trainer.grid, trainer.batch.seeds, run=run,
                             name=f"policy:{source}@{run}")
    ctl.config = configs[run].to_dict()
    return ctl


RUN_MARKER = ".ems-run"  # in every folder this project writes into; a non-empty folder without it is refused


class RunLock:
    """Exclusive use of a run folder, so two jobs never write into the same one, and no job writes into a
    folder that is not ours.

    The lock is an ``fcntl.flock`` on the persistent file ``.lock``: the kernel releases it when its holder
    exits in any way (SIGKILL included), so there is no stale lock to guess about. A folder that exists,
    holds files and has neither our marker (``.ems-run``) nor a checkpoint of ours is refused untouched.
    """

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.path = self.folder / ".lock"
        self._fd: int | None = None

    def _fail(self, message: str, exc: OSError | None = None):
        why = f" ({exc.strerror or exc.__class__.__name__})" if exc is not None else ""
        raise InputError(message + why, source=str(self.folder)) from None

    def __enter__(self):
        import fcntl

        if self.folder.exists() and not self.folder.is_dir():
            self._fail("is not a folder")
        if self.folder.is_dir():
            try:
                names = {p.name for p in self.folder.iterdir()}
            except OSError as exc:
                self._fail("cannot read this folder", exc)
            if names - {".lock"} and not names & {RUN_MARKER, "checkpoint.pt"}:
                self._fail("holds files and is not a run folder of ours (no .ems-run marker): choose a new or "
                           "empty folder")
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
        except IsADirectoryError:
            self._fail(".lock is a folder; remove it")
        except OSError as exc:
            self._fail("cannot write into this folder", exc)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            self._fail("another job is writing into this folder")
        except OSError as exc:
            os.close(fd)
            self._fail("cannot lock this folder", exc)
        self._fd = fd
        try:
            os.ftruncate(fd, 0)
            os.write(fd, str(os.getpid()).encode())  # for people: who holds it
            (self.folder / RUN_MARKER).touch()
        except OSError as exc:
            self.__exit__()
            self._fail("cannot write into this folder", exc)
        return self

    def __exit__(self, *exc):
        if self._fd is not None:
            os.close(self._fd)  # releases the flock; the file stays (unlinking it would race a new holder)
            self._fd = None
        return False


class TensorBoardLog:
    """One TensorBoard run per configuration; runs of a configuration logged as mean and spread."""

    def __init__(self, folder: Path, batch: RunBatch, purge_step: int | None = None, name_runs: bool = False):
        from torch.utils.tensorboard import SummaryWriter

        self.groups: list[tuple[TrainConfig, list[int]]] = []
        for i, c in enumerate(batch.configs):
            for cfg, idx in self.groups:
                if cfg == c:
                    idx.append(i)
                    break
            else:
                self.groups.append((c, [i]))
        self.writers = []
        from experiments.config import config_labels

        labels = config_labels([cfg for cfg, _ in self.groups])
        for k, (cfg, idx) in enumerate(self.groups):
            # named after the configuration, plus a digest of all its fields so that no two ever share a log
            digest = hashlib.sha1(json.dumps(cfg.to_dict(), sort_keys=True).encode()).hexdigest()[:6]
            name = f"{_slug(labels[k])}__{digest}" if (len(self.groups) > 1 or name_runs) else "."
            w = SummaryWriter(log_dir=str(folder / name), purge_step=purge_step)
            if not purge_step:
                table = "|param|value|\n|-|-|\n" + "\n".join(f"|{k_}|{v}|" for k_, v in cfg.to_dict().items())
                w.add_text("hyperparameters", table + f"\n|seeds|{[int(batch.seeds[i]) for i in idx]}|")
            self.writers.append(w)

    def log_episode(self, episode: int, metrics: dict[str, torch.Tensor], theta: torch.Tensor, sps: float,
                    learner_names: list[list[str]]) -> None:
        for (cfg, idx), w in zip(self.groups, self.writers):
            sel = torch.tensor(idx)

            def put(tag, values):
                v = values[sel].double()
                w.add_scalar(tag, float(v.mean()), episode)
                if len(idx) > 1:
                    w.add_scalar(tag + "_std", float(v.std()), episode)

            put("charts/energy_efficiency", metrics["energy_efficiency"].cpu())
            put("ems/oec_MJ", metrics["oec_MJ"].cpu())
            put("ems/oec_soc_corrected_MJ", metrics["oec_soc_corrected_MJ"].cpu())
            put("ems/end_soc", metrics["end_soc"].cpu())
            put("ems/fuel_L", metrics["fuel_L"].cpu())
            put("ems/unmet_demand_kWh", metrics["unmet_demand_kWh"].cpu())
            put("charts/episodic_return", metrics["reward_sum"].cpu())
            for j, name in enumerate(learner_names[idx[0]]):
                w.add_scalar(f"e2e/theta_{j}_{_slug(name)}", float(theta[sel, j].mean()), episode)
            w.add_scalar("charts/SPS", sps, episode)

    def add_final(self, greedy: list[dict]) -> None:
        for (cfg, idx), w in zip(self.groups, self.writers):
            hp = {k: (str(v) if isinstance(v, (list, tuple)) or v is None else v) for k, v in cfg.to_dict().items()}
            final = {f"hparam/greedy_{k}": sum(greedy[i][k] for i in idx) / len(idx)
                     for k in ("energy_efficiency", "oec_MJ", "end_soc")}
            w.add_hparams(hp, final, run_name=".")

    def close(self) -> None:
        for w in self.writers:
            w.flush()
            w.close()


def _slug(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_.=" else "_" for ch in text)


def train(configs: list[TrainConfig], seeds: list[int], out_dir: Path | None = None, *, resume: bool = False,
          device=None, progress: bool = True, checkpoint_every: int = 1, tensorboard: bool = True,
          evaluate: bool = True, compare_thermostat: bool = True, backend: str = "auto",
          tb_dir: Path | None = None) -> TrainResult:
    """Train a batch of runs; with ``out_dir``, log to TensorBoard and checkpoint every ``checkpoint_every`` episodes.

    ``backend``: ``fused`` (the Numba kernel), ``general`` (the tensor pipeline) or ``auto`` (fused when the
    configuration allows). ``tb_dir`` puts the TensorBoard runs (one per configuration, named after it) elsewhere
    than ``out_dir/tb``.
    """
    batch = RunBatch.build(configs, seeds, device=device)
    trainer = Trainer(batch, device=device, backend=backend)
    episodes = batch.base.episodes
    if out_dir is None:
        return _loop(trainer, episodes, None, None, progress, checkpoint_every, evaluate, compare_thermostat)
    out_dir = Path(out_dir)
    with RunLock(out_dir):
        ckpt = out_dir / "checkpoint.pt"
        if ckpt.exists():
            if not resume:
                raise InputError("the folder already holds a training run; add --resume to continue it or "
                                 "choose another --out", source=str(out_dir))
            trainer.load_checkpoint_state(safe_load(ckpt), str(ckpt))
            log.info("resuming %s at episode %d", out_dir, trainer.episodes_done + 1)
        atomic_write_json(out_dir / "config.json", {"configs": [c.to_dict() for c in configs], "seeds": list(seeds),
                                                    "environment": environment_info()})
        tb = TensorBoardLog(Path(tb_dir) if tb_dir else out_dir / "tb", batch,
                            purge_step=trainer.episodes_done + 1 if trainer.episodes_done else None,
                            name_runs=tb_dir is not None) if tensorboard else None
        try:
            with _DeferredInterrupt() as interrupt:
                result = _loop(trainer, episodes, ckpt, tb, progress, checkpoint_every, evaluate, compare_thermostat,
                               interrupt)
        except KeyboardInterrupt:
            # the checkpoint on disk is the last episode boundary (saved by _loop): never the half-run episode
            if tb is not None:
                tb.close()
            raise
        save_policy(trainer, out_dir / "policy.pt")
        if tb is not None:
            if result.greedy:
                tb.add_final(result.greedy)
            tb.close()
        atomic_write_json(out_dir / "result.json", result.to_json())
        return result


class _DeferredInterrupt:
    """Ctrl-C during training: finish the current episode, checkpoint it, then stop (a second Ctrl-C stops at once).

    A checkpoint taken in the middle of an episode would hold half-updated tables with the previous episode's
    counters, and a resume from it would not reproduce the uninterrupted run.
    """

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            self._previous = signal.getsignal(signal.SIGINT)
            signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        import signal

        if self.requested:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            raise KeyboardInterrupt
        self.requested = True
        log.warning("interrupted: finishing the current episode, saving a checkpoint, then stopping "
                    "(press Ctrl-C again to stop at once)")

    def __exit__(self, *exc):
        import signal

        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False


def _loop(trainer: Trainer, episodes: int, ckpt: Path | None, tb: TensorBoardLog | None, progress: bool,
          checkpoint_every: int, evaluate: bool, compare_thermostat: bool,
          interrupt: _DeferredInterrupt | None = None) -> TrainResult:
    names = [list(c.learners) for c in trainer.batch.configs]
    start = trainer.episodes_done
    steps_per_episode = trainer.n_runs * trainer.stepper.cycle_steps
    t0 = time.perf_counter()
    first_s = 0.0
    bar = tqdm(total=episodes, initial=start, desc="train", unit="ep", disable=not progress, leave=False)
    for _ in range(start, episodes):
        te = time.perf_counter()
        metrics = trainer.train_episode()
        took = time.perf_counter() - te
        if trainer.episodes_done == start + 1:
            first_s = took
        sps = steps_per_episode / max(took, 1e-9)
        ep = trainer.episodes_done
        if tb is not None:
            tb.log_episode(ep, metrics, trainer.theta_history[-1], sps, names)
        stopping = interrupt is not None and interrupt.requested
        if ckpt is not None and (ep % checkpoint_every == 0 or ep == episodes or stopping):
            save_checkpoint(trainer, ckpt)
        if stopping:
            if tb is not None:
                for w in tb.writers:
                    w.flush()
            bar.close()
            raise KeyboardInterrupt
        eff = metrics["energy_efficiency"]
        bar.set_postfix(eff=f"{100 * float(eff.mean()):.2f}%", sps=f"{sps / 1e3:.0f}k")
        bar.update(1)
    bar.close()
    wall = time.perf_counter() - t0
    hist = trainer.history_tensors()
    result = TrainResult(batch=trainer.batch, history=hist,
                         theta=torch.stack(trainer.theta_history) if trainer.theta_history else torch.empty(0),
                         wall_s=wall, env_steps=(episodes - start) * steps_per_episode, backend=trainer.backend,
                         first_episode_s=first_s, episodes_run=episodes - start)
    if evaluate:
        result.greedy = trainer.evaluate_greedy()
    if compare_thermostat:
        cfg = trainer.batch.base
        res = simulate(trainer.stepper.cycle, ThermostatController(), cfg.soc0, params=trainer.params,
                       record_traces=False)
        result.thermostat = res.metrics.row(0)
    return result


def environment_info() -> dict:
    import platform
    import subprocess

    info = {"python": platform.python_version(), "torch": torch.__version__, "platform": platform.platform()}
    from importlib.metadata import PackageNotFoundError, version

    for mod in ("torchrl", "tensordict", "numpy", "gymnasium"):
        try:  # the installed distribution's version: no import (TorchRL's alone takes seconds)
            info[mod] = version(mod)
        except PackageNotFoundError:
            info[mod] = None
    try:
        info["git_commit"] = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                            cwd=Path(__file__).resolve().parent, timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        info["git_commit"] = None
    return info


def summary_lines(result: TrainResult) -> list[str]:
    """Human summary: learning curve ends, greedy policy beside the thermostat."""
    h = result.history
    k = min(10, len(h["energy_efficiency"]))
    first = h["energy_efficiency"][:k].mean(0)
    last = h["energy_efficiency"][-k:].mean(0)
    n = result.batch.n_runs
    speed = f"{result.env_steps / max(result.wall_s, 1e-9) / 1e6:.2f} M env-steps/s"
    steady = result.env_steps_per_s_after_first
    if steady is not None:  # the first episode holds any compilation of the kernel
        speed += (f" over all episodes, {steady / 1e6:.2f} M after the first ({result.first_episode_s:.1f} s, "
                  "with any compilation)")
    lines = [f"{result.batch.base.label()}: {n} run(s), {h['oec_MJ'].shape[0]} episodes, {speed} "
             f"({result.backend} backend)"]
    episodes_word = "episode" if k == 1 else f"{k} episodes"
    lines.append(f"  energy efficiency, mean of the first {episodes_word} {100 * float(first.mean()):.2f} %, "
                 f"of the last {k} {100 * float(last.mean()):.2f} %")
    if result.greedy:
        oec = sum(g["oec_MJ"] for g in result.greedy) / n
        corr = sum(g["oec_soc_corrected_MJ"] for g in result.greedy) / n
        corr0 = sum(g.get("oec_soc0_corrected_MJ", math.nan) for g in result.greedy) / n
        end = sum(g["end_soc"] for g in result.greedy) / n
        lines.append(f"  greedy policy:  OEC {oec:.2f} MJ (SoC-corrected to 28 % {corr:.2f}, to SoC0 {corr0:.2f}), "
                     f"end SoC {100 * end:.2f} %")
    if result.thermostat:
        t = result.thermostat
        lines.append(f"  thermostat:     OEC {t['oec_MJ']:.2f} MJ (SoC-corrected to 28 % {t['oec_soc_corrected_MJ']:.2f}, "
                     f"to SoC0 {t.get('oec_soc0_corrected_MJ', math.nan):.2f}), end SoC {100 * t['end_soc']:.2f} %")
    if not math.isfinite(float(last.mean())):
        lines.append("  warning: non-finite efficiency")
    return lines


def dump_json(result: TrainResult) -> str:
    return strict_dumps(result.to_json())
