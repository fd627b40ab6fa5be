"""Drive cycles: the built-in synthetic towing cycles, standard and real-world road cycles for a passenger car
(``data/road/``, extracted from FASTSim's data by ``tools/extract_fastsim_cycles.py``; see ``docs/cycles.md``) and
a validating loader for user CSV files.

Two CSV formats (SPEC 6), each with a header row:

* speed-based ``time_s,speed_mps[,towed_mass_kg][,grade_pct]``: the DC-link demand is derived with
  :func:`ems.physics.traction_demand`;
* demand-based ``time_s,power_demand_kw``.

Time starts at 0 and rises by the step (1 s by default). The first problem found is reported as an
:class:`~ems.errors.InputError` naming the file, line and column.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import math
import re
from dataclasses import dataclass, fields, replace
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from ems.errors import MiB, InputError, check_input_file
from ems.params import MotorParams, SupervisorParams, TractorParams, VehicleParams
from ems.physics import traction_demand

BUILTIN_CYCLES = ("tow1", "tow2", "tow3", "tow4")  # the tractor's shifts: the default set of every command
HELDOUT_CYCLES = tuple(f"held{i}" for i in range(10))  # generated like tow1..4 with unused seeds: never train on them
# road cycles (data/road/, provenance in its PROVENANCE.md): too demanding for the tractor, made for a car
ROAD_CYCLES = ("udds", "hwfet", "us06", "wltc3b", "trip1", "trip2", "trip3", "trip4", "trip5",
               "day_city", "day_mixed", "day_highway")
NAMED_CYCLES = BUILTIN_CYCLES + HELDOUT_CYCLES + ROAD_CYCLES
DEMAND_PRIOR_S = 1200.0  # [decision] the weight (s) of the prior demand rate in a causal estimate of the demand ahead
SPEED_COLUMNS = ("time_s", "speed_mps", "towed_mass_kg", "grade_pct")
DEMAND_COLUMNS = ("time_s", "power_demand_kw")


@dataclass(frozen=True, eq=False)
class Cycle:
    """One drive cycle sampled every ``dt_s`` seconds. Arrays are float64 numpy, one entry a step."""

    name: str
    time_s: np.ndarray
    power_demand_kw: np.ndarray
    dt_s: float = 1.0
    speed_mps: np.ndarray | None = None
    towed_mass_kg: np.ndarray | None = None
    grade_pct: np.ndarray | None = None
    source: str = ""

    def __len__(self) -> int:
        return len(self.power_demand_kw)

    @property
    def duration_s(self) -> float:
        return len(self) * self.dt_s

    @property
    def demand_energy_MJ(self) -> float:
        """DC-link traction energy the cycle asks for (MJ)."""
        return float(self.power_demand_kw.sum() * self.dt_s / 1000.0)

    def demand_energy_above_MJ(self, power_kw: float) -> float:
        """The part of :attr:`demand_energy_MJ` above ``power_kw`` at each step (MJ): with the EGU's full power, what
        the pack must supply whatever the controller does."""
        return float(np.maximum(self.power_demand_kw - power_kw, 0.0).sum() * self.dt_s / 1000.0)

    @property
    def distance_km(self) -> float:
        return float(self.speed_mps.sum() * self.dt_s / 1000.0) if self.speed_mps is not None else float("nan")

    def progress(self, axis: str = "time", expected_demand_kw: float | None = None) -> np.ndarray:
        """Fraction of the cycle done at the start of each step, ``[T]`` in ``[0, 1)``: by time (``t / T``), by
        distance (``axis="distance"``: the distance covered before the step over the whole, where the cycle
        has a speed trace that moves; by time otherwise), or by energy (``axis="energy"``: the demand energy
        delivered before the step over ``expected_demand_kw`` times the duration, capped at 1, so it needs no
        knowledge of the demand ahead)."""
        n = len(self)
        if axis == "energy":
            if expected_demand_kw is None or not expected_demand_kw > 0.0:
                raise ValueError("the energy axis needs a positive expected demand (kW)")
            done = np.concatenate([[0.0], np.cumsum(np.asarray(self.power_demand_kw, dtype=np.float64))[:-1]])
            return np.minimum(done / (expected_demand_kw * n), 1.0)
        if axis == "distance" and self.speed_mps is not None and float(self.speed_mps.sum()) > 0.0:
            prev = np.concatenate([self.speed_mps[:1], self.speed_mps[:-1]])
            step_m = 0.5 * (self.speed_mps + prev)  # the interval mean, as the traction demand uses it
            done = np.concatenate([[0.0], np.cumsum(step_m)[:-1]])
            return done / float(step_m.sum())
        return np.arange(n, dtype=np.float64) / n

    def expected_demand_left_kJ(self, prior_kw: float, tau_s: float = DEMAND_PRIOR_S) -> np.ndarray:
        """``[T]`` the demand (kJ) a causal estimate expects over the rest of the cycle at the start of each step:
        the rate ``(prior_kw * tau_s + demand so far) / (tau_s + t)`` (the prior blended with the mean seen so far)
        times the time left, at least one step. It reads no demand ahead: the budget ECMS's estimate
        (:class:`ems.ecms_budget.BudgetECMSController`, which accumulates the same sums as it goes)."""
        if not (prior_kw > 0.0 and tau_s > 0.0):
            raise ValueError(f"the demand estimate needs a prior rate and a weight > 0, got {prior_kw!r}, {tau_s!r}")
        n, dt = len(self), self.dt_s
        done_kJ = np.concatenate([[0.0], np.cumsum(np.asarray(self.power_demand_kw, dtype=np.float64))[:-1]]) * dt
        t_s = np.arange(n, dtype=np.float64) * dt
        rate_kw = (prior_kw * tau_s + done_kJ) / (tau_s + t_s)
        return rate_kw * np.maximum(n * dt - t_s, dt)

    def reference_progress(self, reward, params: TractorParams | None = None) -> np.ndarray:
        """:meth:`progress` on the clock of a :class:`~ems.params.RewardParams`' SoC reference. The ``budget``
        reference's clock is no fraction but the SoC it holds above SoC_ref: ``budget_share`` of
        :meth:`expected_demand_left_kJ` over the pack's chemical energy per unit of SoC at SoC_ref; it needs the
        vehicle, ``params``."""
        if reward.progress_axis != "budget":
            return self.progress(reward.progress_axis, reward.expected_demand_kw)
        if params is None:
            raise ValueError("the budget reference needs the vehicle's parameters (its pack)")
        kJ_per_soc = params.battery.kJ_per_soc(params.supervisor.soc_ref)
        return reward.budget_share * self.expected_demand_left_kJ(reward.expected_demand_kw) / kJ_per_soc

    def demand_tensor(self, device=None, dtype=torch.float32) -> torch.Tensor:
        return torch.as_tensor(self.power_demand_kw, dtype=dtype, device=device)


def available() -> tuple[str, ...]:
    """Every cycle :func:`load` knows by name: the tractor's towing cycles, the held-out ones, then the road cycles."""
    return NAMED_CYCLES


