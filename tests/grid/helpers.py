"""Shared helpers for the grid tests: pandapower as the independent reference."""

from __future__ import annotations

import copy
import warnings
from typing import Any

import numpy as np
import pandapower as pp

from voltsense.grid.network import Network


def representative_pp_bus(network: Network) -> dict[int, int]:
    """Map each network bus position to one pandapower bus index."""
    out: dict[int, int] = {}
    for pp_bus, pos in sorted(network.pandapower_bus.items()):
        out.setdefault(pos, pp_bus)
    return out


def pandapower_reference(
    net: Any, network: Network, p_kw: np.ndarray, q_kvar: np.ndarray, vm_slack_pu: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Solve ``net`` with the extra injections ``p_kw``, ``q_kvar`` (on top of its own) by runpp."""
    net = copy.deepcopy(net)
    rep = representative_pp_bus(network)
    for k in range(1, network.n_bus):
        if p_kw[k] or q_kvar[k]:
            pp.create_sgen(net, rep[k], p_mw=p_kw[k] / 1000.0, q_mvar=q_kvar[k] / 1000.0)
    net.ext_grid["vm_pu"] = vm_slack_pu
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pp.runpp(net, tolerance_mva=1e-11, numba=False, calculate_voltage_angles=True)
    vm = np.array([net.res_bus.vm_pu.at[rep[k]] for k in range(network.n_bus)])
    va = np.array([net.res_bus.va_degree.at[rep[k]] for k in range(network.n_bus)])
    return vm, va
