"""The report's figures, mirroring the paper's (PNG, matplotlib's Agg backend)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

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


def _utc(t: pd.DatetimeIndex) -> np.ndarray:
    """Timestamps as naive UTC ``datetime64``: the same date numbers, but matplotlib
    converts them in one vectorised step (a zone-aware index goes datetime by datetime in
    Python: 4.6 s of the 8.5 s a day's figures took)."""
    index = pd.DatetimeIndex(t)
    if index.tz is not None:
        index = index.tz_convert("UTC").tz_localize(None)
    return index.to_numpy()


def _thin(t: pd.DatetimeIndex, *ys: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Every k-th sample of long series, k chosen so that at most MAX_POINTS remain, the
    times as :func:`_utc`.

    Drawing 86 400 points per line costs seconds and shows nothing more at figure size;
    voltages use :func:`_block_max` instead, so that no excursion disappears.
    """
    k = max(1, len(t) // MAX_POINTS)
    return _utc(t[::k]), [np.asarray(y)[::k] for y in ys]


def _block_max(y: np.ndarray, k: int) -> np.ndarray:
    n = (len(y) // k) * k
    head = np.asarray(y[:n]).reshape(-1, k, *np.shape(y)[1:])
    out = np.nanmax(head, axis=1)
    return out if n == len(y) else np.concatenate([out, np.nanmax(y[n:], axis=0, keepdims=True)])


#: Unit of every coefficient the report shows (as in coefficients.parquet and ``estimate``).
COEFFICIENT_UNIT = {"p": "pu/kW", "q": "pu/kvar"}
#: Panels of the coefficient figure at most.
MAX_COEFFICIENTS = 8
#: Buses labelled in the voltage figure; beyond, the others form an envelope.
MAX_LABELLED_BUSES = 8


def site_timezone(result: SimulationResult) -> str:
    """The site's IANA zone from the result's scenario (``UTC`` when it cannot be read)."""
    import tomllib

    try:
        zone = tomllib.loads(result.scenario_toml).get("site", {}).get("timezone", "UTC")
    except tomllib.TOMLDecodeError:
        return "UTC"
    return str(zone) if zone else "UTC"


def _zone(result: SimulationResult, tz: str | None) -> str:
    """``tz`` as given, ``"site"`` (the default) for the site's zone."""
    return site_timezone(result) if tz in (None, "site") else str(tz)


def _time_axis(ax: plt.Axes, tz: str = "UTC") -> None:
    ax.xaxis.set_major_formatter(mdates.DateFormatter("%H:%M", tz=tz))
    ax.grid(True, alpha=0.3)


def _time_label(tz: str) -> str:
    return "time (UTC)" if tz == "UTC" else f"local time ({tz}; the files are in UTC)"


def worst_bus(result: SimulationResult) -> str | None:
    """The measured bus (slack excluded) with the highest voltage without control."""
    outputs = [b for b in result.pmu_buses[1:] if b in result.bus_names]
    if not outputs:
        return None
    cols = [result.bus_names.index(b) for b in outputs]
    peak = np.nanmax(result.vm_no_control_pu[:, cols], axis=0)
    return outputs[int(np.nanargmax(peak))] if np.isfinite(peak).any() else outputs[0]


def report_coefficients(result: SimulationResult) -> list[str]:
    """The coefficients the report shows, in order.

    On the DESL microgrid the paper's four (Table II); on any network, for each controllable
    plant at bus ``j``: ``Kp[j,j]`` (its own bus, when measured) and ``Kp[w,j]`` (``w`` the
    measured bus with the highest voltage without control), and the same ``Kq`` for
    four-quadrant plants; at most :data:`MAX_COEFFICIENTS`.
    """
    coefs = result.coefficients
    if not len(coefs):
        return []
    present = set(coefs["name"])
    chosen = [coefficient_name("p", b, w) for b, w in PAPER_COEFFICIENTS]
    chosen = [n for n in chosen if n in present]
    worst = worst_bus(result)
    for kind in ("p", "q"):
        for bus in dict.fromkeys(result.plant_buses):
            for out in (bus, worst):
                if out is None:
                    continue
                name = coefficient_name(kind, out, bus)
                if name in present and name not in chosen:
                    chosen.append(name)
    return chosen[:MAX_COEFFICIENTS]


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _finish(fig: plt.Figure, path: Path | None) -> Any:
    """Write and close ``fig`` (returning the path), or return it when ``path`` is None."""
    if path is None:
        fig.tight_layout()
        return fig
    return _save(fig, path)


def coefficient_figure(
    result: SimulationResult, path: Path | None, *, tz: str | None = "site"
) -> Path | plt.Figure | None:
    """The paper's Fig. 5: estimates with their bands against the model-based truth.

    The coefficients are those of :func:`report_coefficients` (the paper's four on DESL, the
    controllable plants' own on any network, Kq for four-quadrant plants), in pu/kW and
    pu/kvar. ``path=None`` returns the figure instead of writing it.
    """
    coefs = result.coefficients
    names = report_coefficients(result)
    if not names:
        return None
    zone = _zone(result, tz)
    fig, axes = plt.subplots(len(names), 1, figsize=(9, 2.0 * len(names) + 0.6), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, names, strict=True):
        rows = coefs[coefs["name"] == name]
        t = _utc(pd.DatetimeIndex(rows["timestamp"]))
        est = rows["coef"].to_numpy()
        hw = rows["half_width"].to_numpy()
        ax.fill_between(t, est - hw, est + hw, color="0.75", step="post", label="interval")
        ax.plot(t, est, color="tab:red", lw=1.0, drawstyle="steps-post", label="estimate")
        ax.plot(t, rows["true"].to_numpy(), color="black", lw=1.0, label="true")
        unit = COEFFICIENT_UNIT.get(str(rows["kind"].iloc[0]), "pu/kW")
        ax.set_title(name, fontsize=9, loc="left")
        ax.set_ylabel(f"[{unit}]")
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
        _time_axis(ax, zone)
    axes[0].legend(loc="upper right", ncol=3, fontsize=8)
    axes[-1].set_xlabel(_time_label(zone))
    fig.suptitle(f"Sensitivity coefficients: estimates and intervals ({result.controller})")
    return _finish(fig, path)


def voltage_figure(
    result: SimulationResult, path: Path | None, *, tz: str | None = "site"
) -> Path | plt.Figure:
    """The paper's Fig. 6a: voltages with control against the no-control envelope.

    Up to :data:`MAX_LABELLED_BUSES` measured buses are drawn and labelled; with more, the
    controlled voltages of every bus form a band and only the buses with the highest
    voltages are drawn, so the figure stays readable with 100 buses.
    """
    zone = _zone(result, tz)
    fig, ax = plt.subplots(figsize=(9, 3.8))
    k = max(1, len(result.index) // MAX_POINTS)
    t = _utc(result.index[::k])
    lo = -_block_max(-np.nanmin(result.vm_no_control_pu, axis=1), k)
    hi = _block_max(np.nanmax(result.vm_no_control_pu, axis=1), k)
    ax.fill_between(t, lo, hi, color="0.8", label="no control (all buses)")
    buses = [b for b in result.pmu_buses[1:] if b in result.bus_names]
    if len(buses) > MAX_LABELLED_BUSES:
        lo_c = -_block_max(-np.nanmin(result.vm_pu, axis=1), k)
        hi_c = _block_max(np.nanmax(result.vm_pu, axis=1), k)
        ax.fill_between(
            t, lo_c, hi_c, color="tab:blue", alpha=0.25, lw=0, label="with control (all buses)"
        )
        cols = [result.bus_names.index(b) for b in buses]
        peak = np.nanmax(result.vm_pu[:, cols], axis=0)
        order = np.argsort(-np.nan_to_num(peak, nan=-np.inf))[: MAX_LABELLED_BUSES // 2]
        buses = [buses[i] for i in order]
        title = f"highest {len(buses)} of {len(cols)} measured buses"
    else:
        title = "measured buses"
    for bus in buses:
        col = result.bus_names.index(bus)
        ax.plot(t, _block_max(result.vm_pu[:, col], k), lw=0.8, label=bus)
    ax.axhline(result.v_max_pu, color="tab:red", ls="--", lw=0.8)
    ax.axhline(result.v_min_pu, color="tab:red", ls="--", lw=0.8)
    ax.set_ylabel("|v| [pu]")
    ax.set_xlabel(_time_label(zone))
    ax.set_title(f"Voltages with control ({result.controller}; {title}) and without (grey)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
    _time_axis(ax, zone)
    return _finish(fig, path)


def pv_figure(
    result: SimulationResult, path: Path | None, *, tz: str | None = "site"
) -> Path | plt.Figure:
    """The paper's Fig. 6b-c: each plant's output against its MPP."""
    zone = _zone(result, tz)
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
        _time_axis(ax, zone)
    axes[-1].set_xlabel(_time_label(zone))
    return _finish(fig, path)


def uncontrollable_figure(
    result: SimulationResult, path: Path | None, *, tz: str | None = "site"
) -> Path | plt.Figure:
    """The paper's Fig. 6d-e: uncontrollable active and reactive injections.

    With more than :data:`MAX_LABELLED_BUSES` such buses, the largest by energy are drawn.
    """
    zone = _zone(result, tz)
    fig, (ax_p, ax_q) = plt.subplots(2, 1, figsize=(9, 4.6), sharex=True)
    plant_buses = set(result.plant_buses)
    shown = [
        k
        for k, bus in enumerate(result.injection_buses)
        if not (bus in plant_buses and not np.any(result.p_uncontrolled_kw[:, k]))
    ]
    if len(shown) > MAX_LABELLED_BUSES:
        energy = np.nansum(np.abs(result.p_uncontrolled_kw[:, shown]), axis=0)
        shown = [shown[i] for i in np.argsort(-energy)[:MAX_LABELLED_BUSES]]
    for k, bus in enumerate(result.injection_buses):
        if k not in shown:
            continue
        t, (p, q) = _thin(
            result.index, result.p_uncontrolled_kw[:, k], result.q_uncontrolled_kvar[:, k]
        )
        ax_p.plot(t, p, lw=0.7, label=bus)
        ax_q.plot(t, q, lw=0.7, label=bus)
    ax_p.set_ylabel("P [kW]")
    ax_q.set_ylabel("Q [kvar]")
    ax_p.set_title("Uncontrollable injections (generator sign)")
    ax_p.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
    _time_axis(ax_p, zone)
    _time_axis(ax_q, zone)
    ax_q.set_xlabel(_time_label(zone))
    return _finish(fig, path)


def cycle_time_figure(result: SimulationResult, path: Path | None) -> Path | plt.Figure:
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
    return _finish(fig, path)


def comparison_figure(table: pd.DataFrame, path: Path) -> Path:
    """Controllers side by side: violation and curtailment, every bar labelled.

    Violations span orders of magnitude (no control: ~100 pu·s; robust: ~1e-3), so that
    panel is on a log scale when they do, with each bar's value written on it (0 included).
    """
    fig, (ax_v, ax_c) = plt.subplots(1, 2, figsize=(10, 3.6))
    names = table["controller"].tolist()
    viol = table["violation_pu_s"].to_numpy(dtype=float)
    positive = viol[viol > 0]
    log = positive.size > 0 and positive.max() / positive.min() > 50
    if log:
        floor = positive.min() / 10
        bars = ax_v.bar(names, np.where(viol > 0, viol, floor), color="tab:red")
        ax_v.set_yscale("log")
        ax_v.set_ylim(bottom=floor)
        ax_v.set_ylabel("voltage violation [pu·s] (log)")
    else:
        bars = ax_v.bar(names, viol, color="tab:red")
        ax_v.set_ylabel("voltage violation [pu·s]")
    ax_v.bar_label(bars, labels=[f"{v:.2g}" for v in viol], fontsize=7, padding=1)
    ax_v.set_title("Violation (lower is better)")
    cur = table["curtailed_kwh"].to_numpy(dtype=float)
    bars = ax_c.bar(names, cur, color="tab:orange")
    ax_c.bar_label(bars, labels=[f"{v:.3g}" for v in cur], fontsize=7, padding=1)
    ax_c.set_ylabel("curtailed PV energy [kWh]")
    ax_c.set_title("Curtailment (lower is better)")
    for ax in (ax_v, ax_c):
        ax.tick_params(axis="x", rotation=20)
        ax.grid(True, axis="y", alpha=0.3)
        ax.margins(y=0.15)
    return _save(fig, path)


def all_figures(result: SimulationResult, out: Path, *, tz: str | None = "site") -> list[Path]:
    """Write every figure of one run into ``out``; return their paths.

    ``tz``: the time axis's zone, ``"site"`` (the scenario's ``site.timezone``, the default)
    or an IANA name such as ``"UTC"``.
    """
    paths: list[Path | plt.Figure | None] = [
        coefficient_figure(result, out / "coefficients.png", tz=tz),
        voltage_figure(result, out / "voltages.png", tz=tz),
        pv_figure(result, out / "pv.png", tz=tz),
        uncontrollable_figure(result, out / "uncontrollable.png", tz=tz),
        cycle_time_figure(result, out / "cycle_time.png"),
    ]
    return [p for p in paths if isinstance(p, Path)]


def figure_names(paths: Sequence[Path]) -> list[str]:
    """File names of the figures, for the HTML report."""
    return [p.name for p in paths]
