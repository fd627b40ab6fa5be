"""The TensorBoard log of a batch: one run per configuration, its runs as mean and spread per episode."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from experiments.training.batch import RunBatch
from experiments.training.config import TrainConfig, config_labels


def _slug(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_.=" else "_" for ch in text)


DQN_TAGS = {"dqn_loss": "dqn/loss", "dqn_td_error": "dqn/td_error", "dqn_grad_norm": "dqn/grad_norm",
            "dqn_max_q": "dqn/max_q"}
PER_RUN_KEYS = {"energy_efficiency": "energy_efficiency", "reward_sum": "episodic_return", "oec_MJ": "oec_MJ"}


class TensorBoardLog:
    """One TensorBoard run per configuration; runs of a configuration logged as mean and spread.

    The x-axis is the episode; ``cycle_steps`` (env steps of one run's episode) adds ``charts/env_steps`` and
    the ``env_steps/`` curves with env steps as the x-axis; ``per_run`` adds one curve per run (opt-in: a big
    batch would write thousands). The README lists every tag (tested against the event files).
    """

    def __init__(self, folder: Path, batch: RunBatch, purge_step: int | None = None, name_runs: bool = False,
                 cycle_steps: int | None = None, per_run: bool = False):
        from torch.utils.tensorboard import SummaryWriter

        self.cycle_steps = cycle_steps
        self.per_run = per_run
        self.seeds = [int(s) for s in batch.seeds.tolist()]

        self.groups: list[tuple[TrainConfig, list[int]]] = []
        for i, c in enumerate(batch.configs):
            for cfg, idx in self.groups:
                if cfg == c:
                    idx.append(i)
                    break
            else:
                self.groups.append((c, [i]))
        self.writers = []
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
            for key, tag in DQN_TAGS.items():
                if key in metrics:
                    put(tag, metrics[key].cpu())
            if self.cycle_steps:
                steps = episode * self.cycle_steps  # env steps of one run so far
                w.add_scalar("charts/env_steps", steps, episode)
                w.add_scalar("env_steps/energy_efficiency", float(metrics["energy_efficiency"].cpu()[sel].mean()), steps)
                w.add_scalar("env_steps/episodic_return", float(metrics["reward_sum"].cpu()[sel].double().mean()),
                             steps)
            if self.per_run:
                for key, name in PER_RUN_KEYS.items():
                    values = metrics[key].cpu()
                    for i in idx:
                        w.add_scalar(f"per_run/{name}/run{i}_seed{self.seeds[i]}", float(values[i]), episode)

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
