"""Figures people would rather look at than read, all drawn here: power flows, SoC traces and the drive cycles
(``ems simulate``, ``ems cycles``), the E2E schedules (``ems schedules``), and the reproduction report's learning
curves, weight study and real-time run (:mod:`experiments.paper.report`). Each is written as a PNG with
``write(path, bytes)`` (default: atomically)."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ems.cycles import Cycle  # noqa: E402
from ems.simulate import SimulationResult  # noqa: E402
from experiments.analysis.stats import band  # noqa: E402
from experiments.training.io import atomic_savefig  # noqa: E402


def plot_simulation(result: SimulationResult, cycle: Cycle, path: str | Path, title: str = "", vehicle: int = 0,
                    soc_ref: float | None = None, write=None) -> Path:
    """Power flows, losses and SoC of one simulated vehicle, as a PNG (``write(path, bytes)`` writes it; default
    atomically). ``soc_ref``: the simulated vehicle's SoC guard, drawn on the SoC panel when given."""
    tr = {k: v[:, vehicle].cpu().numpy() for k, v in result.traces.items()}
    t_min = cycle.time_s / 60.0
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    ax = axes[0]
    ax.plot(t_min, tr["power_demand_kw"], lw=0.6, color="0.3", label="demand $P_{dem}$")
    ax.plot(t_min, tr["egu_power_kw"], lw=0.9, color="tab:red", label="EGU $P_{egu}$")
    ax.plot(t_min, tr["batt_power_kw"], lw=0.6, color="tab:blue", alpha=0.8, label="battery $P_{batt}$")
    ax.axhline(0.0, color="k", lw=0.4)
    ax.set_ylabel("power (kW)")
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    ax = axes[1]
    ax.plot(t_min, tr["engine_loss_kw"], lw=0.7, color="tab:orange", label="engine loss")
    ax.plot(t_min, tr["batt_loss_kw"], lw=0.7, color="tab:purple", label="battery loss")
    ax.set_ylabel("loss (kW)")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[2]
    ax.plot(t_min, 100 * tr["soc"], color="tab:green", label="SoC")
    if soc_ref is not None:
        ax.axhline(100 * soc_ref, color="tab:red", ls="--", lw=0.8, label=f"SoC_ref {100 * soc_ref:g} %")
    ax.set_ylabel("SoC (%)")
    ax.set_xlabel("time (min)")
    ax.legend(loc="upper right", fontsize=8)
    m = result.metrics.row(vehicle)
    fig.suptitle(f"{title}  OEC {m['oec_MJ']:.1f} MJ, fuel {m['fuel_L']:.2f} L, "
                 f"efficiency {100 * m['energy_efficiency']:.2f} %, end SoC {100 * m['end_soc']:.2f} %")
    fig.tight_layout()
    out = atomic_savefig(fig, path, write=write)
    plt.close(fig)
    return out


def plot_cycles(cycles: list[Cycle], path: str | Path, write=None) -> Path:
    """Demand and speed of each cycle, one row each, as a PNG."""
    fig, axes = plt.subplots(len(cycles), 1, figsize=(11, 2.3 * len(cycles)), sharex=True, squeeze=False)
    for ax, cyc in zip(axes[:, 0], cycles):
        t_min = cyc.time_s / 60.0
        ax.plot(t_min, cyc.power_demand_kw, lw=0.5, color="tab:red")
        ax.set_ylabel("demand (kW)", color="tab:red")
        ax.set_ylim(0, max(260.0, 1.05 * float(cyc.power_demand_kw.max())))
        ax.set_title(f"{cyc.name}: {cyc.duration_s / 60:.0f} min, {cyc.demand_energy_MJ:.1f} MJ demand, "
                     f"peak {cyc.power_demand_kw.max():.0f} kW", fontsize=9, loc="left")
        if cyc.speed_mps is not None:
            ax2 = ax.twinx()
            ax2.plot(t_min, cyc.speed_mps * 3.6, lw=0.5, color="tab:blue", alpha=0.6)
            ax2.set_ylabel("speed (km/h)", color="tab:blue")
            ax2.set_ylim(0, max(35.0, 1.05 * 3.6 * float(cyc.speed_mps.max())))
    axes[-1, 0].set_xlabel("time (min)")
    fig.tight_layout()
    out = atomic_savefig(fig, path, write=write)
    plt.close(fig)
    return out


