"""Sweep throughput: runs per minute on 1 and 2 LocalCluster workers and on a cluster started
by hand (``dask scheduler`` + 2 ``dask worker`` on 127.0.0.1), and the CPU cost of a run-day.

The sweep: controller ``nonrobust``, 8 seeds, a 4-hour midday window of the default scenario
(``time.start_s``/``time.duration_s``), light outputs. Each run is one task (its own
preparation: both days' inputs, the uncontrolled window, the LS seed). Runs per minute are
counted over ``SweepSummary.run_s`` (first submission to last result: the cluster's start
and the workers' imports left out) and over the whole call. The peer of the 2-worker figure
is the 1-worker figure measured in the same run; target ratio >= 1.7 on 2 cores. Each line
also says how many cores the workers got (their CPU seconds over the wall time) and the load
average: on a machine shared with other work, 2 workers get less than 2 cores.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from voltsense.simulation.engine import prepare, simulate
from voltsense.sweep import SweepSpec, SweepSummary, parse_spec, run_sweep

SEEDS = list(range(1, 9))
WINDOW = {"time.start_s": 36000, "time.duration_s": 14400}  # 10:00-14:00 UTC
THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _spec() -> SweepSpec:
    return parse_spec(
        {"controllers": ["nonrobust"], "seeds": SEEDS, "set": WINDOW}, source="<bench_sweep>"
    )


def _port() -> int:
    for _ in range(500):
        port = random.randrange(20000, 32000)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port below 32768")


@contextlib.contextmanager
def _hand_started_cluster(workdir: Path, n_workers: int = 2) -> Iterator[str]:
    from distributed import Client

    port = _port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, **THREAD_ENV}
    procs = []

    def start(*args: str) -> None:
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "dask", *args],
                cwd=workdir,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,
            )
        )

    try:
        start("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard")
        for _ in range(n_workers):
            start(
                "worker", address, "--host", "127.0.0.1", "--worker-port", str(_port()),
                "--nthreads", "1", "--nworkers", "1", "--no-nanny", "--no-dashboard",
            )  # fmt: skip
        deadline = time.monotonic() + 60
        while True:
            try:
                with Client(address, timeout=5) as client:
                    client.wait_for_workers(n_workers, timeout=60)
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        yield address
    finally:
        for p in reversed(procs):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)


def _sweep(label: str, **kwargs: object) -> SweepSummary:
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        summary = run_sweep(_spec(), Path(tmp), progress=False, **kwargs)  # type: ignore[arg-type]
        records = [json.loads(p.read_text()) for p in Path(tmp).glob("runs/*/run.json")]
    assert summary.failed == 0 and summary.done == len(SEEDS), summary
    whole = 60.0 * summary.done / summary.wall_s
    # one controller per task: every run has its own preparation
    cpu = sum(r["prepare_cpu_s"] + r["simulate_cpu_s"] + r["write_cpu_s"] for r in records)
    print(
        f"{label:<34} {summary.runs_per_minute:6.1f} runs/min over the runs "
        f"({summary.run_s:5.1f} s), {whole:6.1f} runs/min whole call ({summary.wall_s:5.1f} s); "
        f"workers used {cpu / summary.run_s:.2f} cores, {cpu / len(records):.1f} CPU s per run; "
        f"load average {os.getloadavg()[0]:.1f}",
        flush=True,
    )
    return summary


def _run_day_cpu() -> tuple[float, float]:
    """CPU and wall seconds of one default day (prepare + robust closed loop), in process."""
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    wall0 = time.perf_counter()
    simulate(prepare("desl-2022-07-18"), "robust")
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    return cpu, time.perf_counter() - wall0


def _exit_on_sigterm(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)  # run the finally blocks: stop the hand-started cluster


def run() -> None:
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    print(
        f"sweep: nonrobust x {len(SEEDS)} seeds, window {WINDOW['time.duration_s'] / 3600:g} h, "
        f"light outputs; {os.cpu_count()} cores",
        flush=True,
    )
    one = _sweep("LocalCluster, 1 worker:", workers=1)
    two = _sweep("LocalCluster, 2 workers:", workers=2)
    with (
        tempfile.TemporaryDirectory(prefix="bench-sweep-cluster-") as tmp,
        _hand_started_cluster(Path(tmp)) as address,
    ):
        ext = _sweep("dask scheduler + 2 dask workers:", scheduler=address)
    print(
        f"2 workers / 1 worker:              {two.runs_per_minute / one.runs_per_minute:6.2f} x "
        "over the runs (target >= 1.7)"
    )
    print(f"external 2 workers / 1 worker:     {ext.runs_per_minute / one.runs_per_minute:6.2f} x")
    cpu, wall = _run_day_cpu()
    print(
        f"one run-day (default day, robust): {cpu:6.1f} CPU s ({wall:.1f} s wall): "
        f"{3600 / cpu:.0f} run-days per core-hour"
    )


if __name__ == "__main__":
    run()
