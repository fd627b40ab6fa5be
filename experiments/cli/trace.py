"""``ems simulate --trace``: every step of one simulated vehicle as CSV (or Parquet), written through the
command's :class:`~experiments.cli.outputs.Outputs` (atomically by default)."""

from __future__ import annotations

import io
from pathlib import Path

from experiments.training.io import atomic_write_bytes

# one row per step of vehicle 0, in this column order
TRACE_COLUMNS = ("time_s", "power_demand_kw", "soc", "egu_command_kw", "egu_power_kw", "batt_power_kw",
                 "batt_chem_power_kw", "batt_cell_current_a", "fuel_power_kw", "fuel_rate_L_per_h", "engine_loss_kw",
                 "batt_loss_kw", "unmet_demand_kw", "egu_surplus_kw", "guard_active", "flagged")


def trace_columns(result, kw_per_L_per_h: float, vehicle: int = 0) -> dict[str, list]:
    """The per-step trace of one vehicle of a :class:`ems.simulate.SimulationResult` recorded with traces.

    ``soc`` is the SoC at the start of each step; powers are the step's means (kW); the fuel rate is the fuel
    power over the fuel's kW per L/h; ``guard_active`` and ``flagged`` (unmet demand or curtailed surplus) are
    0/1."""
    tr = result.traces
    cols: dict[str, list] = {"time_s": result.time_s.double().tolist()}
    for name in TRACE_COLUMNS[1:]:
        if name == "fuel_rate_L_per_h":
            cols[name] = (tr["fuel_power_kw"][:, vehicle].double() / kw_per_L_per_h).tolist()
        elif name in ("guard_active", "flagged"):
            cols[name] = tr[name][:, vehicle].to(int).tolist()
        else:
            cols[name] = tr[name][:, vehicle].double().tolist()
    return cols


def write_trace(path: str | Path, columns: dict[str, list], write=atomic_write_bytes) -> Path:
    """Write a trace with ``write(path, bytes)`` (atomically) as CSV, or as Parquet for a ``.parquet`` path
    (needs pyarrow)."""
    path = Path(path)
    if path.suffix.lower() == ".parquet":
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError as exc:
            from ems.errors import InputError

            raise InputError(f"{path}: writing Parquet needs pyarrow (pip install pyarrow); or give a .csv path",
                             field="--trace") from exc
        buf = pa.BufferOutputStream()
        pq.write_table(pa.table(columns), buf)
        return write(path, buf.getvalue().to_pybytes())
    out = io.StringIO()
    out.write(",".join(columns) + "\n")
    for row in zip(*columns.values()):
        out.write(",".join(repr(v) if isinstance(v, float) else str(v) for v in row) + "\n")
    return write(path, out.getvalue().encode("utf-8"))
