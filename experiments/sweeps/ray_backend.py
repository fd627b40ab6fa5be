"""``ems sweep --backend ray``: a study's batches split into shards, trained as Ray tasks, merged on the driver.

Each shard (:mod:`experiments.sweeps.sharding`) is one Ray task that trains its runs as one batch on whatever the
worker offers (CPUs, or a GPU with ``gpus_per_shard``). Workers stream their episodes to a small progress
actor; the driver takes finished shards as they come (``ray.wait``), writes each to ``shards/<key>.pt`` at
once, and at the end merges them into the same results, batch folders, TensorBoard runs and report as the
local backend. A task whose worker dies is retried by Ray (``max_retries``); a finished shard is on disk and
is never run again, in this sweep or in a ``--resume``.

Without an address, a private Ray instance is started for the sweep, bound to 127.0.0.1, without dashboard
or usage statistics. Ray stays an optional extra (``pip install -e '.[ray]'``): this module imports it only
when a sweep asks for it. Every node needs this project installed (the same commit as the driver's).
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import math
import os
import secrets
import shutil
import socket
import tempfile
import time
from pathlib import Path

from ems.errors import InputError

log = logging.getLogger("ems.ray")

SHARDS_PER_SLOT = 2  # default shard count per task slot: balance without losing much batching
# set in every process of a Ray instance this project starts or joins
RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0"}
# On Linux, Ray replaces a loopback node address with the machine's network address unless this is "0" (it is
# named for Windows and macOS, where that is the default); with it, a cluster on 127.0.0.1 stays on 127.0.0.1.
LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}


def is_loopback(address: str | None) -> bool:
    """Whether a ``host:port`` Ray address (or none: a private local instance) is on this machine's loopback."""
    if address is None:
        return True
    host = _host_port(address)[0]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _host_port(address: str) -> tuple[str, int | None]:
    text = address.split("://", 1)[-1]
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit():
        return text, None
    return host, int(port)


def _import_ray(loopback: bool):
    """Ray, imported with usage statistics off (and loopback addresses kept) in this process and its children."""
    os.environ.update(RAY_ENV)
    if loopback:
        os.environ.update(LOOPBACK_ENV)
    try:
        import ray
    except ImportError:
        raise InputError("the ray backend needs Ray, an optional extra: pip install -e '.[ray]'",
                         field="--backend") from None
    if loopback:
        # the variable is read when Ray is imported, and torchrl imports Ray as soon as it is installed
        import ray._private.ray_constants as ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = False
    return ray


def _check_reachable(address: str) -> None:
    host, port = _host_port(address)
    if address == "auto":
        return
    if port is None:
        raise InputError(f"expected HOST:PORT, got {address!r}", field="--address")
    try:
        with socket.create_connection((host.strip("[]"), port), timeout=5):
            pass
    except OSError as exc:
        raise InputError(f"cannot reach a Ray cluster at {address} ({exc.strerror or exc.__class__.__name__}); "
                         "start one with `ray start --head` or leave out --address for a local instance",
                         field="--address") from None


