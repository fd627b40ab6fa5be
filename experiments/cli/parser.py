"""The ``ems`` parser: every command, its flags and their help (each command's work is in
:mod:`experiments.cli.commands`, the entry point :func:`experiments.cli.main`).

Built from light modules only (no torch, TorchRL, Numba or NumPy): ``--help``, ``--version`` and a usage error
answer at once, and a command imports what it needs when it runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ems.errors import InputError
from experiments.cli.vehicle_args import add_vehicle_flags
from experiments.training.config import ENGINES

COMMANDS = ("cmd_bench", "cmd_compare", "cmd_cycles", "cmd_export", "cmd_reproduce", "cmd_schedules", "cmd_simulate",
            "cmd_sweep", "cmd_train")


def _command(name: str):
    """``args.func``: the command ``name`` of :mod:`experiments.cli.commands`, imported when it runs."""
    def run(args):
        import experiments.cli.commands

        return getattr(experiments.cli.commands, name)(args)

    run.__name__ = run.__qualname__ = name
    return run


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


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ems-ensemble-rl")
    except PackageNotFoundError:  # a source checkout that was never installed
        return "unknown (not installed)"


_WRITES = (": atomically, through a symlink to its regular file, never over a device, a folder, an input of the "
           "command or another of its outputs, and over an existing file only with --overwrite.")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ems", description="Ensemble RL energy management of a series-hybrid towing tractor.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress messages")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("simulate", help="run one controller over one cycle",
                       description="Run one controller over one cycle and print its metrics. Writes only the "
                                   "files named by --plot (PNG) and --trace (CSV or Parquet)" + _WRITES)
    p.add_argument("--cycle", default="tow1", help="built-in cycle name (tow1..tow4) or CSV path")
    p.add_argument("--soc0", type=probability, default=0.5, help="initial SoC in [0, 1]")
    p.add_argument("--controller", default="thermostat",
                   help="thermostat[:LOW,HIGH[,KW]] | follower[:LOW,HIGH] | constant:KW | dp[:GRID_STEP] | "
                        "ecms[:TARGET_SOC] | ecms-fixed:S | ecms-adaptive[:S0,K[,budget[=SHARE]]] | "
                        "ecms-budget[:PRIOR_KW,SAFETY[,lowest]][,planned[=KWH[:PEAK_KWH]]] | policy:PATH[@RUN]")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", type=Path, help="save power-flow and SoC traces to this PNG")
    p.add_argument("--trace", type=Path, help="write every step (time, demand, SoC, EGU and battery power and "
                   "current, fuel rate, losses, flags) to this CSV (or .parquet, with pyarrow)")
    p.add_argument("--device", help="torch device (default cpu)")
    p.add_argument("--overwrite", action="store_true", help="replace files named by --plot and --trace that already exist "
                   "(never an input of the command, a device or a folder)")
    add_vehicle_flags(p)
    p.set_defaults(func=_command("cmd_simulate"))

    p = sub.add_parser("compare", help="table of controllers x cycles x initial SoCs")
    p.add_argument("--cycle", action="append", help="repeatable; default all built-in cycles")
    p.add_argument("--soc0", action="append", type=probability, help="repeatable; default 0.3, 0.5, 0.7")
    p.add_argument("--controller", action="append", help="repeatable; default thermostat")
    p.add_argument("--json", action="store_true", help="print a JSON list of rows")
    p.add_argument("--device", help="torch device (default cpu)")
    add_vehicle_flags(p)
    p.set_defaults(func=_command("cmd_compare"))

    p = sub.add_parser("train", help="train tabular or DQN learners (optionally a LAM ensemble), many runs at once",
                       description="Train tabular Q-learners, DQN learners or a LAM ensemble of them, many runs "
                                   "at once. Every configuration field has a flag (generated from its declaration "
                                   "in experiments/training/config.py); --config reads them from a file.")
    p.add_argument("--config", type=Path, help="TOML or YAML file of configuration fields: a flat table, or a study "
                                               "file's [base] table; flags given override it")
    p.add_argument("--runs", type=positive_int, default=1, help="independent runs; run i uses seed S + i (default 1)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed S of run 0 (default 0)")
    p.add_argument("--out", type=Path, help="run folder (default runs/CYCLE__LEARNERS__SEED__TIME)")
    p.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    p.add_argument("--checkpoint-every", type=positive_int, default=1, help="episodes between checkpoints (default 1)")
    p.add_argument("--no-tensorboard", action="store_true")
    p.add_argument("--tb-per-run", action="store_true", help="TensorBoard: one curve per run as well (opt-in)")
    p.add_argument("--engine", choices=ENGINES, default="auto",
                   help="fused Numba kernel (tabular, or with DQN learners the fused DQN kernel), general tensor "
                        "pipeline (compiled: under torch.compile), or auto (fused when possible; default)")
    p.add_argument("--json", action="store_true", help="print the per-episode metrics of every run as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--device", help="torch device (default cpu)")
    p.add_argument("--force", action="store_true",
                   help="skip the memory preflight (the estimate of the arrays against the available memory)")
    from experiments.training.config import DECLARED
    from experiments.training.fields import add_arguments

    add_arguments(p, DECLARED)
    p.set_defaults(func=_command("cmd_train"))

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
    p.set_defaults(func=_command("cmd_sweep"))

    p = sub.add_parser("reproduce", help="the paper's experiments E1-E6, DP, and report.md "
                                         "(re-running into the same --out continues from its checkpoints)")
    p.add_argument("--quick", action="store_true", help="5 seeds x 30 episodes, coarse DP (about a minute)")
    p.add_argument("--out", type=Path, help="report folder (default runs/reproduce or runs/reproduce_quick)")
    p.add_argument("--engine", choices=ENGINES, default="auto")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_command("cmd_reproduce"))

    p = sub.add_parser("bench", help="throughput of every path, weight-study time, decision latency")
    p.add_argument("--runs", type=positive_int, nargs="+", help="batch sizes (default 1 64 1024 16384)")
    p.add_argument("--repeats", type=positive_int, default=3, help="timed repeats per figure (median)")
    p.add_argument("--compiled", action="store_true", help="also time the general pipeline under torch.compile")
    p.add_argument("--no-weight-study", action="store_true", help="skip the 225-run weight study timing")
    p.add_argument("--no-dqn", action="store_true", help="skip the DQN batch timing")
    p.add_argument("--device", help="torch device for the general pipeline (default cpu)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_command("cmd_bench"))

    p = sub.add_parser("schedules", help="E2E schedule values (and the paper's Fig. 7 as a PNG)",
                       description="Print E2E schedule values. Writes only the PNG named by --plot" + _WRITES)
    p.add_argument("--learner", action="append", help="repeatable; default exd, sbd, rbd")
    p.add_argument("--episodes", type=positive_int, default=125)
    p.add_argument("--plot", type=Path, help="save the trajectories to this PNG")
    p.add_argument("--json", action="store_true")
    p.add_argument("--overwrite", action="store_true", help="replace files named by --plot that already exist "
                   "(never an input of the command, a device or a folder)")
    p.set_defaults(func=_command("cmd_schedules"))

    p = sub.add_parser("cycles", help="summary (and plot) of drive cycles",
                       description="Print a summary of drive cycles. Writes only the PNG named by --plot" + _WRITES)
    p.add_argument("--cycle", action="append", help="repeatable; default all built-in cycles")
    p.add_argument("--plot", type=Path, help="save demand and speed of each cycle to this PNG")
    p.add_argument("--json", action="store_true")
    p.add_argument("--overwrite", action="store_true", help="replace files named by --plot that already exist "
                   "(never an input of the command, a device or a folder)")
    add_vehicle_flags(p, policies=False)
    p.set_defaults(func=_command("cmd_cycles"))

    p = sub.add_parser("export", help="one run of a trained policy for use outside Python: CSV or C lookup table "
                                      "(tabular), ONNX (DQN)",
                       description="Export one run of a trained policy. Writes only --out (and, for C, "
                                   "NAME_example.c beside NAME.h)" + _WRITES)
    p.add_argument("policy", help="PATH[@RUN]: a policy.pt or its training folder, as in --controller policy:")
    p.add_argument("--format", choices=["csv", "c", "onnx"], help="default: from --out's suffix (.csv, .h, .onnx)")
    p.add_argument("--out", type=Path, required=True,
                   help="file to write (in a folder: policy.csv, policy.h or policy.onnx); c also writes "
                        "NAME_example.c beside NAME.h")
    p.add_argument("--json", action="store_true", help="print the files written as JSON")
    p.add_argument("--overwrite", action="store_true", help="replace files named by --out that already exist "
                   "(never an input of the command, a device or a folder)")
    p.set_defaults(func=_command("cmd_export"))
    return parser
