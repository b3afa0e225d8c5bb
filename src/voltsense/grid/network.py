"""The grid model: buses, admittance matrix, base injections; power flow and coefficients."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from voltsense.errors import ConfigError, PowerFlowDivergence
from voltsense.grid.from_pandapower import import_pandapower
from voltsense.grid.powerflow import PowerFlowResult, _Factor, factorise, solve_batch
from voltsense.grid.sensitivity import Sensitivities, sensitivities

FloatArray = NDArray[np.float64]


class Network:
    """A balanced single-phase-equivalent grid with one slack bus (bus 0).

    Build one with :meth:`from_pandapower` or a function of :mod:`voltsense.networks`.

    Sign convention: injections use the generator sign (positive = power into the grid), in
    ``bus_names`` order; the slack's entries are ignored on input. Per unit on each bus's
    ``vn_kv`` and the network's ``s_base_mva``.

    Attributes
    ----------
    bus_names : tuple of str
        Every bus, the slack first.
    vn_kv : array
        Nominal voltage of each bus [kV].
    ybus : scipy.sparse.csr_matrix
        Bus admittance matrix [pu].
    s_base_mva : float
        Power base [MVA].
    vm_slack_pu, va_slack_degree : float
        Default slack voltage magnitude [pu] and angle [°].
    p_kw, q_kvar : array
        The source network's own injections (loads, static generators, storage) [kW], [kvar].
    lines : pandas.DataFrame
        Line data in absolute units (``r_ohm``, ``x_ohm``, ``b_s``, ``max_i_a``), kept for
        current and congestion work.
    """

    def __init__(
        self,
        *,
        bus_names: tuple[str, ...],
        vn_kv: ArrayLike,
        ybus: sp.spmatrix,
        s_base_mva: float,
        vm_slack_pu: float = 1.0,
        va_slack_degree: float = 0.0,
        p_kw: ArrayLike | None = None,
        q_kvar: ArrayLike | None = None,
        lines: pd.DataFrame | None = None,
        pandapower_bus: dict[int, int] | None = None,
        name: str = "",
        f_hz: float = 50.0,
    ) -> None:
        n = len(bus_names)
        problems = []
        if len(set(bus_names)) != n:
            problems.append("bus_names must be unique")
        y = sp.csr_matrix(ybus, dtype=complex)
        if y.shape != (n, n):
            problems.append(f"ybus must be ({n}, {n}) for {n} buses, got {y.shape}")
        if n < 1:
            problems.append("a network needs at least the slack bus")
        if problems:
            raise ConfigError(problems, source=f"network {name!r}")
        self.bus_names: tuple[str, ...] = tuple(bus_names)
        self.vn_kv: FloatArray = np.asarray(vn_kv, dtype=float)
        self.ybus: sp.csr_matrix = y
        self.s_base_mva = float(s_base_mva)
        self.vm_slack_pu = float(vm_slack_pu)
        self.va_slack_degree = float(va_slack_degree)
        self.p_kw: FloatArray = np.zeros(n) if p_kw is None else np.asarray(p_kw, dtype=float)
        self.q_kvar: FloatArray = np.zeros(n) if q_kvar is None else np.asarray(q_kvar, dtype=float)
        self.lines = lines if lines is not None else pd.DataFrame()
        self.pandapower_bus = dict(pandapower_bus or {})
        self.name = name
        self.f_hz = float(f_hz)
        self._factor: _Factor | None = None

    # Pickling (for process pools and Dask) drops the cached factorisation.
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_factor"] = None
        return state

    def __repr__(self) -> str:
        return f"Network({self.name!r}, {self.n_bus} buses, slack {self.bus_names[0]!r})"

    @classmethod
    def from_pandapower(cls, net: Any, *, name: str | None = None) -> Network:
        """Build a network from a balanced pandapower network with one ``ext_grid``.

        Raises
        ------
        ConfigError
            Listing every unsupported or inconsistent element at once.
        """
        imported = import_pandapower(net)
        return cls(
            bus_names=imported.bus_names,
            vn_kv=imported.vn_kv,
            ybus=imported.ybus,
            s_base_mva=imported.s_base_mva,
            vm_slack_pu=imported.vm_slack_pu,
            va_slack_degree=imported.va_slack_degree,
            p_kw=imported.p_kw,
            q_kvar=imported.q_kvar,
            lines=imported.line_table,
            pandapower_bus=imported.pandapower_bus,
            name=name if name is not None else str(getattr(net, "name", "") or ""),
            f_hz=imported.f_hz,
        )

    @property
    def n_bus(self) -> int:
        """Number of buses, slack included."""
        return len(self.bus_names)

    @property
    def slack(self) -> str:
        """Name of the slack bus."""
        return self.bus_names[0]

    def index(self, buses: str | list[str] | tuple[str, ...]) -> Any:
        """Position(s) of bus name(s) in ``bus_names``; unknown names raise ``ConfigError``."""
        names = [buses] if isinstance(buses, str) else list(buses)
        lookup = {b: k for k, b in enumerate(self.bus_names)}
        missing = [b for b in names if b not in lookup]
        if missing:
            unknown = ", ".join(map(repr, missing))
            where = self.name or "the network"
            raise ConfigError(
                f"unknown bus {unknown}; buses of {where}: {', '.join(self.bus_names)}"
            )
        positions = [lookup[b] for b in names]
        return positions[0] if isinstance(buses, str) else np.array(positions, dtype=np.int64)

    def _factorised(self) -> _Factor:
        if self._factor is None:
            self._factor = factorise(self.ybus)
        return self._factor

    def power_flow(
        self,
        p_kw: ArrayLike,
        q_kvar: ArrayLike,
        *,
        vm_slack_pu: float | ArrayLike | None = None,
        strict: bool = False,
        tolerance_pu: float = 1e-11,
        max_iterations: int = 60,
    ) -> PowerFlowResult:
        """Solve the power flow of one snapshot ``(n_bus,)`` or a batch ``(T, n_bus)``.

        Parameters
        ----------
        p_kw, q_kvar : array
            Injections, generator sign, in ``bus_names`` order [kW], [kvar].
        vm_slack_pu : float or array (T,), optional
            Slack voltage magnitude [pu]; default the network's.
        strict : bool
            Raise :class:`~voltsense.errors.PowerFlowDivergence` if any snapshot fails.
        tolerance_pu : float
            Largest voltage update of the fixed point at convergence [pu].
        max_iterations : int
            Fixed-point iterations before a snapshot is handed to Newton-Raphson.

        Returns
        -------
        PowerFlowResult
        """
        vm0 = self.vm_slack_pu if vm_slack_pu is None else vm_slack_pu
        result = solve_batch(
            self.ybus,
            self._factorised(),
            np.asarray(p_kw, dtype=float),
            np.asarray(q_kvar, dtype=float),
            vm_slack_pu=np.asarray(vm0, dtype=float),
            va_slack_degree=self.va_slack_degree,
            s_base_mva=self.s_base_mva,
            tolerance_pu=tolerance_pu,
            max_iterations=max_iterations,
        )
        if strict and not np.all(result.converged):
            bad = np.flatnonzero(~np.atleast_1d(result.converged))
            raise PowerFlowDivergence(
                f"power flow did not converge for {bad.size} snapshot(s): "
                f"{bad[:10].tolist()}{' ...' if bad.size > 10 else ''}",
                snapshots=bad.tolist(),
            )
        return result

    def sensitivities(self, result: PowerFlowResult) -> Sensitivities:
        """Model-based coefficients ``∂|v_i|/∂p_j``, ``∂|v_i|/∂q_j`` at the points of ``result``."""
        if np.shape(result.vm_pu)[-1] != self.n_bus:
            raise ConfigError(
                f"result has {np.shape(result.vm_pu)[-1]} buses, this network {self.n_bus}"
            )
        return sensitivities(self.ybus, result, s_base_mva=self.s_base_mva)
