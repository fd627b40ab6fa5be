"""``ems export``: the CSV and C lookup tables and the ONNX DQN give the Python policy's actions.

The states are those of ``tow2``: a closed-loop ``ems simulate --trace`` of a trained policy (every step),
then the same states fed to other policies (LAM variants, extra state axes, float64 tables) alongside
probes at and beside every bin edge. The C driver is fed what the README feeds it: the trace's demand and
SoC, one step a line.
"""

import csv
import json
import math
import shutil
import subprocess

import numpy as np
import pytest
import torch
from conftest import write_cycle_slice

import ems.cycles
from agents.lam import LamMethod
from agents.policy import TabularEnsemblePolicy, safe_load
from ems.controllers import ControlInput
from ems.params import TractorParams
from ems.physics import Powertrain
from experiments.cli import main
from experiments.training import load_policy_file

CC = shutil.which("cc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc) on PATH")
RUN = 1  # the second run of each two-run policy, so that a run index mixed up with 0 shows


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Step-by-step simulations are several times faster on one thread when the machine is shared."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("export")


@pytest.fixture(scope="module")
def tabular_pt(folder):
    """Two runs of exd + sbd with the random LAM, trained on five busy minutes of tow1 (by the fused kernel, which
    ``make test`` compiles ahead and which gives the general engine's tables bit for bit, tests/test_train.py:
    15 episodes of the general engine took half a minute)."""
    cycle = write_cycle_slice(folder, 300)
    assert main(["train", "--learner", "exd", "--learner", "sbd", "--lam", "random", "--episodes", "15", "--runs",
                 "2", "--cycle", cycle, "--out", str(folder / "tab"), "--no-tensorboard", "--quiet",
                 "--engine", "fused"]) == 0
    return folder / "tab" / "policy.pt"


def read_trace(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in ("power_demand_kw", "soc", "egu_command_kw")}


@pytest.fixture(scope="module")
def tow2(tabular_pt, folder):
    """The trained tabular policy's closed loop over tow2 (every step), plus each step's SoC reference and
    progress as ``ems simulate`` computes them for the default reward."""
    trace = folder / "trace.csv"
    assert main(["simulate", "--cycle", "tow2", "--controller", f"policy:{tabular_pt}@{RUN}", "--trace", str(trace),
                 "--json"]) == 0
    params = TractorParams()
    progress = torch.as_tensor(ems.cycles.load("tow2").reference_progress(params.reward), dtype=torch.float64)
    ref = Powertrain(params, dtype=torch.float64).soc_reference(torch.tensor([0.5], dtype=torch.float64), progress)
    return {**read_trace(trace), "progress": progress.numpy(), "soc_reference": ref.reshape(-1).numpy()}


def variant(src, dst, q=None, **changes):
    """A copy of the tabular policy file ``src`` with some entries replaced (``q``: its one group's tables)."""
    state = safe_load(src)
    state.update(changes)
    if q is not None:
        state["groups"] = [{"kind": "tabular", "q": q}]
    torch.save(state, dst)
    return dst


def random_tables(src, dst, grid: dict, learners: int, lam: LamMethod, dtype=torch.float32, seed=0):
    """A policy on the grid ``grid`` with seeded random Q-tables (so greedy levels vary from state to state)."""
    g = torch.Generator().manual_seed(seed)
    base = safe_load(src)
    states = grid["power_bins"] * grid["soc_bins"] * grid.get("time_bins", 1)
    weights = torch.softmax(torch.randn(2, learners, generator=g), -1).to(dtype)
    return variant(src, dst, q=torch.randn(2, learners, states, 11, generator=g, dtype=torch.float64).to(dtype),
                   levels_kw=base["levels_kw"].to(dtype), grid=grid, lam_method=torch.full((2,), int(lam)),
                   weights=weights, threshold=torch.tensor([0.3, 0.7], dtype=torch.float64),
                   seeds=torch.tensor([5, 2**32 - 7]), learners=["exd", "sbd", "rbd"][:learners])


def edge_probes(lo, hi, bins, outside=True):
    """Every nominal edge, its float64 and float32 neighbours, and values outside the range."""
    out = []
    for e in (lo + (hi - lo) * i / bins for i in range(bins + 1)):
        f = np.float32(e)
        out += [e, math.nextafter(e, -math.inf), math.nextafter(e, math.inf), float(np.nextafter(f, np.float32(-1e30))),
                float(np.nextafter(f, np.float32(1e30))), float(f)]
    return out + ([lo - 1.0, hi + 1.0, math.inf, -math.inf, math.nan] if outside else [])


