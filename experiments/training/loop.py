"""The training loop around a :class:`~experiments.training.trainer.Trainer`: run folder, checkpoints,
TensorBoard, Ctrl-C, the greedy evaluation and the result files."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from agents.policy import safe_load
from ems.controllers import ThermostatController
from ems.errors import InputError
from ems.simulate import simulate
from experiments.training.batch import RunBatch
from experiments.training.checkpoint import input_digests, save_checkpoint
from experiments.training.config import TrainConfig
from experiments.training.interrupt import DeferredInterrupt
from experiments.training.io import atomic_write_json
from experiments.training.policy_files import save_policy
from experiments.training.results import TrainResult, environment_info
from experiments.training.run_folder import RunLock
from experiments.training.tensorboard_log import TensorBoardLog
from experiments.training.trainer import Trainer

log = logging.getLogger("ems.train")


def train(configs: list[TrainConfig], seeds: list[int], out_dir: Path | None = None, *, resume: bool = False,
          device=None, progress: bool = True, checkpoint_every: int = 1, tensorboard: bool = True,
          evaluate: bool = True, compare_thermostat: bool = True, engine: str = "auto",
          tb_dir: Path | None = None, tb_per_run: bool = False,
          input_files=()) -> TrainResult:
    """Train a batch of runs; with ``out_dir``, log to TensorBoard and checkpoint every ``checkpoint_every`` episodes.

    ``engine``: ``fused`` (the Numba kernel), ``general`` (the tensor pipeline), ``compiled`` (it under
    ``torch.compile``) or ``auto`` (fused when the configuration allows). ``tb_dir`` puts the TensorBoard runs (one per configuration,
    named after it) elsewhere
    than ``out_dir/tb``; ``tb_per_run`` adds one TensorBoard curve per run. The sha256 of the input files
    (the cycle when a path, ``input_files``: ``(what, path)`` pairs) is kept in the checkpoint and
    ``config.json``; a resume after one changed is refused.
    """
    batch = RunBatch.build(configs, seeds, device=device)
    trainer = Trainer(batch, device=device, engine=engine)
    episodes = batch.base.episodes
    if out_dir is None:
        return _loop(trainer, episodes, None, None, progress, checkpoint_every, evaluate, compare_thermostat)
    out_dir = Path(out_dir)
    trainer.inputs = input_digests(configs, input_files)
    with RunLock(out_dir, kind="training"):
        ckpt = out_dir / "checkpoint.pt"
        if ckpt.exists():
            if not resume:
                raise InputError("the folder already holds a training run; add --resume to continue it or "
                                 "choose another --out", source=str(out_dir))
            trainer.load_checkpoint_state(safe_load(ckpt), str(ckpt))
            log.info("resuming %s at episode %d", out_dir, trainer.episodes_done + 1)
        atomic_write_json(out_dir / "config.json", {"configs": [c.to_dict() for c in configs], "seeds": list(seeds),
                                                    "environment": environment_info(), "inputs": trainer.inputs})
        tb = TensorBoardLog(Path(tb_dir) if tb_dir else out_dir / "tb", batch,
                            purge_step=trainer.episodes_done + 1 if trainer.episodes_done else None,
                            name_runs=tb_dir is not None, cycle_steps=trainer.stepper.cycle_steps,
                            per_run=tb_per_run) if tensorboard else None
        try:
            with DeferredInterrupt() as interrupt:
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


def _loop(trainer: Trainer, episodes: int, ckpt: Path | None, tb: TensorBoardLog | None, progress: bool,
          checkpoint_every: int, evaluate: bool, compare_thermostat: bool,
          interrupt: DeferredInterrupt | None = None) -> TrainResult:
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
                         wall_s=wall, env_steps=(episodes - start) * steps_per_episode, engine=trainer.engine,
                         first_episode_s=first_s, episodes_run=episodes - start)
    if evaluate:
        result.greedy = trainer.evaluate_greedy()
    if compare_thermostat:
        cfg = trainer.batch.base
        thermostat = ThermostatController(on_power_kw=trainer.params.egu.max_power_kw)
        res = simulate(trainer.stepper.cycle, thermostat, cfg.soc0, params=trainer.params, record_traces=False)
        result.thermostat = res.metrics.row(0)
    return result
