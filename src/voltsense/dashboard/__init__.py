"""The live web dashboard of a run: a read-only page and JSON API over the run's SQLite log.

``voltsense dashboard --log FILE`` serves it on its own; ``voltsense run --dashboard``
starts it in a thread beside the run (:func:`start_in_background`). Modules:
:mod:`~voltsense.dashboard.reader` (the log, read-only and incremental),
:mod:`~voltsense.dashboard.app` (Starlette routes, server-sent events),
:mod:`~voltsense.dashboard.security` (loopback, token, read-only) and
:mod:`~voltsense.dashboard.server` (uvicorn). See docs/dashboard.md.
"""

from voltsense.dashboard.app import create_app
from voltsense.dashboard.reader import Limits, LogReader
from voltsense.dashboard.security import parse_bind
from voltsense.dashboard.server import DashboardServer, loop_counters, start_in_background

__all__ = [
    "DashboardServer",
    "Limits",
    "LogReader",
    "create_app",
    "loop_counters",
    "parse_bind",
    "start_in_background",
]
