import os
from pathlib import Path

# Read once, when torch and Numba load, so set before they are imported (a user's own choice is kept):
# OpenMP threads that sleep instead of spinning at the end of each parallel region, as the ems command sets them
# (experiments/__init__.py); torch loads here first, before experiments could.
os.environ.setdefault("OMP_WAIT_POLICY", "passive")
# Under pytest-xdist (`make test`: -n 2) the workers already share out the cores: one thread each, so that no
# worker's torch or Numba threads wait at a barrier for a thread descheduled in favour of another worker. The
# variables reach the commands the tests start in subprocesses, and Ray's nodes, too.
if os.environ.get("PYTEST_XDIST_WORKER"):
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import pytest  # noqa: E402
import torch  # noqa: E402

os.environ.setdefault("MPLBACKEND", "Agg")


class SequenceController:
    """Replays fixed EGU commands: row ``b`` of ``commands_kw`` for vehicle ``b``."""

    name = "sequence"

    def __init__(self, commands_kw):
        self.commands_kw = commands_kw

    def reset(self, batch_size, device=None, dtype=torch.float32):
        pass

    def __call__(self, obs):
        return self.commands_kw[torch.arange(obs.soc.numel()), obs.step]


@pytest.fixture
def demand_cycle():
    """A demand-based cycle made in memory: ``make(demand_kw_list)``."""
    from ems.cycles import parse_csv

    def make(demand, name="mem"):
        lines = ["time_s,power_demand_kw"] + [f"{t},{p}" for t, p in enumerate(demand)]
        return parse_csv("\n".join(lines) + "\n", source=name, name=name)

    return make


def write_cycle_slice(folder, seconds: int, start: int = 1800, name: str = "short.csv") -> str:
    """``seconds`` of tow1 from ``start`` (its busiest part) as a demand-based cycle CSV; returns the path."""
    import ems.cycles

    c = ems.cycles.load("tow1")
    path = folder / name
    rows = "".join(f"{t},{c.power_demand_kw[start + t]:.3f}\n" for t in range(seconds))
    path.write_text("time_s,power_demand_kw\n" + rows)
    return str(path)



def one_error_line(capsys, *words) -> str:
    """The captured stderr, checked to be one ``error:`` line without a traceback that names every one of ``words``."""
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, err
    return err


def edited_copy(src, dst, edit):
    """``dst``: the torch file ``src`` (weights only) after ``edit(state)`` changed its state in place."""
    state = torch.load(src, weights_only=True)
    edit(state)
    torch.save(state, dst)
    return dst

def same_data(a, b) -> bool:
    """Plain data with tensors in it (a policy file's dictionary) equal entry by entry, tensors bit for bit."""
    if torch.is_tensor(a) or torch.is_tensor(b):
        return torch.is_tensor(a) and torch.is_tensor(b) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_data(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same_data(x, y) for x, y in zip(a, b))
    return a == b


def write_small_study(folder, name: str, seconds: int, episodes: int, seeds: int = 3) -> Path:
    """A study file of ``exd`` and ``sbd+exd`` on ``seconds`` of tow1 from minute 28; returns its path."""
    cycle = write_cycle_slice(folder, seconds, start=1700)
    study = folder / "study.toml"
    study.write_text(f"""
[study]
name = "{name}"
seeds = {seeds}

[base]
episodes = {episodes}
cycle = "{cycle}"

[grid]
learners = [["exd"], ["sbd", "exd"]]
""")
    return study


def pytest_collection_modifyitems(config, items):
    if not torch.cuda.is_available():
        skip = pytest.mark.skip(reason="needs CUDA")
        for item in items:
            if "cuda" in item.keywords:
                item.add_marker(skip)


def pytest_configure(config):
    config.addinivalue_line("markers", "cuda: needs a CUDA device")
