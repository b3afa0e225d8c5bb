"""Shared pieces of the sweep tests: short days, spec files, a Dask cluster started by hand."""

from __future__ import annotations

import contextlib
import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

# A 10-minute midday window: a run takes about 0.1 s after a 2-s preparation.
SHORT = {"time.start_s": 41400, "time.duration_s": 600}

THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def spec_text(
    *,
    controllers: list[str],
    seeds: list[int] | str,
    grid: dict[str, list[object]] | None = None,
    fixed: dict[str, object] | None = None,
    scenario: str = "desl-2022-07-18",
) -> str:
    """The TOML of a spec (``seeds`` may be the text of an inline table)."""
    import tomli_w

    doc: dict[str, object] = {"scenario": scenario, "controllers": controllers}
    head = tomli_w.dumps(doc)
    seeds_line = f"seeds = {seeds}\n" if isinstance(seeds, str) else tomli_w.dumps({"seeds": seeds})
    body = tomli_w.dumps({"grid": grid or {}, "set": {**SHORT, **(fixed or {})}})
    return head + seeds_line + body


def write_spec(path: Path, **kwargs: object) -> Path:
    path.write_text(spec_text(**kwargs), encoding="utf-8")  # type: ignore[arg-type]
    return path


@pytest.fixture
def bad_weather(tmp_path: Path) -> Path:
    """A weather file that passes the scenario's checks (it exists, it is .csv) but that the
    day cannot be built from: a run with it fails in its preparation."""
    path = tmp_path / "bad-weather.csv"
    path.write_text("timestamp,ghi\nnot a time,abc\n", encoding="utf-8")
    return path


def free_port() -> int:
    """A free TCP port on 127.0.0.1 below 32768 (outside Linux's ephemeral range)."""
    for _ in range(500):
        port = random.randrange(20000, 32000)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port below 32768")


@dataclass
class ExternalCluster:
    address: str
    scheduler: subprocess.Popen[bytes]
    workers: list[subprocess.Popen[bytes]]


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


@contextlib.contextmanager
def external_cluster(workdir: Path, *, n_workers: int = 2) -> Iterator[ExternalCluster]:
    """``dask scheduler`` and ``n_workers`` × ``dask worker --no-nanny`` on 127.0.0.1, as a
    person would start them by hand; stopped (process groups) on exit."""
    from distributed import Client

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, **THREAD_ENV}
    logs = workdir / "dask-logs"
    logs.mkdir(parents=True, exist_ok=True)
    procs: list[subprocess.Popen[bytes]] = []

    def start(args: list[str], name: str) -> subprocess.Popen[bytes]:
        with (logs / f"{name}.log").open("wb") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "dask", *args],
                cwd=workdir,
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        procs.append(proc)
        return proc

    try:
        scheduler = start(
            ["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            "scheduler",
        )
        workers = [
            start(
                [
                    "worker",
                    address,
                    "--host",
                    "127.0.0.1",
                    "--worker-port",
                    str(free_port()),
                    "--nthreads",
                    "1",
                    "--nworkers",
                    "1",
                    "--no-nanny",
                    "--no-dashboard",
                    "--death-timeout",
                    "60",
                ],
                f"worker-{i}",
            )
            for i in range(n_workers)
        ]
        deadline = time.monotonic() + 60
        while True:  # the scheduler takes a few seconds to listen
            try:
                with Client(address, timeout=5) as client:
                    client.wait_for_workers(n_workers, timeout=60)
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline or scheduler.poll() is not None:
                    raise
                time.sleep(0.5)
        yield ExternalCluster(address, scheduler, workers)
    finally:
        for proc in reversed(procs):
            _stop(proc)


@dataclass
class LocalSweep:
    spec: Path
    out: Path
    bad_weather: Path
    summary: object


@pytest.fixture(scope="session")
def local_sweep(tmp_path_factory: pytest.TempPathFactory) -> LocalSweep:
    """One sweep on the default LocalCluster (2 workers): 2 controllers x 2 seeds x a grid
    of two weather inputs, one of which fails every run it is in: 4 runs ok, 4 failed."""
    from voltsense.sweep import load_spec, run_sweep

    root = tmp_path_factory.mktemp("local-sweep")
    bad = root / "bad-weather.csv"
    bad.write_text("timestamp,ghi\nnot a time,abc\n", encoding="utf-8")
    spec = write_spec(
        root / "sweep.toml",
        controllers=["nonrobust", "none"],
        seeds=[1, 2],
        grid={"inputs.weather": ["", str(bad)]},
    )
    out = root / "out"
    summary = run_sweep(load_spec(spec), out, workers=2, progress=False)
    return LocalSweep(spec=spec, out=out, bad_weather=bad, summary=summary)
