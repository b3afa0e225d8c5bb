"""Power flow: voltsense's batched solver vs pandapower's runpp in a loop, same snapshots.

For a day of 1-s snapshots (86 400) on the DESL microgrid and on a ~100-bus LV network
(pandapower's Kerber Dorfnetz, 116 buses), voltsense solves the whole day; pandapower's runpp
solves a sample of the same snapshots one by one (as a user would with a loop), because a
whole day would take it hours. Per-snapshot times are compared, and the sample's voltages are
checked to agree within 1e-8 pu.
"""

from __future__ import annotations

import copy
import time
import warnings

import numpy as np
import pandapower as pp
import pandapower.networks as pn

from voltsense.grid.network import Network
from voltsense.networks import desl_microgrid, desl_pandapower

DAY = 86_400
SAMPLE = 200


def _day_of_injections(network: Network, rng: np.random.Generator, peak_kw: float):
    """Random-walk injections with a daily PV bump: realistic enough to load a solver."""
    t = np.arange(DAY) / DAY
    sun = np.clip(np.sin(np.pi * (t - 0.25) / 0.5), 0, None)
    n = network.n_bus
    walk = np.cumsum(rng.normal(0, 0.02, (DAY, n)), axis=0)
    walk -= walk.mean(axis=0)
    p = network.p_kw + peak_kw * (sun[:, None] * rng.uniform(0, 1, n) - 0.3 + 0.1 * np.tanh(walk))
    q = network.q_kvar + 0.3 * peak_kw * (0.1 * np.tanh(walk) - 0.1)
    vm0 = 1.02 + 0.005 * np.sin(2 * np.pi * t)
    return p, q, vm0


def _pandapower_loop(net, network: Network, p, q, vm0, rows):
    rep: dict[int, int] = {}
    for pp_bus, pos in sorted(network.pandapower_bus.items()):
        rep.setdefault(pos, pp_bus)
    net.load["in_service"] = False
    net.sgen["in_service"] = False
    buses = [rep[k] for k in range(1, network.n_bus)]
    sgen = [pp.create_sgen(net, b, p_mw=0.0) for b in buses]
    vm = np.empty((len(rows), network.n_bus))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pp.runpp(net)  # warm-up (numba compilation, lookups)
        start = time.perf_counter()
        for k, t in enumerate(rows):
            net.sgen.loc[sgen, "p_mw"] = p[t, 1:] / 1000.0
            net.sgen.loc[sgen, "q_mvar"] = q[t, 1:] / 1000.0
            net.ext_grid["vm_pu"] = vm0[t]
            pp.runpp(net, tolerance_mva=1e-10)
            vm[k] = net.res_bus.vm_pu.loc[[rep[i] for i in range(network.n_bus)]].to_numpy()
        elapsed = time.perf_counter() - start
    return vm, elapsed / len(rows)


def _case(label: str, network: Network, net, peak_kw: float) -> None:
    rng = np.random.default_rng(0)
    p, q, vm0 = _day_of_injections(network, rng, peak_kw)
    # Injections of the network's own loads are replaced by the profile above.
    p = p - network.p_kw
    q = q - network.q_kvar
    network.power_flow(p[:10], q[:10], vm_slack_pu=vm0[:10])  # factorise once, outside the timing
    start = time.perf_counter()
    result = network.power_flow(p, q, vm_slack_pu=vm0)
    ours = (time.perf_counter() - start) / DAY
    rows = np.linspace(0, DAY - 1, SAMPLE).astype(int)
    vm_pp, theirs = _pandapower_loop(net, network, p, q, vm0, rows)
    agree = float(np.max(np.abs(result.vm_pu[rows] - vm_pp)))
    ok = bool(result.converged.all())
    print(f"{label}: {network.n_bus} buses, {DAY} snapshots, all converged: {ok}")
    print(
        f"  voltsense batched   {ours * 1e6:10.2f} µs/snapshot  (whole day {ours * DAY:6.2f} s, "
        f"mean {result.iterations.mean():.1f} iterations)"
    )
    print(
        f"  pandapower runpp    {theirs * 1e6:10.2f} µs/snapshot  "
        f"(loop over {SAMPLE} of the same snapshots)"
    )
    print(f"  speed-up            {theirs / ours:10.0f} x   (target >= 200 x)")
    print(f"  max |dvm| vs runpp  {agree:10.2e} pu (target <= 1e-8)")


def run() -> None:
    _case("DESL microgrid", desl_microgrid(), desl_pandapower(), peak_kw=15.0)
    # One net for both: pandapower's Kerber builder does not return identical nets twice.
    kerber = pn.create_kerber_dorfnetz()
    _case("Kerber Dorfnetz", Network.from_pandapower(kerber), copy.deepcopy(kerber), peak_kw=4.0)


if __name__ == "__main__":
    run()
