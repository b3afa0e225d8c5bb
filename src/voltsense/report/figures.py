"""The report's figures, mirroring the paper's (PNG, matplotlib's Agg backend)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.dates as mdates
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from voltsense.simulation.result import (
    PAPER_COEFFICIENTS,
    SimulationResult,
    coefficient_name,
)

DPI = 110
MAX_POINTS = 20_000  # per line: a day at 1 s is drawn at about 5 s, peaks kept (see _thin)


def _thin(t: pd.DatetimeIndex, *ys: np.ndarray) -> tuple[pd.DatetimeIndex, list[np.ndarray]]:
    """Every k-th sample of long series, k chosen so that at most MAX_POINTS remain.

    Drawing 86 400 points per line costs seconds and shows nothing more at figure size;
    voltages use :func:`_block_max` instead, so that no excursion disappears.
    """
    k = max(1, len(t) // MAX_POINTS)
    return t[::k], [np.asarray(y)[::k] for y in ys]


def _block_max(y: np.ndarray, k: int) -> np.ndarray:
    n = (len(y) // k) * k
    head = np.asarray(y[:n]).reshape(-1, k, *np.shape(y)[1:])
    out = np.nanmax(head, axis=1)
    return out if n == len(y) else np.concatenate([out, np.nanmax(y[n:], axis=0, keepdims=True)])


def _time_axis(ax: plt.Axes) -> None:
    ax.xaxis.set_major_formatter(mdates.DateFormatter("%H:%M", tz="UTC"))
    ax.grid(True, alpha=0.3)


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def coefficient_figure(result: SimulationResult, path: Path) -> Path | None:
    """The paper's Fig. 5: estimates with their bands against the model-based truth."""
    coefs = result.coefficients
    names = [coefficient_name("p", b, w) for b, w in PAPER_COEFFICIENTS]
    names = [n for n in names if n in set(coefs["name"])] if len(coefs) else []
    if not names:
        return None
    fig, axes = plt.subplots(len(names), 1, figsize=(9, 2.2 * len(names)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, names, strict=True):
        rows = coefs[coefs["name"] == name]
        t = pd.DatetimeIndex(rows["timestamp"])
        scale = 1000.0  # pu/kW -> pu/MW reads better
        est = rows["coef"].to_numpy() * scale
        hw = rows["half_width"].to_numpy() * scale
        ax.fill_between(t, est - hw, est + hw, color="0.75", step="post", label="interval")
        ax.plot(t, est, color="tab:red", lw=1.0, drawstyle="steps-post", label="estimate")
        ax.plot(t, rows["true"].to_numpy() * scale, color="black", lw=1.0, label="true")
        ax.set_ylabel(f"{name}\n[pu/MW]")
        _time_axis(ax)
    axes[0].legend(loc="upper right", ncol=3, fontsize=8)
    axes[-1].set_xlabel("time (UTC)")
    fig.suptitle(f"Sensitivity coefficients: estimates and intervals ({result.controller})")
    return _save(fig, path)


def voltage_figure(result: SimulationResult, path: Path) -> Path:
    """The paper's Fig. 6a: voltages with control against the no-control envelope."""
    fig, ax = plt.subplots(figsize=(9, 3.6))
    k = max(1, len(result.index) // MAX_POINTS)
    t = result.index[::k]
    lo = -_block_max(-np.nanmin(result.vm_no_control_pu, axis=1), k)
    hi = _block_max(np.nanmax(result.vm_no_control_pu, axis=1), k)
    ax.fill_between(t, lo, hi, color="0.8", label="no control (all buses)")
    for bus in result.pmu_buses[1:]:
        col = result.bus_names.index(bus)
        ax.plot(t, _block_max(result.vm_pu[:, col], k), lw=0.8, label=bus)
    ax.axhline(result.v_max_pu, color="tab:red", ls="--", lw=0.8)
    ax.axhline(result.v_min_pu, color="tab:red", ls="--", lw=0.8)
    ax.set_ylabel("|v| [pu]")
    ax.set_xlabel("time (UTC)")
    ax.set_title(f"Voltages with control ({result.controller}) and without (grey)")
    ax.legend(loc="lower center", ncol=8, fontsize=7)
    _time_axis(ax)
    return _save(fig, path)


def pv_figure(result: SimulationResult, path: Path) -> Path:
    """The paper's Fig. 6b-c: each plant's output against its MPP."""
    n = len(result.plant_names)
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.4 * max(n, 1)), sharex=True)
    axes = np.atleast_1d(axes)
    for k, ax in enumerate(axes):
        t, (mpp, p, q) = _thin(
            result.index, result.p_mpp_kw[:, k], result.p_pv_kw[:, k], result.q_pv_kvar[:, k]
        )
        ax.fill_between(t, 0, mpp, color="0.8", label="MPP")
        ax.plot(t, p, color="tab:blue", lw=0.9, label="P delivered")
        if np.any(np.abs(q) > 1e-6):
            ax.plot(t, q, color="tab:green", lw=0.8, label="Q")
        ax.set_ylabel(f"{result.plant_names[k]} at {result.plant_buses[k]}\n[kW, kvar]")
        ax.legend(loc="upper right", fontsize=8)
        _time_axis(ax)
    axes[-1].set_xlabel("time (UTC)")
    return _save(fig, path)


