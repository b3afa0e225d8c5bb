"""The named result of a simulated day: what the twin did, what the loop saw and decided."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import pandas as pd
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: How much of a run is written (``--outputs``): see :mod:`voltsense.simulation.outputs`.
Outputs = Literal["full", "light", "metrics"]
#: The values of :data:`Outputs`, the fullest first.
OUTPUTS: tuple[str, ...] = get_args(Outputs)

# The paper's Table II coefficients: (output bus, injection bus).
PAPER_COEFFICIENTS: tuple[tuple[str, str], ...] = (
    ("B09", "B03"),
    ("B09", "B09"),
    ("B11", "B03"),
    ("B11", "B11"),
)


def coefficient_name(kind: str, bus: str, wrt_bus: str) -> str:
    """``Kp[B09,B03]``-style name of a coefficient (``kind`` is ``"p"`` or ``"q"``)."""
    return f"K{kind}[{bus},{wrt_bus}]"


def coefficient_frame(
    timestamps: pd.DatetimeIndex,
    *,
    output_buses: tuple[str, ...] | list[str],
    p_buses: tuple[str, ...] | list[str],
    q_buses: tuple[str, ...] | list[str],
    kp: FloatArray,
    dkp: FloatArray,
    kp_true: FloatArray,
    kq: FloatArray,
    dkq: FloatArray,
    kq_true: FloatArray,
) -> pd.DataFrame:
    """Long-form estimates vs truth, one row per (cycle, coefficient), built vectorised.

    ``kp``, ``dkp``, ``kp_true`` are ``(n_cycles, n_out, n_p)`` (``kq``… ``(n_cycles, n_out,
    n_q)``): estimate, half-width and the twin's coefficient of each cycle. Rows run cycle by
    cycle, the ``p`` block before the ``q`` block, each output by output and then injection
    by injection, with the columns ``timestamp, name, kind, bus, wrt_bus, coef, half_width,
    true`` (issue 13: the same frame a loop of dicts built in ~0.6 s for a day).
    """
    n_c = len(timestamps)
    labels: list[tuple[str, str, str]] = [
        (kind, bus, wrt)
        for kind, wrt_buses in (("p", p_buses), ("q", q_buses))
        for bus in output_buses
        for wrt in wrt_buses
    ]
    block = len(labels)

    def values(p: FloatArray, q: FloatArray) -> FloatArray:
        both = np.concatenate(
            [np.asarray(p, float).reshape(n_c, -1), np.asarray(q, float).reshape(n_c, -1)],
            axis=1,
        )
        return both.reshape(-1)

    def column(k: int) -> NDArray[np.object_]:
        return np.tile(np.array([lab[k] for lab in labels], dtype=object), n_c)

    names = np.array([coefficient_name(*lab) for lab in labels], dtype=object)
    return pd.DataFrame(
        {
            "timestamp": timestamps.repeat(block),
            "name": np.tile(names, n_c),
            "kind": column(0),
            "bus": column(1),
            "wrt_bus": column(2),
            "coef": values(kp, kq),
            "half_width": values(dkp, dkq),
            "true": values(kp_true, kq_true),
        }
    )


@dataclass(frozen=True, eq=False, repr=False)
class SimulationResult:
    """Everything a simulated day produced. Arrays are time-first, 1 s per row.

    Attributes
    ----------
    controller : str
        Controller name.
    index : pandas.DatetimeIndex
        UTC time of each second.
    bus_names, pmu_buses, injection_buses, plant_names, plant_buses : tuple of str
    vm_pu, vm_no_control_pu : (T, n_bus)
        True voltages of the twin with this controller and without control [pu].
    vm_meas_pu : (T, n_pmu)
        Measured voltage magnitudes (what the loop saw) [pu].
    p_meas_kw, q_meas_kvar : (T, n_inj)
        Measured injections at the injection buses [kW], [kvar].
    p_uncontrolled_kw, q_uncontrolled_kvar : (T, n_inj)
        True uncontrollable injections at the injection buses (plants excluded).
    p_mpp_kw : (T, n_pv)
        True maximum power available to each controllable plant [kW].
    p_pv_kw, q_pv_kvar : (T, n_pv)
        What each plant delivered [kW], [kvar].
    p_set_kw, q_set_kvar : (T, n_pv)
        Setpoints in force (``inf`` = no cap) [kW], [kvar].
    vm_slack_pu : (T,)
    cycles : pandas.DataFrame
        One row per control cycle (time, status, fallback, reason, cycle_ms, solve_ms,
        margins, slack).
    coefficients : pandas.DataFrame
        Long form, one row per cycle and reported coefficient: ``timestamp, name, kind, bus,
        wrt_bus, coef, half_width, true``.
    metrics : dict
        The content of ``metrics.json``: exactly the keys listed in docs/simulation.md ("Outputs").
    details : dict
        Everything else worth keeping (``details.json``): fallback reasons, cycles in which
        the controller's voltage slack was needed, counters, the measured buses.
    line_loading : pandas.DataFrame
        One row per line of the twin, the most loaded first
        (:func:`voltsense.grid.loading.line_loading_summary`: ampacity [A], highest and mean
        loading [%], seconds above 100 %, time of the highest loading); ``lines.csv``.
    """

    controller: str
    scenario_name: str
    scenario_toml: str
    index: pd.DatetimeIndex
    bus_names: tuple[str, ...]
    pmu_buses: tuple[str, ...]
    injection_buses: tuple[str, ...]
    plant_names: tuple[str, ...]
    plant_buses: tuple[str, ...]
    v_min_pu: float
    v_max_pu: float
    vm_pu: FloatArray
    vm_no_control_pu: FloatArray
    vm_meas_pu: FloatArray
    p_meas_kw: FloatArray
    q_meas_kvar: FloatArray
    p_uncontrolled_kw: FloatArray
    q_uncontrolled_kvar: FloatArray
    p_mpp_kw: FloatArray
    p_pv_kw: FloatArray
    q_pv_kvar: FloatArray
    p_set_kw: FloatArray
    q_set_kvar: FloatArray
    vm_slack_pu: FloatArray
    cycles: pd.DataFrame
    coefficients: pd.DataFrame
    metrics: dict[str, Any]
    details: dict[str, Any]
    line_loading: pd.DataFrame = field(default_factory=pd.DataFrame)

    def measurements(self) -> pd.DataFrame:
        """What the PMUs reported, in the table format ``voltsense estimate`` reads.

        Columns ``timestamp`` (UTC), ``vm_pu.<bus>`` at the PMU buses (slack first),
        ``p_kw.<bus>`` and ``q_kvar.<bus>`` at the injection buses; NaN where a dropout was;
        ``control_sample``: True on the rows the controller decided on (the second before each
        cycle), which ``estimate`` bridges (docs/estimation.md, "Closed-loop identification").
        """
        cols: dict[str, Any] = {"timestamp": self.index}
        for k, bus in enumerate(self.pmu_buses):
            cols[f"vm_pu.{bus}"] = self.vm_meas_pu[:, k]
        for k, bus in enumerate(self.injection_buses):
            cols[f"p_kw.{bus}"] = self.p_meas_kw[:, k]
            cols[f"q_kvar.{bus}"] = self.q_meas_kvar[:, k]
        control = np.zeros(len(self.index), dtype=bool)
        if len(self.cycles):
            rows = self.index.get_indexer(pd.DatetimeIndex(self.cycles["timestamp"])) - 1
            control[rows[rows >= 0]] = True
        cols["control_sample"] = control
        return pd.DataFrame(cols)

    def day_series(self) -> pd.DataFrame:
        """The 1-s series that do not depend on the controller, indexed by ``timestamp``.

        ``vm_slack_pu``, ``vm_no_control_pu.<bus>`` (every bus, no control), the
        uncontrollable injections ``p_uncontrolled_kw.<bus>`` / ``q_uncontrolled_kvar.<bus>``
        at the injection buses, and each plant's MPP ``p_mpp_kw.<plant>``. Every controller
        of one scenario and seed has the same values (the content of ``day.parquet`` under
        ``--controller all``).
        """
        cols: dict[str, Any] = {"vm_slack_pu": self.vm_slack_pu}
        for k, bus in enumerate(self.bus_names):
            cols[f"vm_no_control_pu.{bus}"] = self.vm_no_control_pu[:, k]
        for k, bus in enumerate(self.injection_buses):
            cols[f"p_uncontrolled_kw.{bus}"] = self.p_uncontrolled_kw[:, k]
            cols[f"q_uncontrolled_kvar.{bus}"] = self.q_uncontrolled_kvar[:, k]
        for k, name in enumerate(self.plant_names):
            cols[f"p_mpp_kw.{name}"] = self.p_mpp_kw[:, k]
        frame = pd.DataFrame(cols, index=self.index)
        frame.index.name = "timestamp"
        return frame

    def timeseries(self, *, measured: bool = True, day: bool = True) -> pd.DataFrame:
        """The 1-s time series as one wide frame.

        Estimates, half-widths and true values of the reported coefficients are those of the
        latest cycle (held between cycles).

        Parameters
        ----------
        measured : bool, default True
            Include what the sensors reported (``vm_meas_pu.*``, ``p_meas_kw.*``,
            ``q_meas_kvar.*``): the content of :meth:`measurements`, which the written
            ``timeseries.parquet`` leaves to ``measurements.parquet``.
        day : bool, default True
            Include the columns that do not depend on the controller (:meth:`day_series`:
            slack voltage, no-control voltages, uncontrollable injections, MPP), which
            ``--controller all`` writes once, to ``day.parquet``.
        """
        cols: dict[str, Any] = {}
        shared = self.day_series() if day else None
        if shared is not None:
            cols["vm_slack_pu"] = shared["vm_slack_pu"].to_numpy()
        for k, bus in enumerate(self.bus_names):
            cols[f"vm_pu.{bus}"] = self.vm_pu[:, k]
        if shared is not None:
            for name in shared.columns[1:]:
                cols[name] = shared[name].to_numpy()
        if measured:
            for k, bus in enumerate(self.pmu_buses):
                cols[f"vm_meas_pu.{bus}"] = self.vm_meas_pu[:, k]
            for k, bus in enumerate(self.injection_buses):
                cols[f"p_meas_kw.{bus}"] = self.p_meas_kw[:, k]
                cols[f"q_meas_kvar.{bus}"] = self.q_meas_kvar[:, k]
        for k, name in enumerate(self.plant_names):
            cols[f"p_pv_kw.{name}"] = self.p_pv_kw[:, k]
            cols[f"q_pv_kvar.{name}"] = self.q_pv_kvar[:, k]
            cols[f"p_set_kw.{name}"] = self.p_set_kw[:, k]
            cols[f"q_set_kvar.{name}"] = self.q_set_kvar[:, k]
        frame = pd.DataFrame(cols, index=self.index)
        frame.index.name = "timestamp"
        if len(self.coefficients):
            wide = self.coefficients.pivot_table(
                index="timestamp", columns="name", values=["coef", "half_width", "true"]
            )
            wide.columns = [f"{value}.{name}" for value, name in wide.columns]
            frame = frame.join(wide.reindex(frame.index, method="ffill"))
        return frame

    # -- reading a result in Python (issue 14) ---------------------------------------------

    def __repr__(self) -> str:
        v = self.metrics.get("voltage", {})
        c = self.metrics.get("curtailment", {})
        hours = len(self.index) / 3600.0
        return (
            f"SimulationResult({self.scenario_name!r}, controller={self.controller!r}, "
            f"{hours:.3g} h from {self.index[0]:%Y-%m-%d %H:%M} UTC, {len(self.bus_names)} "
            f"buses, {len(self.plant_names)} plants; max {v.get('max_pu', float('nan')):.4f} "
            f"pu, {v.get('seconds_above_max', float('nan')):.0f} s above "
            f"{self.v_max_pu:g} pu, curtailed {c.get('curtailed_kwh', float('nan')):.3g} kWh)"
        )

    def summary(self) -> pd.DataFrame:
        """The headline numbers with and without control, one row per metric.

        Columns ``with control`` and ``without control`` (curtailment and timing only in
        the first), units in the metric names (``_pu``, ``_s``, ``_kwh``, ``_ms``).
        """
        m = self.metrics
        rows: dict[str, dict[str, Any]] = {}
        for key, value in m["voltage"].items():
            rows[key] = {
                "with control": value,
                "without control": m["voltage_no_control"].get(key),
            }
        available = m["curtailment"].get("available_kwh")
        for key, value in m["curtailment"].items():
            # without control every plant delivers its MPP: nothing is curtailed
            uncontrolled = {"delivered_kwh": available, "curtailed_kwh": 0.0}.get(key, value)
            if key == "curtailed_share":
                uncontrolled = 0.0
            rows[key] = {"with control": value, "without control": uncontrolled}
        for key in ("cycles", "cycle_ms_p50", "cycle_ms_p99", "fallbacks", "wall_s"):
            if key in m["timing"]:
                rows[key] = {"with control": m["timing"][key], "without control": None}
        frame = pd.DataFrame.from_dict(rows, orient="index")
        frame.index.name = f"{self.scenario_name} / {self.controller}"
        return frame

    def save(self, out: str | Path, *, outputs: Outputs = "full") -> list[Path]:
        """Write the run to directory ``out`` as ``voltsense simulate --out`` does.

        ``outputs``: ``"full"``, ``"light"`` (no 1-s files) or ``"metrics"``; returns the
        files written.
        """
        from voltsense.simulation.outputs import write_run

        return write_run(Path(out), self, outputs=outputs)

    def plot_voltages(self, *, tz: str = "site") -> Any:
        """The voltage figure of the report (a matplotlib ``Figure``; ``tz`` as in the
        report: ``"site"`` for the site's zone, or an IANA name such as ``"UTC"``)."""
        from voltsense.report.figures import voltage_figure

        return voltage_figure(self, None, tz=tz)

    def plot_coefficients(self, *, tz: str = "site") -> Any:
        """The coefficient figure of the report (estimates, intervals, truth; pu/kW and
        pu/kvar), or None when the run has no cycle."""
        from voltsense.report.figures import coefficient_figure

        return coefficient_figure(self, None, tz=tz)

    def plot_pv(self, *, tz: str = "site") -> Any:
        """Each controllable plant's output against its MPP (a matplotlib ``Figure``)."""
        from voltsense.report.figures import pv_figure

        return pv_figure(self, None, tz=tz)
