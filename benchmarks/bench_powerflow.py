"""Power flow: voltsense's batched solver beside power-grid-model and pandapower, same snapshots.

Cases: the DESL microgrid (14 buses) and the SimBench LV grids 1-LV-semiurb4 (44) and
1-LV-urban6 (59), at 300, 3 000 and 86 400 snapshots (a day at 1 s). Peers, in the same run:

- power-grid-model, batch, ``iterative_current`` (the same Z-bus fixed point), one thread
  (``threading=-1``) like voltsense, and all cores (``threading=0``) for the record; built from
  voltsense's admittance matrix (``peers.pgm_model``), agreement printed (target <= 1e-10 pu);
- pandapower ``runpp`` in a loop, with and without lightsim2grid, on a sample of the day's
  snapshots (a whole day would take it an hour); agreement target <= 1e-8 pu.

Then the same 300-snapshot flow on 1-LV-semiurb4 under a parallel CPU load (two busy
processes on the two cores): voltsense with BLAS pinned to one thread (its default for such
a batch) and unpinned, and power-grid-model.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import peers
from voltsense.grid import powerflow
from voltsense.grid.network import Network
from voltsense.networks import desl_microgrid, desl_pandapower

SIZES = (300, 3_000, peers.DAY)
SAMPLE = 100  # snapshots for pandapower's loop


def _cases() -> list[tuple[str, Network, object, float]]:
    out: list[tuple[str, Network, object, float]] = [
        ("DESL", desl_microgrid(), desl_pandapower(), 15.0)
    ]
    for code in ("1-LV-semiurb4--0-sw", "1-LV-urban6--0-sw"):
        net = peers.simbench_net(code)
        out.append((code.split("--")[0], Network.from_pandapower(net), net, 4.0))
    return out


def _batch_table(label: str, network: Network, peak_kw: float) -> tuple[np.ndarray, ...]:
    p, q, vm0 = peers.day_of_injections(network, np.random.default_rng(0), peak_kw)
    model = peers.pgm_model(network)
    network.power_flow(p[:10], q[:10], vm_slack_pu=vm0[:10])  # factorise outside the timing
    print(f"{label}: {network.n_bus} buses")
    print(
        f"  {'snapshots':>9}  {'voltsense':>10}  {'pgm 1 thr':>10}  {'pgm/ours':>8}  "
        f"{'pgm all':>9}  {'|dvm| pgm':>9}   [µs/snapshot]"
    )
    for n in SIZES:
        repeat = 5 if n < peers.DAY else 2
        result = network.power_flow(p[:n], q[:n], vm_slack_pu=vm0[:n])
        ours = peers.best_of(
            lambda n=n: network.power_flow(p[:n], q[:n], vm_slack_pu=vm0[:n]), repeat
        )
        runs = [peers.pgm_batch(model, p[:n], q[:n], vm0[:n]) for _ in range(repeat)]
        theirs = min(t for _, t in runs)
        threaded = min(
            peers.pgm_batch(model, p[:n], q[:n], vm0[:n], threading=0)[1] for _ in range(repeat)
        )
        agree = float(np.max(np.abs(runs[0][0] - result.vm_pu)))
        print(
            f"  {n:9d}  {ours / n * 1e6:10.2f}  {theirs / n * 1e6:10.2f}  {theirs / ours:7.2f}x  "
            f"{threaded / n * 1e6:9.2f}  {agree:9.1e}"
            + ("" if result.converged.all() else "  (not all converged)")
        )
    return p, q, vm0


def _pandapower_table(
    label: str, network: Network, net: object, p: np.ndarray, q: np.ndarray, vm0: np.ndarray
) -> None:
    rows = np.linspace(0, peers.DAY - 1, SAMPLE).astype(int)
    ours = peers.best_of(lambda: network.power_flow(p, q, vm_slack_pu=vm0), 1) / peers.DAY
    vm_ours = network.power_flow(p[rows], q[rows], vm_slack_pu=vm0[rows]).vm_pu
    for ls in (False, True):
        vm_pp, per = peers.pandapower_loop(net, network, p, q, vm0, rows, lightsim2grid=ls)
        agree = float(np.max(np.abs(vm_pp - vm_ours)))
        name = "runpp + lightsim2grid" if ls else "runpp"
        print(
            f"  {label} pandapower {name:22s} {per * 1e6:10.1f} µs/snapshot ({SAMPLE} in a loop): "
            f"{per / ours:7.0f}x voltsense's day batch; |dvm| {agree:.1e} pu"
        )


def _under_load() -> None:
    net = peers.simbench_net("1-LV-semiurb4--0-sw")
    network = Network.from_pandapower(net)
    p, q, vm0 = peers.day_of_injections(network, np.random.default_rng(1), 4.0, n_t=300)
    model = peers.pgm_model(network)
    network.power_flow(p, q, vm_slack_pu=vm0)

    def ours() -> float:
        return peers.best_of(lambda: network.power_flow(p, q, vm_slack_pu=vm0), 20)

    def unpinned() -> float:
        saved = powerflow.SMALL_WORK
        powerflow.SMALL_WORK = 1 << 62  # never pin
        try:
            return ours()
        finally:
            powerflow.SMALL_WORK = saved

    def pgm() -> float:
        return min(peers.pgm_batch(model, p, q, vm0)[1] for _ in range(20))

    idle = (ours(), unpinned(), pgm())
    with peers.cpu_load(2, 60.0):
        loaded = (ours(), unpinned(), pgm())
    print("1-LV-semiurb4, 300 snapshots, best of 20 [ms]: idle | two busy processes")
    for name, a, b in zip(
        ("voltsense (pinned)", "voltsense unpinned", "power-grid-model"), idle, loaded, strict=True
    ):
        print(f"  {name:20s} {a * 1e3:7.2f} | {b * 1e3:7.2f}  ({b / a:5.1f}x)")


def run() -> None:
    for label, network, net, peak in _cases():
        p, q, vm0 = _batch_table(label, network, peak)
        if label != "1-LV-urban6":
            _pandapower_table(label, network, net, p, q, vm0)
    _under_load()


if __name__ == "__main__":
    run()