def load(name_or_path: str | Path, *, dt_s: float = 1.0, vehicle: VehicleParams | TractorParams = VehicleParams(),
         motor: MotorParams = MotorParams(), supervisor: SupervisorParams = SupervisorParams(),
         refuse_over_cap: bool = True) -> Cycle:
    """A cycle by name (one of :func:`available`) or a CSV file by path, its demand derived for one vehicle: a speed
    trace's demand comes from its chassis and motor. ``vehicle`` is a run's whole :class:`~ems.params.TractorParams`
    (then ``motor`` and ``supervisor`` come from it) or a chassis alone.

    A speed trace whose demand exceeds ``supervisor.max_demand_kw`` is refused, unless ``refuse_over_cap`` is
    False (for summaries only: such a cycle is not one the vehicle can drive).
    """
    if isinstance(vehicle, TractorParams):
        vehicle, motor, supervisor = vehicle.vehicle, vehicle.motor, vehicle.supervisor
    name = str(name_or_path)
    if name in NAMED_CYCLES:
        folder = ("data", "road") if name in ROAD_CYCLES else ("data",)
        text = resources.files("ems.cycles").joinpath(*folder, f"{name}.csv").read_text(encoding="ascii")
        return _parse_once(text, source=name, name=name, dt_s=dt_s, vehicle=vehicle, motor=motor,
                           supervisor=supervisor, refuse_over_cap=refuse_over_cap)
    path = Path(name_or_path)
    if not path.exists():
        raise InputError(
            f"no such cycle file (built-in cycles: {', '.join(available())})", source=str(path)
        )
    check_input_file(path, max_bytes=MAX_CYCLE_FILE_BYTES, what="cycle file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the file as UTF-8 text ({exc.__class__.__name__})", source=str(path)) from None
    return _parse_once(text, source=str(path), name=path.stem, dt_s=dt_s, vehicle=vehicle, motor=motor,
                       supervisor=supervisor, refuse_over_cap=refuse_over_cap)


