"""What each ``ems`` command does: one ``cmd_*`` function per command (the parser is :mod:`experiments.cli`).

A user mistake raises :class:`ems.errors.InputError`; :func:`experiments.cli.main` turns it into one
``error:`` line and exit 2.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

import ems.cycles
from ems.errors import InputError
from ems.simulate import simulate
from experiments.cli.controller_specs import equivalence_info, resolve_controller
from experiments.cli.vehicle_args import check_policy_vehicle, run_vehicle
from experiments.training.io import dumps as strict_dumps

log = logging.getLogger("ems")

SIMULATE_KEYS = ("oec_MJ", "charged_oec_MJ", "oec_soc_corrected_MJ", "oec_soc0_corrected_MJ", "fuel_L", "end_soc", "energy_efficiency", "traction_MJ",
                 "unmet_demand_kWh", "egu_surplus_kWh", "time_below_soc_ref_s", "engine_loss_MJ", "batt_loss_MJ",
                 "flagged_steps")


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


def _outputs(args, flags: dict[str, Path | None], inputs=()):
    """The command's user-named outputs, claimed before any work (:mod:`experiments.cli.outputs`)."""
    from experiments.cli.outputs import Outputs

    outputs = Outputs(overwrite=getattr(args, "overwrite", False), inputs=inputs)
    for flag, path in flags.items():
        if path is not None:
            outputs.claim(path, flag)
    return outputs


def cmd_simulate(args) -> int:
    from experiments.cli.outputs import input_file, policy_input

    device = _device(args.device)  # before a DP solve or a kernel compile: a bad flag answers at once
    outputs = _outputs(args, {"--plot": args.plot, "--trace": args.trace},
                       [("--cycle", input_file(args.cycle)), ("--controller", policy_input(args.controller))])
    params, vehicle = run_vehicle(args)
    cycle = ems.cycles.load(args.cycle, vehicle=params)
    controller = resolve_controller(args.controller, cycle, torch.tensor([args.soc0], dtype=torch.float64), params)
    params = check_policy_vehicle(controller, params, vehicle, args.allow_other_vehicle)
    result = simulate(cycle, controller, args.soc0, params=params, device=device,
                      record_traces=bool(args.plot or args.trace))
    row = result.metrics.row(0)
    out = {"vehicle": vehicle.name, "cycle": cycle.name, "soc0": args.soc0, "controller": controller.name,
           **{k: row[k] for k in SIMULATE_KEYS}, **equivalence_info(controller)}
    if args.plot:
        from experiments.analysis.plots import plot_simulation

        plot_simulation(result, cycle, args.plot, title=f"{cycle.name}, {controller.name}, SoC0 {args.soc0:g}",
                        soc_ref=params.supervisor.soc_ref, write=outputs.write)
        out["plot"] = str(args.plot)
    if args.trace:
        from experiments.cli.trace import trace_columns, write_trace

        try:
            write_trace(args.trace, trace_columns(result, params.egu.kw_per_L_per_h), write=outputs.write)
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
    params, vehicle = run_vehicle(args)
    cycles = [ems.cycles.load(c, vehicle=params) for c in (args.cycle or list(ems.cycles.BUILTIN_CYCLES))]
    socs = args.soc0 or [0.3, 0.5, 0.7]
    specs = args.controller or ["thermostat"]
    device = _device(args.device)
    soc_t = torch.tensor(socs, dtype=torch.float64)
    rows = []
    for cycle in cycles:
        dp_oec, dp_charged = {}, {}
        for spec in specs:
            controller = resolve_controller(spec, cycle, soc_t, params)
            run_params = check_policy_vehicle(controller, params, vehicle, args.allow_other_vehicle)
            res = simulate(cycle, controller, soc_t, params=run_params, device=device, record_traces=False)
            info = equivalence_info(controller)
            for i, (soc0, m) in enumerate(zip(socs, res.metrics.rows())):
                if spec.startswith("dp"):
                    dp_oec[soc0], dp_charged[soc0] = m["oec_MJ"], m["charged_oec_MJ"]
                extra = {k: (v[i] if isinstance(v, list) and len(v) == len(socs) else v) for k, v in info.items()}
                rows.append({"cycle": cycle.name, "soc0": soc0, "controller": controller.name, **m, **extra})
        for r in rows:
            if r["cycle"] == cycle.name and r["soc0"] in dp_oec:
                r["oec_pct_of_dp"] = 100.0 * r["oec_MJ"] / dp_oec[r["soc0"]]
                r["charged_pct_of_dp"] = 100.0 * r["charged_oec_MJ"] / dp_charged[r["soc0"]]
    if args.json:
        print(strict_dumps(rows))
    else:
        print(markdown_table(rows))
    return 0