def python_levels(pol: TabularEnsemblePolicy, states: dict) -> np.ndarray:
    """The policy's own decisions (level indices) for a batch of states, step ``k`` for state ``k``."""
    n = len(states["power_demand_kw"])
    pol.reset(n)
    t = {k: None if v is None else torch.as_tensor(v, dtype=torch.float64) for k, v in states.items()}
    kw = pol(ControlInput(power_demand_kw=t["power_demand_kw"], soc=t["soc"], step=torch.arange(n),
                          progress=t["progress"], soc_reference=t["soc_reference"]))
    return level_of(pol.levels_kw, kw)


def level_of(levels_kw, kw) -> np.ndarray:
    levels = torch.as_tensor(levels_kw).double().tolist()
    return np.array([levels.index(x) for x in torch.as_tensor(kw).double().tolist()])


def run_c(policy, folder, name, states, four_columns=False) -> tuple[np.ndarray, np.ndarray]:
    """``ems export --format c``, the example compiled with cc and fed the states: its levels and kW."""
    header = folder / f"{name}.h"
    assert main(["export", f"{policy}@{RUN}", "--format", "c", "--out", str(header)]) == 0
    exe = folder / name
    subprocess.run([CC, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off", "-o", str(exe),
                    str(folder / f"{name}_example.c"), "-lm"], check=True, capture_output=True, text=True)
    keys = ["power_demand_kw", "soc"] + (["soc_reference", "progress"] if four_columns else [])
    text = "".join(" ".join(repr(float(states[k][i])) for k in keys) + "\n" for i in range(len(states["soc"])))
    done = subprocess.run([str(exe)], input=text, check=True, capture_output=True, text=True)
    rows = [line.split() for line in done.stdout.splitlines()]
    assert [int(r[0]) for r in rows] == list(range(len(states["soc"])))
    return np.array([int(r[1]) for r in rows]), np.array([float(r[2]) for r in rows])


@needs_cc
def test_c_example_gives_the_trained_policys_actions_on_every_step_of_tow2(tow2, tabular_pt, folder):
    """The README's route: the trace's demand and SoC into the compiled example, its level and kW against the
    EGU command of the same step (the policy's own decision, before the SoC guard)."""
    python = level_of(safe_load(tabular_pt)["levels_kw"], torch.as_tensor(tow2["egu_command_kw"]))
    assert len(python) == len(ems.cycles.load("tow2")) and len(set(python.tolist())) >= 3
    c, kw = run_c(tabular_pt, folder, "trained", tow2)
    np.testing.assert_array_equal(c, python)
    np.testing.assert_array_equal(kw, tow2["egu_command_kw"])


@needs_cc
@pytest.mark.parametrize("lam", [LamMethod.MAXIMUM, LamMethod.WEIGHTED, LamMethod.RANDOM])
@pytest.mark.parametrize("axes", ["paper", "deviation+time"])
def test_c_lookup_bins_and_combines_like_python(tow2, tabular_pt, folder, lam, axes):
    """Random tables (three learners, so that the weighted snap and the random pick of more than two
    learners count) on tow2's states and on probes at every bin edge: float32 tables on the paper's grid,
    float64 ones on the deviation axis with time bins."""
    if axes == "paper":
        grid, dtype = {"power_bins": 20, "soc_bins": 12, "power_min_kw": 0.0, "power_max_kw": 253.0, "soc_min": 0.2,
                       "soc_max": 0.8}, torch.float32
    else:
        grid, dtype = {"power_bins": 7, "soc_bins": 5, "power_min_kw": 10.0, "power_max_kw": 190.0, "soc_min": 0.2,
                       "soc_max": 0.8, "soc_feature": "deviation", "deviation_range": 0.07,
                       "time_bins": 3}, torch.float64
    name = f"{axes.replace('+', '_')}_{lam.name.lower()}"
    policy = random_tables(tabular_pt, folder / f"{name}.pt", grid, 3, lam, dtype)
    soc_lo, soc_hi = (0.2, 0.8) if axes == "paper" else (-0.07, 0.07)
    p_probe = edge_probes(grid["power_min_kw"], grid["power_max_kw"], grid["power_bins"])
    s_probe = edge_probes(soc_lo, soc_hi, grid["soc_bins"])
    t_probe = edge_probes(0.0, 1.0, grid.get("time_bins", 1), outside=False)
    p, s = (np.array(x).ravel() for x in np.meshgrid(p_probe, s_probe))
    ref = np.resize([0.5, 0.31, 0.64], p.size) if axes != "paper" else np.zeros(p.size)
    states = {"power_demand_kw": np.concatenate([tow2["power_demand_kw"], p]),
              "soc": np.concatenate([tow2["soc"], s + ref]),  # on the deviation axis s is the deviation
              "soc_reference": np.concatenate([tow2["soc_reference"], ref]),
              "progress": np.concatenate([tow2["progress"], np.resize(t_probe, p.size)])}
    python = python_levels(load_policy_file(f"{policy}@{RUN}"), states)
    assert len(set(python.tolist())) >= 8
    c, _ = run_c(policy, folder, name, states, four_columns=axes != "paper")
    np.testing.assert_array_equal(c, python)


