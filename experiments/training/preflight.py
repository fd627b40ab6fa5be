"""What a batch of training runs will allocate, as :class:`ems.resources.Need` items for the memory preflight.

The counted arrays are those that grow with the inputs: the Q-tables (runs x learners x states x actions),
the per-episode history (episodes x runs), the DQN networks with their target, gradient and Adam moments,
and the DQN replay buffers (capacity x runs). Each item names the input that drives it most, measured as a
multiple of its default, so the refusal points at what the user changed.
"""

from __future__ import annotations

from agents.learner_kinds import LearnerKind
from experiments.training.config import TrainConfig
from ems.resources import Need, require

PER_RUN_BYTES = 500  # [decision] the Python side of one run (its seed, schedule rows, tensors): a floor
DQN_FEATURES = 4  # demand, SoC, SoC deviation, cycle progress (DQNLearners.features, agents.dqn.learners)
DEFAULTS = TrainConfig()


def _culprit(candidates: dict[str, tuple[float, float]]) -> str:
    """The input whose value is the largest multiple of its default: ``{label: (value, default)}``."""
    label, (value, _) = max(candidates.items(), key=lambda kv: kv[1][0] / max(kv[1][1], 1.0))
    shown = f"{int(value)}" if float(value).is_integer() else f"{value:g}"
    return f"{label} {shown}" if label.startswith("--") or label.startswith("runs") else f"{label} = {shown}"


def training_needs(config: TrainConfig, runs: int, *, runs_flag: str = "--runs",
                   episodes_flag: str = "--episodes") -> list[Need]:
    """The large arrays of ``runs`` runs of ``config`` (one batch)."""
    item = 8 if config.dtype == "float64" else 4
    states = config.power_bins * config.soc_bins * config.time_bins
    kinds = config.learner_kinds
    n_tab, n_dqn = kinds.count(LearnerKind.TABULAR), kinds.count(LearnerKind.DQN)
    needs = [Need("the per-run settings", runs * PER_RUN_BYTES, f"{runs_flag} {runs}")]
    if n_tab:
        needs.append(Need("the Q-tables", float(runs) * n_tab * states * config.n_levels * item,
                          _culprit({runs_flag: (runs, 1), "soc_bins": (config.soc_bins, DEFAULTS.soc_bins),
                                    "power_bins": (config.power_bins, DEFAULTS.power_bins),
                                    "time_bins": (config.time_bins, 1),
                                    "n_levels": (config.n_levels, DEFAULTS.n_levels)})))
    history_per_episode = (8 + len(config.learners)) * 8  # the episode metrics and the exploration rates
    needs.append(Need("the per-episode history", float(config.episodes) * runs * history_per_episode,
                      _culprit({episodes_flag: (config.episodes, DEFAULTS.episodes), runs_flag: (runs, 1)})))
    if n_dqn:
        width_in = states if config.dqn_input == "one_hot" else DQN_FEATURES
        widths = [width_in, *config.dqn_hidden, config.n_levels]
        params = sum(a * b + (b if config.dqn_bias else 0) for a, b in zip(widths[:-1], widths[1:]))
        hidden = {"--dqn-hidden": (max(config.dqn_hidden, default=1), max(DEFAULTS.dqn_hidden))}
        # the network, its target, its gradient and Adam's two moments, float32
        needs.append(Need("the DQN networks", float(runs) * n_dqn * params * 4 * 5,
                          _culprit({runs_flag: (runs, 1), **hidden})))
        transition = 4 * (2 * width_in + 1) + 8 + 2  # observation and next, reward, action, done flags
        needs.append(Need("the DQN replay buffers", float(runs) * n_dqn * config.dqn_buffer * transition,
                          _culprit({runs_flag: (runs, 1), "--dqn-buffer": (config.dqn_buffer,
                                                                           DEFAULTS.dqn_buffer)})))
        if config.dqn_input == "features":  # the fused DQN kernel's packed copy (agents.dqn.engine): one replay
            needs.append(Need("the fused DQN kernel's copies", float(runs) * (config.dqn_buffer * (transition - 2)
                                                                             + n_dqn * params * 4 * 4),
                              _culprit({runs_flag: (runs, 1), "--dqn-buffer": (config.dqn_buffer,
                                                                               DEFAULTS.dqn_buffer)})))
        activations = 4 * runs * n_dqn * config.dqn_batch * max(widths) * len(widths) * 3
        needs.append(Need("the DQN minibatch activations", float(activations),
                          _culprit({runs_flag: (runs, 1), "--dqn-batch": (config.dqn_batch, DEFAULTS.dqn_batch),
                                    **hidden})))
    return needs


def check_training(batches: list[tuple[TrainConfig, int]], *, force: bool = False, **flags) -> None:
    """Refuse before any work when the largest of ``batches`` ((config, runs) each, trained one after the
    other) would not fit in the memory available now."""
    if not batches:
        return
    needs = [training_needs(config, runs, **flags) for config, runs in batches]
    require(max(needs, key=lambda ns: sum(n.nbytes for n in ns)), force=force)
