"""Who may talk to the dashboard: loopback by default, a token on every request otherwise.

The rules (docs/dashboard.md, "Security"):

* the server binds a loopback address unless told otherwise, and a non-loopback bind is
  refused unless a token is configured (from an environment variable, never the command
  line, where ``ps`` would show it);
* with a token, every request must carry it: ``Authorization: Bearer <token>``, or the
  ``voltsense_dashboard`` cookie that the server sets when the page is opened once with
  ``?token=<token>`` (the browser's ``EventSource`` cannot send headers); tokens are
  compared in constant time;
* on a loopback bind, the ``Host`` header must name a loopback host, so a web page elsewhere
  cannot reach the dashboard through DNS rebinding;
* only ``GET`` and ``HEAD`` exist: nothing on the page or the API can change a setpoint;
* every response carries a strict Content-Security-Policy (scripts and styles from the
  package only) and no-sniff / no-frame headers.
"""

from __future__ import annotations

import hmac
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from http.cookies import SimpleCookie
from urllib.parse import parse_qs

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from voltsense.actuation.base import is_loopback_host
from voltsense.errors import ConfigError

__all__ = [
    "COOKIE",
    "DEFAULT_BIND",
    "DEFAULT_TOKEN_ENV",
    "MIN_TOKEN_LENGTH",
    "Bind",
    "SecurityMiddleware",
    "parse_bind",
    "token_from_env",
]

DEFAULT_BIND = "127.0.0.1:8050"
DEFAULT_TOKEN_ENV = "VOLTSENSE_DASHBOARD_TOKEN"
MIN_TOKEN_LENGTH = 16
COOKIE = "voltsense_dashboard"
_LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
_TOKEN_CHARS = re.compile(r"[A-Za-z0-9._~+/=-]+")

HEADERS: tuple[tuple[bytes, bytes], ...] = (
    (
        b"content-security-policy",
        b"default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
        b"connect-src 'self'; font-src 'self'; base-uri 'none'; form-action 'none'; "
        b"frame-ancestors 'none'",
    ),
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    (b"cache-control", b"no-store"),
)


@dataclass(frozen=True, slots=True)
class Bind:
    """Where the server listens."""

    host: str
    port: int

    @property
    def loopback(self) -> bool:
        return is_loopback_host(self.host)

    def url(self, port: int | None = None) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port if port is None else port}/"


def parse_bind(text: str) -> Bind:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6; port 0 picks a free one) as a :class:`Bind`."""
    value = text.strip()
    host, sep, port_text = value.rpartition(":")
    if value.startswith("["):
        close = value.find("]")
        host, port_text = value[1:close], value[close + 2 :]
        sep = ":" if value[close + 1 : close + 2] == ":" else ""
    if not sep or not host or not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ConfigError(
            f"--bind {text!r}; allowed: HOST:PORT such as {DEFAULT_BIND} or [::1]:8050, "
            "port 0..65535"
        )
    return Bind(host, int(port_text))


def token_from_env(
    bind: Bind, *, env: str = DEFAULT_TOKEN_ENV, environ: Mapping[str, str] | None = None
) -> str | None:
    """The token from ``env``; required (at least 16 characters) for a non-loopback bind."""
    environ = os.environ if environ is None else environ
    token = environ.get(env) or None
    if token is not None and len(token) < MIN_TOKEN_LENGTH:
        raise ConfigError(
            f"the dashboard token in ${env} has {len(token)} characters; allowed: at least "
            f"{MIN_TOKEN_LENGTH} (for example: python -c 'import secrets; "
            "print(secrets.token_urlsafe(24))')"
        )
    if token is not None and not _TOKEN_CHARS.fullmatch(token):
        raise ConfigError(
            f"the dashboard token in ${env} has characters a cookie or header cannot carry "
            "as they are; allowed: letters, digits and - _ . ~ + / ="
        )
    if token is None and not bind.loopback:
        raise ConfigError(
            f"--bind {bind.host}:{bind.port} is not a loopback address: set a token of at "
            f"least {MIN_TOKEN_LENGTH} characters in ${env} (every request must then carry "
            "it), or bind 127.0.0.1"
        )
    return token


def _host_name(value: str) -> str:
    if value.startswith("["):
        return value[1 : value.find("]")] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


class SecurityMiddleware:
    """ASGI middleware enforcing the rules of this module's docstring."""

    def __init__(self, app: ASGIApp, *, token: str | None, loopback: bool) -> None:
        self.app = app
        self.token = token
        self.loopback = loopback

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            if scope["type"] == "lifespan":
                await self.app(scope, receive, send)
            return  # no websockets or other protocols
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        if self.loopback and _host_name(headers.get("host", "")).lower() not in _LOOPBACK_NAMES:
            await _reply(send, 421, "misdirected request: this dashboard answers to loopback only")
            return
        if scope["method"] not in ("GET", "HEAD"):
            await _reply(send, 405, "read-only: GET and HEAD only", allow=True)
            return
        set_cookie = False
        if self.token is not None:
            given, set_cookie = _presented_token(scope, headers)
            if given is None or not hmac.compare_digest(
                given.encode("utf-8", "replace"), self.token.encode("utf-8")
            ):
                await _reply(send, 401, "a valid dashboard token is required")
                return

        async def send_secured(message: Message) -> None:
            if message["type"] == "http.response.start":
                extra = list(HEADERS)
                if set_cookie:
                    assert self.token is not None
                    extra.append(
                        (
                            b"set-cookie",
                            f"{COOKIE}={self.token}; Path=/; HttpOnly; SameSite=Strict".encode(),
                        )
                    )
                names = {k for k, _ in extra if k != b"set-cookie"}
                kept = [(k, v) for k, v in message.get("headers", []) if k.lower() not in names]
                message = {**message, "headers": kept + extra}
            await send(message)

        await self.app(scope, receive, send_secured)


def _presented_token(scope: Scope, headers: Mapping[str, str]) -> tuple[str | None, bool]:
    """``(token, came from the query string)`` of a request, or ``(None, False)``."""
    auth = headers.get("authorization", "")
    if auth[:7].lower() == "bearer ":
        return auth[7:].strip(), False
    query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
    if query.get("token"):
        return query["token"][0], True
    cookie = SimpleCookie()
    try:
        cookie.load(headers.get("cookie", ""))
    except Exception:
        return None, False
    if COOKIE in cookie:
        return cookie[COOKIE].value, False
    return None, False


async def _reply(send: Send, status: int, text: str, *, allow: bool = False) -> None:
    headers = [(b"content-type", b"text/plain; charset=utf-8"), *HEADERS]
    if status == 401:
        headers.append((b"www-authenticate", b'Bearer realm="voltsense dashboard"'))
    if allow:
        headers.append((b"allow", b"GET, HEAD"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": text.encode() + b"\n"})
