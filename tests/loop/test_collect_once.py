"""The loop's one full garbage collection per process (issue 13: not in a cycle)."""

from __future__ import annotations

import pytest

import voltsense.loop.control_loop as control_loop


def test_a_full_collection_once_per_process(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    monkeypatch.setattr(control_loop, "_collected", False)
    monkeypatch.setattr(control_loop.gc, "collect", lambda *a: calls.append(1) or 0)
    control_loop._collect_once()
    control_loop._collect_once()
    assert calls == [1]
