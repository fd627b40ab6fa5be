"""The compiled copies of the hash and the state index against their originals (``tests/copies.py`` lists every
copy; ``tests/test_copies.py`` checks that each has its test): the exported C header and the C reference
compiled by ``cc`` into small harnesses called through ctypes, the ONNX graph run by onnxruntime, the DQN
kernel's inputs compiled by Numba. Each is skipped, with its reason, where its compiler or runtime is missing.
"""

import ctypes

import numpy as np
import pytest
import torch
import copies
from copies import (C_REFERENCE, CC, GRIDS, HEADER, U32_EDGES, call, chain, checks, compile_library, grid_ids,
                    identity_table, index_of, keys, states, u32)
from copies import seeded  # noqa: F401 - the autouse fixture that seeds each test's draws

from agents import rng
from agents.frozen import network_input
from agents.lam import LamMethod, combine
from agents.policy import GREEDY_EPISODE
from envs.spaces import StateGrid, egu_levels_kw
from experiments.export.policy import table_c_header

needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc) on PATH")

# ---- the exported C header ----------------------------------------------------------------------------------

HARNESS = """#include <stddef.h>
#include "policy.h"

void levels(size_t n, const double *p, const double *s, const double *r, const double *g, const uint32_t *step,
            int32_t *out) {
    for (size_t i = 0; i < n; i++) out[i] = ems_policy_level(p[i], s[i], r[i], g[i], step[i]);
}
#if EMS_LAM_RANDOM
void mix32(size_t n, const uint32_t *x, uint32_t *out) { for (size_t i = 0; i < n; i++) out[i] = ems_mix32(x[i]); }
void lam_y(size_t n, const uint32_t *step, double *out) { for (size_t i = 0; i < n; i++) out[i] = ems_lam_y(step[i]); }
#endif
"""


