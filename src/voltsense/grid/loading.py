"""Line currents and loading against ampacity from solved voltages (vectorised over time).

The current at each end of a line follows from its pi model and the phasors at its two
buses, in absolute units: with phase-to-neutral voltages ``V_f, V_t`` [V], series impedance
``Z = r + jx`` [Ω] and total shunt susceptance ``B`` [S] (half at each end),

    I_f = (V_f - V_t) / Z + j B/2 · V_f,      I_t = (V_t - V_f) / Z + j B/2 · V_t.

The loading of a line is the larger end current over its ampacity ``max_i_a``, in percent,
as pandapower's ``res_line.loading_percent`` (derating factor 1).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from voltsense.errors import ConfigError

FloatArray = NDArray[np.float64]

#: Columns of :func:`line_loading_summary`, in order.
SUMMARY_COLUMNS = (
    "line",
    "from_bus",
    "to_bus",
    "max_i_a",
    "max_loading_percent",
    "mean_loading_percent",
    "seconds_over_100",
    "time_of_max",
)


class LineModel:
    """The lines of a network, ready to turn bus voltages into line currents.

    Parameters
    ----------
    lines : pandas.DataFrame
        :attr:`voltsense.grid.Network.lines`: ``name, from_bus, to_bus, r_ohm, x_ohm, b_s,
        max_i_a`` (bus names, [Ω], [S], [A]).
    bus_names : sequence of str
        The network's buses, in the column order of the voltages given later.
    vn_kv : array_like
        Nominal (line-to-line) voltage of each bus [kV].
    """

    def __init__(self, lines: pd.DataFrame, bus_names: Sequence[str], vn_kv: ArrayLike) -> None:
        position = {b: k for k, b in enumerate(bus_names)}
        missing = sorted(
            {str(b) for b in (*lines.get("from_bus", ()), *lines.get("to_bus", ()))} - set(position)
        )
        if missing:
            raise ConfigError(
                f"the line table names buses the network does not have: {', '.join(missing)}",
                source="line loading",
            )
        self.names: tuple[str, ...] = tuple(str(n) for n in lines.get("name", ()))
        self.from_bus: tuple[str, ...] = tuple(str(b) for b in lines.get("from_bus", ()))
        self.to_bus: tuple[str, ...] = tuple(str(b) for b in lines.get("to_bus", ()))
        self._f = np.array([position[b] for b in self.from_bus], dtype=np.int64)
        self._t = np.array([position[b] for b in self.to_bus], dtype=np.int64)
        self._base_v = np.asarray(vn_kv, dtype=float) * 1e3 / np.sqrt(3.0)
        if len(lines):
            z = lines["r_ohm"].to_numpy(dtype=float) + 1j * lines["x_ohm"].to_numpy(dtype=float)
            self._y_series = 1.0 / z
            self._y_half = 0.5j * lines["b_s"].to_numpy(dtype=float)
            self.max_i_a: FloatArray = lines["max_i_a"].to_numpy(dtype=float)
        else:
            self._y_series = np.zeros(0, dtype=complex)
            self._y_half = np.zeros(0, dtype=complex)
            self.max_i_a = np.zeros(0)

    @property
    def n_line(self) -> int:
        """Number of lines."""
        return len(self.names)

    def currents_a(self, vm_pu: ArrayLike, va_degree: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Current magnitudes at the from and to ends of every line [A], each ``(T, n_line)``.

        Parameters
        ----------
        vm_pu, va_degree : array_like, (T, n_bus)
            Voltage magnitudes [pu] and angles [°] of every bus.
        """
        vm = np.atleast_2d(np.asarray(vm_pu, dtype=float))
        va = np.atleast_2d(np.asarray(va_degree, dtype=float))
        v = vm * self._base_v * np.exp(1j * np.deg2rad(va))
        v_f, v_t = v[:, self._f], v[:, self._t]
        series = (v_f - v_t) * self._y_series
        i_f = np.abs(series + self._y_half * v_f)
        i_t = np.abs(-series + self._y_half * v_t)
        return i_f, i_t

    def loading_percent(self, vm_pu: ArrayLike, va_degree: ArrayLike) -> FloatArray:
        """The larger end current of each line over its ampacity [%], ``(T, n_line)``.

        NaN for a line without an ampacity (``max_i_a`` NaN or not positive).
        """
        i_f, i_t = self.currents_a(vm_pu, va_degree)
        with np.errstate(divide="ignore", invalid="ignore"):
            rating = np.where(self.max_i_a > 0, self.max_i_a, np.nan)
            return np.asarray(100.0 * np.fmax(i_f, i_t) / rating, dtype=float)


def line_loading_summary(
    model: LineModel, loading_percent: ArrayLike, index: pd.DatetimeIndex
) -> pd.DataFrame:
    """One row per line, the most loaded first: ampacity [A], highest and mean loading [%],
    seconds above 100 % and the time of the highest loading (UTC).

    Parameters
    ----------
    model : LineModel
    loading_percent : array_like, (T, n_line)
        Loading of each line at each second [%] (NaN rows, such as unsolved seconds, are
        left out).
    index : pandas.DatetimeIndex
        Time of each row.
    """
    loading = np.asarray(loading_percent, dtype=float)
    if model.n_line == 0 or loading.size == 0:
        return pd.DataFrame({c: [] for c in SUMMARY_COLUMNS})
    finite = np.isfinite(loading)
    any_finite = finite.any(axis=0)
    filled = np.where(finite, loading, -np.inf)
    at_max = np.argmax(filled, axis=0)
    with np.errstate(invalid="ignore"):
        peak = np.where(any_finite, filled[at_max, np.arange(model.n_line)], np.nan)
        mean = np.where(
            any_finite,
            np.where(finite, loading, 0.0).sum(axis=0) / np.maximum(finite.sum(axis=0), 1),
            np.nan,
        )
    frame = pd.DataFrame(
        {
            "line": list(model.names),
            "from_bus": list(model.from_bus),
            "to_bus": list(model.to_bus),
            "max_i_a": model.max_i_a,
            "max_loading_percent": peak,
            "mean_loading_percent": mean,
            "seconds_over_100": np.sum(np.where(finite, loading, 0.0) > 100.0, axis=0),
            "time_of_max": pd.DatetimeIndex(
                [index[k] if ok else pd.NaT for k, ok in zip(at_max, any_finite, strict=True)]
            ),
        }
    )
    return frame.sort_values(
        "max_loading_percent", ascending=False, na_position="last", kind="stable"
    ).reset_index(drop=True)
