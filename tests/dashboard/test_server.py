"""The server beside a run: counters read on the run's loop, a fallback when it is gone."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path
from typing import Any

from voltsense.dashboard.reader import LogReader
from voltsense.dashboard.server import loop_counters


def test_counters_are_read_on_the_runs_loop(recorded: tuple[Path, Any]) -> None:
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    seen: list[threading.Thread] = []

    def counters() -> dict[str, Any]:
        seen.append(threading.current_thread())
        return {"frames_received": 42, "cycles": 3}

    try:
        reader = LogReader(recorded[0], counters=loop_counters(loop, counters))
        doc = reader.state()["counters"]
        assert doc == {"source": "run", "frames_received": 42, "cycles": 3}
        assert seen == [thread]  # called on the run's loop, not in the caller's thread
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
    # The run's loop has stopped: the counters come from the log after a 1-s wait.
    doc = reader.state()["counters"]
    assert doc["source"] == "log" and doc["cycles"] == recorded[1]["cycles"]
    loop.close()


def test_a_failing_counter_source_falls_back_to_the_log(recorded: tuple[Path, Any]) -> None:
    def broken() -> dict[str, Any]:
        raise RuntimeError("stopping")

    doc = LogReader(recorded[0], counters=broken).state()["counters"]
    assert doc["source"] == "log" and doc["frames_received"] == 21000
