"""``ems bench``: env-steps per second of every path, the weight study's wall time, decision latency.

Paths: the naive one-vehicle Python loops (``benchmarks/naive_loop.py``: through the Gymnasium env, the
reference, and with plain Python physics), the general
tensor pipeline eager and (optionally) under ``torch.compile``, and the fused Numba kernel, each at
1, 64, 1024 and 16384 runs, as the median of repeated runs in one process; DQN training at 1 and 32
runs (the batch speed-up). Beside the kernel, at every batch size, a plain C loop of the same step
(``benchmarks/c_reference``, built with ``cc`` when there is one) is timed call for call in turn with it,
and ``fused_vs_c_reference`` is the kernel's speed as a fraction of the C loop's in that same run. Beside the
DQN kernel, a BLAS yardstick of its minibatch products (:func:`blas_products`) is timed in turn with it, and
``dqn_vs_blas_reference`` is the kernel's speed as a fraction of the yardstick's.
"""

from __future__ import annotations

import importlib.util
import logging
import statistics
import time
from pathlib import Path

import torch

from experiments.training import RunBatch, TrainConfig

log = logging.getLogger("ems.bench")
RUNS = (1, 64, 1024, 16384)


def _median_rate(fn, steps: int, repeats: int) -> float:
    fn()  # warm-up (compilation, caches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return steps / statistics.median(times)


def _shorten(tr, steps: int) -> None:
    """Put a trainer on the first ``steps`` of tow1's busiest part (from minute 30)."""
    st = tr.stepper
    st.cycle = _short_cycle(steps)
    st.demand_kw = st.cycle.demand_tensor(device=tr.device, dtype=tr.dtype)
    st.cycle_steps = steps
    st.progress = torch.as_tensor(st.cycle.reference_progress(st.params.reward, st.params), device=tr.device, dtype=tr.dtype)


def _short_cycle(steps: int):
    import ems.cycles
    from ems.cycles import Cycle

    c = ems.cycles.load("tow1")
    sl = slice(1800, 1800 + steps)
    return Cycle(name=f"tow1[{steps}]", time_s=c.time_s[:steps], power_demand_kw=c.power_demand_kw[sl].copy())


def general_rate(n_runs: int, steps: int, repeats: int, device, compiled: bool = False,
                 cfg: TrainConfig | None = None) -> float:
    from experiments.training import Trainer

    cfg = cfg or TrainConfig(learners=("sbd", "exd"), lam="weighted", mu=0.9)
    tr = Trainer(RunBatch.build([cfg] * n_runs, list(range(n_runs)), device=device), device=device,
                 engine="compiled" if compiled else "general")
    return _episode_rate(tr, steps, repeats, lambda: tr.run_episode(1))


def _episode_rate(tr, steps: int, repeats: int, episode) -> float:
    """Env-steps/s of ``episode()`` on trainer ``tr`` put on ``steps`` steps of tow1 (:func:`_shorten`)."""
    _shorten(tr, steps)

    def once():
        episode()
        if tr.device.type == "cuda":
            torch.cuda.synchronize()

    return _median_rate(once, tr.n_runs * steps, repeats)


DQN_RUNS = (1, 32, 256)
DQN_RUNS_CUDA = (1024,)  # added on a GPU, where the batch is the point
DQN_STEPS = 1000  # env steps per run and timed episode of the fused DQN (its pack/unpack is per call)


def _dqn_trainer(n_runs: int, device, engine: str):
    from experiments.training import Trainer

    cfg = TrainConfig(learners=("dqn",), dqn_learning_starts=1)
    return Trainer(RunBatch.build([cfg] * n_runs, list(range(n_runs)), device=device), device=device, engine=engine)


def dqn_rate(n_runs: int, steps: int, repeats: int, device, engine: str = "auto") -> float:
    """Env-steps/s of DQN training as ``ems train --learner dqn`` runs it (whole training episodes: the fused
    kernel on the CPU, its packing of the TorchRL objects included; ``engine="general"``: the TorchRL pipeline),
    a gradient step every 4 env steps, replay warm from the first step."""
    tr = _dqn_trainer(n_runs, device, engine)
    return _episode_rate(tr, steps, repeats, tr.train_episode)


