"""Every copy of the counter hash and of the state index that is not a kernel twin (``tests/copies.py`` lists them)
is tested here or in ``tests/test_copies_compiled.py`` against its original, on seeded random inputs and at and
beside every bin edge, bit for bit. A listed copy without a test, a test of an unlisted copy, a copy and an
original that do not name each other, or a file that spells the hash's constants without a listed copy in it
fails the first tests. Here: the Python copies (the Python-int hash, the single-vehicle policy, the CSV rows).
"""

import re

import numpy as np
import pytest
import torch
import copies
from copies import (COPIES, GRIDS, PAPER_GRIDS, ROOT, TESTED, chain, checks, grid_ids, identity_table, index_of, keys,
                    resolve, states, u32)
from copies import seeded  # noqa: F401 - the autouse fixture that seeds each test's draws

from agents import rng
from agents.lam import LamMethod, combine
from agents.policy import GREEDY_EPISODE, SingleVehiclePolicy, TabularEnsemblePolicy
from envs.spaces import StateGrid, egu_levels_kw
from experiments.export.policy import table_csv


def test_every_copy_is_tested_here_and_it_and_its_original_name_each_other():
    import test_copies_compiled  # noqa: F401 - its tests register the copies they check

    assert set(COPIES) == TESTED, "a copy without its test here (or a test of an unlisted copy)"
    for name, c in COPIES.items():
        original = resolve(c.original)
        assert c.named_as in original.__doc__, f"{c.original}'s docstring does not name {name}"
        assert c.original.endswith(c.names_original.strip("/* ")), f"{name}: {c.names_original}?"
        assert c.names_original in c.text(), f"{name} does not name its original {c.original}"


def test_every_file_that_spells_the_hash_holds_a_listed_copy():
    """A new copy of the hash shows by its constants (or by the names that ``agents.rng`` gives them)."""
    spelled = re.compile(r"0x9E3779B9|0x7FEB352D|0x846CA68B|\brng\._(?:GOLDEN|C1|C2)\b", re.IGNORECASE)
    found = {str(p.relative_to(ROOT)) for folder in ("agents", "envs", "ems", "experiments", "benchmarks", "tools")
             for p in (ROOT / folder).rglob("*") if p.suffix in (".py", ".c", ".h") and spelled.search(p.read_text())}
    assert found, "the search found no copy at all: the pattern is wrong"
    assert found <= {"agents/rng.py"} | {c.file for c in COPIES.values()}, sorted(found)


# ---- Python copies --------------------------------------------------------------------------------------------

@checks("agents.rng._mix32_int")
def test_mix32_int():
    x = np.concatenate([u32(5000), copies.GEN.integers(2**32, 2**62, 100)])  # the bits above 32 are dropped
    expected = rng.as_uint32(rng.mix32(rng.as_pattern(torch.from_numpy(x)))).tolist()
    assert [rng._mix32_int(int(v)) for v in x] == expected


@checks("agents.rng.hash_int")
def test_hash_int():
    k = keys()
    assert [rng.hash_int(*(int(a) for a in row)) for row in zip(*k)] == chain(*k).tolist()


def _single(grid: StateGrid, n_learners: int = 1, lam: LamMethod = LamMethod.MAXIMUM, seed: int = 0,
            threshold: float = 0.5) -> SingleVehiclePolicy:
    """A one-run policy whose greedy action is the state itself (one learner) or the learner (several)."""
    if n_learners == 1:
        n = max(2, grid.n_states)
        q = torch.eye(grid.n_states, n).reshape(1, 1, grid.n_states, n)
    else:
        q = torch.eye(n_learners).reshape(1, n_learners, 1, n_learners).expand(1, n_learners, grid.n_states, -1)
    n_actions = q.shape[-1]
    return SingleVehiclePolicy(TabularEnsemblePolicy(
        q.contiguous(), egu_levels_kw(n_actions), grid, torch.tensor([int(lam)]),
        torch.full((1, n_learners), 1 / n_learners), torch.tensor([threshold], dtype=torch.float64),
        torch.tensor([seed])))


@checks("agents.policy.SingleVehiclePolicy.action")
@pytest.mark.parametrize("grid", PAPER_GRIDS, ids=grid_ids)
def test_the_single_vehicle_policys_state(grid):
    """Its index at and beside every edge, far outside, NaN and infinite; its Y (random LAM) at every step."""
    s = states(grid, 3000, odd=True)
    pol = _single(grid)
    got = [pol.action(a, b) for a, b in zip(s["power_demand_kw"].tolist(), s["soc"].tolist())]
    assert got == index_of(grid, s).tolist()


@checks("agents.policy.SingleVehiclePolicy.action")
@pytest.mark.parametrize("n_learners, threshold", [(2, 0.5), (2, 0.3), (3, 0.5)])
def test_the_single_vehicle_policys_random_lam_draw(n_learners, threshold):
    grid = StateGrid(power_bins=3, soc_bins=2)
    for seed in (0, 2**31, 2**32 - 1, 12345):
        pol = _single(grid, n_learners, LamMethod.RANDOM, seed, threshold)
        steps = u32(300)
        y = rng.uniform(torch.tensor([seed]), GREEDY_EPISODE, torch.from_numpy(steps), rng.Purpose.LAM, 0,
                        dtype=torch.float64)
        b = steps.size
        expected = combine(torch.full((b,), int(LamMethod.RANDOM)), torch.arange(n_learners).expand(b, -1),
                           torch.zeros(b, n_learners), egu_levels_kw(n_learners), torch.full((b, n_learners), 0.5),
                           torch.full((b,), threshold, dtype=torch.float64), y)
        assert [pol.action(100.0, 0.5, int(t)) for t in steps] == expected.tolist()


@checks("experiments.export.policy.table_csv")
@pytest.mark.parametrize("grid", GRIDS, ids=grid_ids)
def test_csv_rows_are_in_the_state_order(grid):
    """Each row's bin centres index back to the row's state, which is its executed level."""
    rows = [line.split(",") for line in table_csv(identity_table(grid, torch.float32, 1)).splitlines()]
    head, rows = rows[0], rows[1:]
    col = lambda name: np.array([float(r[head.index(name)]) for r in rows])  # noqa: E731
    centre = lambda name, unit="": (col(f"{name}_from{unit}") + col(f"{name}_to{unit}")) / 2  # noqa: E731
    soc = centre("soc" if grid.soc_feature == "soc" else "soc_deviation")
    s = {"power_demand_kw": centre("power_demand", "_kw"), "soc": soc, "soc_reference": np.zeros(len(rows)),
         "progress": centre("progress") if grid.time_bins > 1 else np.zeros(len(rows))}
    assert col("state").tolist() == col("egu_level").tolist() == index_of(grid, s).tolist() == list(range(len(rows)))