def plot_schedules(episodes, theta: dict[str, list[float]], path: str | Path, title: str = "E2E schedules",
                   from_zero: bool = True, write=None) -> Path:
    """E2E trajectories theta(K), the paper's Fig. 7: one line per learner (``ems schedules``; the report's as run,
    with ``from_zero=False`` leaving the y-axis to its data)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, values in theta.items():
        ax.plot(episodes, values, label=name.upper() if ":" not in name else name, lw=1.5)
    ax.set_xlabel("episode K")
    ax.set_ylabel(r"exploration probability $\theta$")
    if from_zero:
        ax.set_ylim(0, max(max(v) for v in theta.values()) * 1.05)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    out = atomic_savefig(fig, path, write=write)
    plt.close(fig)
    return out


def plot_learning_curves(curves: dict[str, list], title: str, path: str | Path, write=None) -> Path:
    """Energy efficiency per episode of each labelled ``[episodes, seeds]`` curve: mean and 95 % CI over seeds
    (the paper's Fig. 6, 8 and 9)."""
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for label, curve in curves.items():
        m, lo, hi = band(np.asarray(curve))
        k = np.arange(1, len(m) + 1)
        ax.plot(k, 100 * m, label=label, lw=1.4)
        ax.fill_between(k, 100 * lo, 100 * hi, alpha=0.25)
    ax.set_xlabel("episode")
    ax.set_ylabel("energy efficiency (%)")
    ax.set_title(title + " (mean and 95 % CI over seeds)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out = atomic_savefig(fig, path, write=write)
    plt.close(fig)
    return out


def plot_weight_study(table: list[dict], path: str | Path, write=None) -> Path:
    """E3: final energy efficiency (mean and 95 % CI) against the weighted LAM's proportion of learner A, from
    rows ``{"mu", "final": {"mean", "ci_high", ...}}``."""
    fig, ax = plt.subplots(figsize=(7, 4))
    mus = [row["mu"] for row in table]
    means = [100 * row["final"]["mean"] for row in table]
    err = [100 * (row["final"]["ci_high"] - row["final"]["mean"]) for row in table]
    ax.errorbar(mus, means, yerr=err, fmt="o-", capsize=3)
    ax.set_xlabel("proportion of learner A (SBD)")
    ax.set_ylabel("final energy efficiency (%)")
    ax.set_title("E3: weighted LAM proportions (95 % CI)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out = atomic_savefig(fig, path, write=write)
    plt.close(fig)
    return out


def plot_realtime(runs: dict[str, dict], title: str, path: str | Path, write=None) -> Path:
    """E5, the paper's Fig. 10: cumulative loss and SoC over the cycle of each labelled set of replayed runs
    (``time_s`` [T], ``cumulative_loss_MJ`` and ``soc`` [T, seeds]), mean and 95 % CI over seeds, with the
    tractor's SoC_ref of 28 %."""
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for label, d in runs.items():
        t = np.asarray(d["time_s"]) / 60.0
        m, lo, hi = band(np.asarray(d["cumulative_loss_MJ"]))
        axes[0].plot(t, m, label=label)
        axes[0].fill_between(t, lo, hi, alpha=0.25)
        ms, los, his = band(100 * np.asarray(d["soc"]))
        axes[1].plot(t, ms, label=label)
        axes[1].fill_between(t, los, his, alpha=0.25)
    axes[1].axhline(28.0, color="tab:red", ls="--", lw=0.8, label="SoC_ref")
    axes[0].set_ylabel("cumulative loss (MJ)")
    axes[1].set_ylabel("SoC (%)")
    axes[1].set_xlabel("time (min)")
    axes[0].legend()
    axes[1].legend()
    axes[0].set_title(title)
    fig.tight_layout()
    out = atomic_savefig(fig, path, write=write)
    plt.close(fig)
    return out
