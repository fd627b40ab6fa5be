import os

import pytest
import torch

os.environ.setdefault("MPLBACKEND", "Agg")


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


def pytest_collection_modifyitems(config, items):
    if not torch.cuda.is_available():
        skip = pytest.mark.skip(reason="needs CUDA")
        for item in items:
            if "cuda" in item.keywords:
                item.add_marker(skip)


def pytest_configure(config):
    config.addinivalue_line("markers", "cuda: needs a CUDA device")