def markdown_table(rows: list[dict]) -> str:
    """``ems compare``'s table, one row per cycle, SoC0 and controller (with the % of DP where DP ran)."""
    from experiments.analysis.tables import md_table

    with_dp = any("oec_pct_of_dp" in r for r in rows)
    head = ["cycle", "SoC0", "controller", "OEC (MJ)", "OEC SoC-corr. (MJ)", "fuel (L)", "efficiency (%)",
            "end SoC (%)", "unmet (kWh)", "charged OEC (MJ)"] + (["OEC % of DP", "charged % of DP"] if with_dp else [])
    cells = []
    for r in rows:
        row = [r["cycle"], f"{100 * r['soc0']:.0f} %", r["controller"], f"{r['oec_MJ']:.1f}",
               f"{r['oec_soc_corrected_MJ']:.1f}", f"{r['fuel_L']:.2f}", f"{100 * r['energy_efficiency']:.2f}",
               f"{100 * r['end_soc']:.2f}", f"{r['unmet_demand_kWh']:.2f}", f"{r['charged_oec_MJ']:.1f}"]
        if with_dp:
            row += ([f"{r['oec_pct_of_dp']:.1f}", f"{r['charged_pct_of_dp']:.2f}"] if "oec_pct_of_dp" in r
                    else [None, None])
        cells.append(row)
    return md_table(head, cells)


def cmd_cycles(args) -> int:
    from experiments.cli.outputs import input_file

    outputs = _outputs(args, {"--plot": args.plot}, [("--cycle", input_file(c)) for c in args.cycle or ()])
    params, vehicle = run_vehicle(args)
    # every named cycle, those above the vehicle's demand cap too (marked: the vehicle cannot drive them)
    cycles = [ems.cycles.load(c, vehicle=params, refuse_over_cap=False)
              for c in (args.cycle or list(ems.cycles.available()))]
    cap_kw = params.supervisor.max_demand_kw
    rows = [{"vehicle": vehicle.name, "cycle": c.name, "duration_s": c.duration_s,
             "demand_MJ": round(c.demand_energy_MJ, 2),
             "peak_kw": round(float(c.power_demand_kw.max()), 1), "distance_km": round(c.distance_km, 2),
             "peak_speed_kmh": round(3.6 * float(c.speed_mps.max()), 1) if c.speed_mps is not None else None,
             "within_cap": bool(c.power_demand_kw.max() <= cap_kw)}
            for c in cycles]
    if args.plot:
        from experiments.analysis.plots import plot_cycles

        plot_cycles(cycles, args.plot, write=outputs.write)
    if args.json:
        print(strict_dumps(rows))
    else:
        from experiments.analysis.tables import md_table

        cells = []
        for r in rows:
            speed = "" if r["peak_speed_kmh"] is None else f"{r['peak_speed_kmh']:.0f}"
            over = "" if r["within_cap"] else f" (above the {cap_kw:g} kW cap)"
            cells.append([r["cycle"], f"{r['duration_s'] / 60:.0f}", f"{r['distance_km']:.1f}", speed,
                          f"{r['demand_MJ']:.1f}", f"{r['peak_kw']:.0f}{over}"])
        print(md_table(["cycle", "duration (min)", "distance (km)", "peak speed (km/h)", "demand (MJ)", "peak (kW)"],
                       cells))
    return 0


def train_config(args):
    """The configuration of ``ems train``: the ``--config`` file's fields, then the flags given (each field
    declared once in :mod:`experiments.training.config`, its flag generated from the declaration)."""
    from agents.learner_kinds import LearnerKind, parse_learners
    from experiments.training.config import DECLARED, TrainConfig
    from experiments.training.fields import flag_of, given

    fields = {}
    source = None
    if args.config is not None:
        from experiments.sweeps.study import load_train_config

        fields, source = load_train_config(args.config), str(args.config)
    flags = given(args, DECLARED)
    learners = flags.get("learners") or fields.get("learners") or ("exd",)
    learners = (learners,) if isinstance(learners, str) else tuple(learners)  # a file may give one name as text
    if len(learners) == 1 and ("lam" in flags or "mu" in flags):
        raise InputError("--lam and --mu combine two or more learners; give a second --learner", field="--lam")
    declared = {f.name: f for f in DECLARED}
    specs = parse_learners(n for n in learners if isinstance(n, str))  # anything else: TrainConfig says why below
    for name in flags:
        if name.startswith("dqn_") and all(spec.kind is not LearnerKind.DQN for spec in specs):
            raise InputError("applies to DQN learners only; add --learner dqn", field=flag_of(declared[name]))
    fields.update(flags)
    try:
        if source is not None:
            return TrainConfig.from_dict(fields, source=source)
        return TrainConfig(**fields)
    except InputError as exc:
        if exc.field in flags:  # a value given on the command line: name its flag
            raise InputError(exc.message, field=flag_of(declared[exc.field])) from None
        raise


