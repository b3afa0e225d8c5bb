"""The dashboard's ASGI application (Starlette): the page, its assets, the JSON API, the stream.

Routes (all ``GET``; see docs/live.md, "Dashboard HTTP API"):

``/``                 the page (``static/index.html``)
``/static/...``       the page's script, style and the vendored uPlot, from the package
``/api/state``        the state document of :meth:`LogReader.state`
``/api/history``      chart series (``?since=`` Unix seconds) of :meth:`LogReader.history`
``/api/stream``       server-sent events: ``update`` messages ``{"reset", "state",
                      "history"}``; the first is a reset with the whole last hour, the next
                      ones carry what is new (at least every ``heartbeat_s``)

One :class:`Broadcaster` task polls the log (in a worker thread: SQLite releases the GIL)
and builds each update once for every connected browser, so the number of browsers does
not change the work done on the log.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from collections.abc import AsyncIterator
from importlib import resources
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from voltsense.dashboard.reader import LogReader
from voltsense.dashboard.security import SecurityMiddleware

__all__ = ["STATIC_DIR", "Broadcaster", "create_app", "dumps"]

STATIC_DIR = Path(str(resources.files("voltsense.dashboard") / "static"))
_NS = 1_000_000_000


def dumps(doc: Any) -> str:
    """Strict JSON (no NaN/Infinity, which browsers' ``JSON.parse`` rejects).

    A large document is encoded piece by piece (one call per top-level value and per
    series), so that no single C-level ``json.dumps`` holds the GIL for long when the
    server runs in a thread of ``voltsense run``.
    """
    if isinstance(doc, dict) and len(doc) > 1:
        return "{" + ",".join(f"{json.dumps(str(k))}:{dumps(v)}" for k, v in doc.items()) + "}"
    if isinstance(doc, list) and len(doc) > 2000:
        step = 500
        parts = (
            json.dumps(doc[i : i + step], allow_nan=False, separators=(",", ":"))[1:-1]
            for i in range(0, len(doc), step)
        )
        return "[" + ",".join(p for p in parts if p) + "]"
    return json.dumps(doc, allow_nan=False, separators=(",", ":"))


class JSONText(Response):
    media_type = "application/json"


class Broadcaster:
    """Polls the log and hands each connected stream the same update.

    Parameters
    ----------
    reader : LogReader
        The log.
    poll_s : float
        How often the log is looked at [s].
    heartbeat_s : float
        An update is sent at least this often, new data or not (ages and the silent-PMU
        banner move on even when nothing is written) [s].
    """

    def __init__(self, reader: LogReader, *, poll_s: float = 0.5, heartbeat_s: float = 2.0):
        self.reader = reader
        self.poll_s = float(poll_s)
        self.heartbeat_s = float(heartbeat_s)
        self.message: str | None = None
        self.version = 0
        self.closing = False
        self._changed = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self.clients = 0

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._run(), name="dashboard-poll")

    async def stop(self) -> None:
        self.closing = True
        self._changed.set()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
            self._task = None

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        marks: tuple[int | None, int | None] = (None, None)
        last_sent = -math.inf
        while not self.closing:
            try:
                if self.clients:
                    await asyncio.to_thread(self.reader.refresh)
                    now_marks = self.reader.marks()
                    due = loop.time() - last_sent >= self.heartbeat_s
                    if now_marks != marks or due:
                        since = [m for m in marks if m is not None]
                        text = await asyncio.to_thread(
                            self._update, min(since) - 10 * _NS if since else None
                        )
                        marks, last_sent = now_marks, loop.time()
                        self.message = text
                        self.version += 1
                        self._changed.set()
                        self._changed = asyncio.Event()
            except Exception:  # a bad read is retried at the next poll; the stream lives on
                pass
            await asyncio.sleep(self.poll_s)

    def _update(self, since_ns: int | None) -> str:
        history = self.reader.history(since_ns)
        return dumps({"reset": False, "state": self.reader.state(), "history": history})

    def _reset(self) -> str:
        history = self.reader.history(None)
        return dumps({"reset": True, "state": self.reader.state(), "history": history})

    async def stream(self, request: Request) -> AsyncIterator[str]:
        """Server-sent events for one browser: a reset, then every update."""
        self.clients += 1
        try:
            version = self.version
            text = await asyncio.to_thread(self._reset)
            yield f"retry: 2000\nevent: update\ndata: {text}\n\n"
            while not self.closing:
                changed = self._changed
                if self.version == version:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(changed.wait(), self.heartbeat_s * 2)
                if self.closing or await request.is_disconnected():
                    return
                if self.version != version and self.message is not None:
                    version = self.version
                    yield f"event: update\ndata: {self.message}\n\n"
                else:
                    yield ": keep-alive\n\n"
        finally:
            self.clients -= 1


def create_app(
    reader: LogReader,
    *,
    token: str | None = None,
    loopback: bool = True,
    poll_s: float = 0.5,
    heartbeat_s: float = 2.0,
) -> Starlette:
    """The dashboard application over ``reader``.

    Parameters
    ----------
    reader : LogReader
        The run log.
    token : str, optional
        Required on every request when given (see :mod:`voltsense.dashboard.security`).
    loopback : bool
        The server listens on loopback only: requests must name a loopback ``Host``.
    poll_s, heartbeat_s : float
        See :class:`Broadcaster` [s].
    """
    broadcaster = Broadcaster(reader, poll_s=poll_s, heartbeat_s=heartbeat_s)

    async def index(request: Request) -> Response:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    async def state(request: Request) -> Response:
        return JSONText(await asyncio.to_thread(lambda: dumps(reader.state())))

    async def history(request: Request) -> Response:
        since = request.query_params.get("since")
        since_ns: int | None = None
        if since is not None:
            try:
                value = float(since)
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                return JSONText(
                    dumps({"error": f"since={since!r}; allowed: Unix seconds"}), status_code=400
                )
            since_ns = int(value * _NS)
        return JSONText(await asyncio.to_thread(lambda: dumps(reader.history(since_ns))))

    async def stream(request: Request) -> Response:
        broadcaster.start()
        return StreamingResponse(
            broadcaster.stream(request),
            media_type="text/event-stream",
            headers={"x-accel-buffering": "no"},
        )

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette) -> AsyncIterator[None]:
        yield
        await broadcaster.stop()

    app = Starlette(
        routes=[
            Route("/", index, methods=["GET"]),
            Route("/api/state", state, methods=["GET"]),
            Route("/api/history", history, methods=["GET"]),
            Route("/api/stream", stream, methods=["GET"]),
            Mount("/static", app=StaticFiles(directory=STATIC_DIR), name="static"),
        ],
        lifespan=lifespan,
    )
    app.state.broadcaster = broadcaster
    app.add_middleware(SecurityMiddleware, token=token, loopback=loopback)
    return app
