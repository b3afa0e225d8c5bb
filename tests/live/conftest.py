"""Shared pieces of the live tests: the model-less keys of a DESL site file, the runner's
setup with the twin's seed, a seed recording from the twin, and the import blocker."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from voltsense.live.setup import LiveSetup, live_setup
from voltsense.live.site import SiteConfig

#: What each DESL PMU streams (B14 has no PMU: PMU-B07 measures it), as in
#: examples/site-loopback.toml.
DESL_CHANNELS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "B01": (("B01",), ()),
    "B03": (("B03",), ("B03",)),
    "B05": (("B05",), ("B05",)),
    "B07": (("B07", "B14"), ("B14",)),
    "B09": (("B09",), ("B09",)),
    "B11": (("B11",), ("B11",)),
    "B13": (("B13",), ()),
}
#: The DESL plants of the built-in scenario, as [[inverter]] keys.
DESL_PLANTS: dict[str, dict[str, Any]] = {
    "PV1": {"s_kva": 21.0, "kwp": 20.0, "q_control": False},
    "PV2": {"s_kva": 27.0, "kwp": 25.0, "q_control": True, "pf_min": 0.85},
}
#: [control] and [location] of a DESL site (the built-in scenario's values).
DESL_MODEL_TABLES = """\
[control]
v_min_pu = 0.96
v_max_pu = 1.04
period_s = 30
window_s = 300
confidence = 0.99

[location]
latitude = 46.518
longitude = 6.565
altitude = 400.0
"""


def pmu_channel_lines(bus: str, *, base_kv: float | None = 0.4) -> list[str]:
    """The model-less keys of the DESL ``[[pmu]]`` of ``bus`` (TOML lines)."""
    v, i = DESL_CHANNELS[bus]
    lines = [] if base_kv is None else [f"base_kv = {base_kv}"]
    return [
        *lines,
        "voltage_buses = [" + ", ".join(f'"{b}"' for b in v) + "]",
        "current_buses = [" + ", ".join(f'"{b}"' for b in i) + "]",
    ]


def plant_lines(plant: str) -> list[str]:
    """The plant keys of the DESL ``[[inverter]]`` of ``plant`` (TOML lines)."""
    out = []
    for key, value in DESL_PLANTS[plant].items():
        text = "true" if value is True else "false" if value is False else repr(value)
        out.append(f"{key} = {text}")
    return out


def setup_with_twin_seed(prep: Any, site: SiteConfig) -> LiveSetup:
    """The site's live setup, its estimator seeded like ``simulate`` (the twin's previous
    day): for tests that need setpoints from the first cycle. The layout is the
    scenario's (the same buses; the order of the injection buses may differ)."""
    setup = live_setup(site)
    assert setup.loop.pmu_buses == tuple(prep.pmu_buses)
    assert set(setup.loop.injection_buses) == set(prep.injection_buses)
    loop = dataclasses.replace(
        setup.loop,
        injection_buses=tuple(prep.injection_buses),
        q_buses=tuple(prep.q_buses),
        layout=prep.layout,
        seed_state=prep.seed_state,
        whitener_state=prep.whitener_state,
        decoupling=prep.decoupling,
    )
    return dataclasses.replace(setup, loop=loop, seeded_from="the twin's previous day (test)")


def twin_recording(prep: Any, path: Path) -> Path:
    """A recording of the twin without control (``simulate``'s measurements, the
    ``estimate`` input format) at ``path``: a ``--seed`` file for ``run``."""
    from voltsense.simulation.engine import simulate

    result = simulate(prep, "none")
    frame = result.measurements().drop(columns=["control_sample"])
    frame.to_parquet(path, index=False)
    return path


BLOCKED = ("voltsense.simulation", "voltsense.grid", "pandapower")

#: Python run first in a child process: a meta-path finder that refuses the modules of
#: :data:`BLOCKED` (an import of one raises ImportError naming it).
BLOCKER = f"""
import sys
BLOCKED = {BLOCKED!r}
class _Blocker:
    def find_spec(self, name, path=None, target=None):
        if any(name == b or name.startswith(b + ".") for b in BLOCKED):
            raise ImportError(f"blocked by the import-boundary test: {{name}}")
        return None
sys.meta_path.insert(0, _Blocker())
"""


class Proc:
    """A ``voltsense`` subprocess (or ``python -c code``) whose stderr and stdout are
    collected in threads."""

    def __init__(self, *args: str, code: str | None = None) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
        head = ["-m", "voltsense"] if code is None else ["-c", code]
        self.p = subprocess.Popen(
            [sys.executable, *head, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        self.err: list[str] = []
        self.out: list[str] = []
        self._threads = [
            threading.Thread(target=self._pump, args=(self.p.stderr, self.err), daemon=True),
            threading.Thread(target=self._pump, args=(self.p.stdout, self.out), daemon=True),
        ]
        for t in self._threads:
            t.start()

    @staticmethod
    def _pump(stream: IO[str] | None, lines: list[str]) -> None:
        assert stream is not None
        for line in stream:
            lines.append(line)

    def wait_for(self, predicate: Callable[[], bool], timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while not predicate():
            if self.p.poll() is not None and not predicate():
                raise AssertionError(
                    f"process ended ({self.p.returncode}) before {what}: " + "".join(self.err[-20:])
                )
            if time.monotonic() > end:
                raise AssertionError(f"no {what} within {timeout} s: " + "".join(self.err[-20:]))
            time.sleep(0.05)

    def ready(self, timeout: float = 60.0) -> None:
        self.wait_for(lambda: any(": ready" in line for line in self.err), timeout, "ready line")

    def json_lines(self) -> list[dict[str, Any]]:
        return [json.loads(line) for line in self.out if line.startswith("{")]

    def finish(self, timeout: float) -> dict[str, Any]:
        try:
            self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            raise
        for t in self._threads:
            t.join(2.0)
        assert self.p.returncode == 0, "".join(self.err[-30:])
        lines = self.json_lines()
        assert len(lines) >= 1, "no JSON line on stdout"
        return lines[-1]

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(10)