def cmd_train(args) -> int:
    from experiments.training import dump_json, summary_lines, train

    config = train_config(args)
    device = _device(args.device)
    import ems.vehicles

    ems.cycles.load(config.cycle, vehicle=ems.vehicles.load(config.vehicle)[0])  # fail early: bad vehicle or cycle
    out = args.out
    if out is None:
        import time as _time

        out = Path("runs") / f"{Path(config.cycle).stem}__{'+'.join(config.learners).replace(':', '')}__" \
                             f"{args.seed}__{int(_time.time())}"
    if args.resume:
        from experiments.training.run_folder import require_run_folder

        require_run_folder(args.out)
    from experiments.training.preflight import check_training

    check_training([(config, args.runs)], force=args.force)
    seeds = [args.seed + i for i in range(args.runs)]
    result = train([config] * args.runs, seeds, out, resume=args.resume, device=device,
                   progress=not args.quiet and not args.json, checkpoint_every=args.checkpoint_every,
                   tensorboard=not args.no_tensorboard, engine=args.engine, tb_per_run=args.tb_per_run,
                   input_files=[("config file", args.config)] if args.config is not None else ())
    if args.json:
        print(dump_json(result))
    else:
        print("\n".join(summary_lines(result)))
        print(f"  output: {out} (policy: {out / 'policy.pt'}, TensorBoard: {out / 'tb'})")
    return 0


def cmd_sweep(args) -> int:
    from experiments.sweeps.study import batch_groups, load_study, run_study, summary_rows, write_sweep_outputs
    from experiments.training import RunLock

    study = load_study(args.config)
    if args.episodes or args.seeds:
        study = study.with_budget(args.episodes, args.seeds)
    out = Path(args.out) if args.out else Path("runs") / f"sweep__{study.name}"
    ray_options = {"address": None, "shard_runs": None, "cpus_per_shard": 1, "gpus_per_shard": 0.0, "max_retries": 3}
    given = {k: getattr(args, k) for k in ray_options if getattr(args, k, None) is not None}
    if args.backend != "ray" and given:
        raise InputError("applies to --backend ray only", field="--" + next(iter(given)).replace("_", "-"))
    progress = not args.quiet and not args.json
    if args.resume:
        from experiments.training.run_folder import require_run_folder

        require_run_folder(out, kind="sweep")
    if args.backend != "ray":  # Ray shards are sized and placed by the cluster
        from experiments.training.preflight import check_training

        check_training([(study.configs[g[0]], len(g) * len(study.seeds)) for g in batch_groups(study.configs)],
                       force=args.force, runs_flag="runs (configurations x seeds)", episodes_flag="episodes")
    with RunLock(out, kind="sweep"):
        if args.backend == "ray":
            from experiments.sweeps.ray_backend import run_study_ray

            results = run_study_ray(study, out, engine=args.engine, progress=progress, resume=args.resume,
                                    **{**ray_options, **given})
        else:
            results = run_study(study, out, engine=args.engine, progress=progress, resume=args.resume)
        write_sweep_outputs(study, results, out)
    if args.json:
        print(strict_dumps({"study": study.name, "summary": summary_rows(results)}))
    else:
        print((out / "summary.md").read_text())
    return 0


def cmd_reproduce(args) -> int:
    from experiments.paper.reproduce import reproduce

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

    outputs = _outputs(args, {"--plot": args.plot})
    names = args.learner or ["exd", "sbd", "rbd"]
    specs = [ScheduleSpec.parse(n) for n in names]
    from ems.resources import Need, require

    # Python lists of floats: about 100 bytes per episode and learner once the JSON text is counted
    require([Need("the schedule table", 100.0 * args.episodes * (len(specs) + 1), f"--episodes {args.episodes}")],
            force_flag=None)
    episodes = list(range(1, args.episodes + 1))
    table = {s.label: [s.value_at(k) for k in episodes] for s in specs}
    if args.plot:
        from experiments.analysis.plots import plot_schedules

        plot_schedules(episodes, table, args.plot, write=outputs.write)
    if args.json:
        print(strict_dumps({"episodes": episodes, "theta": table}))
    else:
        from experiments.analysis.tables import md_table

        marks = [k for k in (1, 10, 20, 40, 60, 80, 100, 125) if k <= args.episodes]
        print(md_table(["K", *table], [[k, *(f"{table[n][k - 1]:.4g}" for n in table)] for k in marks]))
    return 0


def cmd_export(args) -> int:
    from experiments.export.policy import export_policy

    files = [str(f) for f in export_policy(args.policy, args.out, args.format, overwrite=args.overwrite)]
    print(strict_dumps({"policy": args.policy, "files": files}) if args.json else "\n".join(files))
    return 0


def cmd_bench(args) -> int:
    from experiments.speed.bench import RUNS, format_table, run_bench

    runs = tuple(args.runs) if args.runs else RUNS
    res = run_bench(runs=runs, repeats=args.repeats, compiled=args.compiled, device=args.device,
                    weight_study=not args.no_weight_study, dqn=not getattr(args, "no_dqn", False))
    print(strict_dumps(res) if args.json else format_table(res))
    return 0
