"""The ``ems`` command line.

Exit status 0 on success; 2 with one line ``error: ...`` on stderr for bad input or usage, never a
traceback for a user mistake (SPEC 6).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

import torch

import ems.cycles
from ems.controllers import Controller, parse_rule_controller
from ems.errors import InputError, NumericalError
from ems.params import TractorParams
from ems.simulate import simulate
from experiments.config import ENGINES
from experiments.io import dumps as strict_dumps

log = logging.getLogger("ems")

SIMULATE_KEYS = ("oec_MJ", "oec_soc_corrected_MJ", "oec_soc0_corrected_MJ", "fuel_L", "end_soc", "energy_efficiency", "traction_MJ",
                 "unmet_demand_kWh", "egu_surplus_kWh", "time_below_soc_ref_s", "engine_loss_MJ", "batt_loss_MJ",
                 "flagged_steps")


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage mistake as one ``error:`` line and exit 2."""

    def error(self, message):  # noqa: D401 - argparse API
        raise InputError(message)


def probability(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not 0.0 <= x <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    return x


def resolve_controller(spec: str, cycle=None, soc0=None, params: TractorParams = TractorParams()) -> Controller:
    """A controller from its command-line spec.

    ``thermostat[:LOW,HIGH[,KW]]``, ``follower[:LOW,HIGH]``, ``constant:KW``, ``policy:PATH[@RUN]``,
    ``dp[:GRID_STEP]`` (solved for ``cycle``), ``ecms[:TARGET_SOC]`` (its factor tuned for ``cycle`` and each
    ``soc0``), ``ecms-fixed:S`` (a given factor) and ``ecms-adaptive[:S0,K]`` (SoC feedback, no hindsight).
    """
    name, _, arg = spec.partition(":")
    if name == "policy":
        from experiments.trainer import load_policy_file

        return load_policy_file(arg)
    if name == "dp":
        from ems import dp

        step = _float_arg(arg, 1e-4, "dp:GRID_STEP")
        return dp.solve(cycle, params=params, soc_step=step, progress=sys.stderr.isatty()).controller()
    if name == "ecms":
        from ems import ecms

        target = _float_arg(arg, params.supervisor.soc_ref, "ecms:TARGET_SOC")
        if not 0.0 < target < 1.0:
            raise InputError(f"the target SoC must lie in (0, 1), got {target:g}", field="--controller")
        s, _ = ecms.tune(cycle, soc0, target_soc=target, params=params)
        return ecms.ECMSController(s, params=params, name="ecms" if not arg else f"ecms:{target:g}")
    if name == "ecms-fixed":
        from ems import ecms

        s = _float_arg(arg, float("nan"), "ecms-fixed:S")
        if not 0.0 <= s <= 100.0:
            raise InputError(f"expected ecms-fixed:S with a factor S in [0, 100], got {arg!r}", field="--controller")
        return ecms.ECMSController(s, params=params)
    if name == "ecms-adaptive":
        from ems import ecms

        parts = arg.split(",") if arg else ["2.85", "5"]
        try:
            s0, k = (float(x) for x in parts)
        except ValueError:
            raise InputError(f"cannot read {arg!r}; expected ecms-adaptive[:S0,K]", field="--controller") from None
        if not (0.0 <= s0 <= 100.0 and abs(k) <= 1000.0):
            raise InputError(f"expected S0 in [0, 100] and |K| <= 1000, got {arg!r}", field="--controller")
        return ecms.AdaptiveECMSController(s0, k, params=params)
    return parse_rule_controller(spec, params.egu)


def equivalence_info(controller) -> dict:
    """The ECMS factor a controller used, for the JSON output (empty for other controllers)."""
    from ems import ecms

    if isinstance(controller, ecms.AdaptiveECMSController):
        return {"ecms_s0": controller.s0, "ecms_k": controller.k}
    if isinstance(controller, ecms.ECMSController):
        return {"ecms_equivalence": [float(x) for x in controller.equivalence]}
    return {}


def _float_arg(arg: str, default: float, form: str) -> float:
    if not arg:
        return default
    try:
        return float(arg)
    except ValueError:
        raise InputError(f"cannot read {arg!r}; expected {form}", field="--controller") from None


def _device(text: str | None) -> torch.device:
    if text is None:
        return torch.device("cpu")
    try:
        dev = torch.device(text)
    except RuntimeError:
        raise InputError(f"unknown device {text!r}", field="--device") from None
    if dev.type not in ("cpu", "cuda", "mps"):  # meta, xpu, ...: tensors there cannot run our steps
        raise InputError(f"expected cpu, cuda[:N] or mps, got {text!r}", field="--device")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError("CUDA was asked for but is not available on this machine", field="--device")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise InputError(f"this machine has {torch.cuda.device_count()} CUDA device(s); {text!r} is not one",
                         field="--device")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise InputError("MPS was asked for but is not available on this machine", field="--device")
    return dev


def cmd_simulate(args) -> int:
    cycle = ems.cycles.load(args.cycle)
    controller = resolve_controller(args.controller, cycle, torch.tensor([args.soc0], dtype=torch.float64))
    params = TractorParams()
    if getattr(controller, "config", None):  # a trained policy: its reward's SoC reference, as in training
        from experiments.config import TrainConfig
        from experiments.trainer import tractor_params

        params = tractor_params(TrainConfig.from_dict(controller.config, source=args.controller))
    result = simulate(cycle, controller, args.soc0, params=params, device=_device(args.device),
                      record_traces=bool(args.plot or args.trace))
    row = result.metrics.row(0)
    out = {"cycle": cycle.name, "soc0": args.soc0, "controller": controller.name,
           **{k: row[k] for k in SIMULATE_KEYS}, **equivalence_info(controller)}
    if args.plot:
        from experiments.plots import plot_simulation

        plot_simulation(result, cycle, args.plot, title=f"{cycle.name}, {controller.name}, SoC0 {args.soc0:g}")
        out["plot"] = str(args.plot)
    if args.trace:
        from experiments.io import trace_columns, write_trace

        try:
            write_trace(args.trace, trace_columns(result, params.egu.kw_per_L_per_h))
        except OSError as exc:
            raise InputError(f"{args.trace}: cannot write the trace ({exc.strerror or exc})", field="--trace") from exc
        out["trace"] = str(args.trace)
    if args.json:
        print(strict_dumps(out))
    else:
        width = max(len(k) for k in out)
        for k, v in out.items():
            print(f"{k:<{width}}  {v:.4f}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    return 0


def cmd_compare(args) -> int:
    cycles = [ems.cycles.load(c) for c in (args.cycle or list(ems.cycles.BUILTIN_CYCLES))]
    socs = args.soc0 or [0.3, 0.5, 0.7]
    specs = args.controller or ["thermostat"]
    device = _device(args.device)
    soc_t = torch.tensor(socs, dtype=torch.float64)
    rows = []
    for cycle in cycles:
        dp_oec = {}
        for spec in specs:
            controller = resolve_controller(spec, cycle, soc_t)
            res = simulate(cycle, controller, soc_t, device=device, record_traces=False)
            info = equivalence_info(controller)
            for i, (soc0, m) in enumerate(zip(socs, res.metrics.rows())):
                if spec.startswith("dp"):
                    dp_oec[soc0] = m["oec_MJ"]
                extra = {k: (v[i] if isinstance(v, list) and len(v) == len(socs) else v) for k, v in info.items()}
                rows.append({"cycle": cycle.name, "soc0": soc0, "controller": controller.name, **m, **extra})
        for r in rows:
            if r["cycle"] == cycle.name and r["soc0"] in dp_oec:
                r["oec_pct_of_dp"] = 100.0 * r["oec_MJ"] / dp_oec[r["soc0"]]
    if args.json:
        print(strict_dumps(rows))
    else:
        print(markdown_table(rows))
    return 0


def markdown_table(rows: list[dict]) -> str:
    with_dp = any("oec_pct_of_dp" in r for r in rows)
    head = ["cycle", "SoC0", "controller", "OEC (MJ)", "OEC SoC-corr. (MJ)", "fuel (L)", "efficiency (%)",
            "end SoC (%)", "unmet (kWh)"] + (["OEC % of DP"] if with_dp else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        line = (f"| {r['cycle']} | {100 * r['soc0']:.0f} % | {r['controller']} | {r['oec_MJ']:.1f} | "
                f"{r['oec_soc_corrected_MJ']:.1f} | {r['fuel_L']:.2f} | {100 * r['energy_efficiency']:.2f} | "
                f"{100 * r['end_soc']:.2f} | {r['unmet_demand_kWh']:.2f} |")
        if with_dp:
            line += f" {r['oec_pct_of_dp']:.1f} |" if "oec_pct_of_dp" in r else " |"
        lines.append(line)
    return "\n".join(lines)


def cmd_cycles(args) -> int:
    cycles = [ems.cycles.load(c) for c in (args.cycle or list(ems.cycles.BUILTIN_CYCLES))]
    rows = [{"cycle": c.name, "duration_s": c.duration_s, "demand_MJ": round(c.demand_energy_MJ, 2),
             "peak_kw": round(float(c.power_demand_kw.max()), 1), "distance_km": round(c.distance_km, 2)}
            for c in cycles]
    if args.plot:
        from experiments.plots import plot_cycles

        plot_cycles(cycles, args.plot)
    if args.json:
        print(strict_dumps(rows))
    else:
        print("| cycle | duration (min) | demand (MJ) | peak (kW) | distance (km) |\n|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['cycle']} | {r['duration_s'] / 60:.0f} | {r['demand_MJ']:.1f} | {r['peak_kw']:.0f} | "
                  f"{r['distance_km']:.1f} |")
    return 0


def _whole_number_at_least(minimum: int):
    def parse(text: str) -> int:
        try:
            x = int(text)
        except ValueError:
            x = minimum - 1
        if x < minimum:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {text!r}")
        return x

    return parse


positive_int = _whole_number_at_least(1)
nonnegative_int = _whole_number_at_least(0)


DQN_OPTIONS = ("dqn_hidden", "dqn_input", "dqn_lr", "dqn_optimizer", "dqn_batch", "dqn_buffer", "dqn_learning_starts",
               "dqn_train_every", "dqn_target", "dqn_tau", "dqn_target_every", "dqn_double", "dqn_reward_scale")


REWARD_OPTIONS = ("reward", "soc_ref", "equivalence_s0", "equivalence_k", "soc_feature", "deviation_range",
                  "time_bins", "power_bins", "soc_bins", "n_levels")


def _add_reward_arguments(p) -> None:
    g = p.add_argument_group("reward and state (defaults in experiments/config.py: the paper's)")
    g.add_argument("--reward", choices=["paper", "equivalent-fuel"],
                   help="paper (losses) | equivalent-fuel (fuel + s(t) x chemical battery power)")
    g.add_argument("--soc-ref", choices=["linear", "distance", "constant"],
                   help="equivalent-fuel: SoC reference from SoC0 to SoC_ref with time, with distance, or SoC_ref")
    g.add_argument("--s0", dest="equivalence_s0", type=float, help="equivalent-fuel: base factor (default 2.85)")
    g.add_argument("--k", dest="equivalence_k", type=float, help="equivalent-fuel: SoC feedback gain (default 5)")
    g.add_argument("--soc-feature", choices=["soc", "deviation"],
                   help="tabular SoC axis: the SoC (paper) or its deviation from the reference")
    g.add_argument("--deviation-range", type=float, help="half-width of the deviation axis (default 0.1)")
    g.add_argument("--time-bins", type=positive_int, help="tabular bins over the cycle's time fraction (default 1)")
    g.add_argument("--power-bins", type=positive_int, help="tabular demand bins (default 20)")
    g.add_argument("--soc-bins", type=positive_int, help="tabular SoC (or deviation) bins (default 12)")
    g.add_argument("--n-levels", type=_whole_number_at_least(2), help="EGU power levels (default 11)")


def _add_dqn_arguments(p) -> None:
    g = p.add_argument_group("DQN learners (defaults in experiments/config.py)")
    g.add_argument("--dqn-hidden", type=positive_int, nargs="*", help="hidden layer widths (none: linear)")
    g.add_argument("--dqn-input", help="features (normalized demand, SoC) | one_hot (tabular state code)")
    g.add_argument("--dqn-lr", type=float, help="optimizer learning rate")
    g.add_argument("--dqn-optimizer", help="adam | sgd")
    g.add_argument("--dqn-batch", type=positive_int, help="minibatch size per run")
    g.add_argument("--dqn-buffer", type=positive_int, help="replay capacity per run (steps)")
    g.add_argument("--dqn-learning-starts", type=nonnegative_int, help="env steps before the first update")
    g.add_argument("--dqn-train-every", type=positive_int, help="env steps between gradient steps")
    g.add_argument("--dqn-target", help="soft | hard | none")
    g.add_argument("--dqn-tau", type=float, help="soft target update rate")
    g.add_argument("--dqn-target-every", type=positive_int, help="hard target period (gradient steps)")
    g.add_argument("--double-dqn", dest="dqn_double", action="store_const", const=True, help="double DQN targets")
    g.add_argument("--dqn-reward-scale", type=float, help="the network learns Q times this")


def cmd_train(args) -> int:
    from experiments.config import TrainConfig
    from experiments.trainer import dump_json, summary_lines, train

    learners = tuple(args.learner or ["exd"])
    if len(learners) == 1 and (args.lam is not None or args.mu is not None):
        raise InputError("--lam and --mu combine two or more learners; give a second --learner", field="--lam")
    fields = dict(learners=learners, episodes=args.episodes, cycle=args.cycle, soc0=args.soc0, lr=args.lr,
                  lr_schedule=args.lr_schedule, gamma=args.gamma, update=args.update)
    for name in REWARD_OPTIONS:
        value = getattr(args, name)
        if value is not None:
            fields[name] = value
    if args.lam is not None:
        fields["lam"] = args.lam
    if args.mu is not None:
        fields["mu"] = args.mu
    if args.weights is not None:
        fields["weights"] = tuple(args.weights)
    if args.lam_threshold is not None:
        fields["lam_threshold"] = args.lam_threshold
    if args.dtype is not None:
        fields["dtype"] = args.dtype
    from experiments.config import learner_kind

    for name in DQN_OPTIONS:
        value = getattr(args, name)
        if value is not None:
            if "dqn" not in map(learner_kind, learners):
                raise InputError("applies to DQN learners only; add --learner dqn", field="--" + name.replace("_", "-")
                                 .replace("dqn-double", "double-dqn"))
            fields[name] = tuple(value) if isinstance(value, list) else value
    config = TrainConfig(**fields)
    import ems.cycles

    ems.cycles.load(config.cycle)  # fail early on a bad cycle
    out = args.out
    if out is None:
        import time as _time

        out = Path("runs") / f"{Path(config.cycle).stem}__{'+'.join(learners).replace(':', '')}__{args.seed}__" \
                             f"{int(_time.time())}"
    from experiments.preflight import check_training

    check_training([(config, args.runs)], force=args.force)
    seeds = [args.seed + i for i in range(args.runs)]
    result = train([config] * args.runs, seeds, out, resume=args.resume, device=_device(args.device),
                   progress=not args.quiet and not args.json, checkpoint_every=args.checkpoint_every,
                   tensorboard=not args.no_tensorboard, backend=args.engine)
    if args.json:
        print(dump_json(result))
    else:
        print("\n".join(summary_lines(result)))
        print(f"  output: {out} (policy: {out / 'policy.pt'}, TensorBoard: {out / 'tb'})")
    return 0


def cmd_reproduce(args) -> int:
    from experiments.reproduce import reproduce

    out = args.out or Path("runs") / ("reproduce_quick" if args.quick else "reproduce")
    reproduce(out, quick=args.quick, progress=not args.quiet, engine=args.engine, resume=True)
    print(f"report: {out / 'report.md'}")
    text = (out / "report.md").read_text()
    start = text.index("## Claims")
    end = text.index("## E1")
    print(text[start:end].strip())
    return 0


def cmd_schedules(args) -> int:
    from agents.schedules import ScheduleSpec

    names = args.learner or ["exd", "sbd", "rbd"]
    specs = [ScheduleSpec.parse(n) for n in names]
    from ems.resources import Need, require

    # Python lists of floats: about 100 bytes per episode and learner once the JSON text is counted
    require([Need("the schedule table", 100.0 * args.episodes * (len(specs) + 1), f"--episodes {args.episodes}")],
            force_flag=None)
    episodes = list(range(1, args.episodes + 1))
    table = {s.label: [s.value_at(k) for k in episodes] for s in specs}
    if args.plot:
        from experiments.plots import plot_schedules

        plot_schedules(episodes, table, args.plot)
    if args.json:
        print(strict_dumps({"episodes": episodes, "theta": table}))
    else:
        marks = [k for k in (1, 10, 20, 40, 60, 80, 100, 125) if k <= args.episodes]
        print("| K | " + " | ".join(table) + " |\n|---|" + "---|" * len(table))
        for k in marks:
            print(f"| {k} | " + " | ".join(f"{table[n][k - 1]:.4g}" for n in table) + " |")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ems", description="Ensemble RL energy management of a series-hybrid towing tractor.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress messages")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("simulate", help="run one controller over one cycle")
    p.add_argument("--cycle", default="tow1", help="built-in cycle name (tow1..tow4) or CSV path")
    p.add_argument("--soc0", type=probability, default=0.5, help="initial SoC in [0, 1]")
    p.add_argument("--controller", default="thermostat",
                   help="thermostat[:LOW,HIGH[,KW]] | follower[:LOW,HIGH] | constant:KW | dp[:GRID_STEP] | "
                        "ecms[:TARGET_SOC] | ecms-fixed:S | ecms-adaptive[:S0,K] | policy:PATH[@RUN]")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", type=Path, help="save power-flow and SoC traces to this PNG")
    p.add_argument("--trace", type=Path, help="write every step (time, demand, SoC, EGU and battery power and "
                   "current, fuel rate, losses, flags) to this CSV (or .parquet, with pyarrow)")
    p.add_argument("--device", help="torch device (default cpu)")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("compare", help="table of controllers x cycles x initial SoCs")
    p.add_argument("--cycle", action="append", help="repeatable; default all built-in cycles")
    p.add_argument("--soc0", action="append", type=probability, help="repeatable; default 0.3, 0.5, 0.7")
    p.add_argument("--controller", action="append", help="repeatable; default thermostat")
    p.add_argument("--json", action="store_true", help="print a JSON list of rows")
    p.add_argument("--device", help="torch device (default cpu)")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("train", help="train tabular or DQN learners (optionally a LAM ensemble), many runs at once",
                       description="Train tabular Q-learners, DQN learners or a LAM ensemble of them, many runs "
                                   "at once.")
    p.add_argument("--learner", action="append",
                   help="repeatable, learner A first: tabular exd | sbd | rbd | constant:EPS, or neural dqn | "
                        "dqn:SCHEDULE (a DQN exploring by that schedule; dqn explores by exd)")
    p.add_argument("--lam", choices=["maximum", "random", "weighted"], help="ensemble method (default weighted)")
    p.add_argument("--mu", type=probability, help="weighted LAM: proportion of learner A (default 0.5)")
    p.add_argument("--weights", type=float, nargs="+", help="weighted LAM: one proportion per learner")
    p.add_argument("--lam-threshold", type=probability, help="random LAM: deciding variable T (default 0.5)")
    p.add_argument("--episodes", type=positive_int, default=125)
    p.add_argument("--runs", type=positive_int, default=1, help="independent runs; run i uses seed S + i")
    p.add_argument("--seed", type=nonnegative_int, default=0)
    p.add_argument("--cycle", default="tow1")
    p.add_argument("--soc0", type=probability, default=0.5)
    p.add_argument("--lr", type=probability, default=0.5, help="initial learning rate")
    p.add_argument("--lr-schedule", default="constant", help="constant | exd | sbd | rbd")
    p.add_argument("--gamma", type=probability, default=0.9, help="discount factor (0 suits --reward equivalent-fuel)")
    p.add_argument("--update", choices=["executed", "literal"], default="executed",
                   help="Q update at the executed action, or the paper's literal Step 3")
    p.add_argument("--dtype", choices=["float32", "float64"])
    p.add_argument("--out", type=Path, help="run folder (default runs/CYCLE__LEARNERS__SEED__TIME)")
    p.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    p.add_argument("--checkpoint-every", type=positive_int, default=1, help="episodes between checkpoints")
    p.add_argument("--no-tensorboard", action="store_true")
    p.add_argument("--engine", choices=ENGINES, default="auto",
                   help="fused Numba kernel, general tensor pipeline (compiled: under torch.compile), "
                        "or auto (fused when possible)")
    _add_reward_arguments(p)
    _add_dqn_arguments(p)
    p.add_argument("--json", action="store_true", help="print the per-episode metrics of every run as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--device", help="torch device (default cpu)")
    p.add_argument("--force", action="store_true",
                   help="skip the memory preflight (the estimate of the arrays against the available memory)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("sweep", help="a study file's grid x seeds, trained as batches, with a summary table")
    p.add_argument("--config", required=True, type=Path, help="study file (.toml, .yaml)")
    p.add_argument("--out", type=Path, help="study folder (default runs/sweep__NAME)")
    p.add_argument("--backend", choices=["local", "ray"], default="local",
                   help="local: batches in this process; ray: shards on a Ray cluster (optional extra '.[ray]')")
    p.add_argument("--engine", choices=ENGINES, default="auto")
    p.add_argument("--episodes", type=positive_int, help="override every configuration's episodes")
    p.add_argument("--seeds", type=positive_int, help="use only the first N seeds")
    p.add_argument("--resume", action="store_true", help="continue the study in --out (finished shards are kept)")
    p.add_argument("--address", help="ray: the cluster's HOST:PORT (default: a private local instance on 127.0.0.1)")
    p.add_argument("--shard-runs", type=positive_int, help="ray: runs per shard (default: about 2 shards per slot)")
    p.add_argument("--cpus-per-shard", type=positive_int, help="ray: CPUs each shard asks for and uses (default 1)")
    p.add_argument("--gpus-per-shard", type=float, help="ray: GPUs each shard asks for; it then trains on its GPU "
                                                        "(default 0)")
    p.add_argument("--max-retries", type=nonnegative_int, help="ray: retries of a shard whose worker dies (default 3)")
    p.add_argument("--force", action="store_true",
                   help="skip the memory preflight (the estimate of the arrays against the available memory)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=lambda a: __import__("experiments.study", fromlist=["cmd_sweep"]).cmd_sweep(a))

    p = sub.add_parser("reproduce", help="the paper's experiments E1-E6, DP, and report.md "
                                         "(re-running into the same --out continues from its checkpoints)")
    p.add_argument("--quick", action="store_true", help="5 seeds x 30 episodes, coarse DP (about a minute)")
    p.add_argument("--out", type=Path, help="report folder (default runs/reproduce or runs/reproduce_quick)")
    p.add_argument("--engine", choices=ENGINES, default="auto")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("bench", help="throughput of every path, weight-study time, decision latency")
    p.add_argument("--runs", type=positive_int, nargs="+", help="batch sizes (default 1 64 1024 16384)")
    p.add_argument("--repeats", type=positive_int, default=3, help="timed repeats per figure (median)")
    p.add_argument("--compiled", action="store_true", help="also time the general pipeline under torch.compile")
    p.add_argument("--no-weight-study", action="store_true", help="skip the 225-run weight study timing")
    p.add_argument("--no-dqn", action="store_true", help="skip the DQN batch timing")
    p.add_argument("--device", help="torch device for the general pipeline (default cpu)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=lambda a: __import__("experiments.bench", fromlist=["cmd_bench"]).cmd_bench(a))

    p = sub.add_parser("schedules", help="E2E schedule values (and the paper's Fig. 7 as a PNG)")
    p.add_argument("--learner", action="append", help="repeatable; default exd, sbd, rbd")
    p.add_argument("--episodes", type=positive_int, default=125)
    p.add_argument("--plot", type=Path, help="save the trajectories to this PNG")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_schedules)

    p = sub.add_parser("cycles", help="summary (and plot) of drive cycles")
    p.add_argument("--cycle", action="append", help="repeatable; default all built-in cycles")
    p.add_argument("--plot", type=Path, help="save demand and speed of each cycle to this PNG")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_cycles)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(message)s")
        stdout, sys.stdout = sys.stdout, _NamedStdout(sys.stdout)
        try:
            rc = int(args.func(args) or 0)
            sys.stdout.flush()  # a full disk or a closed pipe on stdout shows here, not at the interpreter's exit
        finally:
            sys.stdout = stdout
        return rc
    except (InputError, NumericalError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (`ems ... --json | head -c 10`): stop quietly, as Unix tools do
        _silence_stdout()
        return 141
    except OSError as exc:  # a full or read-only disk, a permission, a device: one line, never a traceback
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"error: {where}{exc.strerror or exc}", file=sys.stderr)
        if exc.filename == "stdout":
            _silence_stdout()
        return 2


class _NamedStdout:
    """stdout whose write errors name it (``error: stdout: No space left on device``); a closed pipe stays a
    :class:`BrokenPipeError`, which :func:`main` turns into a quiet exit."""

    def __init__(self, stream):
        self._stream = stream

    def _call(self, method, *args):
        try:
            return getattr(self._stream, method)(*args)
        except BrokenPipeError:
            raise
        except OSError as exc:
            raise OSError(exc.errno, exc.strerror, "stdout") from None

    def write(self, text):
        return self._call("write", text)

    def flush(self):
        return self._call("flush")

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _silence_stdout() -> None:
    """Point the process's stdout at /dev/null, so that the interpreter's own flush at exit cannot fail again
    (only when stdout is the process's own: a caller that replaced ``sys.stdout`` keeps its stream)."""
    if sys.stdout is not sys.__stdout__:
        return
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


if __name__ == "__main__":
    sys.exit(main())
