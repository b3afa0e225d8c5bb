"""Control outcome metrics (docs/simulation.md, "Outputs"): voltages, curtailment, cycle timing.

Pure functions over arrays; the keys they return are those of ``metrics.json``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike


def voltage_metrics(
    vm_pu: ArrayLike, *, v_min_pu: float, v_max_pu: float, dt_s: float = 1.0
) -> dict[str, float]:
    """Voltage block of ``metrics.json`` from true voltages shaped ``(T, n_bus)``.

    Returns
    -------
    dict
        ``max_pu``, ``min_pu`` over all buses and times; ``seconds_above_max`` and
        ``seconds_below_min``: time during which at least one bus is outside the limit [s];
        ``violation_pu_s``: integral over time of the worst bus's distance outside the
        limits [pu·s]. NaN samples (non-converged snapshots) are ignored.
    """
    v = np.asarray(vm_pu, dtype=float)
    v = v.reshape(v.shape[0], -1)
    with np.errstate(invalid="ignore"):
        above = np.nanmax(np.clip(v - v_max_pu, 0.0, None), axis=1)
        below = np.nanmax(np.clip(v_min_pu - v, 0.0, None), axis=1)
    above = np.nan_to_num(above)
    below = np.nan_to_num(below)
    return {
        "max_pu": float(np.nanmax(v)),
        "min_pu": float(np.nanmin(v)),
        "seconds_above_max": float(np.count_nonzero(above > 0) * dt_s),
        "seconds_below_min": float(np.count_nonzero(below > 0) * dt_s),
        "violation_pu_s": float(np.sum(np.maximum(above, below)) * dt_s),
    }


def curtailment_metrics(
    p_available_kw: ArrayLike, p_delivered_kw: ArrayLike, *, dt_s: float = 1.0
) -> dict[str, float]:
    """Curtailment block from available and delivered PV power shaped ``(T, n_pv)`` [kW]."""
    avail = (
        float(np.nansum(np.clip(np.asarray(p_available_kw, dtype=float), 0, None))) * dt_s / 3600
    )
    deliv = (
        float(np.nansum(np.clip(np.asarray(p_delivered_kw, dtype=float), 0, None))) * dt_s / 3600
    )
    curtailed = max(avail - deliv, 0.0)
    return {
        "available_kwh": avail,
        "delivered_kwh": deliv,
        "curtailed_kwh": curtailed,
        "curtailed_share": curtailed / avail if avail > 0 else 0.0,
    }


def timing_metrics(
    cycle_ms: ArrayLike, *, fallbacks: int, wall_s: float, triggered_cycles: int = 0
) -> dict[str, Any]:
    """Timing block from the measured cycle times [ms] (``cycles`` counts triggered ones)."""
    ms = np.asarray(cycle_ms, dtype=float)
    ms = ms[np.isfinite(ms)]
    if ms.size == 0:
        stats = dict.fromkeys(
            ("cycle_ms_mean", "cycle_ms_p50", "cycle_ms_p99", "cycle_ms_max"), 0.0
        )
    else:
        stats = {
            "cycle_ms_mean": float(ms.mean()),
            "cycle_ms_p50": float(np.percentile(ms, 50)),
            "cycle_ms_p99": float(np.percentile(ms, 99)),
            "cycle_ms_max": float(ms.max()),
        }
    return {
        "cycles": int(ms.size),
        **stats,
        "fallbacks": int(fallbacks),
        "triggered_cycles": int(triggered_cycles),
        "wall_s": float(wall_s),
    }
