"""The HTTP API on a recorded log: /api/state, /api/history, the stream, and security
(loopback Host, token, read-only, path traversal on static files)."""

from __future__ import annotations

import json
import socket
from pathlib import Path
from typing import Any

import pytest
from starlette.testclient import TestClient

from voltsense.dashboard.app import STATIC_DIR, create_app
from voltsense.dashboard.reader import LogReader
from voltsense.dashboard.security import (
    Bind,
    parse_bind,
    token_from_env,
)
from voltsense.dashboard.server import DashboardServer
from voltsense.errors import ConfigError

from .conftest import LIMITS, clock_at

TOKEN = "s3cret-token-of-24-chars"


def client(path: Path, *, token: str | None = None, now: float | None = None) -> TestClient:
    reader = LogReader(path, limits=LIMITS, **({"clock": clock_at(now)} if now else {}))
    return TestClient(create_app(reader, token=token), base_url="http://127.0.0.1:8050")


def without_time(doc: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in doc.items() if k not in ("generated_at", "cycle", "pmus")}


def test_state_endpoint_is_the_readers_document(recorded: tuple[Path, dict[str, Any]]) -> None:
    path, facts = recorded
    now = facts["last_second"] + 2
    with client(path, now=now) as c:
        r = c.get("/api/state")
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    doc = r.json()
    expected = LogReader(path, limits=LIMITS, clock=clock_at(now)).state()
    assert doc == json.loads(json.dumps(expected))
    assert doc["counters"]["cycles"] == facts["cycles"]
    assert doc["coefficients"]["rows"][0].keys() >= {"coef", "half_width", "bus", "wrt_bus"}


def test_history_endpoint(recorded: tuple[Path, dict[str, Any]]) -> None:
    path, facts = recorded
    with client(path) as c:
        full = c.get("/api/history").json()
        part = c.get("/api/history", params={"since": facts["last_second"] - 9}).json()
        bad = c.get("/api/history", params={"since": "yesterday"})
    assert len(full["voltages"]["t"]) == 300
    assert len(part["voltages"]["t"]) == 10
    assert bad.status_code == 400 and "Unix seconds" in bad.json()["error"]


def test_page_and_assets_are_served_by_the_package(recorded: tuple[Path, dict[str, Any]]) -> None:
    with client(recorded[0]) as c:
        page = c.get("/")
        assert page.status_code == 200
        html = page.text
        for asset in (
            "/static/dashboard.js",
            "/static/dashboard.css",
            "/static/vendor/uPlot.iife.min.js",
            "/static/vendor/uPlot.min.css",
        ):
            assert f'"{asset}"' in html
            r = c.get(asset)
            assert r.status_code == 200 and len(r.content) > 500
    # Offline: nothing refers to another host.
    for f in STATIC_DIR.rglob("*"):
        if f.suffix in (".html", ".js", ".css"):
            text = f.read_text()
            assert "http://" not in text.replace("http://www.w3.org", "") or f.name.startswith(
                "uPlot"
            )
            assert "https://" not in text or f.name.startswith("uPlot")
            assert "//cdn" not in text
    csp = page.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "default-src 'none'" in csp
    assert page.headers["x-frame-options"] == "DENY"
    assert page.headers["x-content-type-options"] == "nosniff"


