"""``ems export``: one run of a trained policy for use outside Python.

A tabular policy becomes its greedy decision per state, the deterministic LAMs (maximum, weighted) folded
in: a CSV table or a C header (bin edges, ``egu_level[power_bin][soc_bin]``, a lookup) with an example
driver. The random LAM draws per step, so the header keeps each learner's table, the threshold and the
run's seed, and draws ``Y`` with :mod:`agents.rng`'s hash. A DQN policy becomes an ONNX graph (built with
``onnx.helper``, no ``torch.onnx``): raw state in, Q-values and the greedy EGU level out. Twins of
``StateGrid.index`` + ``agents.lam.combine`` and of ``DQNLearners.features`` + ``q_values``, tested
against them on every step of ``tow2``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from agents import rng
from agents.lam import LamMethod, combine
from agents.policy import GREEDY_EPISODE, TabularEnsemblePolicy, policy_path
from ems.errors import InputError
from experiments.export.c_text import c_comment, c_example, c_identifier, check_header_name, reference_text
from envs.spaces import StateGrid

FORMATS = ("csv", "c", "onnx")
SUFFIXES = {"csv": ".csv", "c": ".h", "onnx": ".onnx"}
ONNX_OPSET = 17  # [decision] ReduceMax still takes its axes as an attribute; onnxruntime >= 1.13 runs it
_num = "{:.12g}".format  # bin edges and powers in the CSV and the header's comments


@dataclass(frozen=True)
class PolicyTable:
    """The greedy decision of one run of a tabular policy over its grid's states (index order of
    :meth:`StateGrid.index`)."""

    grid: StateGrid
    dtype: torch.dtype  # the tables' float type: the state is binned in it
    levels_kw: Tensor  # [A] EGU power of each level
    learner_levels: Tensor  # [L, S] each learner's greedy level
    egu_level: Tensor | None  # [S] the executed level; None for the random LAM over several learners
    lam: str
    threshold: float  # random LAM: learner A when Y >= T
    seed: int
    learners: tuple[str, ...]
    source: str
    run: int
    vehicle: str = "tractor"  # the vehicle it was trained for: its demand axis and EGU levels are that one's
    reference: str = ""  # how the caller computes the soc_reference input (reference_text)


@torch.no_grad()
def policy_table(pol: TabularEnsemblePolicy, run: int, source: str = "policy") -> PolicyTable:
    """Run ``run``'s greedy decision in every state, combined by its LAM as the policy does per step."""
    n_states = pol.grid.n_states
    q = pol.q[run]  # [L, S, A]
    greedy = q.argmax(-1)  # [L, S]
    values = q.gather(-1, greedy.unsqueeze(-1)).squeeze(-1)
    method = int(pol.lam_method[run])
    random = method == int(LamMethod.RANDOM) and q.shape[0] > 1
    rows = lambda t: t.expand(n_states, *t.shape)  # noqa: E731 - the run's LAM settings, one row per state
    executed = None if random else combine(rows(pol.lam_method[run]), greedy.T, values.T, pol.levels_kw,
                                           rows(pol.weights[run]), rows(pol.threshold[run]),
                                           torch.zeros(n_states, dtype=torch.float64))
    return PolicyTable(grid=pol.grid, dtype=pol.q.dtype, levels_kw=pol.levels_kw.cpu(), learner_levels=greedy.cpu(),
                       egu_level=None if executed is None else executed.cpu(), lam=LamMethod(method).name.lower(),
                       threshold=float(pol.threshold[run]), seed=int(pol.seeds[run]),
                       learners=tuple(pol.learners), source=source, run=run, vehicle=vehicle_label(pol),
                       reference=reference_text(pol.vehicle_params))


def vehicle_label(pol) -> str:
    """``NAME (sha256 PREFIX)`` of the vehicle a loaded policy was trained for."""
    v = pol.vehicle or {"name": "tractor", "sha256": "?"}
    return f"{v.get('name', '?')} (sha256 {str(v.get('sha256', '?'))[:16]})"


def _edges(lo: float, hi: float, n: int) -> list[float]:
    """Nominal bin edges: the lookup bins by formula, so a value exactly at an edge may round either way."""
    return [lo + (hi - lo) * i / n for i in range(n + 1)]


