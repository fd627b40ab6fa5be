"""The DQN learners' settings, in a module of their own: the configuration reads them without importing
TorchRL (which takes seconds), so a tabular training never pays for it."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DQNSettings:
    """Hyperparameters shared by every run of a batch (they fix shapes and the optimizer).

    These defaults are the project's one declaration of the DQN's settings: ``TrainConfig``'s ``dqn_*`` fields
    take theirs from here (``experiments.training.config``)."""

    hidden: tuple[int, ...] = (64, 64)
    input: str = "features"  # normalized [P_dem, SoC], or the one-hot tabular state code
    lr: float = 1e-3
    # "linear": the learning rate falls from ``lr`` at episode 1 to ``lr_end`` at the last training episode, then
    # stays there (DQNLearners.lr_at); "constant": ``lr`` throughout
    lr_schedule: str = "constant"
    lr_end: float = 1e-4
    optimizer: str = "adam"
    batch_size: int = 32
    buffer_size: int = 20000
    learning_starts: int = 500  # env steps before the first update
    train_every: int = 4  # env steps between updates
    target: str = "soft"
    tau: float = 0.01  # soft target update rate
    target_every: int = 250  # hard target update period (updates)
    double_dqn: bool = False
    reward_scale: float = 0.01  # the network learns Q * reward_scale; values are reported unscaled
    bias: bool = True
    init: str = "default"


def dqn_extra_inputs(grid) -> tuple[str, ...]:
    """The continuous inputs a DQN adds to (demand, SoC) for a state grid's optional features: the deviation
    from the SoC reference (``soc_feature="deviation"``) and the cycle's progress (``time_bins > 1``), the
    neural counterparts of the tabular bins."""
    return (("deviation",) if grid.soc_feature == "deviation" else ()) + (("progress",) if grid.time_bins > 1 else ())