_PARSED: dict[tuple, Cycle] = {}  # the last few parses, by the text's sha256 and every argument
_PARSED_MAX, _PARSED_MAX_STEPS = 8, 200_000


def _parse_once(text: str, **kwargs) -> Cycle:
    """:func:`parse_csv`, remembered: a command that loads one file several times (``ems train`` checks it, then
    its environment loads it) parses it once. Each call returns its own copy of the arrays."""
    key = (hashlib.sha256(text.encode("utf-8")).hexdigest(), *sorted(kwargs.items()))
    cycle = _PARSED.get(key)
    if cycle is None:
        cycle = parse_csv(text, **kwargs)
        if len(cycle) <= _PARSED_MAX_STEPS:
            if len(_PARSED) >= _PARSED_MAX:
                _PARSED.pop(next(iter(_PARSED)))
            _PARSED[key] = cycle
    return replace(cycle, **{f.name: getattr(cycle, f.name).copy() for f in fields(cycle)
                             if isinstance(getattr(cycle, f.name), np.ndarray)})


def parse_csv(text: str, *, source: str, name: str, dt_s: float = 1.0, vehicle: VehicleParams = VehicleParams(),
              motor: MotorParams = MotorParams(), supervisor: SupervisorParams = SupervisorParams(),
              refuse_over_cap: bool = True) -> Cycle:
    """Parse and validate the text of a cycle CSV file (see the module docstring for the formats)."""
    if text.startswith("\ufeff"):  # a UTF-8 byte-order mark (spreadsheet exports): not part of the header
        text = text[1:]
    rows = _rows(text)
    first = next(rows, None)
    if first is None:
        raise InputError("empty file: expected a header row", source=source, line=1)
    header_line, header = first
    header = [h.strip() for h in header]
    columns = _check_header(header, source, header_line)
    plain = _parse_plain(text, header, header_line, source)
    if plain is not None:
        values, lines = plain
    else:
        values, lines = _parse_rows(rows, header, header_line, source)
    return _cycle_of(values, lines, columns, source=source, name=name, dt_s=dt_s, vehicle=vehicle, motor=motor,
                     supervisor=supervisor, refuse_over_cap=refuse_over_cap)


def from_rows(rows: np.ndarray, columns: tuple[str, ...], *, source: str, name: str, dt_s: float = 1.0,
              vehicle: VehicleParams | TractorParams = VehicleParams(), motor: MotorParams = MotorParams(),
              supervisor: SupervisorParams = SupervisorParams(), refuse_over_cap: bool = True) -> Cycle:
    """A cycle from rows ``[T, len(columns)]`` in memory (a CSV file's columns, e.g. :data:`SPEED_COLUMNS`): the
    checks and the demand of :func:`parse_csv` on the same values, a problem named by the line it would have
    in the file. ``vehicle`` as in :func:`load`."""
    if isinstance(vehicle, TractorParams):
        vehicle, motor, supervisor = vehicle.vehicle, vehicle.motor, vehicle.supervisor
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != len(columns) or rows.shape[0] < 2:
        raise ValueError(f"expected rows [T >= 2, {len(columns)}], got {rows.shape}")
    kind = _check_header(list(columns), source, 1)
    values = {c: np.ascontiguousarray(rows[:, j]) for j, c in enumerate(columns)}
    return _cycle_of(values, np.arange(2, rows.shape[0] + 2, dtype=np.int64), kind, source=source, name=name,
                     dt_s=dt_s, vehicle=vehicle, motor=motor, supervisor=supervisor, refuse_over_cap=refuse_over_cap)