@pytest.mark.parametrize("lam", [LamMethod.WEIGHTED, LamMethod.RANDOM])
def test_csv_round_trip_equals_the_python_table(tabular_pt, folder, lam):
    """Each row's state, read back, is the one Python bins the row's bin centre into, and the row's levels
    are Python's decision there (each learner's greedy level, and the executed one where it is per state)."""
    policy = variant(tabular_pt, folder / f"csv_{lam.name}.pt", lam_method=torch.full((2,), int(lam)))
    out = folder / f"csv_{lam.name}.csv"
    assert main(["export", f"{policy}@{RUN}", "--out", str(out)]) == 0
    with open(out) as f:
        rows = list(csv.DictReader(f))
    pol = load_policy_file(f"{policy}@{RUN}")
    grid = pol.grid
    assert len(rows) == grid.n_states
    centre = lambda r, lo, hi: (float(r[lo]) + float(r[hi])) / 2  # noqa: E731
    p = torch.tensor([centre(r, "power_demand_from_kw", "power_demand_to_kw") for r in rows], dtype=torch.float64)
    s = torch.tensor([centre(r, "soc_from", "soc_to") for r in rows], dtype=torch.float64)
    assert [int(r["state"]) for r in rows] == grid.index(p.float(), s.float()).tolist() == list(range(len(rows)))
    greedy = pol.q[RUN].argmax(-1)  # [L, S]
    for i in range(greedy.shape[0]):
        assert [int(r[f"learner{i}_egu_level"]) for r in rows] == greedy[i].tolist()
    if lam == LamMethod.RANDOM:
        assert "egu_level" not in rows[0]
        assert {(r["random_lam_threshold"], r["random_lam_seed"]) for r in rows} == {("0.5", str(RUN))}
    else:
        python = python_levels(pol, {"power_demand_kw": p, "soc": s, "progress": None, "soc_reference": None})
        assert [int(r["egu_level"]) for r in rows] == python.tolist()
        assert [float(r["egu_power_kw"]) for r in rows] == pytest.approx(pol.levels_kw[python].tolist(), abs=1e-6)
        assert len(set(python.tolist())) >= 3


def design_weights(path, seed):
    """The policy file's networks set to ``Q_a = 2 c_a z - c_a^2`` plus seeded noise, where ``z`` grows with
    the demand (and the extra inputs) and falls with the SoC, and ``c_a`` is level ``a``'s place in [0, 1]:
    the greedy level is the one nearest to ``z``, so it changes along the cycle. (A tiny training budget
    learns to keep the engine off everywhere, and a check of a constant action could not fail.)"""
    state = safe_load(path)
    g = torch.Generator().manual_seed(seed)
    noise = lambda t: torch.randn(t.shape, generator=g) * 0.02  # noqa: E731
    for group in (g for g in state["groups"] if g["kind"] == "dqn"):
        for m, layers in enumerate(group["members"]):
            for j, layer in enumerate(layers):
                w, b = noise(layer["weight"]), noise(layer["bias"])
                if j == len(layers) - 1:
                    c = torch.linspace(0, 1, w.shape[1])
                    k1 = 1.2 * (1 + 0.3 * m)  # member m0, m1, ...: a different slope
                    w[:, :, 0] += 2 * c * k1
                    w[:, :, 1] -= 2 * c * 0.8
                    b += 2 * c * 0.64 - c * c
                else:  # demand and SoC through the first two units (ReLU passes them: both are >= 0)
                    w[:, 0, 0] += 1
                    w[:, 1, 1] += 1
                    if j == 0 and m == 0:
                        w[:, 0, 2:] += 0.5
                layer["weight"], layer["bias"] = w, b
    torch.save(state, path)
    return path


@pytest.fixture(scope="module")
def dqn_pt(folder):
    """Two runs of ``ems train --learner dqn`` on two minutes of tow1, weights designed."""
    cycle = write_cycle_slice(folder, 120, name="two_minutes.csv")
    assert main(["train", "--learner", "dqn", "--episodes", "1", "--runs", "2", "--cycle", cycle, "--out",
                 str(folder / "dqn"), "--no-tensorboard", "--quiet", "--dqn-hidden", "32", "32",
                 "--dqn-learning-starts", "16"]) == 0
    return design_weights(folder / "dqn" / "policy.pt", seed=1)


