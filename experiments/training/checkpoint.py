"""Training checkpoints: tensors and plain data only (``torch.load(weights_only=True)``), written atomically.

A checkpoint is taken at episode boundaries only, so a resume continues to the same numbers as a run that
never stopped (tested after SIGKILL, SIGINT, SIGTERM and a full disk).
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import torch

from ems.errors import InputError
from experiments.training.io import atomic_write_torch
from experiments.training.results import EPISODE_KEYS

CHECKPOINT_FORMAT = "ems-train-checkpoint-v1"
RNG_SCHEME = "lowbias32-chain-v1"
log = logging.getLogger("ems.train")


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def input_digests(configs, files=()) -> dict[str, dict]:
    """``{path: {"what", "sha256"}}`` of a training's input files: each configuration's cycles that are files (the
    evaluation cycle and every drawn one), and ``files`` (``(what, path)`` pairs: the ``--config`` or study file).
    A resume compares them."""
    from ems.cycles import available
    from experiments.training.fields import generated_recipe

    cycles = [p for c in configs for p in (c.cycle, *c.cycle_draw) if generated_recipe(p) is None]
    named = [("cycle file", p) for p in cycles if p not in available()] + list(files)
    return {str(p): {"what": what, "sha256": file_sha256(p)} for what, p in dict.fromkeys(named)
            if p and Path(p).is_file()}


def _check_inputs(trainer, stored, source: str) -> None:
    """Refuse a resume whose input files changed since the checkpoint (older checkpoints: not checked)."""
    if stored is None:
        log.warning("%s: made before input hashes were kept; its input files are not checked", source)
        return
    if not isinstance(stored, dict) or not all(isinstance(v, dict) and isinstance(v.get("sha256"), str)
                                               for v in stored.values()):
        raise InputError("checkpoint's input hashes are not readable", source=source)
    now = getattr(trainer, "inputs", {})
    for path, then in stored.items():
        if path in now and now[path]["sha256"] != then["sha256"]:
            raise InputError(f"the {then.get('what', 'input file')} changed since {source} was made (sha256 "
                             f"{then['sha256'][:12]}... then, {now[path]['sha256'][:12]}... now); resume with "
                             "the file as it was or train into another --out", source=path)


def _check_vehicle(trainer, stored, source: str) -> None:
    """Refuse a resume on a vehicle file whose content changed (checkpoints made before vehicle files: none kept)."""
    now = getattr(trainer, "vehicle", None)
    if not isinstance(stored, dict) or now is None or stored.get("sha256") == now.sha256:
        return
    raise InputError(f"checkpoint was made on vehicle {stored.get('name')!r} (sha256 {str(stored.get('sha256'))[:12]}"
                     f"...), this run's vehicle {now.name!r} is {now.sha256[:12]}...; resume with the vehicle file "
                     "as it was or train into another --out", source=source)


def checkpoint_state(trainer) -> dict:
    """Everything a resume needs: configurations, seeds, learners, history, the random scheme."""
    return {
        "format": CHECKPOINT_FORMAT,
        "configs": [c.to_dict() for c in trainer.batch.configs],
        "inputs": getattr(trainer, "inputs", {}),
        "vehicle": trainer.vehicle.record() if getattr(trainer, "vehicle", None) else None,
        "seeds": trainer.batch.seeds.cpu(),
        "episodes_done": trainer.episodes_done,
        "rng": {"scheme": RNG_SCHEME, "next_episode": trainer.episodes_done + 1},
        "agent": {k: {kk: vv.cpu() for kk, vv in v.items()} for k, v in trainer.agent.state_dict().items()},
        "history": {k: torch.stack(v) if v else torch.empty(0) for k, v in trainer.history.items()},
        "theta": torch.stack(trainer.theta_history) if trainer.theta_history else torch.empty(0),
    }


def restore_checkpoint(trainer, state: dict, source: str) -> None:
    """Put ``state`` into ``trainer``, or refuse in one line naming ``source`` and what does not fit."""
    if state.get("format") != CHECKPOINT_FORMAT:
        raise InputError("not an ems training checkpoint", source=source)
    if state.get("rng", {}).get("scheme") != RNG_SCHEME:
        raise InputError("checkpoint uses another random-number scheme", source=source)
    mine = [c.to_dict() for c in trainer.batch.configs]
    if state["configs"] != mine or not torch.equal(state["seeds"], trainer.batch.seeds.cpu()):
        raise InputError("checkpoint was made with another configuration or other seeds; "
                         "resume with the same arguments or use another --out", source=source)
    _check_inputs(trainer, state.get("inputs"), source)
    _check_vehicle(trainer, state.get("vehicle"), source)
    try:
        trainer.agent.load_state_dict({k: {kk: vv.to(trainer.device) for kk, vv in v.items()}
                                    for k, v in state["agent"].items()})
    except (KeyError, ValueError, RuntimeError, TypeError, AttributeError) as exc:
        raise InputError(f"checkpoint's learners do not fit this configuration ({exc})", source=source) from None
    bad = trainer.agent.first_nonfinite_run()
    if bad is not None:
        raise InputError(f"checkpoint's learners hold NaN or infinite values (run {bad}); it cannot be "
                         "resumed", source=source)
    done = state.get("episodes_done")
    episodes = trainer.batch.base.episodes
    if not isinstance(done, int) or isinstance(done, bool) or not 0 <= done <= episodes:
        raise InputError(f"checkpoint claims {done!r} episodes done; expected a whole number in [0, {episodes}]",
                         source=source)
    history, theta = state.get("history"), state.get("theta")
    want = (done, trainer.n_runs)

    def fits(v) -> bool:  # [episodes done, runs] (an empty tensor before the first episode)
        return isinstance(v, torch.Tensor) and (tuple(v.shape[:2]) == want or (done == 0 and v.numel() == 0))

    if not (isinstance(history, dict) and set(history) == set(EPISODE_KEYS)
            and all(fits(v) and (v.dim() == 2 or v.numel() == 0) for v in history.values()) and fits(theta)):
        raise InputError(f"checkpoint's history does not match its {done} episodes x {trainer.n_runs} runs",
                         source=source)
    trainer.episodes_done = done
    trainer.history = {k: list(v.unbind(0)) if v.numel() else [] for k, v in history.items()}
    trainer.theta_history = list(theta.unbind(0)) if theta.numel() else []


def save_checkpoint(trainer, path: Path) -> None:
    """Write :func:`checkpoint_state` to ``path`` atomically (the earlier checkpoint stays whole until then)."""
    atomic_write_torch(path, checkpoint_state(trainer))