def _cycle_of(values: dict, lines: np.ndarray, columns: str, *, source: str, name: str, dt_s: float,
              vehicle: VehicleParams, motor: MotorParams, supervisor: SupervisorParams,
              refuse_over_cap: bool) -> Cycle:
    """The cycle of a file's parsed columns ``values`` (``lines``: each row's line in the file), checked."""
    time_s = values["time_s"]
    if abs(time_s[0]) > 1e-9:
        raise InputError(f"time must start at 0, found {time_s[0]:g}", source=source, line=int(lines[0]),
                         column="time_s")
    steps = np.diff(time_s)
    bad = np.flatnonzero(np.abs(steps - dt_s) > 1e-6 * max(dt_s, 1.0))
    if bad.size:
        k = int(bad[0]) + 1
        raise InputError(f"time must rise by the step of {dt_s:g} s, found {time_s[k - 1]:g} -> {time_s[k]:g}",
                         source=source, line=int(lines[k]), column="time_s")

    max_kw = supervisor.max_demand_kw
    if columns == "demand":
        demand = values["power_demand_kw"]
        _check_range(demand, 0.0, max_kw, "power_demand_kw", "kW", lines, source)
        return Cycle(name=name, time_s=time_s, power_demand_kw=demand, dt_s=dt_s, source=source)

    speed = values["speed_mps"]
    _check_range(speed, 0.0, MAX_SPEED_MPS, "speed_mps", "m/s", lines, source)
    towed = values.get("towed_mass_kg", np.zeros_like(speed))
    _check_range(towed, 0.0, MAX_TOWED_MASS_KG, "towed_mass_kg", "kg", lines, source)
    grade = values.get("grade_pct", np.zeros_like(speed))
    _check_range(grade, -30.0, 30.0, "grade_pct", "%", lines, source)
    if abs(vehicle.dt_s - dt_s) > 1e-12:
        vehicle = _with_dt(vehicle, dt_s)
    chain = traction_demand(torch.from_numpy(speed), torch.from_numpy(towed), torch.from_numpy(grade), vehicle, motor)
    demand = chain.power_demand_kw.numpy()
    over = np.flatnonzero(~(demand <= (max_kw if refuse_over_cap else math.inf)))  # NaN-safe: a NaN is outside too
    if over.size:
        k = int(over[0])
        raise InputError(
            f"speed {speed[k]:g} m/s (from {speed[k - 1] if k else speed[k]:g}) implies a DC-link demand of "
            f"{demand[k]:.1f} kW, outside [0, {max_kw:g}] kW",
            source=source, line=int(lines[k]), column="speed_mps",
        )
    return Cycle(name=name, time_s=time_s, power_demand_kw=demand, dt_s=dt_s, speed_mps=speed, towed_mass_kg=towed,
                 grade_pct=grade, source=source)


# ASCII only: in a str pattern `\d` and `\s` also match other scripts' digits and spaces, which float() reads
_PLAIN_NUMBER = re.compile(r"\s*[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?\s*", re.ASCII)
# the bytes of a file the fast path reads: numbers, commas, blanks and line ends, no quote, letter but e or '\r'
_PLAIN_BYTES = b"0123456789.eE+-, \t\f\v\n"
MAX_CYCLE_FILE_BYTES = 64 * MiB  # [decision] about 3 M rows of `time_s,power_demand_kw`: 5 weeks at 1 s
MAX_SPEED_MPS = 50.0  # [decision] 180 km/h: far above any towing tractor, below any overflow of the physics
MAX_TOWED_MASS_KG = 1.0e6  # [decision] 1000 t: above the heaviest aircraft (about 640 t)


def _rows(text: str):
    """``(line, cells)`` of each row with a non-blank cell, read lazily; the line is the physical one, as
    ``csv.reader`` yields one row per line for these simple files."""
    for i, row in enumerate(csv.reader(io.StringIO(text))):
        if row and any(cell.strip() for cell in row):
            yield i + 1, row


def _parse_rows(rows, header: list[str], header_line: int, source: str) -> tuple[dict, np.ndarray]:
    """The data rows read one by one in Python: every file the fast path declines, and the first problem of each."""
    head = list(itertools.islice(rows, 2))
    if len(head) < 2:
        raise InputError("a cycle needs at least two data rows", source=source, line=header_line + 1)
    columns: list[list[float]] = [[] for _ in header]
    lines = []
    for line, row in itertools.chain(head, rows):
        for column, v in zip(columns, _row_values(row, header, line, source)):
            column.append(v)
        lines.append(line)
    return ({c: np.array(v, dtype=np.float64) for c, v in zip(header, columns)}, np.array(lines, dtype=np.int64))