def test_stream_sends_a_reset_then_updates(server: DashboardServer) -> None:
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
        s.sendall(b"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        data = b""

        def two_whole_updates(d: bytes) -> bool:  # the second event's data ends in a blank line
            parts = d.split(b"event: update")
            return len(parts) >= 3 and b"\n\n" in parts[2]

        while not two_whole_updates(data):
            chunk = s.recv(65536)
            assert chunk, "stream closed"
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    assert b"200 OK" in head and b"text/event-stream" in head
    events = [e for e in body.decode().split("\n\n") if "event: update" in e]
    first = json.loads(events[0].split("data: ", 1)[1])
    second = json.loads(events[1].split("data: ", 1)[1].split("\n")[0])
    assert first["reset"] is True and len(first["history"]["voltages"]["t"]) == 300
    assert second["reset"] is False and second["state"]["schema"] == first["state"]["schema"]


# -- security ----------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "PATCH"])
def test_read_only(recorded: tuple[Path, dict[str, Any]], method: str) -> None:
    with client(recorded[0]) as c:
        for url in ("/", "/api/state", "/api/setpoints", "/static/dashboard.js"):
            r = c.request(method, url, json={"plant": "PV1", "p_kw": 0})
            assert r.status_code == 405 and r.headers["allow"] == "GET, HEAD"


def test_loopback_server_refuses_a_foreign_host_header(recorded: tuple[Path, Any]) -> None:
    with client(recorded[0]) as c:
        assert c.get("/api/state", headers={"host": "localhost:8050"}).status_code == 200
        assert c.get("/api/state", headers={"host": "[::1]:8050"}).status_code == 200
        r = c.get("/api/state", headers={"host": "evil.example:8050"})
        assert r.status_code == 421 and "schema" not in r.text


def test_token_required_on_every_request(recorded: tuple[Path, dict[str, Any]]) -> None:
    with client(recorded[0], token=TOKEN) as c:
        for url in ("/", "/api/state", "/api/history", "/api/stream", "/static/dashboard.js"):
            r = c.get(url)  # no token
            assert r.status_code == 401, url
            assert r.headers["www-authenticate"].startswith("Bearer")
            assert "schema" not in r.text and "uPlot" not in r.text
            wrong = c.get(url, headers={"authorization": "Bearer " + TOKEN[:-1] + "X"})
            assert wrong.status_code == 401, url
        assert c.get("/api/state", params={"token": "nope"}).status_code == 401
        c.cookies.set("voltsense_dashboard", "wrong-cookie-value-xx")
        assert c.get("/api/state").status_code == 401
        c.cookies.clear()
        ok = c.get("/api/state", headers={"authorization": f"Bearer {TOKEN}"})
        assert ok.status_code == 200 and ok.json()["schema"]
        # Opening the page once with ?token= sets an HttpOnly cookie that the page's own
        # requests (EventSource cannot send headers) then carry.
        page = c.get("/", params={"token": TOKEN})
        assert page.status_code == 200
        assert (
            "HttpOnly" in page.headers["set-cookie"]
            and "SameSite=Strict" in page.headers["set-cookie"]
        )
        assert c.get("/api/state").status_code == 200  # the cookie alone


def test_non_loopback_bind_needs_a_token() -> None:
    with pytest.raises(ConfigError, match="not a loopback address"):
        token_from_env(parse_bind("0.0.0.0:8050"), environ={})
    with pytest.raises(ConfigError, match="at least 16"):
        token_from_env(parse_bind("0.0.0.0:8050"), environ={"VOLTSENSE_DASHBOARD_TOKEN": "short"})
    with pytest.raises(ConfigError, match="cannot carry"):
        token_from_env(
            parse_bind("0.0.0.0:8050"), environ={"VOLTSENSE_DASHBOARD_TOKEN": TOKEN + "; x=1"}
        )
    env = {"VOLTSENSE_DASHBOARD_TOKEN": TOKEN}
    assert token_from_env(parse_bind("0.0.0.0:8050"), environ=env) == TOKEN
    assert token_from_env(parse_bind("127.0.0.1:8050"), environ={}) is None
    with pytest.raises(ConfigError, match="token is required"):
        DashboardServer("x.sqlite", bind=Bind("0.0.0.0", 0))


@pytest.mark.parametrize(
    "text, host, port",
    [("127.0.0.1:8050", "127.0.0.1", 8050), ("[::1]:0", "::1", 0), ("localhost:9", "localhost", 9)],
)
def test_parse_bind(text: str, host: str, port: int) -> None:
    assert parse_bind(text) == Bind(host, port)


@pytest.mark.parametrize("text", ["8050", "127.0.0.1", "127.0.0.1:http", "[::1]", ":80", "h:70000"])
def test_parse_bind_rejects(text: str) -> None:
    with pytest.raises(ConfigError, match="HOST:PORT"):
        parse_bind(text)


def raw_get(port: int, target: str) -> tuple[int, bytes]:
    """A GET with the request target sent exactly as given (no client-side normalisation)."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(f"GET {target} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n".encode())
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    status = int(data.split(b" ", 2)[1])
    return status, data


@pytest.mark.parametrize(
    "target",
    [
        "/static/../app.py",
        "/static/../../dashboard/app.py",
        "/static/%2e%2e/app.py",
        "/static/%2E%2E%2Fapp.py",
        "/static/..%2fapp.py",
        "/static/vendor/../../app.py",
        "/static/vendor/%2e%2e/%2e%2e/reader.py",
        "/static//etc/passwd",
        "/static/%2fetc%2fpasswd",
        "/static/....//....//app.py",
        "/static/..\\app.py",
        "/static/%00",
    ],
)
def test_no_path_traversal_on_static_files(server: DashboardServer, target: str) -> None:
    status, data = raw_get(server.port, target)
    assert status in (400, 404), (target, status)
    assert b"def create_app" not in data and b"class LogReader" not in data
    assert b"root:" not in data


def test_static_file_inside_is_served(server: DashboardServer) -> None:
    status, data = raw_get(server.port, "/static/vendor/../dashboard.css")
    assert status == 200 and b"--bg" in data
