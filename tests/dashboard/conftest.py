"""Fixtures of the dashboard tests: a recorded run log, servers, a real headless Chromium.

Browser rule: the browser tests need Debian's ``chromium`` (``apt-get install chromium``)
and the ``playwright`` package (it drives the system browser through
``executable_path``; no browser is downloaded). Outside CI, a machine without them skips
those tests and says why; in CI (``CI`` or ``VOLTSENSE_REQUIRE_BROWSER=1`` set, as
``.ci/run`` does) a missing browser fails them instead.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from voltsense.actuation.base import Setpoint
from voltsense.dashboard.reader import Limits
from voltsense.dashboard.server import DashboardServer
from voltsense.live.log import RunLog

PMU_BUSES = ("B01", "B03", "B05", "B07", "B09", "B11", "B13")
OUTPUTS = PMU_BUSES[1:]
INJECTIONS = ("B03", "B05", "B09", "B11", "B14")
PLANTS = ("PV1", "PV2")
#: Start of the recorded log: 2022-07-18 12:00:00 UTC.
T0_S = 1658145600
PERIOD_S = 30
N_SECONDS = 300
LIMITS = Limits(0.96, 1.04, "test")


def chromium_path() -> str | None:
    """Debian's chromium binary, or ``None`` (``VOLTSENSE_CHROMIUM`` names another, and
    then only that one is looked at)."""
    env = os.environ.get("VOLTSENSE_CHROMIUM")
    candidates = [env] if env else ["/usr/lib/chromium/chromium", shutil.which("chromium")]
    for candidate in candidates:
        if candidate and Path(candidate).is_file() and os.access(candidate, os.X_OK):
            return candidate
    return None


def browser_required() -> bool:
    """In CI a missing browser is a failure, not a skip."""
    return bool(os.environ.get("CI")) or os.environ.get("VOLTSENSE_REQUIRE_BROWSER") == "1"


def need_browser() -> str:
    """The chromium path, or skip (outside CI) / fail (in CI) with the reason."""
    path = chromium_path()
    problem = None
    if path is None:
        problem = "Debian's chromium is not installed (apt-get install -y chromium)"
    else:
        try:
            import playwright.sync_api  # noqa: F401
        except ImportError:
            problem = "the playwright package is not installed (pip install -e '.[test]')"
    if problem is not None:
        if browser_required():
            pytest.fail(f"browser tests are required here (CI): {problem}")
        pytest.skip(problem)
    assert path is not None
    return path


def vm_of(k: int, bus_index: int) -> float:
    """The recorded voltage of second ``k`` at PMU bus ``bus_index`` [pu]."""
    return 1.0 + 0.005 * bus_index + 1e-4 * np.sin(k / 10.0 + bus_index)


def write_recorded_log(
    path: Path, *, seconds: int = N_SECONDS, fallback_at: int | None = 240, stop: bool = True
) -> dict[str, Any]:
    """A run log as ``run`` writes it (same tables, detail and checkpoint keys), with
    known values: ``seconds`` of measurements, a cycle every 30 s, the cycle at
    ``fallback_at`` a ``stale`` fallback, PMU B13 silent for the last 20 s."""
    facts: dict[str, Any] = {"cycles": 0, "fallbacks": 0, "setpoints": 0}
    with RunLog(path) as lg:
        lg.add_event(T0_S, "info", "run started: controller robust", source="run")
        for k in range(seconds):
            values = {
                f"vm_pu.{b}": vm_of(k, i)
                for i, b in enumerate(PMU_BUSES)
                if not (b == "B13" and k >= seconds - 20)
            }
            for b in INJECTIONS:
                values[f"p_kw.{b}"] = 1.0
                values[f"q_kvar.{b}"] = 0.1
            lg.add_measurement_row(T0_S + k, values)
            t = T0_S + k + 1
            if t % PERIOD_S == 0:
                fallback = fallback_at is not None and (t - T0_S) == fallback_at
                n = facts["cycles"] + 1
                detail = {
                    "fallback": fallback,
                    "reason": "stale" if fallback else "",
                    "solve_ms": 1.5 + n,
                    "p_kw": np.array([10.0 + n, np.inf]),
                    "q_kvar": np.array([0.0, -0.5]),
                    "p_mpp_kw": np.array([15.0, 19.0]),
                    "margin_upper_pu": np.full(len(OUTPUTS), 2e-4),
                    "slack_pu": np.zeros(len(OUTPUTS)),
                }
                lg.add_cycle(
                    t,
                    cycle=n,
                    duration_ms=3.0 + n,
                    status="fallback" if fallback else "optimal",
                    detail=detail,
                )
                kinds = [("p", INJECTIONS), ("q", ("B03", "B05", "B09", "B14"))]
                bus, wrt, kind, coef, hw = [], [], [], [], []
                for kk, wrts in kinds:
                    for i, b in enumerate(OUTPUTS):
                        for j, w in enumerate(wrts):
                            bus.append(b)
                            wrt.append(w)
                            kind.append(kk)
                            coef.append(1e-4 * (i + 1) + 1e-5 * j + n * 1e-6)
                            hw.append(2e-5)
                lg.add_estimates(t, bus=bus, wrt_bus=wrt, kind=kind, coef=coef, half_width=hw)
                sps = [
                    Setpoint("PV1", 10.0 + n, 0.0, valid_until=t + 60.0),
                    Setpoint("PV2", np.inf, -0.5, valid_until=t + 60.0),
                ]
                lg.add_setpoints(t, sps, source="fallback" if fallback else "controller")
                lg.set_setpoint_status(t, "PV1", "acked")
                if n % 2:
                    lg.set_setpoint_status(t, "PV2", "acked")
                if fallback:
                    lg.add_event(t, "warning", f"cycle {n} fell back (stale)", source="loop")
                lg.set_checkpoint(
                    "loop",
                    {
                        "loop": {"x": np.zeros(3)},
                        "second": t,
                        "features": [f"p_kw.{b}" for b in INJECTIONS],
                        "outputs": [f"vm_pu.{b}" for b in OUTPUTS],
                        "plants": list(PLANTS),
                        "scenario": "desl-2022-07-18",
                        "controller": "robust",
                    },
                    timestamp=t,
                )
                facts["cycles"] = n
                facts["fallbacks"] += int(fallback)
                facts["setpoints"] += 2
                facts["last_cycle_t"] = t
                facts["last_p_pv1"] = 10.0 + n
            lg.commit()
        if stop:
            lg.add_event(
                T0_S + seconds + 1,
                "info",
                "run stopped",
                source="run",
                data={"frames_received": 21000, "frames_rejected": 7, "cycles": facts["cycles"]},
            )
        lg.commit()
    facts["last_second"] = T0_S + seconds - 1
    return facts


@pytest.fixture(scope="session")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    path = tmp_path_factory.mktemp("recorded") / "run.sqlite"
    return path, write_recorded_log(path)


def clock_at(t_s: float) -> Any:
    return lambda: int(t_s * 1e9)


@pytest.fixture
def server(recorded: tuple[Path, dict[str, Any]]) -> Iterator[DashboardServer]:
    """A dashboard on the recorded log, on an ephemeral loopback port."""
    srv = DashboardServer(recorded[0], bind="127.0.0.1:0", limits=LIMITS, heartbeat_s=0.5)
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


def stamp(t_s: float) -> pd.Timestamp:
    return pd.Timestamp(t_s, unit="s", tz="UTC")
