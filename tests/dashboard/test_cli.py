"""``voltsense log show`` and ``voltsense dashboard`` as a user runs them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from voltsense.cli.main import main


def test_log_show_json_is_the_state_document(recorded: tuple[Path, Any], capsys: Any) -> None:
    path, facts = recorded
    assert main(["log", "show", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["schema"] == "voltsense.dashboard.state/1"
    assert doc["cycle"]["cycle"] == facts["cycles"]
    assert doc["counters"]["fallback_reasons"] == {"stale": 1}
    assert {s["plant"] for s in doc["setpoints"]} == {"PV1", "PV2"}


def test_log_show_text(recorded: tuple[Path, Any], capsys: Any) -> None:
    path, facts = recorded
    assert main(["log", "show", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"cycle      {facts['cycles']} at 2022-07-18T12:05:00.000Z: optimal" in out
    assert "PV2: P cap no cap kW" in out
    assert "Kp[B09,B03]" in out and "status     stopped" in out


def test_log_show_missing_file(tmp_path: Path, capsys: Any) -> None:
    assert main(["log", "show", str(tmp_path / "nope.sqlite")]) == 1
    assert "no such file" in capsys.readouterr().err


def test_dashboard_refuses_non_loopback_without_token(
    recorded: tuple[Path, Any], capsys: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("VOLTSENSE_DASHBOARD_TOKEN", raising=False)
    assert main(["dashboard", "--log", str(recorded[0]), "--bind", "0.0.0.0:0"]) == 1
    err = capsys.readouterr().err
    assert "not a loopback address" in err and "VOLTSENSE_DASHBOARD_TOKEN" in err


def test_dashboard_command_serves_and_stops_on_sigterm(recorded: tuple[Path, Any]) -> None:
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "voltsense",
            "dashboard",
            "--log",
            str(recorded[0]),
            "--bind",
            "127.0.0.1:0",
        ],
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert p.stderr is not None
        line = p.stderr.readline()
        assert "serving http://127.0.0.1:" in line, line
        url = line.split("serving ", 1)[1].split()[0]
        with urllib.request.urlopen(url + "api/state", timeout=10) as r:
            assert json.load(r)["cycle"]["cycle"] == recorded[1]["cycles"]
        p.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        assert p.wait(15) == 0
        assert time.monotonic() - t0 < 10
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