@needs_cc
@checks(f"{HEADER}:ems_policy_level", f"{HEADER}:ems_mix32", f"{HEADER}:ems_lam_y")
@pytest.mark.parametrize("n_learners", [1, 2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("grid", GRIDS[:2], ids=grid_ids)
def test_the_c_header(tmp_path, grid, dtype, n_learners):
    """The state of every input (NaN and infinite ones too), the random LAM's Y at 32-bit steps and the hash."""
    seed = 2**32 - 7
    table = identity_table(grid, dtype, n_learners, seed=seed)
    (tmp_path / "policy.h").write_text(table_c_header(table, "EMS_TEST_H"))
    lib = compile_library(tmp_path, HARNESS, tmp_path, "harness")
    s = states(grid, 4000, odd=True)
    step = u32(s["soc"].size - U32_EDGES.size).astype(np.uint32)
    got = call(lib.levels, step.size, *(s[k] for k in ("power_demand_kw", "soc", "soc_reference", "progress")), step,
               out_dtype=np.int32)
    state = index_of(grid, s, dtype)
    if n_learners == 1:
        np.testing.assert_array_equal(got, state)
        return
    y = rng.uniform(torch.tensor([seed]), GREEDY_EPISODE, torch.from_numpy(step.astype(np.int64)), rng.Purpose.LAM, 0,
                    dtype=torch.float64)
    np.testing.assert_array_equal(call(lib.lam_y, step.size, step, out_dtype=np.float64), y.numpy())
    b = step.size
    learner = combine(torch.full((b,), int(LamMethod.RANDOM)), torch.arange(n_learners).expand(b, -1),
                      torch.zeros(b, n_learners), egu_levels_kw(n_learners), torch.full((b, n_learners), 0.5),
                      torch.full((b,), table.threshold, dtype=torch.float64), y).numpy()
    np.testing.assert_array_equal(got, state + learner * grid.n_states)
    x = u32(5000).astype(np.uint32)
    expected = rng.as_uint32(rng.mix32(rng.as_pattern(torch.from_numpy(x.astype(np.int64))))).numpy()
    np.testing.assert_array_equal(call(lib.mix32, x.size, x, out_dtype=np.uint32), expected)


# ---- the DQN's inputs: the ONNX graph and the DQN kernel ------------------------------------------------------

DQN_INPUTS = [((), (0.2, 0.8), 253.0, 0.1), (("deviation", "progress"), (0.0, 1.0), 86.2, 0.07),
              (("progress",), (0.25, 0.75), 190.0, 0.1)]


def dqn_states(extra_inputs, soc_range, n: int = 3000) -> dict[str, np.ndarray]:
    """States at and between demand and SoC edges, and far ones whose features stay finite in float32."""
    s = states(StateGrid(power_bins=16, soc_bins=10, soc_min=soc_range[0], soc_max=soc_range[1],
                         soc_feature="deviation" if "deviation" in extra_inputs else "soc"), n,
               far=(-1e30, -1e6, 1e6, 1e30))
    return {k: v.astype(np.float32) for k, v in s.items()}


def features_of(s: dict, extra_inputs, soc_range, scale_kw: float, deviation_range: float) -> np.ndarray:
    """The original, :func:`agents.frozen.network_input`, of float32 states."""
    from agents.ensemble import AgentState

    t = {k: torch.from_numpy(v) for k, v in s.items()}
    state = AgentState(torch.zeros(len(s["soc"]), dtype=torch.long), t["power_demand_kw"], t["soc"],
                       t["soc_reference"], t["progress"])
    return network_input(state, "features", 1, soc_range, scale_kw, extra_inputs, deviation_range).numpy()


@checks("experiments.export.policy.dqn_onnx")
@pytest.mark.parametrize("extra_inputs, soc_range, scale_kw, deviation_range", DQN_INPUTS)
def test_the_onnx_graphs_inputs(extra_inputs, soc_range, scale_kw, deviation_range):
    """One learner whose network is the identity (exact in float32 for finite inputs): its Q-values are the
    features the graph computed."""
    ort = pytest.importorskip("onnxruntime", reason="onnxruntime is not installed (pip install -e '.[export]')")
    from agents.ensemble import EnsembleAgent
    from agents.frozen import FrozenDQN
    from agents.policy import EnsembleController
    from experiments.export.policy import dqn_onnx

    n_in = 2 + len(extra_inputs)
    net = FrozenDQN([[(torch.eye(n_in).unsqueeze(0), None)]], input="features", n_states=1, demand_scale_kw=scale_kw,
                    soc_range=soc_range, extra_inputs=extra_inputs, deviation_range=deviation_range, reward_scale=1.0)
    agent = EnsembleAgent([net], torch.tensor([int(LamMethod.MAXIMUM)]), torch.ones(1, 1),
                          torch.tensor([0.5], dtype=torch.float64), egu_levels_kw(n_in))
    ctl = EnsembleController(agent, StateGrid(), torch.tensor([3]))
    session = ort.InferenceSession(dqn_onnx(ctl, 0), providers=["CPUExecutionProvider"])
    s = dqn_states(extra_inputs, soc_range)
    names = session.get_modelmeta().custom_metadata_map["ems.inputs"].split(",")
    q, = session.run(["q_values"], {"state": np.stack([s[k] for k in names], -1)})
    np.testing.assert_array_equal(q[:, 0], features_of(s, extra_inputs, soc_range, scale_kw, deviation_range))


# ---- the C reference ----------------------------------------------------------------------------------------

C_HARNESS = """#include <stddef.h>
#include "tabular_step.c"

void chain(size_t n, const int64_t *seed, const int64_t *episode, const int64_t *step, const int64_t *purpose,
           const int64_t *lane, uint32_t *out) {
    for (size_t i = 0; i < n; i++)
        out[i] = absorb(absorb(absorb(absorb(seed_hash(seed[i]), episode[i]), step[i]), purpose[i]), lane[i]);
}
void mix(size_t n, const uint32_t *x, uint32_t *out) { for (size_t i = 0; i < n; i++) out[i] = mix32(x[i]); }
void draws(size_t n, const uint32_t *h, double *out) { for (size_t i = 0; i < n; i++) out[i] = uniform(h[i]); }
void indices(size_t n, const uint32_t *h, const int64_t *m, int64_t *out) {
    for (size_t i = 0; i < n; i++) out[i] = draw_index(h[i], m[i]);
}
const float *grid_constants;
int64_t grid_power_bins, grid_soc_bins;
void states(size_t n, const float *p, const float *s, const float *r, const float *g, int64_t *out) {
    for (size_t i = 0; i < n; i++)
        out[i] = state_index(p[i], s[i], r[i], g[i], grid_constants, grid_power_bins, grid_soc_bins);
}
"""


@pytest.fixture(scope="module")
def c_reference(tmp_path_factory):
    """``tabular_step.c`` compiled into a harness that calls its hash and its state index."""
    if CC is None:
        pytest.skip("no C compiler (cc) on PATH")
    return compile_library(tmp_path_factory.mktemp("c_reference"), C_HARNESS, C_REFERENCE.parent, "c_harness")


@checks(*(f"benchmarks/c_reference/tabular_step.c:{name}" for name in ("mix32", "absorb", "seed_hash", "uniform",
                                                                       "draw_index")))
def test_the_c_references_hash(c_reference):
    k = keys(20000)
    h = call(c_reference.chain, k[0].size, *k, out_dtype=np.uint32)
    np.testing.assert_array_equal(h, chain(*k))
    pattern = rng.as_pattern(torch.from_numpy(h.astype(np.int64)))
    np.testing.assert_array_equal(call(c_reference.draws, h.size, h, out_dtype=np.float64),
                                  rng.to_uniform(pattern, torch.float64).numpy())
    n = copies.GEN.choice([1, 2, 3, 11, 21, 1000, 1 << 20, (1 << 20) + 1, 2**31 - 1, 2**32 - 1], h.size)
    expected = np.concatenate([rng.to_index(pattern[n == m], int(m)).numpy() for m in np.unique(n)])
    order = np.concatenate([np.flatnonzero(n == m) for m in np.unique(n)])
    np.testing.assert_array_equal(call(c_reference.indices, h.size, h, n, out_dtype=np.int64)[order], expected)
    x = u32(20000).astype(np.uint32)
    expected = rng.as_uint32(rng.mix32(rng.as_pattern(torch.from_numpy(x.astype(np.int64))))).numpy()
    np.testing.assert_array_equal(call(c_reference.mix, x.size, x, out_dtype=np.uint32), expected)


@checks("benchmarks/c_reference/tabular_step.c:state_index")
@pytest.mark.parametrize("grid", GRIDS, ids=grid_ids)
def test_the_c_references_state_index(c_reference, grid):
    """Finite float32 states (the kernel's inputs), at and beside every edge and far outside."""
    g = grid.scalar_constants()
    ctypes.c_void_p.in_dll(c_reference, "grid_constants").value = g.ctypes.data
    ctypes.c_int64.in_dll(c_reference, "grid_power_bins").value = grid.power_bins
    ctypes.c_int64.in_dll(c_reference, "grid_soc_bins").value = grid.soc_bins
    s = {k: v.astype(np.float32) for k, v in states(grid).items()}
    got = call(c_reference.states, s["soc"].size, *(s[k] for k in ("power_demand_kw", "soc", "soc_reference",
                                                                   "progress")), out_dtype=np.int64)
    np.testing.assert_array_equal(got, index_of(grid, s))
