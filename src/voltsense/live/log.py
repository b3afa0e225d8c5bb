"""The crash-safe run log: SQLite in WAL mode, batched transactions, resumable checkpoints.

One file (the site file's ``[log] path``) holds what a live run measured, estimated,
decided and noticed:

=============== ==================================================================
table           rows
=============== ==================================================================
``measurements`` one per (second, channel), long form: ``t_ns``, ``channel_id``,
                ``value``; channels are named like the measurement-file columns
                (``vm_pu.B03``, ``p_kw.B03``, ``q_kvar.B03``) in ``channels``
``estimates``   coefficients with half-widths: ``t_ns, bus, wrt_bus, kind, coef,
                half_width`` (the long form of ``coefficients.parquet``)
``setpoints``   ``t_ns, plant, p_kw, q_kvar, valid_until_ns, source, status``
``cycles``      one per control cycle: ``t_ns, cycle, duration_ms, status, detail``
``events``      ``t_ns, severity, source, message, data`` (JSON)
``checkpoints`` latest state per name (JSON), e.g. the estimator and loop state
``sessions``    one per writer that opened the file (pid, version, resumed-from time)
``meta``        ``schema_version`` and creation data
=============== ==================================================================

Durability. ``journal_mode=WAL`` with ``synchronous=FULL`` (the default). In WAL mode a
transaction is committed once its frames are in the ``-wal`` file; SQLite writes them
with ``write()`` before ``COMMIT`` returns, so a ``kill -9`` right after a commit loses
nothing (the OS still has the data) and the next open replays the WAL. ``NORMAL`` would
already give that against a *process* crash; ``FULL`` also fsyncs the WAL at every commit,
so an OS crash or power cut does not lose committed rows either. A live run commits about
once per second, so the price (one fsync per commit, about a millisecond on an SSD) is
irrelevant; ``synchronous="normal"`` is available for high-rate logging.

Batching. ``add_*`` and :meth:`RunLog.set_checkpoint` only buffer; :meth:`RunLog.commit`
writes everything buffered in one ``BEGIN IMMEDIATE … COMMIT`` transaction, so a
checkpoint is always consistent with the rows committed with it. A writer resumes by
reading :meth:`RunLog.checkpoint` and appends; rows are keyed so that writing the same
second twice replaces it instead of counting it twice.

One writer at a time: the writer holds an exclusive ``flock`` on ``<path>.lock``, which the
OS releases when the process dies, even by ``kill -9``. Readers (``readonly=True``) never
block the writer.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import math
import os
import socket
import sqlite3
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Literal, TypeAlias

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike

from voltsense._version import __version__
from voltsense.actuation.base import Setpoint
from voltsense.errors import ConfigError, InputDataError, VoltsenseError

__all__ = [
    "SCHEMA_VERSION",
    "SEVERITIES",
    "Checkpoint",
    "LogBusyError",
    "RunLog",
    "Severity",
    "decode_state",
    "encode_json",
    "encode_state",
]

_log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
Severity = Literal["debug", "info", "warning", "error", "critical"]
SEVERITIES: tuple[str, ...] = ("debug", "info", "warning", "error", "critical")
Synchronous = Literal["normal", "full"]

TimeLike: TypeAlias = pd.Timestamp | datetime | float | int

_SCHEMA = f"""
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE sessions (
    session_id INTEGER PRIMARY KEY,
    started_ns INTEGER NOT NULL,
    pid INTEGER NOT NULL,
    host TEXT NOT NULL,
    version TEXT NOT NULL,
    resumed_from_ns INTEGER
);
CREATE TABLE channels (channel_id INTEGER PRIMARY KEY, name TEXT NOT NULL UNIQUE);
CREATE TABLE measurements (
    t_ns INTEGER NOT NULL,
    channel_id INTEGER NOT NULL REFERENCES channels(channel_id),
    value REAL NOT NULL,
    PRIMARY KEY (t_ns, channel_id)
) WITHOUT ROWID;
CREATE TABLE estimates (
    t_ns INTEGER NOT NULL,
    bus TEXT NOT NULL,
    wrt_bus TEXT NOT NULL,
    kind TEXT NOT NULL,
    coef REAL,
    half_width REAL,
    PRIMARY KEY (t_ns, bus, wrt_bus, kind)
) WITHOUT ROWID;
CREATE TABLE setpoints (
    t_ns INTEGER NOT NULL,
    plant TEXT NOT NULL,
    p_kw REAL NOT NULL,
    q_kvar REAL NOT NULL,
    valid_until_ns INTEGER,
    source TEXT NOT NULL,
    status TEXT,
    PRIMARY KEY (t_ns, plant)
) WITHOUT ROWID;
CREATE TABLE cycles (
    t_ns INTEGER PRIMARY KEY,
    cycle INTEGER NOT NULL,
    duration_ms REAL,
    status TEXT NOT NULL,
    detail TEXT
);
CREATE TABLE events (
    event_id INTEGER PRIMARY KEY AUTOINCREMENT,
    t_ns INTEGER NOT NULL,
    severity TEXT NOT NULL CHECK (severity IN ({", ".join(repr(s) for s in SEVERITIES)})),
    source TEXT NOT NULL,
    message TEXT NOT NULL,
    data TEXT
);
CREATE INDEX events_by_time ON events (t_ns);
CREATE TABLE checkpoints (name TEXT PRIMARY KEY, t_ns INTEGER NOT NULL, state TEXT NOT NULL);
"""


#: Buffered statements whose oldest rows may be dropped when the buffer overflows.
_DROPPABLE = ("INSERT OR REPLACE INTO measurements", "INSERT OR REPLACE INTO estimates")


class LogBusyError(VoltsenseError):
    """Another process is writing to this log."""


@dataclass(frozen=True, slots=True)
class Checkpoint:
    """A stored state.

    Attributes
    ----------
    name : str
        Checkpoint name, e.g. ``"loop"``.
    timestamp : pandas.Timestamp
        Time it describes (UTC).
    state : dict
        The decoded JSON state (numpy arrays restored).
    """

    name: str
    timestamp: pd.Timestamp
    state: dict[str, Any]


# -- JSON state ------------------------------------------------------------------------
def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": obj.tolist(), "dtype": str(obj.dtype), "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, pd.Timestamp | datetime):
        return {"__timestamp__": pd.Timestamp(obj).isoformat()}
    raise TypeError(f"cannot store {type(obj).__name__} in a checkpoint")


def _json_hook(obj: dict[str, Any]) -> Any:
    if "__ndarray__" in obj and "dtype" in obj:
        return np.asarray(obj["__ndarray__"], dtype=obj["dtype"]).reshape(obj["shape"])
    if "__timestamp__" in obj and len(obj) == 1:
        return pd.Timestamp(obj["__timestamp__"])
    return obj


def encode_state(state: Mapping[str, Any]) -> str:
    """JSON text of a checkpoint state; numpy arrays and timestamps survive exactly.

    Floats are written with ``repr`` (exact round trip); NaN and infinities are allowed.
    """
    return json.dumps(dict(state), default=_json_default, allow_nan=True, sort_keys=True)


def _finite(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by ``None`` (JSON ``null``)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.floating):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        out = _json_default(obj)
        out["__ndarray__"] = _finite(out["__ndarray__"])
        return out
    return obj


def encode_json(data: Mapping[str, Any]) -> str:
    """Strict JSON text of an event's data or a cycle's detail: NaN and infinities become
    ``null`` (SQLite's ``json_extract`` and every JSON reader accept the result); numpy
    arrays and timestamps as in :func:`encode_state` (a float array comes back with NaN
    where ``null`` was)."""
    return json.dumps(_finite(dict(data)), default=_json_default, allow_nan=False, sort_keys=True)


def decode_state(text: str) -> dict[str, Any]:
    """Inverse of :func:`encode_state`."""
    value = json.loads(text, object_hook=_json_hook)
    if not isinstance(value, dict):
        raise InputDataError("checkpoint state is not a JSON object")
    return value


# -- time helpers ------------------------------------------------------------------------
def _to_ns(ts: TimeLike, *, what: str = "timestamp") -> int:
    """Nanoseconds since the Unix epoch of a tz-aware time or of Unix seconds."""
    if isinstance(ts, bool):
        raise InputDataError(f"{what}: {ts!r} is not a time")
    if isinstance(ts, int | float | np.integer | np.floating):
        if not math.isfinite(float(ts)):
            raise InputDataError(f"{what}: {ts!r} is not a finite Unix time")
        return round(float(ts) * 1e9)
    stamp = pd.Timestamp(ts)
    if stamp.tzinfo is None:
        raise InputDataError(f"{what}: {ts!r} has no time zone; give a tz-aware (UTC) time")
    return int(stamp.tz_convert("UTC").as_unit("ns").value)


def _index_ns(index: pd.Index) -> np.ndarray:
    if not isinstance(index, pd.DatetimeIndex) or index.tz is None:
        raise InputDataError("measurements: the index must be a tz-aware pandas.DatetimeIndex")
    return np.asarray(index.tz_convert("UTC").as_unit("ns").asi8, dtype=np.int64)


def _from_ns(values: Any) -> pd.DatetimeIndex:
    return pd.DatetimeIndex(pd.to_datetime(np.asarray(values, dtype=np.int64), unit="ns", utc=True))


def _range_sql(start: TimeLike | None, end: TimeLike | None) -> tuple[str, list[Any]]:
    clauses: list[str] = []
    params: list[Any] = []
    if start is not None:
        clauses.append("t_ns >= ?")
        params.append(_to_ns(start, what="start"))
    if end is not None:
        clauses.append("t_ns <= ?")
        params.append(_to_ns(end, what="end"))
    return (" WHERE " + " AND ".join(clauses)) if clauses else "", params


class RunLog:
    """The run log: a writer (default) or a reader of one SQLite file.

    Parameters
    ----------
    path : path-like
        Database file; created with the current schema if absent (writer only).
    readonly : bool
        Open for reading only; never blocks or locks out the writer.
    synchronous : {"full", "normal"}
        SQLite ``synchronous`` for the writer (see the module docstring).
    busy_timeout_s : float
        How long a statement waits for a lock held by another connection [s].
    max_pending_rows : int
        Most rows kept buffered while commits fail (a full disk); beyond, the oldest
        measurement and estimate rows are dropped and counted (:attr:`rows_dropped`).
    clock : callable
        Wall clock, integer ns since the Unix epoch: the log's creation and each session's
        start (``run`` and ``record`` pass their injected clock).

    Raises
    ------
    LogBusyError
        If another process holds the writer lock.
    VoltsenseError
        If the file is not a voltsense log or has an unsupported schema version.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        readonly: bool = False,
        synchronous: Synchronous = "full",
        busy_timeout_s: float = 5.0,
        max_pending_rows: int = 200_000,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        self.clock = clock
        if synchronous not in ("full", "normal"):
            raise ConfigError(
                f"RunLog: synchronous={synchronous!r} is not allowed; allowed: 'full', 'normal'"
            )
        self.path = Path(path)
        self.readonly = readonly
        self._lock_fd: int | None = None
        self._ops: list[tuple[str, list[tuple[Any, ...]]]] = []
        self._channels: dict[str, int] = {}
        self.session_id: int | None = None
        self.max_pending_rows = int(max_pending_rows)
        #: Rows dropped from the buffer because commits kept failing.
        self.rows_dropped = 0
        if readonly:
            if not self.path.exists():
                raise VoltsenseError(f"log {self.path} does not exist")
            self._con = sqlite3.connect(
                f"file:{self.path}?mode=ro", uri=True, isolation_level=None, timeout=busy_timeout_s
            )
            self._check_schema(create=False)
            self._load_channels()
            return
        if self.path.is_dir():
            raise VoltsenseError(
                f"log {self.path} is a directory; set [log] path to a file in the site file"
            )
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._acquire_lock()
        except OSError as exc:
            raise VoltsenseError(
                f"log {self.path}: cannot open it for writing ({exc.strerror or exc}); set "
                "[log] path in the site file to a writable place"
            ) from None
        try:
            try:
                self._con = sqlite3.connect(self.path, isolation_level=None, timeout=busy_timeout_s)
                mode = self._con.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            except sqlite3.OperationalError as exc:
                raise VoltsenseError(
                    f"log {self.path}: cannot open it for writing ({exc}); set [log] path "
                    "in the site file to a writable place"
                ) from None
            except sqlite3.DatabaseError as exc:
                self._con.close()
                raise VoltsenseError(f"log {self.path} is not a SQLite database: {exc}") from None
            if str(mode).lower() != "wal":
                _log.warning("log %s: journal_mode is %s, not WAL", self.path, mode)
            self._con.execute(f"PRAGMA synchronous={synchronous.upper()}")
            self._con.execute("PRAGMA foreign_keys=ON")
            try:
                self._check_schema(create=True)
                self._load_channels()
                self._start_session()
            except sqlite3.OperationalError as exc:  # e.g. a full disk, a read-only file
                self._con.close()
                raise VoltsenseError(f"log {self.path}: cannot write to it ({exc})") from None
        except BaseException:
            self._release_lock()
            raise

    # -- opening -----------------------------------------------------------------------
    def _acquire_lock(self) -> None:
        lock_path = self.path.with_name(self.path.name + ".lock")
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
            os.close(fd)
            raise LogBusyError(
                f"log {self.path} is being written by another process (pid {holder or '?'}); "
                "one writer at a time"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock_fd = fd

    def _release_lock(self) -> None:
        if self._lock_fd is not None:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = None

    def _check_schema(self, *, create: bool) -> None:
        try:
            version = self._con.execute("PRAGMA user_version").fetchone()[0]
            tables = {
                r[0] for r in self._con.execute("SELECT name FROM sqlite_master WHERE type='table'")
            }
        except sqlite3.DatabaseError as exc:
            raise VoltsenseError(f"log {self.path} is not a SQLite database: {exc}") from None
        if version == 0 and not tables and create:
            meta = [
                ("schema_version", str(SCHEMA_VERSION)),
                ("created_ns", str(self.clock())),
                ("created_by", f"voltsense {__version__}"),
            ]
            inserts = "".join(
                f"INSERT INTO meta (key, value) VALUES ('{k}', '{v}');\n" for k, v in meta
            )
            # One script, one transaction: the schema exists completely or not at all.
            self._con.executescript(
                "BEGIN IMMEDIATE;\n"
                + _SCHEMA
                + inserts
                + f"PRAGMA user_version={SCHEMA_VERSION};\nCOMMIT;\n"
            )
            return
        if version == SCHEMA_VERSION and "checkpoints" in tables:
            return
        if version > SCHEMA_VERSION:
            raise VoltsenseError(
                f"log {self.path} has schema version {version}; this voltsense "
                f"({__version__}) reads versions up to {SCHEMA_VERSION}"
            )
        raise VoltsenseError(
            f"log {self.path} is not a voltsense run log (schema version {version}, "
            f"tables {sorted(tables)})"
        )

    def _load_channels(self) -> None:
        self._channels = {
            name: cid for cid, name in self._con.execute("SELECT channel_id, name FROM channels")
        }

    def _start_session(self) -> None:
        cp = self._con.execute("SELECT MAX(t_ns) FROM checkpoints").fetchone()[0]
        self._con.execute("BEGIN IMMEDIATE")
        cur = self._con.execute(
            "INSERT INTO sessions (started_ns, pid, host, version, resumed_from_ns) "
            "VALUES (?, ?, ?, ?, ?)",
            (self.clock(), os.getpid(), socket.gethostname(), __version__, cp),
        )
        self._con.execute("COMMIT")
        self.session_id = cur.lastrowid

    def close(self) -> None:
        """Commit what is buffered (writer), close the database and release the lock."""
        try:
            if not self.readonly and self._ops:
                self.commit()
        finally:
            self._con.close()
            self._release_lock()

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- buffering writes ----------------------------------------------------------------
    def _need_writer(self) -> None:
        if self.readonly:
            raise VoltsenseError(f"log {self.path} is open read-only")

    def _buffer(self, sql: str, rows: Iterable[tuple[Any, ...]]) -> int:
        rows = list(rows)
        if not rows:
            return 0
        if self._ops and self._ops[-1][0] == sql:
            self._ops[-1][1].extend(rows)
        else:
            self._ops.append((sql, rows))
        return len(rows)

    def _channel_id(self, name: str) -> int:
        cid = self._channels.get(name)
        if cid is None:
            cid = max(self._channels.values(), default=0) + 1
            self._channels[name] = cid
            self._buffer("INSERT INTO channels (channel_id, name) VALUES (?, ?)", [(cid, name)])
        return cid

    @property
    def pending(self) -> int:
        """Rows buffered and not yet committed."""
        return sum(len(rows) for _, rows in self._ops)

    def add_measurements(self, frame: pd.DataFrame) -> int:
        """Buffer 1-s measurement rows.

        Parameters
        ----------
        frame : pandas.DataFrame
            Index: tz-aware :class:`pandas.DatetimeIndex`; columns: channel names such as
            ``vm_pu.B03``, ``p_kw.B03``, ``q_kvar.B03``. NaN cells (gaps) are not stored.

        Returns
        -------
        int
            Values buffered.
        """
        self._need_writer()
        t_ns = _index_ns(frame.index)
        values = frame.to_numpy(dtype=float, na_value=np.nan)
        rows: list[tuple[int, int, float]] = []
        for j, name in enumerate(frame.columns):
            if not isinstance(name, str) or not name:
                raise InputDataError(f"measurements: column {name!r} is not a channel name")
            col = values[:, j]
            ok = np.isfinite(col)
            if not ok.any():
                continue
            cid = self._channel_id(name)
            rows.extend(
                zip(t_ns[ok].tolist(), [cid] * int(ok.sum()), col[ok].tolist(), strict=True)
            )
        return self._buffer(
            "INSERT OR REPLACE INTO measurements (t_ns, channel_id, value) VALUES (?, ?, ?)", rows
        )

    def add_measurement_row(self, timestamp: TimeLike, values: Mapping[str, float]) -> int:
        """Buffer one second of measurements: ``{channel name: value}`` (NaN skipped)."""
        self._need_writer()
        t = _to_ns(timestamp)
        rows = [
            (t, self._channel_id(name), float(v))
            for name, v in values.items()
            if v is not None and math.isfinite(float(v))
        ]
        return self._buffer(
            "INSERT OR REPLACE INTO measurements (t_ns, channel_id, value) VALUES (?, ?, ?)", rows
        )

    def add_estimates(
        self,
        timestamp: TimeLike,
        *,
        bus: Sequence[str],
        wrt_bus: Sequence[str],
        kind: Sequence[str],
        coef: ArrayLike,
        half_width: ArrayLike,
    ) -> int:
        """Buffer coefficient estimates of one time, in long form (equal-length columns).

        ``kind`` is ``"p"`` (∂|v|/∂p [pu/kW]), ``"q"`` (∂|v|/∂q [pu/kvar]) or another
        regressor name such as ``"v0"`` (slack voltage).
        """
        self._need_writer()
        t = _to_ns(timestamp)
        c = np.asarray(coef, dtype=float).ravel()
        h = np.asarray(half_width, dtype=float).ravel()
        n = len(bus)
        if not (len(wrt_bus) == len(kind) == c.size == h.size == n):
            raise InputDataError(
                "estimates: bus, wrt_bus, kind, coef, half_width must have equal lengths; got "
                f"{n}, {len(wrt_bus)}, {len(kind)}, {c.size}, {h.size}"
            )
        rows = [
            (t, str(b), str(w), str(k), _nullable(cv), _nullable(hv))
            for b, w, k, cv, hv in zip(bus, wrt_bus, kind, c.tolist(), h.tolist(), strict=True)
        ]
        return self._buffer(
            "INSERT OR REPLACE INTO estimates (t_ns, bus, wrt_bus, kind, coef, half_width) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            rows,
        )

    def add_setpoints(
        self,
        timestamp: TimeLike,
        setpoints: Sequence[Setpoint],
        *,
        source: str = "controller",
        status: str | None = None,
    ) -> int:
        """Buffer the setpoints decided at ``timestamp``.

        Parameters
        ----------
        setpoints : sequence of voltsense.actuation.Setpoint
            What was decided (``plant``, ``p_kw``, ``q_kvar``, ``valid_until``).
        source : str
            Who decided: ``"controller"``, ``"fallback"``, ``"safe"``...
        status : str, optional
            Delivery status if already known (see :meth:`set_setpoint_status`).
        """
        self._need_writer()
        t = _to_ns(timestamp)
        rows = []
        for sp in setpoints:
            vu = sp.valid_until
            rows.append(
                (
                    t,
                    str(sp.plant),
                    float(sp.p_kw),
                    float(sp.q_kvar),
                    None if vu is None else _to_ns(vu, what="valid_until"),
                    source,
                    status,
                )
            )
        return self._buffer(
            "INSERT OR REPLACE INTO setpoints "
            "(t_ns, plant, p_kw, q_kvar, valid_until_ns, source, status) "
            "VALUES (?, ?, ?, ?, ?, ?, ?)",
            rows,
        )

    def set_setpoint_status(self, timestamp: TimeLike, plant: str, status: str) -> int:
        """Buffer the delivery outcome (``acked``, ``failed``...) of a logged setpoint."""
        self._need_writer()
        return self._buffer(
            "UPDATE setpoints SET status = ? WHERE t_ns = ? AND plant = ?",
            [(status, _to_ns(timestamp), plant)],
        )

    def add_cycle(
        self,
        timestamp: TimeLike,
        *,
        cycle: int,
        duration_ms: float,
        status: str,
        detail: Mapping[str, Any] | None = None,
    ) -> int:
        """Buffer one control cycle: index, computation time [ms], status, JSON detail."""
        self._need_writer()
        return self._buffer(
            "INSERT OR REPLACE INTO cycles (t_ns, cycle, duration_ms, status, detail) "
            "VALUES (?, ?, ?, ?, ?)",
            [
                (
                    _to_ns(timestamp),
                    int(cycle),
                    _nullable(duration_ms),
                    status,
                    None if detail is None else encode_json(detail),
                )
            ],
        )

    def add_event(
        self,
        timestamp: TimeLike,
        severity: Severity,
        message: str,
        *,
        source: str = "",
        data: Mapping[str, Any] | None = None,
    ) -> int:
        """Buffer an event with a severity (``debug`` … ``critical``)."""
        self._need_writer()
        if severity not in SEVERITIES:
            raise ConfigError(
                f"add_event: severity={severity!r} is not allowed; allowed: {', '.join(SEVERITIES)}"
            )
        return self._buffer(
            "INSERT INTO events (t_ns, severity, source, message, data) VALUES (?, ?, ?, ?, ?)",
            [
                (
                    _to_ns(timestamp),
                    severity,
                    source,
                    message,
                    None if data is None else encode_json(data),
                )
            ],
        )

    def set_checkpoint(self, name: str, state: Mapping[str, Any], *, timestamp: TimeLike) -> int:
        """Buffer the state ``name`` as of ``timestamp`` (replaces the previous one on commit).

        The state must be JSON-serialisable; numpy arrays, numpy scalars and timestamps
        are converted and restored exactly by :meth:`checkpoint`.
        """
        self._need_writer()
        text = encode_state(state)
        return self._buffer(
            "INSERT OR REPLACE INTO checkpoints (name, t_ns, state) VALUES (?, ?, ?)",
            [(name, _to_ns(timestamp), text)],
        )

    def commit(self) -> int:
        """Write everything buffered in one transaction; return the rows written.

        On failure the transaction is rolled back, the buffer is kept and the error
        raised; nothing half-written remains.
        """
        self._need_writer()
        if not self._ops:
            return 0
        n = 0
        self._con.execute("BEGIN IMMEDIATE")
        try:
            for sql, rows in self._ops:
                self._con.executemany(sql, rows)
                n += len(rows)
            self._con.execute("COMMIT")
        except BaseException:
            with contextlib.suppress(sqlite3.Error):
                if self._con.in_transaction:
                    self._con.execute("ROLLBACK")
            # The buffer, channel inserts included, is kept for the next attempt, and so is
            # the channel map that matches it (reloading it from the file used to hand out
            # the buffered ids a second time: every later commit then failed on
            # "UNIQUE constraint failed: channels.channel_id"). Bounded: see _trim.
            self._trim()
            raise
        self._ops = []
        return n

    def _trim(self) -> None:
        """Keep the buffer within ``max_pending_rows`` while commits fail (a full disk):
        drop the oldest measurement and estimate rows, never channels, cycles, setpoints,
        events or checkpoints; count what was dropped in :attr:`rows_dropped`."""
        excess = self.pending - self.max_pending_rows
        if excess <= 0:
            return
        for sql, rows in self._ops:
            if excess <= 0:
                break
            if not sql.startswith(_DROPPABLE):
                continue
            n = min(excess, len(rows))
            del rows[:n]
            self.rows_dropped += n
            excess -= n
        self._ops = [(sql, rows) for sql, rows in self._ops if rows]

    # -- reading -------------------------------------------------------------------------
    def measurements(
        self,
        start: TimeLike | None = None,
        end: TimeLike | None = None,
        *,
        channels: Sequence[str] | None = None,
    ) -> pd.DataFrame:
        """Committed measurements as a wide frame (index ``timestamp`` UTC, one column per
        channel, NaN where nothing was stored), ``start <= t <= end``."""
        where, params = _range_sql(start, end)
        sql = (
            "SELECT m.t_ns, c.name, m.value FROM measurements m "
            "JOIN channels c ON c.channel_id = m.channel_id" + where.replace("t_ns", "m.t_ns")
        )
        if channels is not None:
            names = list(channels)
            sql += (" AND " if where else " WHERE ") + (
                "c.name IN (" + ", ".join("?" * len(names)) + ")"
            )
            params = params + names
        rows = self._con.execute(sql, params).fetchall()
        if not rows:
            empty = pd.DataFrame(index=_from_ns([]), columns=list(channels or []), dtype=float)
            empty.index.name = "timestamp"
            return empty
        long = pd.DataFrame(rows, columns=["t_ns", "channel", "value"])
        wide = long.pivot(index="t_ns", columns="channel", values="value").sort_index()
        wide = wide.reindex(columns=sorted(wide.columns))
        wide.index = _from_ns(wide.index.to_numpy())
        wide.index.name = "timestamp"
        wide.columns.name = None
        return wide

    def _frame(self, sql: str, columns: list[str], params: Sequence[Any]) -> pd.DataFrame:
        rows = self._con.execute(sql, list(params)).fetchall()
        df = pd.DataFrame(rows, columns=columns)
        if "t_ns" in df:
            df.insert(0, "timestamp", _from_ns(df.pop("t_ns").to_numpy()))
        return df

    def estimates(self, start: TimeLike | None = None, end: TimeLike | None = None) -> pd.DataFrame:
        """Committed estimates: ``timestamp, bus, wrt_bus, kind, coef, half_width``."""
        where, params = _range_sql(start, end)
        return self._frame(
            "SELECT t_ns, bus, wrt_bus, kind, coef, half_width FROM estimates"
            + where
            + " ORDER BY t_ns, bus, kind, wrt_bus",
            ["t_ns", "bus", "wrt_bus", "kind", "coef", "half_width"],
            params,
        )

    def setpoints(self, start: TimeLike | None = None, end: TimeLike | None = None) -> pd.DataFrame:
        """Committed setpoints: ``timestamp, plant, p_kw, q_kvar, valid_until, source, status``."""
        where, params = _range_sql(start, end)
        df = self._frame(
            "SELECT t_ns, plant, p_kw, q_kvar, valid_until_ns, source, status FROM setpoints"
            + where
            + " ORDER BY t_ns, plant",
            ["t_ns", "plant", "p_kw", "q_kvar", "valid_until_ns", "source", "status"],
            params,
        )
        vu = df.pop("valid_until_ns")
        df.insert(
            df.columns.get_loc("q_kvar") + 1,
            "valid_until",
            pd.to_datetime(pd.array(vu, dtype="Int64"), unit="ns", utc=True),
        )
        return df

    def cycles(self, start: TimeLike | None = None, end: TimeLike | None = None) -> pd.DataFrame:
        """Committed cycles: ``timestamp, cycle, duration_ms, status, detail`` (dict)."""
        where, params = _range_sql(start, end)
        df = self._frame(
            "SELECT t_ns, cycle, duration_ms, status, detail FROM cycles"
            + where
            + " ORDER BY t_ns",
            ["t_ns", "cycle", "duration_ms", "status", "detail"],
            params,
        )
        df["detail"] = [None if d is None else decode_state(d) for d in df["detail"]]
        return df

    def events(
        self,
        start: TimeLike | None = None,
        end: TimeLike | None = None,
        *,
        min_severity: Severity = "debug",
    ) -> pd.DataFrame:
        """Committed events at or above ``min_severity``:
        ``timestamp, severity, source, message, data`` (dict)."""
        if min_severity not in SEVERITIES:
            raise ConfigError(
                f"events: min_severity={min_severity!r} is not allowed; "
                f"allowed: {', '.join(SEVERITIES)}"
            )
        where, params = _range_sql(start, end)
        wanted = SEVERITIES[SEVERITIES.index(min_severity) :]
        cond = "severity IN (" + ", ".join("?" * len(wanted)) + ")"
        where = where + (" AND " if where else " WHERE ") + cond
        df = self._frame(
            "SELECT t_ns, severity, source, message, data FROM events"
            + where
            + " ORDER BY t_ns, event_id",
            ["t_ns", "severity", "source", "message", "data"],
            [*params, *wanted],
        )
        df["data"] = [None if d is None else decode_state(d) for d in df["data"]]
        return df

    def sessions(self) -> pd.DataFrame:
        """Writers that opened the log: ``session_id, started, pid, host, version,
        resumed_from``."""
        df = pd.DataFrame(
            self._con.execute(
                "SELECT session_id, started_ns, pid, host, version, resumed_from_ns "
                "FROM sessions ORDER BY session_id"
            ).fetchall(),
            columns=["session_id", "started_ns", "pid", "host", "version", "resumed_from_ns"],
        )
        df["started"] = _from_ns(df.pop("started_ns").to_numpy())
        df["resumed_from"] = pd.to_datetime(
            pd.array(df.pop("resumed_from_ns"), dtype="Int64"), unit="ns", utc=True
        )
        return df

    def checkpoint(self, name: str) -> Checkpoint | None:
        """The last committed state ``name``, or ``None``."""
        row = self._con.execute(
            "SELECT t_ns, state FROM checkpoints WHERE name = ?", (name,)
        ).fetchone()
        if row is None:
            return None
        return Checkpoint(name=name, timestamp=_from_ns([row[0]])[0], state=decode_state(row[1]))

    def last_time(self, table: str = "measurements") -> pd.Timestamp | None:
        """Latest committed time in ``table`` (``measurements``, ``estimates``,
        ``setpoints``, ``cycles``, ``events``, ``checkpoints``), or ``None``."""
        allowed = ("measurements", "estimates", "setpoints", "cycles", "events", "checkpoints")
        if table not in allowed:
            raise ConfigError(f"last_time: table={table!r}; allowed: {', '.join(allowed)}")
        value = self._con.execute(f"SELECT MAX(t_ns) FROM {table}").fetchone()[0]
        return None if value is None else _from_ns([value])[0]

    def integrity_check(self) -> str:
        """``PRAGMA integrity_check``: ``"ok"`` for a sound database."""
        rows = self._con.execute("PRAGMA integrity_check").fetchall()
        return "\n".join(str(r[0]) for r in rows)


def _nullable(x: float) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x