def dqn_ensemble(src, dst, seed, **config):
    """A DQN policy file as ``ems train`` writes it, for ``src``'s configurations with ``config`` changed."""
    from experiments.training import RunBatch, Trainer, TrainConfig, save_policy

    base = safe_load(src)
    configs = [TrainConfig.from_dict({**c, **config}, source="test") for c in base["configs"]]
    save_policy(Trainer(RunBatch.build(configs, base["seeds"].tolist())), dst)
    return design_weights(dst, seed)


def run_onnx(policy, folder, name, states):
    """``ems export --format onnx`` run by onnxruntime on the states: its outputs, and the inputs it read."""
    ort = pytest.importorskip("onnxruntime", reason="onnxruntime is not installed (pip install -e '.[export]')")
    out = folder / f"{name}.onnx"
    assert main(["export", f"{policy}@{RUN}", "--out", str(out)]) == 0
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    inputs = session.get_modelmeta().custom_metadata_map["ems.inputs"].split(",")
    x = np.stack([np.asarray(states[k], dtype=np.float64).astype(np.float32) for k in inputs], -1)
    names = ["egu_level", "egu_power_kw", "proposals", "q_values"]
    return dict(zip(names, session.run(names, {"state": x}))), inputs


def python_dqn(ctl, states, steps):
    """The DQN controller's own decisions (level indices), one step at a time as in a simulation, and run
    ``RUN``'s Q-values of its first learner at those states."""
    from agents.ensemble import AgentState

    ctl.reset(1)
    f64 = lambda v: torch.tensor([float(v)], dtype=torch.float64)  # noqa: E731
    kw, q = [], []
    group = ctl.agent.groups[0]
    for k in steps:
        obs = ControlInput(power_demand_kw=f64(states["power_demand_kw"][k]), soc=f64(states["soc"][k]),
                           step=torch.tensor([k]), progress=torch.tensor(float(states["progress"][k])),
                           soc_reference=f64(states["soc_reference"][k]))
        kw.append(float(ctl(obs)))
        n = ctl.seeds.numel()
        state = AgentState(torch.zeros(n, dtype=torch.long), obs.power_demand_kw.float().expand(n),
                           obs.soc.float().expand(n), obs.soc_reference.float().expand(n), obs.progress.float())
        q.append(group.q_values(group.features(state), 0)[RUN])
    return level_of(ctl.agent.levels_kw, kw), torch.stack(q)


def test_onnx_gives_the_dqn_policys_actions_on_every_step_of_tow2(dqn_pt, folder):
    """Closed loop: ``ems simulate --trace`` of the DQN policy over tow2, onnxruntime on the trace's states."""
    trace = folder / "dqn_trace.csv"
    assert main(["simulate", "--cycle", "tow2", "--controller", f"policy:{dqn_pt}@{RUN}", "--trace", str(trace),
                 "--json"]) == 0
    tr = read_trace(trace)
    levels = safe_load(dqn_pt)["configs"][RUN]["n_levels"]
    python = level_of(torch.linspace(0, 86.2, levels).float(), torch.as_tensor(tr["egu_command_kw"]))
    assert len(python) == len(ems.cycles.load("tow2")) and len(set(python.tolist())) >= 3
    out, inputs = run_onnx(dqn_pt, folder, "dqn", tr)
    assert inputs == ["power_demand_kw", "soc"]
    np.testing.assert_array_equal(out["egu_level"], python)
    np.testing.assert_array_equal(out["egu_power_kw"].astype(np.float64), tr["egu_command_kw"])
    np.testing.assert_array_equal(out["proposals"][:, 0], python)


@pytest.mark.parametrize("lam,axes", [("maximum", "paper"), ("weighted", "paper"), ("weighted", "deviation+time")])
def test_onnx_dqn_ensembles_combine_like_python(tow2, dqn_pt, folder, lam, axes):
    """Two DQN learners combined in the graph, on every 8th state of tow2 (the Python side steps one state at a
    time): the same levels and the same Q-values; with the deviation and progress inputs too."""
    config = {"learners": ["dqn", "dqn:sbd"], "lam": lam, "mu": 0.3}
    if axes != "paper":
        config.update(soc_feature="deviation", time_bins=3)
    policy = dqn_ensemble(dqn_pt, folder / f"dqn_{lam}_{axes}.pt", seed=2, **config)
    steps = list(range(0, len(tow2["soc"]), 8))
    python, q = python_dqn(load_policy_file(f"{policy}@{RUN}"), tow2, steps)
    assert len(set(python.tolist())) >= 3
    out, inputs = run_onnx(policy, folder, f"dqn_{lam}_{axes.replace('+', '_')}", tow2)
    assert inputs == ["power_demand_kw", "soc"] + (["soc_reference", "progress"] if axes != "paper" else [])
    np.testing.assert_array_equal(out["egu_level"][steps], python)
    torch.testing.assert_close(torch.from_numpy(out["q_values"][steps, 0]), q, rtol=1e-5,
                               atol=1e-6 * float(q.abs().max()))
    assert not np.array_equal(out["proposals"][:, 0], out["proposals"][:, 1])