@contextlib.contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None):
    """Connect to the Ray cluster at ``address``, or start a private local instance on 127.0.0.1.

    Yields the ``ray`` module. A connection this process already holds is used as it is and left open.
    """
    loopback = is_loopback(address)
    ray = _import_ray(loopback)
    if address is not None:
        _check_reachable(address)
    if ray.is_initialized():
        yield ray
        return
    kwargs = dict(logging_level=logging.WARNING, log_to_driver=False, runtime_env={"env_vars": dict(RAY_ENV)})
    temp_dir = None
    try:
        if address is None:
            if not (os.environ.get("RAY_AUTH_TOKEN") or os.environ.get("RAY_AUTH_TOKEN_PATH")):
                # a token for this private instance only, held in the environment (nothing written to ~/.ray)
                os.environ["RAY_AUTH_TOKEN"] = secrets.token_hex(32)
            # its own short folder (unix socket paths must stay under 108 characters), removed afterwards
            temp_dir = tempfile.mkdtemp(prefix="ray", dir="/tmp" if os.path.isdir("/tmp") else None)
            ray.init(_node_ip_address="127.0.0.1", include_dashboard=False, num_cpus=num_cpus, _temp_dir=temp_dir,
                     **kwargs)
        else:
            ray.init(address=address, _node_ip_address="127.0.0.1" if loopback else None, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        if temp_dir is not None:
            shutil.rmtree(temp_dir, ignore_errors=True)
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
        where = address or "a local Ray instance"
        raise InputError(f"cannot connect to {where}: {first}", field="--address") from None
    try:
        yield ray
    finally:
        ray.shutdown()
        if temp_dir is not None:
            shutil.rmtree(temp_dir, ignore_errors=True)


def remote_train_shard(spec: dict, engine: str, progress, threads: int) -> dict:
    """The Ray task: train one shard on this worker, reporting its start and every episode to ``progress``."""
    import ray

    attempt = {"key": spec["key"], "attempt": secrets.token_hex(8), "pid": os.getpid(), "host": socket.gethostname(),
               "node": ray.get_runtime_context().get_node_id()}

    def report(kind: str, done: int = 0) -> None:
        if progress is not None:
            progress.report.remote({**attempt, "kind": kind, "episodes_done": done, "time": time.time()})

    report("start")
    import torch

    from experiments.sweeps.sharding import train_shard

    torch.set_num_threads(threads)
    try:
        import numba

        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    except (ImportError, ValueError):
        pass
    device = "cuda" if ray.get_gpu_ids() else "cpu"
    out = train_shard(spec, engine=engine, device=device, on_episode=lambda done: report("episode", done))
    out["worker"] = attempt
    return out


def default_shard_runs(n_runs: int, slots: int) -> int:
    """About ``SHARDS_PER_SLOT`` shards per task slot of the cluster."""
    return max(1, math.ceil(n_runs / (SHARDS_PER_SLOT * max(1, slots))))


class _Ledger:
    """``shards/progress.json``: every shard's attempts (worker pid, node) and episodes done, kept across resumes."""

    def __init__(self, path: Path):
        self.path = path
        self.shards: dict[str, dict] = {}
        if path.exists():
            try:
                self.shards = json.loads(path.read_text()).get("shards", {})
            except (OSError, ValueError):
                self.shards = {}
        self._dirty = False
        self._written = 0.0

    def plan(self, shards) -> None:
        for s in shards:
            entry = self.shards.setdefault(s.key, {"attempts": []})
            entry.update(runs=s.n_runs, episodes=s.episodes, episodes_done=0, done=False)
        self._dirty = True

    def _attempt(self, entry: dict, ev: dict) -> bool:
        """Record an attempt once (its start report and its result may come in either order); True if new."""
        if any(a.get("attempt") == ev["attempt"] for a in entry["attempts"]):
            return False
        entry["attempts"].append({k: ev[k] for k in ("attempt", "pid", "host", "node")})
        return True

    def event(self, ev: dict) -> int:
        """Record one worker report; returns the shard's episodes done by its current attempt."""
        entry = self.shards.setdefault(ev["key"], {"attempts": [], "episodes_done": 0, "done": False})
        if ev["kind"] == "start":
            if self._attempt(entry, ev) and not entry["done"]:
                entry["episodes_done"] = 0
        elif entry["attempts"] and entry["attempts"][-1].get("attempt") == ev["attempt"] and not entry["done"]:
            entry["episodes_done"] = max(entry["episodes_done"], ev["episodes_done"])
        self._dirty = True
        return entry["episodes_done"]

    def finish(self, key: str, worker: dict, wall_s: float) -> None:
        entry = self.shards.setdefault(key, {"attempts": []})
        self._attempt(entry, worker)
        entry.update(done=True, episodes_done=entry.get("episodes", 0), finished_by=worker, wall_s=wall_s)
        self._dirty = True
        self.write(force=True)

    def write(self, force: bool = False) -> None:
        from experiments.training.io import atomic_write_json

        if self._dirty and (force or time.monotonic() - self._written > 0.2):
            atomic_write_json(self.path, {"shards": self.shards})
            self._dirty = False
            self._written = time.monotonic()


def run_study_ray(study, out_dir: Path, *, address: str | None = None, engine: str = "auto",
                  shard_runs: int | None = None, cpus_per_shard: int = 1, gpus_per_shard: float = 0.0,
                  max_retries: int = 3, progress: bool = True, resume: bool = False):
    """Train every configuration of ``study`` on every seed as shards on Ray; the results of :func:`run_study`.

    ``shard_runs``: runs per shard (default: about two shards per task slot). Finished shards in
    ``out_dir/shards`` are reused with ``resume`` and never trained again.
    """
    from tqdm.auto import tqdm

    from experiments.sweeps import sharding
    from experiments.training import ENGINES

    out_dir = Path(out_dir)
    if engine not in ENGINES:
        raise InputError(f"unknown engine {engine!r}", field="--engine")
    if cpus_per_shard < 1:
        raise InputError(f"expected a whole number >= 1, got {cpus_per_shard!r}", field="--cpus-per-shard")
    if not (gpus_per_shard >= 0 and math.isfinite(gpus_per_shard)):
        raise InputError(f"expected a number >= 0, got {gpus_per_shard!r}", field="--gpus-per-shard")
    if gpus_per_shard > 0 and engine == "fused":
        raise InputError("the fused kernel runs on the CPU; use --engine auto or general with GPUs",
                         field="--gpus-per-shard")
    shard_dir = out_dir / sharding.SHARD_DIR
    if sharding.shard_files(shard_dir) and not resume:
        raise InputError("the folder already holds a study's shards; add --resume to continue it or choose another "
                         "--out", source=str(out_dir))
    finished = sharding.finished_runs(shard_dir)
    todo = sum(1 for _, configs, seeds in sharding.study_groups(study)
               for c, s in zip(configs, seeds) if sharding.run_key(c, s) not in finished)
    if todo:
        with ray_session(address) as ray:
            _check_fits(ray, cpus_per_shard, gpus_per_shard)
            if shard_runs is None:
                res = ray.cluster_resources()
                slots = res.get("GPU", 0) / gpus_per_shard if gpus_per_shard > 0 else res.get("CPU", 1) / cpus_per_shard
                shard_runs = default_shard_runs(todo, int(slots))
            shards = sharding.plan_shards(study, set(finished), shard_runs)
            _run_shards(ray, shards, shard_dir, engine=engine, cpus=cpus_per_shard, gpus=gpus_per_shard,
                        max_retries=max_retries, progress=progress, tqdm=tqdm)
    return sharding.write_merged_outputs(study, out_dir, backend="ray")


def _check_fits(ray, cpus: int, gpus: float) -> None:
    """A shard that no node can hold would wait forever: say so instead."""
    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    if not any(r.get("CPU", 0) >= cpus and r.get("GPU", 0) >= gpus for r in nodes):
        offer = ", ".join(f"{r.get('CPU', 0):g} CPU / {r.get('GPU', 0):g} GPU" for r in nodes) or "no nodes"
        field = "--gpus-per-shard" if gpus > 0 else "--cpus-per-shard"
        raise InputError(f"no node of the cluster can hold a shard of {cpus} CPU and {gpus:g} GPU (nodes: {offer})",
                         field=field)


def _run_shards(ray, shards, shard_dir: Path, *, engine, cpus, gpus, max_retries, progress, tqdm) -> None:
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    from ems.errors import NumericalError
    from experiments.sweeps import sharding
    from experiments.sweeps.ray_progress import ProgressLog

    shard_dir.mkdir(parents=True, exist_ok=True)
    ledger = _Ledger(shard_dir / "progress.json")
    ledger.plan(shards)
    ledger.write(force=True)
    # the progress actor lives on the driver's node, so that losing a worker node loses no progress reports
    here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=True)
    tracker = ray.remote(num_cpus=0, scheduling_strategy=here)(ProgressLog).remote()
    task = ray.remote(remote_train_shard).options(num_cpus=cpus, num_gpus=gpus, max_retries=max_retries,
                                                  retry_exceptions=False)
    pending = {task.remote(s.spec(), engine, tracker, cpus): s for s in shards}
    done_eps = {s.key: 0 for s in shards}
    bar = tqdm(total=sum(s.episodes for s in shards), desc=f"sweep ({len(shards)} shards on ray)", unit="ep",
               disable=not progress, leave=False)
    failures: list[str] = []
    numerical = None

    drain_ref = None
    tracker_lost = False

    def drain(wait: float = 0.0) -> None:
        """Take the workers' reports without blocking on them: one request to the actor is in flight at a time."""
        nonlocal drain_ref, tracker_lost
        if tracker_lost:
            return
        if drain_ref is None:
            drain_ref = tracker.drain.remote()
        ready, _ = ray.wait([drain_ref], timeout=wait)
        if not ready:
            return
        try:
            events = ray.get(drain_ref)
        except ray.exceptions.RayError as exc:  # progress is informative; the results do not depend on it
            log.warning("progress reports lost from here on (%s); the shards go on", exc.__class__.__name__)
            tracker_lost = True
            return
        drain_ref = None
        for ev in events:
            n = ledger.event(ev)
            if ev["key"] in done_eps and not ledger.shards[ev["key"]]["done"]:
                done_eps[ev["key"]] = n
        bar.n = sum(done_eps.values())
        bar.refresh()
        ledger.write()

    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.1)
            drain()
            for ref in ready:
                shard = pending.pop(ref)
                try:
                    out = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    failures.append(f"{shard.key}: {_why(ray, exc, max_retries)}")
                    continue
                if "error" in out:
                    numerical = numerical or out
                    continue
                worker = out.pop("worker")
                sharding.save_shard(shard_dir, out)
                ledger.finish(shard.key, worker, out["wall_s"])
                done_eps[shard.key] = shard.episodes
                bar.n = sum(done_eps.values())
                bar.set_postfix(shards=f"{sum(1 for s in shards if ledger.shards[s.key]['done'])}/{len(shards)}")
            if numerical is not None:
                break
        for _ in range(2):  # reports sent just before a shard returned
            drain(wait=2.0)
    except KeyboardInterrupt:
        _cancel(ray, pending)
        raise
    finally:
        bar.close()
        ledger.write(force=True)
    if numerical is not None:
        _cancel(ray, pending)
        raise NumericalError(numerical["run"], numerical["step"], numerical["quantity"], episode=numerical["episode"],
                             seed=numerical["seed"])
    if failures:
        raise InputError(f"{len(failures)} shard(s) failed ({failures[0]}); the finished shards are kept: rerun with "
                         "--resume to train only the rest", source=str(shard_dir.parent))


def _cancel(ray, refs) -> None:
    for ref in refs:
        with contextlib.suppress(Exception):  # a task that ended meanwhile needs no cancelling
            ray.cancel(ref, force=True)


def _why(ray, exc, max_retries: int) -> str:
    """One line on a failed shard: the task's own exception, or how its worker was lost."""
    cause = getattr(exc, "cause", None) if isinstance(exc, ray.exceptions.RayTaskError) else None
    if cause is not None:
        return f"{cause.__class__.__name__}: {str(cause).strip().splitlines()[0] if str(cause).strip() else ''}"
    first = (str(exc).strip().splitlines() or [""])[0]
    return f"{exc.__class__.__name__} after {max_retries} retries: {first}"
