"""Seeded generator of the four synthetic aircraft-towing duty cycles ``tow1``..``tow4`` and ten held-out ones.

The paper's manufacturer cycles (PRDC-1..4) are not public, so these stand in for them (SPEC 3). A cycle
is a shift of *sorties*: a solo drive to the stand, a coupling idle, a pushback or a maintenance tow with
an aircraft of realistic mass, an uncoupling idle, and waits between sorties. Speeds stay under
32 km/h and the acceleration is capped so the DC-link demand stays inside [0, 253] kW. Each cycle's
demand energy is about 110-130 MJ, which puts its overall energy consumption at roughly 120-400 MJ for
an initial SoC of 30-70 %, the paper's scale (Table 4).

Run ``python -m ems.cycles.generate`` (or ``make cycles``) to rewrite ``ems/cycles/data/*.csv``; the
output is a pure function of the seeds below, and a test checks that the shipped files match it.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from ems.params import TractorParams, VehicleParams
from ems.physics import traction_demand

DATA_DIR = Path(__file__).with_name("data")
MAX_SPEED_MPS = 32.0 / 3.6
ACCEL_POWER_CAP_KW = 215.0  # wheel-side budget used to cap acceleration (the motor losses come on top)
DEMAND_CAP_KW = 245.0  # exact DC-link cap enforced afterwards, a margin under the paper's 253 kW


@dataclass(frozen=True)
class CycleRecipe:
    """How one synthetic cycle is drawn."""

    name: str
    seed: int
    duration_s: int
    tow_share: float  # probability that a sortie is a maintenance tow rather than a pushback
    heavy_share: float  # probability of a wide-body aircraft
    grade_share: float  # probability that a segment lies on a ramp
    description: str


RECIPES = (
    CycleRecipe("tow1", 111, 3600, 0.55, 0.20, 0.0, "learning cycle: mixed pushbacks and tows on a flat apron"),
    CycleRecipe("tow2", 202, 4800, 0.40, 0.15, 0.0, "pushback-heavy shift, flat apron"),
    CycleRecipe("tow3", 303, 3600, 0.50, 0.00, 0.10, "narrow-body aircraft only, a few ramps"),
    CycleRecipe("tow4", 404, 3600, 0.50, 0.30, 0.15, "wide-body aircraft and hangar ramps"),
)

# Ten held-out cycles [decision]: the four recipes in turn with seeds no training run uses (9000 + 17 i), for the
# frozen evaluations of learners and rules on cycles never seen (issue 25); never train on them.
HELDOUT_RECIPES = tuple(
    CycleRecipe(f"held{i}", 9000 + 17 * i, r.duration_s, r.tow_share, r.heavy_share, r.grade_share,
                f"held-out cycle {i}: {r.name}'s recipe, seed {9000 + 17 * i}")
    for i, r in ((i, RECIPES[i % 4]) for i in range(10))
)

# Generated training cycles (``ems train --cycle generated[:RECIPE]``) [decision]: RECIPE's recipe with the seed
# TRAINING_SEED_BASE + key, key a 32-bit draw of the counter RNG for (run seed, episode). Every shipped cycle's seed
# (tow1..4: 111..404, held0..9: 9000 + 17 i) lies below 2**32, so a training cycle is never a shipped one.
TRAINING_SEED_BASE = 1 << 32
TRAINING_RECIPES = {r.name: r for r in RECIPES}


def training_recipe(recipe: str, key: int) -> CycleRecipe:
    """The recipe of one generated training cycle: ``recipe``'s (tow1..tow4) with seed ``TRAINING_SEED_BASE + key``
    (``key`` in [0, 2**32))."""
    if recipe not in TRAINING_RECIPES:
        raise ValueError(f"unknown recipe {recipe!r}; expected one of {', '.join(TRAINING_RECIPES)}")
    if not 0 <= key < TRAINING_SEED_BASE:
        raise ValueError(f"a generated cycle's key is a 32-bit value, got {key!r}")
    seed = TRAINING_SEED_BASE + int(key)
    return replace(TRAINING_RECIPES[recipe], name=f"generated:{recipe}#{key}", seed=seed,
                   description=f"generated training cycle: {recipe}'s recipe, seed {seed}")


def training_cycle(recipe: str, key: int, params: TractorParams = TractorParams()):
    """The generated training cycle ``key`` of ``recipe`` (:func:`training_recipe`): drawn as the shipped cycles
    are (the tractor's chassis), then loaded through the run's vehicle ``params`` as a shipped cycle's file is
    (:func:`ems.cycles.from_rows`: the same values, checks and demand as its CSV, without the text)."""
    from ems.cycles import SPEED_COLUMNS, from_rows

    r = training_recipe(recipe, key)
    return from_rows(generate(r), SPEED_COLUMNS, source=f"generated:{recipe} (seed {r.seed})", name=r.name,
                     vehicle=params)


class _Trace:
    def __init__(self, vehicle: VehicleParams):
        self.vehicle = vehicle
        self.speed: list[float] = [0.0]
        self.towed: list[float] = [0.0]
        self.grade: list[float] = [0.0]

    def idle(self, seconds: int, towed_kg: float) -> None:
        for _ in range(seconds):
            self._push(0.0, towed_kg, 0.0)

    def drive(self, rng: np.random.Generator, distance_m: float, cruise_mps: float, accel_mps2: float,
              decel_mps2: float, towed_kg: float, grade_pct: float) -> None:
        """Accelerate, cruise with a little driver noise, and brake to a stop after ``distance_m``."""
        veh = self.vehicle
        mass = veh.tractor_mass_kg + towed_kg
        g = veh.gravity_m_per_s2
        slope = np.arctan(grade_pct / 100.0)
        resist = mass * g * (veh.rolling_friction * np.cos(slope) + np.sin(slope))
        if resist > 0.0:  # a speed the tractor can hold with the power cap (towing up a ramp)
            cruise_mps = min(cruise_mps, 0.9 * ACCEL_POWER_CAP_KW * 1000.0 / resist)
        travelled = 0.0
        v = 0.0
        wobble = 0.0
        while True:
            remaining = distance_m - travelled
            if remaining <= 0.5 * v * v / decel_mps2 + v:
                v_next = max(v - decel_mps2, 0.0)
            else:
                wobble = 0.9 * wobble + rng.normal(0.0, 0.02)
                # np.clip's value, without its cost on a scalar (a third of the generator's time)
                target = min(cruise_mps * (1.0 + min(max(wobble, -0.08), 0.08)), MAX_SPEED_MPS)
                v_mid = max(v + 0.5 * accel_mps2, 0.5)
                aero = 0.5 * veh.air_density_kg_per_m3 * veh.drag_coefficient * veh.frontal_area_m2 * v_mid**2
                a_cap = (ACCEL_POWER_CAP_KW * 1000.0 / v_mid - resist - aero) / mass
                a = min(accel_mps2, max(a_cap, 0.0))
                v_next = min(v + a, target) if target >= v else max(v - decel_mps2 * 0.5, target)
            travelled += 0.5 * (v + v_next)
            v = v_next
            self._push(round(v, 3), towed_kg, grade_pct)
            if v == 0.0 and travelled > 0.0:
                break

    def _push(self, v: float, towed: float, grade: float) -> None:
        self.speed.append(v)
        self.towed.append(towed)
        self.grade.append(grade)


def generate(recipe: CycleRecipe, vehicle: VehicleParams = VehicleParams()) -> np.ndarray:
    """Rows ``[time_s, speed_mps, towed_mass_kg, grade_pct]`` of one cycle."""
    rng = np.random.default_rng(recipe.seed)
    trace = _Trace(vehicle)

    def ramp() -> float:
        return round(float(rng.uniform(-1.5, 1.5)), 2) if rng.random() < recipe.grade_share else 0.0

    while len(trace.speed) < recipe.duration_s:
        # solo drive to the next aircraft
        trace.drive(rng, rng.uniform(400, 1800), rng.uniform(6.0, MAX_SPEED_MPS), 0.6, 0.8, 0.0, ramp())
        trace.idle(int(rng.integers(60, 200)), 0.0)  # coupling
        heavy = rng.random() < recipe.heavy_share
        aircraft_kg = round(float(rng.uniform(150e3, 230e3) if heavy else rng.uniform(40e3, 80e3)), -2)
        if rng.random() < recipe.tow_share:
            cruise = rng.uniform(2.5, 4.0) if heavy else rng.uniform(4.0, 6.5)
            trace.drive(rng, rng.uniform(800, 3000), cruise, 0.25 if not heavy else 0.12, 0.4, aircraft_kg, ramp())
        else:
            trace.drive(rng, rng.uniform(60, 220), rng.uniform(1.0, 1.8), 0.15, 0.3, aircraft_kg, 0.0)
        trace.idle(int(rng.integers(40, 150)), aircraft_kg)  # uncoupling
        trace.idle(int(rng.integers(30, 400)), 0.0)  # waiting for the next job
    n = recipe.duration_s
    rows = np.zeros((n, 4))
    rows[:, 0] = np.arange(n) * vehicle.dt_s
    rows[:, 1] = trace.speed[:n]
    rows[:, 2] = trace.towed[:n]
    rows[:, 3] = trace.grade[:n]
    rows[-1, 1] = 0.0  # the shift ends standing still
    _soften_peaks(rows, vehicle)
    return rows


def _soften_peaks(rows: np.ndarray, vehicle: VehicleParams) -> None:
    """Where the exact traction chain asks more than the cap, take a smaller speed step (in place).

    The first step over the cap is shrunk towards the speed before it until it is under (read on that step alone,
    :func:`_demand_kw`), then the whole cycle is read again. Where no smaller step can help, because holding the
    speed before is itself over the cap (a heavy tow up a ramp, its driver's wobble on top), the rest of that drive
    (same load and ramp) is held at the fastest steady speed the cap allows. Only cycles that the smaller steps alone
    cannot bring under the cap take that branch."""
    speed, towed, grade = (torch.from_numpy(rows[:, k].copy()) for k in (1, 2, 3))
    for _ in range(10_000):
        demand = traction_demand(speed, towed, grade, vehicle).power_demand_kw
        over = torch.nonzero(demand > DEMAND_CAP_KW)
        if over.numel() == 0:
            rows[:, 1] = speed.numpy()
            return
        k = int(over[0])
        before, load, ramp = float(speed[k - 1]), float(towed[k]), float(grade[k])
        if _demand_kw(before, before, load, ramp, vehicle) > DEMAND_CAP_KW:
            end = k
            while end < len(speed) and towed[end] == towed[k] and grade[end] == grade[k] and speed[end] > 0.0:
                end += 1
            speed[k:end] = torch.clamp(speed[k:end], max=_steady_speed_mps(before, load, ramp, vehicle))
            continue
        v = float(speed[k])
        while _demand_kw(before, v, load, ramp, vehicle) > DEMAND_CAP_KW:
            smaller = round(before + 0.8 * (v - before), 3)
            v = smaller if smaller != v else before  # a step at the speed's 1 mm/s resolution: hold the speed before
        speed[k] = v
    raise RuntimeError("could not bring the cycle under the demand cap")


def _demand_kw(v_before_mps: float, v_mps: float, towed_kg: float, grade_pct: float, vehicle: VehicleParams) -> float:
    """The DC-link demand of one step from ``v_before_mps`` to ``v_mps`` (:func:`ems.physics.traction_demand`)."""
    two = torch.tensor([v_before_mps, v_mps], dtype=torch.float64)
    return float(traction_demand(two, torch.full((2,), towed_kg, dtype=torch.float64),
                                 torch.full((2,), grade_pct, dtype=torch.float64), vehicle).power_demand_kw[1])


def _steady_speed_mps(v_mps: float, towed_kg: float, grade_pct: float, vehicle: VehicleParams) -> float:
    """The fastest speed below ``v_mps`` (in 1 mm/s, 0.1 % under the cap) held with that load on that ramp."""
    lo, hi = 0.0, v_mps
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _demand_kw(mid, mid, towed_kg, grade_pct, vehicle) <= 0.999 * DEMAND_CAP_KW else (lo, mid)
    return math.floor(lo * 1000.0) / 1000.0


def write(recipe: CycleRecipe, directory: Path = DATA_DIR) -> Path:
    rows = generate(recipe)
    path = directory / f"{recipe.name}.csv"
    directory.mkdir(parents=True, exist_ok=True)
    path.write_text(to_csv(rows))
    return path


def to_csv(rows: np.ndarray) -> str:
    lines = ["time_s,speed_mps,towed_mass_kg,grade_pct"]
    lines += [f"{int(t)},{v:.3f},{m:.0f},{g:.2f}" for t, v, m, g in rows]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="Rewrite the built-in synthetic towing cycles (tow1..4, held0..9).")
    parser.add_argument("--out", type=Path, default=DATA_DIR, help="folder for the CSV files")
    args = parser.parse_args(argv)
    for recipe in RECIPES + HELDOUT_RECIPES:
        path = write(recipe, args.out)
        print(f"{recipe.name}: {path} ({recipe.description})")


if __name__ == "__main__":
    main()
