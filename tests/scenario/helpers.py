"""Independent pandapower models of the built-in networks, for open-loop voltage checks.

The DESL microgrid is built here from the line table of docs/scenario.md (not from
voltsense's own network code), so the checks do not depend on the code they help test.
"""

from __future__ import annotations

import copy
import math
import warnings
from typing import Any

import numpy as np
import pandapower as pp
import pandapower.networks as pn

DESL_LINES = (  # from, to, R [ohm], X [ohm], B [S], ampacity [A] (totals)
    ("B01", "B02", 0.01904, 0.0083566, 7.037e-6, 207),
    ("B02", "B03", 0.099, 0.00424115, 1.414e-6, 44),
    ("B02", "B04", 0.00952, 0.004178318, 3.519e-6, 207),
    ("B04", "B05", 0.0234, 0.003769911, 1.979e-6, 108),
    ("B04", "B06", 0.12705, 0.013854424, 7.587e-6, 82),
    ("B06", "B07", 0.0363, 0.003958407, 2.168e-6, 82),
    ("B04", "B08", 0.03878, 0.008576548, 5.718e-6, 135),
    ("B08", "B09", 0.00816, 0.003581416, 3.016e-6, 207),
    ("B08", "B10", 0.12705, 0.013854424, 7.587e-6, 82),
    ("B10", "B11", 0.099, 0.00424115, 1.414e-6, 44),
    ("B10", "B12", 0.04235, 0.004618141, 2.529e-6, 82),
    ("B12", "B13", 0.0363, 0.003958407, 2.168e-6, 82),
    ("B07", "B14", 0.02964, 0.004775221, 2.50699e-6, 108),
)


def desl_net() -> tuple[Any, dict[str, int]]:
    net = pp.create_empty_network(f_hz=50.0)
    bus = {f"B{k:02d}": pp.create_bus(net, vn_kv=0.4, name=f"B{k:02d}") for k in range(1, 15)}
    pp.create_ext_grid(net, bus["B01"], vm_pu=1.0)
    for f, t, r, x, b, amp in DESL_LINES:
        pp.create_line_from_parameters(
            net,
            bus[f],
            bus[t],
            length_km=1.0,
            r_ohm_per_km=r,
            x_ohm_per_km=x,
            c_nf_per_km=b / (2 * math.pi * 50.0) * 1e9,
            max_i_ka=amp / 1000.0,
        )
    return net, bus


def cigre_net() -> tuple[Any, dict[str, int]]:
    net = pn.create_cigre_network_lv()
    net.load["in_service"] = False  # the scenario provides every injection
    bus = {name: int(i) for i, name in net.bus["name"].items()}
    return net, bus


def snapshot_vm(
    net: Any,
    bus: dict[str, int],
    names: tuple[str, ...],
    p_kw: np.ndarray,
    q_kvar: np.ndarray,
    vm_slack_pu: float,
) -> np.ndarray:
    """Voltage magnitudes [pu] at ``names`` by pandapower's runpp for one snapshot."""
    net = copy.deepcopy(net)
    if len(net.sgen):
        net.sgen.drop(net.sgen.index, inplace=True)
    for k, name in enumerate(names[1:], start=1):
        if p_kw[k] or q_kvar[k]:
            pp.create_sgen(net, bus[name], p_mw=p_kw[k] / 1e3, q_mvar=q_kvar[k] / 1e3)
    net.ext_grid["vm_pu"] = vm_slack_pu
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pp.runpp(net, numba=False)
    return np.array([net.res_bus.vm_pu.at[bus[n]] for n in names])
