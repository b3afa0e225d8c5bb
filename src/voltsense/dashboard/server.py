"""Serve the dashboard with uvicorn: in the foreground (``voltsense dashboard``) or in a
thread beside a live run (``voltsense run --dashboard``).

In a thread the server has its own asyncio loop; it only reads the log (its own read-only
SQLite connection) and, for the counters, asks the run's loop for a snapshot with
:func:`loop_counters`, which queues a few microseconds of work after whatever the run's
loop is doing: it never interrupts or delays a control cycle.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import socket
import threading
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from pathlib import Path
from typing import TYPE_CHECKING, Any

import uvicorn

from voltsense.dashboard.app import create_app
from voltsense.dashboard.reader import Limits, LogReader
from voltsense.dashboard.security import (
    DEFAULT_TOKEN_ENV,
    Bind,
    parse_bind,
    token_from_env,
)
from voltsense.errors import ConfigError

if TYPE_CHECKING:
    from voltsense.live.runner import Runner

__all__ = ["DashboardServer", "loop_counters", "start_beside", "start_in_background"]

_log = logging.getLogger(__name__)


def _listen(bind: Bind) -> socket.socket:
    family = socket.AF_INET6 if ":" in bind.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((bind.host, bind.port))
    except OSError as exc:
        sock.close()
        raise ConfigError(
            f"dashboard: cannot listen on {bind.host}:{bind.port}: {exc.strerror or exc}; "
            "choose another --bind (port 0 picks a free one)"
        ) from None
    sock.listen(64)
    sock.set_inheritable(True)
    return sock


class DashboardServer:
    """One dashboard server over one run log.

    Parameters
    ----------
    log_path : path-like
        The run log.
    bind : str or Bind
        ``HOST:PORT``; loopback by default; port 0 picks a free port (see :attr:`url`).
    token : str, optional
        Required on every request when given; mandatory for a non-loopback bind.
    limits : Limits, optional
        Voltage limits to draw (default: the scenario named in the log).
    counters : callable, optional
        Live counters of the run (thread-safe, see :func:`loop_counters`).
    silent_after_s : float
        A PMU bus without data for longer is flagged silent [s].
    poll_s, heartbeat_s : float
        How often the log is polled and the least often the page is updated [s].
    """

    def __init__(
        self,
        log_path: str | Path,
        *,
        bind: str | Bind = "127.0.0.1:8050",
        token: str | None = None,
        limits: Limits | None = None,
        counters: Callable[[], Mapping[str, Any]] | None = None,
        silent_after_s: float = 5.0,
        poll_s: float = 0.5,
        heartbeat_s: float = 2.0,
    ) -> None:
        self.bind = parse_bind(bind) if isinstance(bind, str) else bind
        if not self.bind.loopback and token is None:
            raise ConfigError(
                f"dashboard: bind {self.bind.host} is not loopback; a token is required"
            )
        self.reader = LogReader(
            log_path, silent_after_s=silent_after_s, limits=limits, counters=counters
        )
        self.app = create_app(
            self.reader,
            token=token,
            loopback=self.bind.loopback,
            poll_s=poll_s,
            heartbeat_s=heartbeat_s,
        )
        self._sock = _listen(self.bind)
        self.port: int = self._sock.getsockname()[1]
        self._server = uvicorn.Server(
            uvicorn.Config(
                self.app,
                log_level="warning",
                access_log=False,
                lifespan="on",
                timeout_graceful_shutdown=1,
                server_header=False,
            )
        )
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        """The page's address (with the actual port)."""
        return self.bind.url(self.port)

    def serve(self) -> None:
        """Serve in the calling thread until SIGINT/SIGTERM (uvicorn handles the signals)."""
        if threading.current_thread() is threading.main_thread():
            # uvicorn re-raises the signal that stopped it once it has shut down; with these
            # handlers in place a requested stop is a clean exit (status 0).
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: None)
        try:
            self._server.run(sockets=[self._sock])
        finally:
            self._sock.close()
            self.reader.close()

    def start(self, timeout_s: float = 10.0) -> DashboardServer:
        """Serve in a daemon thread; return once the server accepts connections."""
        self._thread = threading.Thread(target=self._thread_main, name="dashboard", daemon=True)
        self._thread.start()
        waited = 0.0
        while not self._server.started and waited < timeout_s:
            if not self._thread.is_alive():
                raise ConfigError(f"dashboard: the server on {self.url} did not start")
            threading.Event().wait(0.02)
            waited += 0.02
        if not self._server.started:
            raise ConfigError(f"dashboard: the server on {self.url} did not start in time")
        return self

    def _thread_main(self) -> None:
        try:
            asyncio.run(self._server.serve(sockets=[self._sock]))
        except Exception:  # the run goes on without its dashboard
            _log.exception("the dashboard server stopped")
        finally:
            self._sock.close()
            self.reader.close()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop a server started with :meth:`start` (open streams end within a second)."""
        self.app.state.broadcaster.closing = True
        self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout_s)


def loop_counters(
    loop: asyncio.AbstractEventLoop, counters: Callable[[], Mapping[str, Any]]
) -> Callable[[], dict[str, Any]]:
    """A thread-safe view of ``counters()``: called on ``loop`` (the run's), waited for here.

    The snapshot is queued after the callback the run's loop is executing, so a cycle is
    never interrupted; if the loop does not answer within a second (it is stopping), the
    call raises and the dashboard falls back to the counters in the log.
    """

    def snapshot() -> dict[str, Any]:
        fut: Future[dict[str, Any]] = Future()

        def call() -> None:
            try:
                fut.set_result(dict(counters()))
            except Exception as exc:
                fut.set_exception(exc)

        loop.call_soon_threadsafe(call)
        return fut.result(timeout=1.0)

    return snapshot


def start_in_background(
    log_path: str | Path,
    *,
    bind: str = "127.0.0.1:8050",
    token_env: str = DEFAULT_TOKEN_ENV,
    limits: Limits | None = None,
    counters: Callable[[], Mapping[str, Any]] | None = None,
) -> DashboardServer:
    """Start a dashboard in a daemon thread beside a live run; return it (``.url``, ``.stop()``).

    The token, if any, comes from the environment variable ``token_env`` (required for a
    non-loopback ``bind``).
    """
    parsed = parse_bind(bind)
    token = token_from_env(parsed, env=token_env)
    return DashboardServer(
        log_path, bind=parsed, token=token, limits=limits, counters=counters
    ).start()


def start_beside(
    runner: Runner, *, bind: str, token_env: str = DEFAULT_TOKEN_ENV
) -> DashboardServer:
    """Start a dashboard beside a live :class:`~voltsense.live.runner.Runner` (``run
    --dashboard``); call it from the run's asyncio loop. The limits are the run's own and
    the counters are the runner's, read on its loop (:func:`loop_counters`)."""
    control = runner.setup.control
    limits = Limits(float(control.v_min_pu), float(control.v_max_pu), "this run's site file")
    return start_in_background(
        runner.site.log_path,
        bind=bind,
        token_env=token_env,
        limits=limits,
        counters=loop_counters(asyncio.get_running_loop(), lambda: runner.counters),
    )
