"""What a training call returns and how it is reported: the per-episode history, greedy results, summaries."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import torch

from experiments.training.batch import RunBatch
from experiments.training.io import dumps as strict_dumps

# the per-episode metrics every run records (history, checkpoints, TensorBoard, result.json)
EPISODE_KEYS = ("energy_efficiency", "oec_MJ", "oec_soc_corrected_MJ", "end_soc", "fuel_L", "unmet_demand_kWh",
                "reward_sum")


@dataclass
class TrainResult:
    batch: RunBatch
    history: dict[str, torch.Tensor]  # each [episodes, R]
    theta: torch.Tensor  # [episodes, R, L]
    greedy: list[dict] = field(default_factory=list)
    thermostat: dict | None = None
    wall_s: float = 0.0
    env_steps: int = 0
    engine: str = ""  # the engine that trained it: fused, general or compiled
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
        out["engine"] = self.engine
        out["wall_s"] = self.wall_s
        out["env_steps_per_s"] = self.env_steps / self.wall_s if self.wall_s > 0 else None
        out["env_steps_per_s_after_first"] = self.env_steps_per_s_after_first
        return out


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
             f"({result.engine} engine)"]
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