def blas_products(tr):
    """One gradient step's matrix products of every run and DQN member of trainer ``tr`` through BLAS
    (``torch.bmm`` over the runs, into preallocated outputs): the minibatch's forward pass of the online network
    and of the target network (and the online one again on the next inputs for double DQN), then the backward
    pass's weight gradients of every layer and input gradients of every layer but the first. These are the
    multiply-adds the DQN kernel makes per update, in the same shapes; nothing else it does (acting, physics,
    replay, biases, ReLU, Adam) is in it. Returns ``(products, env_steps)``: a callable doing one round, and the
    env-steps that round stands for in the kernel (``train_every`` per run)."""
    dqn = next(g for g in tr.agent.groups if g.kind == "dqn")
    s = dqn.settings
    sizes = [dqn.in_features, *s.hidden, dqn.n_actions]
    r, bsz = tr.n_runs * len(dqn.members), s.batch_size
    gen = torch.Generator().manual_seed(0)
    w = [torch.rand(r, i, o, generator=gen) - 0.5 for i, o in zip(sizes[:-1], sizes[1:])]
    acts = [torch.rand(r, bsz, n, generator=gen) for n in sizes]  # inputs and each layer's outputs
    grads = [torch.empty_like(wk) for wk in w]
    deltas = [torch.rand(r, bsz, n, generator=gen) for n in sizes]  # the gradient at each layer's output
    passes = 3 if s.double_dqn else 2

    def products():
        for _ in range(passes):
            for k, wk in enumerate(w):
                torch.bmm(acts[k], wk, out=acts[k + 1])
        for k in range(len(w) - 1, -1, -1):
            torch.bmm(acts[k].transpose(1, 2), deltas[k + 1], out=grads[k])
            if k > 0:
                torch.bmm(deltas[k + 1], w[k].transpose(1, 2), out=deltas[k])

    return products, tr.n_runs * s.train_every