def table_csv(t: PolicyTable) -> str:
    """One row per state: its bins and their nominal ranges (units in the names), the executed EGU level
    (index and kW) and, for an ensemble, each learner's greedy level; a random LAM's rows carry its
    threshold and seed instead of an executed level. A row's bins undo the state's layout in
    :meth:`StateGrid.index` (a copy of it, checked in ``tests/test_copies.py``)."""
    g = t.grid
    soc_name = "soc" if g.soc_feature == "soc" else "soc_deviation"
    p_edges, s_edges, t_edges = (_edges(g.power_min_kw, g.power_max_kw, g.power_bins), _edges(*g.soc_axis, g.soc_bins),
                                 _edges(0.0, 1.0, g.time_bins))
    n_learners = t.learner_levels.shape[0]
    head = ["state", "power_bin", "power_demand_from_kw", "power_demand_to_kw", "soc_bin", f"{soc_name}_from",
            f"{soc_name}_to"]
    head += ["time_bin", "progress_from", "progress_to"] if g.time_bins > 1 else []
    head += ["egu_level", "egu_power_kw"] if t.egu_level is not None else []
    head += [f"learner{i}_egu_level" for i in range(n_learners)] if n_learners > 1 else []
    head += ["random_lam_threshold", "random_lam_seed"] if t.egu_level is None else []
    lines = [",".join(head)]
    levels, by_learner = t.levels_kw.tolist(), t.learner_levels.T.tolist()
    executed = t.egu_level.tolist() if t.egu_level is not None else None
    for s in range(g.n_states):
        (pb, sb), tb = divmod(s // g.time_bins, g.soc_bins), s % g.time_bins
        row = [s, pb, _num(p_edges[pb]), _num(p_edges[pb + 1]), sb, _num(s_edges[sb]), _num(s_edges[sb + 1])]
        row += [tb, _num(t_edges[tb]), _num(t_edges[tb + 1])] if g.time_bins > 1 else []
        row += [executed[s], _num(levels[executed[s]])] if executed is not None else []
        row += by_learner[s] if n_learners > 1 else []
        row += [repr(t.threshold), t.seed] if executed is None else []
        lines.append(",".join(str(v) for v in row))
    return "\n".join(lines) + "\n"


def _c_real(x: float, dtype: torch.dtype) -> str:
    """``x`` rounded to ``dtype`` as an exact C99 hexadecimal literal."""
    exact = torch.tensor(x, dtype=dtype).item()
    return exact.hex() + ("f" if dtype == torch.float32 else "") + f" /* {exact:.9g} */"


def _c_array(values, indent: int = 1) -> str:
    if not isinstance(values[0], list):
        return "{" + ", ".join(str(v) for v in values) + "}"
    pad = "    " * indent
    return "{\n" + ",\n".join(pad + _c_array(v, indent + 1) for v in values) + "\n" + "    " * (indent - 1) + "}"


def table_c_header(t: PolicyTable, guard: str) -> str:
    """A self-contained C99 header: the bins, the table(s), ``ems_policy_level`` (and the random LAM's draw).

    Copies in C (each comment names its original; ``tests/test_copies.py`` compiles and checks them):
    ``ems_policy_level`` of :meth:`StateGrid.index`, ``ems_mix32`` of ``agents.rng.mix32``, ``ems_lam_y`` of
    ``agents.rng.uniform``."""
    g, dt = t.grid, t.dtype
    if not 0.0 <= t.threshold <= 1.0:  # a policy file's check refuses it first; a NaN would print as `nan`
        raise InputError(f"the random LAM's threshold must be a number in [0, 1], got {t.threshold!r}",
                         source=t.source)
    lo, hi = g.soc_axis
    deviation = g.soc_feature == "deviation"
    n_learners = t.learner_levels.shape[0]
    random = t.egu_level is None
    shape = (g.power_bins, g.soc_bins) + ((g.time_bins,) if g.time_bins > 1 else ())
    dims = "[EMS_POWER_BINS][EMS_SOC_BINS]" + ("[EMS_TIME_BINS]" if g.time_bins > 1 else "")
    at = "[p][s]" + ("[t]" if g.time_bins > 1 else "")
    n_levels = t.levels_kw.numel()
    int_type = "uint8_t" if n_levels <= 1 << 8 else "uint16_t" if n_levels <= 1 << 16 else "int32_t"
    soc_what = "SoC deviation from the reward's SoC reference" if deviation else "SoC (fraction of capacity)"
    source, learners = c_comment(t.source), c_comment("+".join(t.learners))  # no */ to end the comment
    out = [f"""/* Greedy EGU decision of a trained tabular policy, generated by `ems export`: do not edit.
 * Source: {source}, run {t.run} (seed {t.seed}); learners {learners or "?"}, LAM {t.lam}.
 * Vehicle: {c_comment(t.vehicle)}: the demand axis and the EGU levels are this vehicle's.
 *
 * State: demand (kW) x {soc_what}{" x the cycle's time fraction" if g.time_bins > 1 else ""}.{
    chr(10) + " * soc_reference: " + c_comment(t.reference) if deviation else ""}
 * Each axis is binned as the Python policy bins it (envs.spaces.StateGrid.index), in the tables' float
 * type ems_real: bin = floor((x - low) * scale), a value below the range (or NaN) in bin 0, above it in
 * the last bin. The edge arrays are the nominal edges, for reading; the lookup uses the formula, so that a
 * value at an edge lands where Python puts it. Compile as C99 with float operations rounded to their type
 * (any SSE2 or ARM target; not x87) and -ffp-contract=off.
 */""", f"#ifndef {guard}\n#define {guard}\n\n#include <math.h>\n#include <stdint.h>\n",
           f"typedef {'float' if dt == torch.float32 else 'double'} ems_real;\n"]
    defines = {"POWER_BINS": g.power_bins, "SOC_BINS": g.soc_bins, "TIME_BINS": g.time_bins, "N_LEVELS": n_levels,
               "N_LEARNERS": n_learners, "SOC_AXIS_IS_DEVIATION": int(deviation),
               "POLICY_NEEDS_REFERENCE": f"{int(g.needs_reference)}  /* soc_reference and progress are read */",
               "LAM_RANDOM": f"{int(random)}\n", "POWER_LOW_KW": _c_real(g.power_min_kw, dt),
               "POWER_SCALE": _c_real(g.power_bins / (g.power_max_kw - g.power_min_kw), dt),
               "SOC_LOW": _c_real(lo, dt), "SOC_SCALE": _c_real(g.soc_bins / (hi - lo), dt) + "\n"}
    out += [f"#define EMS_{k} {v}" for k, v in defines.items()]
    listing = lambda xs, text: "{" + ", ".join(text(x) for x in xs) + "}"  # noqa: E731
    p_edges, s_edges = _edges(g.power_min_kw, g.power_max_kw, g.power_bins), _edges(lo, hi, g.soc_bins)
    out.append(f"""/* demand bin edges (kW) */
static const double ems_power_edges_kw[EMS_POWER_BINS + 1] = {listing(p_edges, _num)};
/* {soc_what} bin edges */
static const double ems_soc_edges[EMS_SOC_BINS + 1] = {listing(s_edges, _num)};
/* EGU power of each level (kW) */
static const ems_real ems_egu_kw[EMS_N_LEVELS] = {listing(t.levels_kw.tolist(), lambda x: _c_real(x, dt))};
""")
    if not random:
        out.append(f"/* the executed EGU level of every state */\nstatic const {int_type} egu_level{dims} = "
                   f"{_c_array(t.egu_level.reshape(shape).tolist())};\n")
    else:
        by_learner = _c_array(t.learner_levels.reshape(n_learners, *shape).tolist())
        out.append(f"""/* Random LAM: each learner's greedy level; the executed one is drawn per step as in Python, with
 * Y from the hash of (seed, episode {GREEDY_EPISODE}, step, purpose {int(rng.Purpose.LAM)}, lane 0) (agents.rng) */
static const {int_type} egu_level_by_learner[EMS_N_LEARNERS]{dims} = {by_learner};
#define EMS_LAM_THRESHOLD {float(t.threshold).hex()} /* T = {t.threshold:.9g}: learner A when Y >= T */
#define EMS_LAM_SEED {t.seed & rng.MASK32}u

/* agents.rng.mix32 (lowbias32) in uint32_t arithmetic */
static inline uint32_t ems_mix32(uint32_t x) {{
    x ^= x >> 16;
    x *= 0x{rng._C1:08x}u;
    x ^= x >> 15;
    x *= 0x{rng._C2:08x}u;
    return x ^ (x >> 16);
}}

/* the LAM's comparing variable Y in [0, 1) at step `step` of the cycle: agents.rng.uniform of the key above */
static inline double ems_lam_y(uint32_t step) {{
    const uint32_t golden = 0x{rng._GOLDEN:08x}u, key[4] = {{{GREEDY_EPISODE}u, step, {int(rng.Purpose.LAM)}u, 0u}};
    uint32_t h = ems_mix32(EMS_LAM_SEED + golden);
    for (int i = 0; i < 4; i++)
        h = ems_mix32((h ^ key[i]) + golden);
    return (double)(h >> 8) * (1.0 / 16777216.0);
}}
""")
    soc_x = "(ems_real)((ems_real)soc - (ems_real)soc_reference)" if deviation else "(ems_real)soc"
    time_line = ("    int t = ems_bin((ems_real)progress, 0, (ems_real)EMS_TIME_BINS, EMS_TIME_BINS);\n"
                 if g.time_bins > 1 else "    (void)progress;\n")
    ref_line = "" if deviation else "    (void)soc_reference;\n"
    if not random:
        pick = f"    (void)step;\n    return egu_level{at};"
    elif n_learners == 2:
        pick = f"    return egu_level_by_learner[ems_lam_y(step) >= EMS_LAM_THRESHOLD ? 0 : 1]{at};"
    else:
        pick = (f"    int i = (int)(ems_lam_y(step) * EMS_N_LEARNERS);\n"
                f"    return egu_level_by_learner[i > EMS_N_LEARNERS - 1 ? EMS_N_LEARNERS - 1 : i]{at};")
    out.append(f"""static inline int ems_bin(ems_real x, ems_real low, ems_real scale, int n) {{
    ems_real b = (ems_real)floor((ems_real)((ems_real)(x - low) * scale));
    if (!(b >= 0))
        return 0;
    return b > (ems_real)(n - 1) ? n - 1 : (int)b;
}}

/* The executed EGU level (an index into ems_egu_kw) at step `step` (from 0) of a cycle, in the state of
 * envs.spaces.StateGrid.index. soc_reference is read only with the deviation axis, progress only with time
 * bins, step only by the random LAM. */
static inline int ems_policy_level(double power_demand_kw, double soc, double soc_reference, double progress,
                                   uint32_t step) {{
    int p = ems_bin((ems_real)power_demand_kw, EMS_POWER_LOW_KW, EMS_POWER_SCALE, EMS_POWER_BINS);
    int s = ems_bin({soc_x}, EMS_SOC_LOW, EMS_SOC_SCALE, EMS_SOC_BINS);
{time_line}{ref_line}{pick}
}}

#endif /* {guard} */
""")
    return "\n".join(out)


@torch.no_grad()
def dqn_onnx(ctl, run: int, source: str = "policy") -> bytes:
    """Run ``run``'s greedy DQN ensemble as an ONNX model. Input ``state`` ``[N, F]`` float32, raw:
    ``power_demand_kw``, ``soc``, then ``soc_reference`` (deviation input) and ``progress`` (time input) where
    the policy has them; the graph normalises them as :meth:`~agents.dqn.learners.DQNLearners.features` does (a
    copy of :func:`agents.frozen.network_input`, checked in ``tests/test_copies.py``). Outputs:
    ``q_values`` ``[N, L, A]`` (unscaled), ``proposals`` ``[N, L]`` (each learner's greedy level),
    ``egu_level`` ``[N]`` (the LAM's choice) and ``egu_power_kw`` ``[N]``."""
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:
        raise InputError("ONNX export needs the onnx package (pip install -e '.[export]')", field="--format") from None
    agent = ctl.agent
    group, method = agent.groups[0], int(agent.lam_method[run])
    if len(agent.groups) != 1 or group.kind != "dqn":
        raise InputError("mixed tabular + DQN ensembles cannot be exported yet (ONNX takes all-DQN policies)",
                         source=source)
    if group.input != "features":
        raise InputError(f"a DQN with --dqn-input {group.input} cannot be exported yet (ONNX takes the "
                         "features input)", source=source)
    if agent.n_learners > 1 and method == int(LamMethod.RANDOM):
        raise InputError("the random LAM draws per step; ONNX exports deterministic ensembles only (maximum, "
                         "weighted)", source=source)
    f32 = lambda x: torch.tensor(x, dtype=torch.float32).numpy()  # noqa: E731
    nodes, inits = [], []

    def const(value) -> str:
        name = f"c{len(inits)}"
        inits.append(numpy_helper.from_array(value if hasattr(value, "dtype") else f32(value), name))
        return name

    def op(kind: str, *inputs: str, out: str | None = None, **attrs) -> str:
        out = out or f"{kind.lower()}{len(nodes)}"
        nodes.append(helper.make_node(kind, list(inputs), [out], **attrs))
        return out

    column = lambda k: op("Gather", "state", const(torch.tensor([k]).numpy()), axis=1)  # noqa: E731 - [N, 1]
    lo, hi = group.soc_range
    names = ["power_demand_kw", "soc"] + [{"deviation": "soc_reference", "progress": "progress"}[x]
                                          for x in group.extra_inputs]
    soc = column(1)
    cols = [op("Div", column(0), const(group.demand_scale_kw)), op("Div", op("Sub", soc, const(lo)), const(hi - lo))]
    for x in group.extra_inputs:
        k = names.index("soc_reference" if x == "deviation" else "progress")
        cols.append(op("Div", op("Sub", soc, column(k)), const(group.deviation_range)) if x == "deviation"
                    else column(k))
    features = op("Concat", *cols, axis=1)
    greedy, values, q_all = [], [], []
    for layers in group.members:  # FrozenDQN.q_values: ReLU between the layers
        h = features
        for j, (weight, bias) in enumerate(layers):
            h = op("MatMul", h, const(weight[run].cpu().T.contiguous().numpy()))
            if bias is not None:
                h = op("Add", h, const(bias[run].cpu().numpy()))
            if j < len(layers) - 1:
                h = op("Relu", h)
        q = op("Div", h, const(group.reward_scale))  # [N, A], unscaled as DQNLearners.q_values
        greedy.append(op("ArgMax", q, axis=1, keepdims=1))  # the first maximum, as torch's max
        values.append(op("ReduceMax", q, axes=[1], keepdims=1))
        q_all.append(op("Unsqueeze", q, const(torch.tensor([1]).numpy())))
    levels = const(agent.levels_kw.detach().cpu().to(torch.float32).numpy())
    proposals = op("Concat", *greedy, axis=1, out="proposals")
    if len(greedy) == 1:
        chosen = greedy[0]
    elif method == int(LamMethod.MAXIMUM):
        chosen = op("GatherElements", proposals, op("ArgMax", op("Concat", *values, axis=1), axis=1, keepdims=1),
                    axis=1)
    else:  # weighted: sum_i w_i P(a_i), learner by learner, snapped to the nearest level (the lower on a tie)
        w = agent.weights[run].detach().cpu().to(torch.float32).tolist()
        power = op("Mul", op("Gather", levels, greedy[0]), const(w[0]))
        for a, wi in zip(greedy[1:], w[1:]):
            power = op("Add", power, op("Mul", op("Gather", levels, a), const(wi)))
        chosen = op("ArgMin", op("Abs", op("Sub", power, levels)), axis=1, keepdims=1)
    op("Gather", levels, op("Squeeze", chosen, const(torch.tensor([1]).numpy()), out="egu_level"), out="egu_power_kw")
    op("Concat", *q_all, axis=1, out="q_values")
    outputs = {"egu_level": (TensorProto.INT64, ["N"]), "egu_power_kw": (TensorProto.FLOAT, ["N"]),
               "proposals": (TensorProto.INT64, ["N", len(greedy)]),
               "q_values": (TensorProto.FLOAT, ["N", len(greedy), agent.n_actions])}
    graph = helper.make_graph(nodes, "ems_dqn_policy",
                              [helper.make_tensor_value_info("state", TensorProto.FLOAT, ["N", len(names)])],
                              [helper.make_tensor_value_info(k, *v) for k, v in outputs.items()], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", ONNX_OPSET)], producer_name="ems export")
    model.ir_version = 8  # the IR of opset 17, so that older runtimes load it too
    model.doc_string = (f"Greedy DQN policy of {source}, run {run}. Input state [N, {len(names)}] float32: "
                        f"{', '.join(names)} (raw, normalised inside).")
    helper.set_model_props(model, {"ems.inputs": ",".join(names), "ems.run": str(run), "ems.source": source,
                                   "ems.seed": str(int(ctl.seeds[run])), "ems.lam": LamMethod(method).name.lower(),
                                   "ems.learners": "+".join(ctl.learners), "ems.vehicle": vehicle_label(ctl),
                                   "ems.levels_kw": ",".join(repr(x) for x in agent.levels_kw.tolist()),
                                   "ems.soc_reference": reference_text(ctl.vehicle_params)})
    onnx.checker.check_model(model)
    return model.SerializeToString()


def output_path(out: Path, fmt: str | None) -> tuple[Path, str]:
    """The file to write and the format: ``fmt``, or the one ``out``'s suffix names; a folder gets
    ``policy.csv``, ``policy.h`` or ``policy.onnx``."""
    out = Path(out)
    fmt = fmt or {v: k for k, v in SUFFIXES.items()}.get(out.suffix.lower())
    if fmt is None:
        raise InputError(f"cannot tell the format from {out.name!r}; give --format csv, c or onnx (or name the "
                         "file .csv, .h or .onnx)", field="--format")
    if fmt not in FORMATS:
        raise InputError(f"unknown format {fmt!r}; expected csv, c or onnx", field="--format")
    if out.exists() and not (out.is_dir() or out.is_file()):  # a device or a FIFO: never renamed over
        raise InputError("is not a regular file or a folder", source=str(out), field="--out")
    return (out / f"policy{SUFFIXES[fmt]}" if out.is_dir() else out), fmt


def export_policy(spec: str, out: Path, fmt: str | None = None, overwrite: bool = False) -> list[Path]:
    """Write run ``RUN`` of the policy ``PATH[@RUN]`` as ``fmt`` to ``out``; returns the files written.

    The files are claimed first (:class:`experiments.cli.outputs.Outputs`): never the policy itself, a device or
    a link's place, nor an existing file without ``overwrite``."""
    from experiments.cli.outputs import Outputs, input_file
    from experiments.training import load_policy_file

    path, fmt = output_path(out, fmt)
    example = path.with_name(f"{path.stem}_example.c") if fmt == "c" else None
    if example is not None:
        check_header_name(path)
    outputs = Outputs(overwrite=overwrite, inputs=[("POLICY", input_file(spec, policy=True))])
    for target in (path, example):
        if target is not None:
            outputs.claim(target, "--out")
    try:
        pol = load_policy_file(spec)
    except InputError as exc:
        if exc.field != "--controller":
            raise
        raise InputError(exc.message.replace("policy:PATH@RUN", "PATH@RUN"), field="POLICY") from None
    source = str(policy_path(spec)[0])
    tabular = isinstance(pol, TabularEnsemblePolicy)
    if fmt == "onnx" and tabular:
        raise InputError("a tabular policy is a lookup table: export it with --format csv or --format c",
                         source=source)
    if fmt != "onnx" and not tabular:
        raise InputError("a policy with neural (DQN) learners is a network, not a table: export it with "
                         "--format onnx", source=source)
    if fmt == "onnx":
        files = {path: dqn_onnx(pol, pol.run, source)}
    else:
        table = policy_table(pol, pol.run, source)
        if fmt == "csv":
            files = {path: table_csv(table)}
        else:
            guard = "EMS_POLICY_" + c_identifier(path.stem).upper() + "_H"
            files = {path: table_c_header(table, guard), example: c_example(path.name, example.name)}
    for target, data in files.items():
        try:
            outputs.write(target, data)
        except OSError as exc:
            raise InputError(f"cannot write the export ({exc.strerror or exc.__class__.__name__})",
                             source=str(target), field="--out") from None
    return list(files)
