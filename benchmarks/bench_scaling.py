"""Cost of a day against the number of buses (issue 13).

For each grid: the twin's day of 86 400 power flows (batched), and the model-based truth
coefficients at the day's 2 880 cycles (timed on 288 snapshots, scaled; the whole inverse, and
only the 6 x 5 a loop needs with ``coefficients_at``), beside
power-grid-model's batch on the same day (one thread); and the whole closed-loop day with
``robust``, prepare included: the built-in scenarios for DESL and CIGRE LV, and for each
SimBench grid a scenario made as docs/your-grid.md makes one (two plants at feeder ends, the
grid's loads and PV on SimBench profiles, PMUs at the slack, the LV side, plants and feeder
ends).

``python benchmarks/bench_scaling.py --plot PATH`` also draws the figure of docs/performance.md.
"""

from __future__ import annotations

import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import peers
from voltsense.errors import ConfigError
from voltsense.grid.network import Network
from voltsense.grid.sensitivity import coefficients_at
from voltsense.networks import cigre_lv_residential, desl_microgrid
from voltsense.simulation.engine import prepare, simulate

SIMBENCH = (
    "1-LV-semiurb4--0-sw",
    "1-LV-urban6--0-sw",
    "1-LV-rural2--0-sw",
    "1-LV-semiurb5--0-sw",
    "1-LV-rural3--0-sw",
    "1-MV-urban--0-sw",
)
CYCLES = 2_880
SENS_SAMPLE = 288


def _grids() -> list[tuple[str, Network, str]]:
    """(label, network, scenario): a built-in scenario's name, or a SimBench code."""
    out = [
        ("DESL", desl_microgrid(), "desl-2022-07-18"),
        ("CIGRE LV", cigre_lv_residential(), "cigre-lv-residential"),
    ]
    for code in SIMBENCH:
        try:
            network = Network.from_pandapower(peers.simbench_net(code))
        except ConfigError as exc:
            print(f"{code}: not importable ({exc})")
            continue
        out.append((code.split("--")[0], network, code))
    return out


def _simbench_scenario(code: str, folder: Path) -> str:
    """A scenario for a SimBench grid as docs/your-grid.md makes one (two plants at feeder
    ends, SimBench profiles), written to ``folder``."""
    import pandapower as pp

    from voltsense.grid.catalog import load_network
    from voltsense.scenario.new import feeder_ends, write_new_scenario

    path = folder / f"{code}.json"
    pp.to_json(peers.simbench_net(code), str(path))
    ends = feeder_ends(load_network(str(path)))
    toml = write_new_scenario(
        folder / f"{code}.toml",
        path,
        pv=[f"{ends[-1]}=30:pq", f"{ends[-2]}=25"],
        profiles="simbench",
        date="2016-07-18",
    )
    return str(toml)


REPEAT = 2  # best of: the least disturbed by other load


def _best_day_flow(network: Network, p: np.ndarray, q: np.ndarray, vm0: np.ndarray) -> float:
    best = float("inf")
    for _ in range(REPEAT):
        start = time.perf_counter()
        network.power_flow(p, q, vm_slack_pu=vm0)
        best = min(best, time.perf_counter() - start)
    return best


def _closed_loop_day(name: str) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        start = time.perf_counter()
        simulate(prepare(name), "robust")
        return time.perf_counter() - start


def run(plot: str | None = None) -> None:
    rows = []
    print(
        f"{'grid':14s} {'buses':>5s} {'flow day [s]':>12s} {'pgm day [s]':>11s} "
        f"{'truth 2880 [s]':>14s} {'needed [s]':>12s} {'closed loop [s]':>15s}"
    )
    folder = Path(tempfile.mkdtemp(prefix="bench-scaling-"))
    for label, network, scenario in _grids():
        peak = 15.0 if network.n_bus < 20 else 4.0
        p, q, vm0 = peers.day_of_injections(network, np.random.default_rng(0), peak)
        network.power_flow(p[:10], q[:10], vm_slack_pu=vm0[:10])
        flow = _best_day_flow(network, p, q, vm0)
        model = peers.pgm_model(network)
        pgm = min(peers.pgm_batch(model, p, q, vm0)[1] for _ in range(REPEAT))
        sample = network.power_flow(
            p[::300][:SENS_SAMPLE], q[::300][:SENS_SAMPLE], vm_slack_pu=vm0[::300][:SENS_SAMPLE]
        )
        snaps = [sample.snapshot(k) for k in range(len(sample.converged))]
        start = time.perf_counter()
        for s in snaps:
            network.sensitivities(s)
        truth = (time.perf_counter() - start) / len(snaps) * CYCLES
        # what the loop judges its estimates by: 6 measured buses x 5 injection buses
        rng = np.random.default_rng(1)
        outs = rng.choice(np.arange(1, network.n_bus), min(6, network.n_bus - 1), replace=False)
        ins = rng.choice(np.arange(1, network.n_bus), min(5, network.n_bus - 1), replace=False)
        start = time.perf_counter()
        for s in snaps:
            coefficients_at(
                network.ybus, s, s_base_mva=network.s_base_mva, outputs=outs, inputs=ins
            )
        needed = (time.perf_counter() - start) / len(snaps) * CYCLES
        if label == "DESL":
            loop = min(_closed_loop_day(scenario) for _ in range(2))
        elif label == "CIGRE LV":
            loop = _closed_loop_day(scenario)
        else:
            loop = _closed_loop_day(_simbench_scenario(scenario, folder))
        rows.append((label, network.n_bus, flow, pgm, truth, needed, loop))
        print(
            f"{label:14s} {network.n_bus:5d} {flow:12.2f} {pgm:11.2f} {truth:14.2f} "
            f"{needed:12.2f} {loop:15.2f}",
            flush=True,
        )
    if plot:
        _plot(rows, Path(plot))


def _plot(rows: list[tuple[str, int, float, float, float, float, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    buses = np.array([r[1] for r in rows], dtype=float)
    order = np.argsort(buses)
    fig, ax = plt.subplots(figsize=(9.0, 4.0))
    for k, name in ((2, "voltsense: 86 400 power flows"), (3, "power-grid-model: same batch")):
        ax.plot(buses[order], np.array([r[k] for r in rows])[order], "o-", label=name)
    ax.plot(
        buses[order],
        np.array([r[4] for r in rows])[order],
        "s--",
        label="truth coefficients at 2 880 cycles (whole inverse)",
    )
    ax.plot(
        buses[order],
        np.array([r[5] for r in rows])[order],
        "s:",
        label="the 6 x 5 needed ones (coefficients_at)",
    )
    loops = [(r[1], r[6]) for r in rows if np.isfinite(r[6])]
    if loops:
        ax.plot(*zip(*loops, strict=True), "k*", ms=12, label="closed-loop day (robust)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("buses")
    ax.set_ylabel("seconds per day")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    print(f"figure: {path}")


if __name__ == "__main__":
    args = sys.argv[1:]
    run(plot=args[1] if len(args) >= 2 and args[0] == "--plot" else None)