def dqn_blas_rates(n_runs: int, steps: int, repeats: int) -> dict:
    """The fused DQN kernel's env-steps/s (as :func:`dqn_rate`) timed call for call in turn with the BLAS yardstick
    of :func:`blas_products` doing the products of the same number of updates.

    The yardstick runs on one torch thread and its time is divided by the threads the kernel spreads its runs
    over (as many as runs, at most Numba's thread count): the products' time on one core, shared out perfectly.
    (Two torch threads on a shared 2-core machine make each small product wait for a descheduled thread, up to
    100x slower; see docs/performance.md.) Returns the kernel's rate, the yardstick's (the env-steps/s of a
    kernel spending only the products' time) and ``vs_blas`` = the median over the timed pairs of yardstick time
    / kernel time, the kernel's rate as a fraction of the yardstick's (1: as fast as its products alone)."""
    from ems.jit import numba

    tr = _dqn_trainer(n_runs, torch.device("cpu"), "auto")
    _shorten(tr, steps)
    products, per_round = blas_products(tr)
    rounds = max(1, n_runs * steps // per_round)
    lanes = min(n_runs, numba.get_num_threads())

    def yardstick():
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            for _ in range(rounds):
                products()
        finally:
            torch.set_num_threads(threads)

    kernel_s, blas_s = [], []
    for _ in range(repeats + 1):  # the first pair warms up (compilation, caches)
        for fn, times in ((tr.train_episode, kernel_s), (yardstick, blas_s)):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    kernel_s, blas_s = kernel_s[1:], [b / lanes for b in blas_s[1:]]
    return {"dqn": n_runs * steps / statistics.median(kernel_s),
            "blas": rounds * per_round / statistics.median(blas_s),
            "vs_blas": statistics.median(n_runs * steps / (rounds * per_round) * b / k for k, b in zip(kernel_s, blas_s))}


def _benchmark_module(name: str, *parts: str):
    """``benchmarks/<parts>`` loaded as module ``name``, or None where the checkout has no such file."""
    path = Path(__file__).resolve().parents[2].joinpath("benchmarks", *parts)
    if not path.exists():
        return None
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def c_reference_status():
    """``(module, None)`` when the C reference builds here, else ``(None, reason)``."""
    mod = _benchmark_module("c_reference", "c_reference", "reference.py")
    if mod is None:
        return None, "benchmarks/c_reference is not in this checkout"
    try:
        mod.check_layouts()
        mod.build()
    except mod.Unavailable as exc:
        return None, str(exc)
    return mod, None


def _agrees(tr, ref, kernel_out, c_out) -> bool:
    """Whether the kernel's and the C loop's episode gave the same Q-tables, metric sums and end SoCs (to float
    rounding; they are equal bit for bit when both follow the same operations, which the tests check)."""
    import numpy as np

    pairs = ((tr.learners.q.numpy(), ref.q), (kernel_out[0].numpy(), c_out[0]), (kernel_out[1].numpy(), c_out[1]))
    return all(np.allclose(a, b, rtol=1e-6, atol=1e-6) for a, b in pairs)


def fused_rate(n_runs: int, repeats: int, c_reference=None) -> dict:
    """Env-steps/s of the fused kernel (one episode of ``tow1`` per call, the paper's weighted ensemble).

    With ``c_reference`` (the module of :func:`c_reference_status`), the C loop runs the same batch on its own
    copy of the Q-tables, its calls alternating with the kernel's, and the result adds its rate, the ratio
    (the median over the timed pairs of C time / kernel time) and whether the two warm-up episodes agreed."""
    from agents import fused
    from experiments.training import Trainer

    cfg = TrainConfig(learners=("sbd", "exd"), lam="weighted", mu=0.9)
    tr = Trainer(RunBatch.build([cfg] * n_runs, list(range(n_runs))), engine="fused")
    steps = n_runs * tr.stepper.cycle_steps

    def kernel():  # the call timed, as training makes it
        return fused.run_episodes(tr.kernel_batch(1, 1))

    if c_reference is None:
        return {"fused": _median_rate(kernel, steps, repeats)}
    ref = c_reference.CReference(tr.kernel_batch(1, 1))  # a copy of the tables before the warm-up
    agrees = _agrees(tr, ref, kernel(), ref.run())  # warm-up: both from the same tables, then compared
    kernel_s, c_s = [], []
    for _ in range(repeats):
        for fn, times in ((kernel, kernel_s), (ref.run, c_s)):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return {"fused": steps / statistics.median(kernel_s), "c_reference": steps / statistics.median(c_s),
            "fused_vs_c_reference": statistics.median(c / k for k, c in zip(kernel_s, c_s)), "agrees": agrees}


def naive_rate(steps: int, repeats: int, kind: str = "run") -> float | None:
    mod = _benchmark_module("naive_loop", "naive_loop.py")
    if mod is None:
        return None
    return statistics.median(getattr(mod, kind)(steps=steps) for _ in range(repeats))


def weight_study_seconds() -> float:
    from experiments.paper.studies import builtin_study
    from experiments.training import train

    study = builtin_study("e3_weights")
    configs = [c for c in study.configs for _ in study.seeds]
    seeds = [s for _ in study.configs for s in study.seeds]
    t0 = time.perf_counter()
    train(configs, seeds, None, progress=False, evaluate=False, compare_thermostat=False, engine="fused")
    return time.perf_counter() - t0


def decision_latency_us(samples: int = 20000) -> float:
    from agents.policy import SingleVehiclePolicy
    from experiments.training import Trainer

    cfg = TrainConfig(learners=("sbd", "exd"), lam="weighted", mu=0.9)
    tr = Trainer(RunBatch.build([cfg], [0]))
    tr.learners.q.normal_(generator=torch.Generator().manual_seed(0))
    pol = SingleVehiclePolicy(tr.policy(run=0))
    demands = [(k * 37.0) % 253.0 for k in range(samples)]
    socs = [0.2 + (k * 0.013) % 0.6 for k in range(samples)]
    times = []
    for _ in range(5):
        t0 = time.perf_counter_ns()
        for k in range(samples):
            pol.egu_power_kw(demands[k], socs[k], k)
        times.append((time.perf_counter_ns() - t0) / samples / 1000.0)
    return statistics.median(times)


def run_bench(runs=RUNS, repeats: int = 3, general_steps: int = 100, compiled: bool = False, device=None,
              weight_study: bool = True, dqn: bool = True) -> dict:
    dev = torch.device(device) if device is not None else torch.device("cpu")
    out: dict = {"device": str(dev), "threads": torch.get_num_threads(), "env_steps_per_s": {}}
    rates = out["env_steps_per_s"]
    naive = naive_rate(2000, repeats)
    rates["naive_loop"] = {"1": naive}
    plain = naive_rate(20000, repeats, kind="run_plain")
    rates["naive_python"] = {"1": plain}
    rates["general_eager"] = {str(r): general_rate(r, general_steps, repeats, dev) for r in runs}
    if compiled:
        try:
            rates["general_compiled"] = {str(r): general_rate(r, general_steps, repeats, dev, compiled=True)
                                         for r in runs}
        except Exception as exc:  # noqa: BLE001 - an unavailable compiler is reported, not fatal
            out["general_compiled_error"] = f"{exc.__class__.__name__}: {str(exc)[:200]}"
            rates["general_compiled"] = {str(r): None for r in runs}
    else:
        rates["general_compiled"] = {str(r): None for r in runs}
    if dev.type == "cpu":
        c_mod, note = c_reference_status()
        fused = {str(r): fused_rate(r, repeats, c_mod) for r in runs}
        rates["fused"] = {r: f["fused"] for r, f in fused.items()}
        rates["c_reference"] = {r: f.get("c_reference") for r, f in fused.items()}
        out["fused_vs_c_reference"] = ({r: f["fused_vs_c_reference"] for r, f in fused.items()} if c_mod else None)
        out["c_reference"] = {"build": c_mod.build()[1] if c_mod else None,
                              "threads": c_mod.CReference.default_threads() if c_mod else None,
                              "agrees_with_kernel": {r: f["agrees"] for r, f in fused.items()} if c_mod else None,
                              "note": note}
    if dqn:
        dqn_runs = DQN_RUNS + DQN_RUNS_CUDA if dev.type == "cuda" else DQN_RUNS
        if dev.type == "cpu":
            timed = {str(r): dqn_blas_rates(r, DQN_STEPS, repeats) for r in dqn_runs}
            rates["dqn"] = {r: t["dqn"] for r, t in timed.items()}
            rates["dqn_blas_reference"] = {r: t["blas"] for r, t in timed.items()}
            out["dqn_vs_blas_reference"] = {r: t["vs_blas"] for r, t in timed.items()}
        else:
            rates["dqn"] = {str(r): dqn_rate(r, DQN_STEPS, repeats, dev) for r in dqn_runs}
        out["dqn_batch_speedup"] = {str(r): rates["dqn"][str(r)] / rates["dqn"]["1"] for r in dqn_runs}
        if dev.type == "cpu":  # off the CPU the engine ems train picks is the general pipeline itself
            rates["dqn_general"] = {str(r): dqn_rate(r, general_steps, repeats, dev, engine="general")
                                    for r in dqn_runs}
            out["dqn_fused_vs_general"] = {str(r): rates["dqn"][str(r)] / rates["dqn_general"][str(r)]
                                           for r in dqn_runs}
    if naive:
        out["ratio_vs_naive"] = {path: {k: (v / naive if v else None) for k, v in d.items()}
                                 for path, d in rates.items() if path != "naive_loop"}
    if plain:
        out["ratio_vs_naive_python"] = {path: {k: (v / plain if v else None) for k, v in d.items()}
                                        for path, d in rates.items() if not path.startswith("naive")}
    out["weight_study_s"] = weight_study_seconds() if weight_study and dev.type == "cpu" else None
    out["decision_latency_us"] = decision_latency_us()
    return out


def format_table(res: dict) -> str:
    from experiments.analysis.tables import md_table

    rates = res["env_steps_per_s"]
    runs = sorted({int(k) for d in rates.values() for k in d})
    cells = [[path, *("-" if d.get(str(r)) is None else f"{d[str(r)] / 1e6:.3f} M" for r in runs)]
             for path, d in rates.items()]
    lines = [md_table(["path", *(f"{r} runs" for r in runs)], cells), ""]
    if res.get("weight_study_s") is not None:
        lines.append(f"weight study (225 runs x 125 episodes, fused): {res['weight_study_s']:.1f} s")
    lines.append(f"single-vehicle greedy decision: {res['decision_latency_us']:.2f} us (median)")
    c = res.get("c_reference")
    if c and res.get("fused_vs_c_reference"):
        ratios = ", ".join(f"{v:.2f} at {r} runs" for r, v in res["fused_vs_c_reference"].items())
        lines.append(f"fused kernel / C reference (`{c['build']}`, {c['threads']} threads), same run: {ratios}")
        if not all(c["agrees_with_kernel"].values()):
            lines.append("warning: the C reference's episode differed from the kernel's (see agrees_with_kernel)")
    elif c:
        lines.append(f"C reference skipped: {c['note']}")
    for r, ratio in res.get("dqn_fused_vs_general", {}).items():
        lines.append(f"DQN at {r} runs: the engine `ems train` picks makes {ratio:.1f}x the env-steps/s of the "
                     "general TorchRL pipeline, same run")
    if res.get("dqn_vs_blas_reference"):
        ratios = ", ".join(f"{v:.2f} at {r} runs" for r, v in res["dqn_vs_blas_reference"].items())
        lines.append("DQN kernel / BLAS yardstick of its minibatch products (the same multiply-adds per env-step "
                     "through torch.bmm on one thread, shared over the kernel's; 1 = as fast as the products "
                     f"alone), same run: {ratios}")
    for r, ratio in res.get("dqn_batch_speedup", {}).items():
        if r != "1":
            lines.append(f"DQN: {r} runs in one batch make {ratio:.1f}x the env-steps/s of one run alone")
    return "\n".join(lines)