def _row_values(row: list[str], header: list[str], line: int, source: str) -> list[float]:
    if len(row) != len(header):
        raise InputError(f"expected {len(header)} fields ({','.join(header)}), found {len(row)}", source=source,
                         line=line)
    out = []
    for col, cell in zip(header, row):
        if not _PLAIN_NUMBER.fullmatch(cell):  # Python's float() also reads '1_0', 'nan', 'infinity', '\uff11'
            if cell.strip().lower().lstrip("+-") in ("nan", "inf", "infinity"):
                raise InputError(f"value {cell.strip()!r} is not a finite number", source=source, line=line,
                                 column=col)
            if not cell.isascii():
                raise InputError(f"non-ASCII value {cell.strip()!r} (expected a plain decimal number, digits 0-9)",
                                 source=source, line=line, column=col)
            raise InputError(f"non-numeric value {cell.strip()!r} (expected a plain decimal number)",
                             source=source, line=line, column=col)
        v = float(cell)
        if not math.isfinite(v):
            raise InputError(f"value {cell.strip()!r} is not a finite number", source=source, line=line, column=col)
        out.append(v)
    return out


def _parse_plain(text: str, header: list[str], header_line: int, source: str) -> tuple[dict, np.ndarray] | None:
    """The data rows parsed by NumPy (in C, ~0.05 s a MiB) when the text after the header holds only ASCII numbers,
    commas, blanks and line ends; ``None`` where the row reader must decide (any other byte, a blank line that is
    not empty, a malformed number): it gives the same values and reports the first problem."""
    if not text.isascii() or '"' in text:
        return None
    end = -1
    for _ in range(header_line):
        end = text.find("\n", end + 1)
        if end < 0:
            return None
    body = text[end + 1:]
    if "\r" in body:
        body = body.replace("\r\n", "\n")
        if "\r" in body:
            return None
    if body.encode("ascii").translate(None, _PLAIN_BYTES):
        return None
    core = body.rstrip("\n")
    n = core.count("\n") + 1 if core else 0
    if n < 2:
        return None
    try:  # NumPy reads exactly the plain numbers among these bytes, as float() does (tested); it skips empty lines
        table = np.loadtxt(io.StringIO(core), delimiter=",", comments=None, dtype=np.float64, ndmin=2)
    except ValueError:
        return None
    if table.shape[0] < 2 or table.shape[1] != len(header):
        return None
    if table.shape[0] == n:
        lines = np.arange(header_line + 1, header_line + 1 + n, dtype=np.int64)
    else:
        lines = np.array([i for i, s in enumerate(core.split("\n"), header_line + 1) if s], dtype=np.int64)
        if len(lines) != table.shape[0]:
            return None
    finite = np.isfinite(table).all(axis=1)
    if not finite.all():  # an overflow such as 1e999: the row reader names it
        line = int(lines[int(np.argmin(finite))])
        _row_values(core.split("\n")[line - header_line - 1].split(","), header, line, source)
        return None
    return {c: np.ascontiguousarray(table[:, j]) for j, c in enumerate(header)}, lines


def _check_header(header: list[str], source: str, line: int) -> str:
    if len(set(header)) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise InputError("duplicate column", source=source, line=line, column=dup)
    expected = (f"expected 'time_s,speed_mps[,towed_mass_kg][,grade_pct]' or 'time_s,power_demand_kw'")
    if "time_s" not in header:
        raise InputError(f"missing column; {expected}", source=source, line=line, column="time_s")
    if "power_demand_kw" in header:
        allowed, kind = DEMAND_COLUMNS, "demand"
    elif "speed_mps" in header:
        allowed, kind = SPEED_COLUMNS, "speed"
    else:
        raise InputError(f"missing column; {expected}", source=source, line=line, column="speed_mps")
    for h in header:
        if h not in allowed:
            raise InputError(f"unexpected column for a {kind}-based cycle; {expected}", source=source, line=line,
                             column=h)
    return kind


def _check_range(values: np.ndarray, low: float, high: float, column: str, unit: str, lines: np.ndarray,
                 source: str) -> None:
    bad = np.flatnonzero(~((values >= low) & (values <= high)))  # NaN-safe
    if bad.size:
        k = int(bad[0])
        bound = f"[{low:g}, {high:g}]" if math.isfinite(high) else f">= {low:g}"
        raise InputError(f"value {values[k]:g} {unit} outside {bound}", source=source, line=int(lines[k]),
                         column=column)


def _with_dt(vehicle: VehicleParams, dt_s: float) -> VehicleParams:
    from dataclasses import replace

    return replace(vehicle, dt_s=dt_s)
