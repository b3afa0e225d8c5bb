"""The dashboard in a real headless Chromium, beside ``emulate`` + ``run --dashboard`` on
loopback: the page loads without console errors and fetches nothing from elsewhere, the
voltage chart gains points at each cycle, the counters match ``/api/state``, and the
fallback and silent-PMU banners appear when a PMU stops (and go once it is back).

Needs Debian's ``chromium`` and ``playwright`` (see conftest.py for when a missing browser
skips and when it fails).
"""

from __future__ import annotations

import json
import time
import urllib.request
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from .conftest import need_browser
from .live_harness import LiveRun, live_run

pytestmark = [pytest.mark.live]


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveRun]:
    need_browser()
    with live_run(tmp_path_factory.mktemp("browser")) as run:
        yield run


@pytest.fixture(scope="module")
def page(live: LiveRun) -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    path = need_browser()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=path, args=["--no-sandbox"])
        pg = browser.new_page(viewport={"width": 1400, "height": 1000})
        pg.problems = []  # console errors, page errors, failed requests
        pg.requests = []
        pg.on("console", lambda m: m.type == "error" and pg.problems.append(m.text))
        pg.on("pageerror", lambda e: pg.problems.append(f"page error: {e}"))
        pg.on("requestfailed", lambda r: pg.problems.append(f"request failed: {r.url}"))
        pg.on("request", lambda r: pg.requests.append(r.url))
        pg.goto(live.url)
        yield pg
        browser.close()


def until(predicate: Callable[[], Any], timeout: float, what: str) -> Any:
    end = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.2)


def js(page: Any, expr: str) -> Any:
    # page.evaluate runs over the DevTools protocol, which the page's strict CSP (no eval)
    # does not restrict; wait_for_function would need 'unsafe-eval'.
    return page.evaluate(f"() => {expr}")


def cycle_no(page: Any) -> int:
    text = js(page, "document.getElementById('cycle-cycle').textContent")
    return int(text) if text.isdigit() else -1


def api_state(live: LiveRun) -> dict[str, Any]:
    with urllib.request.urlopen(live.url + "api/state", timeout=10) as r:
        return json.load(r)


def test_page_loads_without_console_errors(live: LiveRun, page: Any) -> None:
    until(lambda: js(page, "window.voltsenseDashboard.updates") >= 2, 30, "two updates")
    until(lambda: cycle_no(page) >= 1, 60, "a first cycle")
    assert page.problems == []
    assert js(page, "document.getElementById('connection').dataset.state") == "open"
    # Offline: every request went to the dashboard itself.
    assert page.requests and all(u.startswith(live.url) for u in page.requests), page.requests
    assert js(page, "typeof uPlot") == "function"


def test_voltage_chart_gains_points_at_each_cycle(live: LiveRun, page: Any) -> None:
    points = []
    first = until(lambda: cycle_no(page) if cycle_no(page) >= 1 else 0, 60, "a cycle")
    for k in range(1, 3):
        until(lambda k=k: cycle_no(page) >= first + k, 30, f"cycle {first + k}")
        points.append(int(js(page, "document.getElementById('chart-voltage').dataset.points")))
    assert points[0] > 0 and points[1] > points[0], points
    # The plant charts gain a point per cycle too.
    n = js(page, "document.getElementById('chart-plant-PV1').dataset.points")
    assert int(n) >= 2
    assert page.problems == []


def test_counters_match_api_state(live: LiveRun, page: Any) -> None:
    keys = ("cycles", "fallbacks", "setpoints_sent", "setpoints_acked", "frames_rejected")

    def dom() -> dict[str, int]:
        return {
            k: int(js(page, f"document.getElementById('counter-{k}').dataset.value") or -1)
            for k in (*keys, "frames_received")
        }

    def agree() -> dict[str, Any] | None:
        shown, api = dom(), api_state(live)["counters"]
        if all(shown[k] == api[k] for k in keys):
            return {"dom": shown, "api": api}
        return None

    got = until(agree, 20, "the page's counters to equal /api/state's")
    assert got["api"]["source"] == "run"
    assert got["dom"]["cycles"] >= 2 and got["dom"]["setpoints_sent"] >= 2
    # Frames arrive continuously: the page's count is at most a moment behind.
    assert 0 < got["dom"]["frames_received"] <= got["api"]["frames_received"]
    # The rendered state is exactly the streamed state.
    streamed = js(page, "window.voltsenseDashboard.state.counters")
    assert (
        int(js(page, "document.getElementById('counter-cycles').dataset.value"))
        == (streamed["cycles"])
    )


def test_fallback_banner_when_a_pmu_stops(live: LiveRun, page: Any) -> None:
    # A cycle can fall back on its own on a loaded machine (a 5-s period, stale after 3 s):
    # start from a cycle that did not, so that the banner below is the silent PMU's.
    until(
        lambda: js(page, "document.getElementById('banner-fallback')") is None,
        30,
        "a cycle without fallback before the PMU stops",
    )
    live.proxy.mute = True
    try:
        until(lambda: page.locator("#banner-pmu_silent").is_visible(), 30, "silent banner")
        assert "B13" in page.locator("#banner-pmu_silent").inner_text()
        until(lambda: page.locator("#banner-fallback").is_visible(), 40, "fallback banner")
        text = page.locator("#banner-fallback").inner_text()
        assert "FALLBACK" in text and "stale" in text
        assert js(page, "document.getElementById('level').dataset.level") == "fallback"
        row = page.locator("#pmus tr[data-bus='B13'] td.silent")
        assert row.inner_text() == "SILENT"
    finally:
        live.proxy.mute = False
    until(lambda: js(page, "document.getElementById('banner-fallback')") is None, 60, "recovery")
    until(lambda: js(page, "document.getElementById('banner-pmu_silent')") is None, 30, "PMU back")
    assert api_state(live)["counters"]["fallback_reasons"].get("stale", 0) >= 1
    assert page.problems == []