def uncontrollable_figure(result: SimulationResult, path: Path) -> Path:
    """The paper's Fig. 6d-e: uncontrollable active and reactive injections."""
    fig, (ax_p, ax_q) = plt.subplots(2, 1, figsize=(9, 4.6), sharex=True)
    plant_buses = set(result.plant_buses)
    for k, bus in enumerate(result.injection_buses):
        if bus in plant_buses and not np.any(result.p_uncontrolled_kw[:, k]):
            continue
        t, (p, q) = _thin(
            result.index, result.p_uncontrolled_kw[:, k], result.q_uncontrolled_kvar[:, k]
        )
        ax_p.plot(t, p, lw=0.7, label=bus)
        ax_q.plot(t, q, lw=0.7, label=bus)
    ax_p.set_ylabel("P [kW]")
    ax_q.set_ylabel("Q [kvar]")
    ax_p.set_title("Uncontrollable injections (generator sign)")
    ax_p.legend(loc="upper right", ncol=5, fontsize=8)
    _time_axis(ax_p)
    _time_axis(ax_q)
    ax_q.set_xlabel("time (UTC)")
    return _save(fig, path)


def cycle_time_figure(result: SimulationResult, path: Path) -> Path:
    """The paper's Fig. 7: histogram of the cycle computation time."""
    ms = result.cycles["cycle_ms"].to_numpy(dtype=float)
    ms = ms[np.isfinite(ms)]
    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.hist(ms, bins=50, color="tab:blue")
    ax.set_xlabel("cycle computation time [ms]")
    ax.set_ylabel("cycles")
    if ms.size:
        ax.set_title(
            f"{ms.size} cycles: mean {ms.mean():.2f} ms, p99 {np.percentile(ms, 99):.2f} ms "
            "(paper: 12.8 s mean)",
            fontsize=9,
        )
    return _save(fig, path)


def comparison_figure(table: pd.DataFrame, path: Path) -> Path:
    """Controllers side by side: violation and curtailment."""
    fig, (ax_v, ax_c) = plt.subplots(1, 2, figsize=(10, 3.4))
    names = table["controller"].tolist()
    ax_v.bar(names, table["violation_pu_s"], color="tab:red")
    ax_v.set_ylabel("voltage violation [pu·s]")
    ax_v.set_title("Violation (lower is better)")
    ax_c.bar(names, table["curtailed_kwh"], color="tab:orange")
    ax_c.set_ylabel("curtailed PV energy [kWh]")
    ax_c.set_title("Curtailment (lower is better)")
    for ax in (ax_v, ax_c):
        ax.tick_params(axis="x", rotation=20)
        ax.grid(True, axis="y", alpha=0.3)
    return _save(fig, path)


def all_figures(result: SimulationResult, out: Path) -> list[Path]:
    """Write every figure of one run into ``out``; return their paths."""
    paths: list[Path | None] = [
        coefficient_figure(result, out / "coefficients.png"),
        voltage_figure(result, out / "voltages.png"),
        pv_figure(result, out / "pv.png"),
        uncontrollable_figure(result, out / "uncontrollable.png"),
        cycle_time_figure(result, out / "cycle_time.png"),
    ]
    return [p for p in paths if p is not None]


def figure_names(paths: Sequence[Path]) -> list[str]:
    """File names of the figures, for the HTML report."""
    return [p.name for p in paths]