def test_a_folder_out_gets_the_default_name(tabular_pt, folder, capsys):
    out = folder / "into_a_folder"
    out.mkdir()
    assert main(["export", f"{tabular_pt}@{RUN}", "--format", "c", "--out", str(out), "--json"]) == 0
    files = json.loads(capsys.readouterr().out)["files"]
    assert files == [str(out / "policy.h"), str(out / "policy_example.c")]
    assert "egu_level_by_learner[EMS_N_LEARNERS][EMS_POWER_BINS][EMS_SOC_BINS]" in (out / "policy.h").read_text()


@pytest.mark.parametrize("policy,flags,message", [
    ("tab", ["--format", "xml", "--out", "x.h"], "invalid choice: 'xml'"),
    ("tab", ["--out", "x.txt"], "cannot tell the format from 'x.txt'"),
    ("tab", ["--out", "x.onnx"], "a tabular policy is a lookup table: export it with --format csv or --format c"),
    ("dqn", ["--out", "x.csv"], "is a network, not a table: export it with --format onnx"),
    ("dqn", ["--format", "c", "--out", "x.h"], "is a network, not a table"),
    ("dqn_random", ["--out", "x.onnx"], "the random LAM draws per step; ONNX exports deterministic ensembles only"),
    ("tab@7", ["--out", "x.csv"], "run 7 is not in this policy (2 runs)"),
    ("tab@x", ["--out", "x.csv"], "field 'POLICY': expected PATH@RUN with a whole-number RUN"),
    ("tab", ["--out", "a_file/x.h"], "field '--out': cannot write the export"),
    ("tab", ["--format", "csv", "--out", "/dev/null"], "/dev/null, field '--out': is not a regular file or a folder"),
])
def test_refusals_are_one_error_line(tabular_pt, dqn_pt, folder, capsys, monkeypatch, policy, flags, message):
    monkeypatch.chdir(folder)
    (folder / "a_file").write_text("not a folder\n")
    name, _, run = policy.partition("@")
    path = {"tab": tabular_pt, "dqn": dqn_pt}.get(name) or dqn_ensemble(
        dqn_pt, folder / "dqn_random.pt", seed=3, learners=["dqn", "dqn:sbd"], lam="random")
    capsys.readouterr()
    assert main(["export", f"{path}@{run or RUN}", *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert not any((folder / f).exists() for f in ("x.h", "x.csv", "x.onnx", "x.txt", "x_example.c"))


@needs_cc
@pytest.mark.parametrize("lam", [LamMethod.RANDOM, LamMethod.WEIGHTED])
def test_nan_and_infinite_inputs_give_the_same_level_in_python_and_in_c(tabular_pt, folder, lam):
    """A NaN demand or SoC bins into the axis's first bin and an infinite one into its end bin, in the exported C,
    in the policy and in the real-time ``SingleVehiclePolicy`` alike (which used to raise on a NaN)."""
    from agents.policy import SingleVehiclePolicy

    policy = variant(tabular_pt, folder / f"nan_{lam.name}.pt", lam_method=torch.full((2,), int(lam)))
    odd = [math.nan, math.inf, -math.inf, 1e300, -1e300, 0.5, 120.0]
    p, s = (np.array(x).ravel() for x in np.meshgrid(odd, odd))
    states = {"power_demand_kw": p, "soc": s, "soc_reference": np.zeros(p.size), "progress": np.zeros(p.size)}
    pol = load_policy_file(f"{policy}@{RUN}")
    fast = SingleVehiclePolicy(pol, run=RUN)
    single = np.array([fast.action(float(a), float(b), k) for k, (a, b) in enumerate(zip(p, s))])
    c, _ = run_c(policy, folder, f"nan_{lam.name.lower()}", states)
    np.testing.assert_array_equal(c, single)
    np.testing.assert_array_equal(python_levels(pol, states), single)
