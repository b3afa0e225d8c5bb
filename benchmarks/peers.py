"""Peers measured beside voltsense in the same run (issue 13), and the shared helpers.

- power-grid-model (C++, batch): built from voltsense's own admittance matrix, so that both
  solve exactly the same equations (:func:`pgm_model`), with ``iterative_current`` (the same
  fixed point as voltsense's Z-bus method) and ``newton_raphson``;
- pandapower ``runpp`` in a loop, with its own Newton-Raphson and with lightsim2grid's
  (``lightsim2grid=True``), on the pandapower net the network was imported from;
- the SimBench LV grids (``simbench`` package, shipped data, no download).

Not a ``bench_*`` module: ``run_all.py`` does not run it on its own.
"""

from __future__ import annotations

import contextlib
import copy
import multiprocessing
import time
import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np
import pandapower as pp

from voltsense.grid.network import Network

DAY = 86_400


# -- inputs ---------------------------------------------------------------------------------


def day_of_injections(
    network: Network, rng: np.random.Generator, peak_kw: float, n_t: int = DAY
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random-walk injections with a daily PV bump (generator sign, slack entries 0)."""
    t = np.arange(n_t) / DAY
    sun = np.clip(np.sin(np.pi * (t - 0.25) / 0.5), 0, None)
    n = network.n_bus
    walk = np.cumsum(rng.normal(0, 0.02, (n_t, n)), axis=0)
    walk -= walk.mean(axis=0)
    p = peak_kw * (sun[:, None] * rng.uniform(0, 1, n) - 0.3 + 0.1 * np.tanh(walk))
    q = 0.3 * peak_kw * (0.1 * np.tanh(walk) - 0.1)
    p[:, 0] = 0.0
    q[:, 0] = 0.0
    vm0 = 1.02 + 0.005 * np.sin(2 * np.pi * t)
    return p, q, vm0


def simbench_net(code: str) -> Any:
    """A SimBench grid as a pandapower net (shipped with the ``simbench`` package)."""
    import simbench

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return simbench.get_simbench_net(code)


def best_of(fn: Any, repeat: int) -> float:
    """Smallest wall time of ``repeat`` calls [s] (the least disturbed by other load)."""
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


# -- power-grid-model ------------------------------------------------------------------------

U_BASE_V = 1000.0  # every node at one rated voltage: the per-unit system of voltsense's Y


def pgm_model(network: Network) -> tuple[Any, Any]:
    """A power-grid-model model with exactly voltsense's admittance matrix.

    Every off-diagonal pair of ``Y`` becomes a ``generic_branch`` (series admittance), the
    rest of each diagonal a ``shunt``; every node is rated ``U_BASE_V`` so that per-unit
    values carry over. A transformer's phase shift is taken out of the pair
    (``y = −sqrt(Y_ij Y_ji)``, the root with a positive real part): magnitudes of a radial
    network do not depend on it. Returns ``(model, (sym_gen ids, source id))``; the source
    feeds bus 0.
    """
    from power_grid_model import ComponentType, PowerGridModel, initialize_array

    y = network.ybus.toarray()
    n = network.n_bus
    s_base_va = network.s_base_mva * 1e6
    to_siemens = s_base_va / U_BASE_V**2
    iu, ju = np.nonzero(np.triu(np.abs(y) > 0, k=1))
    series = -np.sqrt(y[iu, ju] * y[ju, iu])
    series = np.where(series.real < 0, -series, series)
    y_sym = np.zeros_like(y)
    y_sym[iu, ju] = y_sym[ju, iu] = -series
    shunt = np.diag(y) + y_sym.sum(axis=1)

    node = initialize_array("input", ComponentType.node, n)
    node["id"] = np.arange(n)
    node["u_rated"] = U_BASE_V
    ids = n
    branch = initialize_array("input", ComponentType.generic_branch, len(iu))
    branch["id"] = np.arange(ids, ids + len(iu))
    ids += len(iu)
    branch["from_node"], branch["to_node"] = iu, ju
    branch["from_status"] = branch["to_status"] = 1
    z = 1.0 / (series * to_siemens)
    branch["r1"], branch["x1"] = z.real, z.imag
    branch["g1"] = branch["b1"] = 0.0
    branch["k"], branch["theta"] = 1.0, 0.0
    branch["sn"] = s_base_va
    keep = np.flatnonzero(np.abs(shunt) > 0)
    shunts = initialize_array("input", ComponentType.shunt, len(keep))
    shunts["id"] = np.arange(ids, ids + len(keep))
    ids += len(keep)
    shunts["node"], shunts["status"] = keep, 1
    # PGM's shunt draws |U|² (g + jb)* : an admittance to ground y = g + jb
    shunts["g1"], shunts["b1"] = shunt[keep].real * to_siemens, shunt[keep].imag * to_siemens
    shunts["g0"] = shunts["b0"] = 0.0
    source = initialize_array("input", ComponentType.source, 1)
    source["id"], source["node"], source["status"] = ids, 0, 1
    source["u_ref"], source["u_ref_angle"] = 1.0, 0.0
    source["sk"] = 1e40  # a stiff slack, as voltsense's (its default 1e10 VA sags ~1e-6 pu)
    ids += 1
    gen = initialize_array("input", ComponentType.sym_gen, n - 1)
    gen["id"] = np.arange(ids, ids + n - 1)
    gen["node"], gen["status"], gen["type"] = np.arange(1, n), 1, 0  # const power
    gen["p_specified"] = gen["q_specified"] = 0.0
    data = {
        ComponentType.node: node,
        ComponentType.generic_branch: branch,
        ComponentType.shunt: shunts,
        ComponentType.source: source,
        ComponentType.sym_gen: gen,
    }
    return PowerGridModel(data), (gen["id"].copy(), int(source["id"][0]))


def pgm_batch(
    model_ids: tuple[Any, Any],
    p_kw: np.ndarray,
    q_kvar: np.ndarray,
    vm0: np.ndarray,
    *,
    method: str = "iterative_current",
    threading: int = -1,
) -> tuple[np.ndarray, float]:
    """Batch power flow in power-grid-model; ``(vm_pu (T, n), seconds)``."""
    from power_grid_model import ComponentType, initialize_array

    model, (gen_ids, source_id) = model_ids
    n_t = p_kw.shape[0]
    gen = initialize_array("update", ComponentType.sym_gen, (n_t, len(gen_ids)))
    gen["id"] = gen_ids[None, :]
    gen["p_specified"] = p_kw[:, 1:] * 1e3
    gen["q_specified"] = q_kvar[:, 1:] * 1e3
    src = initialize_array("update", ComponentType.source, (n_t, 1))
    src["id"] = source_id
    src["u_ref"] = vm0[:, None]
    update = {ComponentType.sym_gen: gen, ComponentType.source: src}
    start = time.perf_counter()
    out = model.calculate_power_flow(
        update_data=update,
        calculation_method=method,
        error_tolerance=1e-12,
        max_iterations=100,
        threading=threading,
        output_component_types={ComponentType.node: ["u_pu"]},
    )
    elapsed = time.perf_counter() - start
    return np.asarray(out[ComponentType.node]["u_pu"]), elapsed


# -- pandapower ------------------------------------------------------------------------------


def pandapower_loop(
    net: Any,
    network: Network,
    p_kw: np.ndarray,
    q_kvar: np.ndarray,
    vm0: np.ndarray,
    rows: np.ndarray,
    *,
    lightsim2grid: bool = False,
) -> tuple[np.ndarray, float]:
    """``runpp`` snapshot by snapshot on ``rows``; ``(vm_pu (len(rows), n), s per snapshot)``.

    The net's own loads and generators are switched off and one static generator per bus
    carries the profile (the slack's column is ignored, as in voltsense).
    """
    net = copy.deepcopy(net)
    rep: dict[int, int] = {}
    for pp_bus, pos in sorted(network.pandapower_bus.items()):
        rep.setdefault(pos, pp_bus)
    for table in ("load", "sgen", "storage"):
        if len(net[table]):
            net[table]["in_service"] = False
    buses = [rep[k] for k in range(1, network.n_bus)]
    sgen = [pp.create_sgen(net, b, p_mw=0.0) for b in buses]
    order = [rep[i] for i in range(network.n_bus)]
    vm = np.empty((len(rows), network.n_bus))
    kwargs = {"tolerance_mva": 1e-10, "lightsim2grid": lightsim2grid, "numba": True}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pp.runpp(net, **kwargs)  # warm-up (numba compilation, lookups)
        start = time.perf_counter()
        for k, t in enumerate(rows):
            net.sgen.loc[sgen, "p_mw"] = p_kw[t, 1:] / 1000.0
            net.sgen.loc[sgen, "q_mvar"] = q_kvar[t, 1:] / 1000.0
            net.ext_grid["vm_pu"] = vm0[t]
            pp.runpp(net, **kwargs)
            vm[k] = net.res_bus.vm_pu.loc[order].to_numpy()
        elapsed = time.perf_counter() - start
    return vm, elapsed / len(rows)


# -- a parallel CPU load ---------------------------------------------------------------------


def _burn(stop_at: float) -> None:  # pragma: no cover - runs in a child process
    import numpy as np_child

    a = np_child.random.default_rng(0).normal(size=(400, 400))
    while time.perf_counter() < stop_at:
        a = np_child.tanh(a @ a.T * 1e-3)


@contextlib.contextmanager
def cpu_load(processes: int, seconds: float) -> Iterator[None]:
    """Run ``processes`` busy processes (BLAS products) in the background for the block."""
    context = multiprocessing.get_context("spawn")
    stop_at = time.perf_counter() + seconds
    procs = [context.Process(target=_burn, args=(stop_at,), daemon=True) for _ in range(processes)]
    for proc in procs:
        proc.start()
    time.sleep(1.0)  # let them start burning
    try:
        yield
    finally:
        for proc in procs:
            proc.terminate()
            proc.join()
