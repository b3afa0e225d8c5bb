"""Read a live run's SQLite log for the dashboard: read-only, incremental, WAL-friendly.

:class:`LogReader` opens the log with a ``mode=ro`` URI (it never writes, takes no lock
file and holds no transaction open between queries, so the writer's commits and WAL
checkpoints go on undisturbed), and keeps the last hour in memory: each
:meth:`LogReader.refresh` reads only the rows committed since the previous one (the
measurement and cycle tables are keyed by time, so a range query on ``t_ns`` is an index
seek). :meth:`LogReader.state` is the JSON document of ``GET /api/state`` and
``voltsense log show``; :meth:`LogReader.history` the chart series the page draws.

A log that does not exist yet, or whose schema the writer has not committed yet, reads as
``waiting``; a log cut by ``kill -9`` reads up to its last committed transaction.
"""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from voltsense.errors import VoltsenseError

__all__ = ["SCHEMA_VERSION", "STATE_SCHEMA", "Limits", "LogReader", "iso", "limits_of_scenario"]

#: The run-log schema this reader understands (``voltsense.live.log.SCHEMA_VERSION``).
SCHEMA_VERSION = 1
#: Identifies the layout of the state document (bumped on incompatible changes).
STATE_SCHEMA = "voltsense.dashboard.state/1"
_NS = 1_000_000_000
# Rows of an older second may be committed a little later (a late PMU report completes a
# row): every refresh re-reads this much before its cursor.
_OVERLAP_NS = 10 * _NS


@dataclass(frozen=True, slots=True)
class Limits:
    """Voltage limits drawn on the page [pu] and where they come from."""

    v_min_pu: float
    v_max_pu: float
    source: str


def limits_of_scenario(name: str, overrides: tuple[str, ...] = ()) -> Limits | None:
    """The limits of a scenario (built-in name or file), or ``None`` if it cannot be read."""
    from voltsense.scenario import load_scenario

    try:
        sc = load_scenario(name, overrides=overrides)
    except VoltsenseError:
        return None
    what = f"scenario {name}" + (" with overrides" if overrides else "")
    return Limits(float(sc.control.v_min_pu), float(sc.control.v_max_pu), what)


def iso(t_ns: int | None) -> str | None:
    """ISO 8601 UTC text of a time in ns since the Unix epoch (millisecond precision)."""
    if t_ns is None:
        return None
    secs, ns = divmod(int(t_ns), _NS)
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(secs)) + f".{ns // 1_000_000:03d}Z"


def _num(x: Any) -> float | None:
    """A JSON-safe float: NaN and infinities become ``None`` (strict JSON has neither)."""
    if x is None:
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _array(value: Any) -> list[float | None]:
    """A numeric array of a cycle's JSON detail (encoded as ``{"__ndarray__": [...]}``)."""
    if isinstance(value, dict) and "__ndarray__" in value:
        value = value["__ndarray__"]
    if not isinstance(value, list):
        return []
    return [_num(v) for v in value]


class LogReader:
    """Read-only view of a run log.

    Parameters
    ----------
    path : path-like
        The run log (``[log] path`` of the site file).
    clock : callable
        Wall clock, integer ns since the Unix epoch (staleness is measured against it).
    silent_after_s : float
        A PMU bus with no measurement for longer is reported silent [s].
    window_s : float
        Length of the history kept and served [s] (the page shows the last hour).
    limits : Limits, optional
        Voltage limits to draw; by default those of the scenario named in the log's
        checkpoint (without the run's ``--set`` overrides, which the log does not keep).
    counters : callable, optional
        Live counters of the running process (``run --dashboard``); without it the
        counters are those the log holds.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        clock: Callable[[], int] = time.time_ns,
        silent_after_s: float = 5.0,
        window_s: float = 3600.0,
        limits: Limits | None = None,
        counters: Callable[[], Mapping[str, Any]] | None = None,
    ) -> None:
        self.path = Path(path)
        self.clock = clock
        self.silent_after_s = float(silent_after_s)
        self.window_ns = int(window_s * _NS)
        self._limits = limits
        self._scenario_limits: dict[str, Limits | None] = {}
        self._counters = counters
        self._lock = threading.RLock()
        self._con: sqlite3.Connection | None = None
        self._channels: dict[int, str] = {}
        # History kept in memory: second [ns] -> {bus: vm_pu}, cycles by time.
        self._vm: dict[int, dict[str, float]] = {}
        self._last_seen: dict[str, int] = {}
        self._meas_cursor: int | None = None
        self._cycles: dict[int, dict[str, Any]] = {}
        self._cycle_cursor: int | None = None
        self._plants: list[str] = []
        self._outputs: list[str] = []
        self._scenario: str | None = None
        self._controller: str | None = None
        self._error: str | None = None
        self._count_cursor = -1
        self._n_cycles = 0
        self._n_triggered = 0
        self._reasons: dict[str, int] = {}

    # -- connection ------------------------------------------------------------------------
    def _connect(self) -> sqlite3.Connection | None:
        """The read-only connection, opened once the log exists with its schema."""
        if self._con is not None:
            return self._con
        if not self.path.exists():
            self._error = f"log {self.path} does not exist (yet)"
            return None
        uri = self.path.resolve().as_uri() + "?mode=ro"
        try:
            con = sqlite3.connect(uri, uri=True, isolation_level=None, check_same_thread=False)
            con.execute("PRAGMA busy_timeout = 2000")
            version = con.execute("PRAGMA user_version").fetchone()[0]
            tables = {
                r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")
            }
        except sqlite3.DatabaseError as exc:
            raise VoltsenseError(f"log {self.path} is not a SQLite database: {exc}") from None
        if version == 0 and not tables:  # the writer has not committed the schema yet
            con.close()
            self._error = f"log {self.path} is empty (its writer is starting)"
            return None
        if version != SCHEMA_VERSION or "cycles" not in tables:
            con.close()
            raise VoltsenseError(
                f"log {self.path} is not a voltsense run log of schema version "
                f"{SCHEMA_VERSION} (it has version {version}, tables {sorted(tables)})"
            )
        self._con = con
        self._error = None
        return con

    def close(self) -> None:
        """Close the connection (a later call reopens it)."""
        with self._lock:
            if self._con is not None:
                self._con.close()
                self._con = None

    # -- incremental refresh -----------------------------------------------------------------
    def refresh(self) -> bool:
        """Read what was committed since the last refresh; ``True`` if anything new."""
        with self._lock:
            con = self._connect()
            if con is None:
                return False
            try:
                return self._refresh(con)
            except sqlite3.OperationalError as exc:  # e.g. busy beyond the timeout: next time
                self._error = f"reading {self.path}: {exc}"
                return False

    def _refresh(self, con: sqlite3.Connection) -> bool:
        changed = False
        newest = con.execute("SELECT MAX(t_ns) FROM measurements").fetchone()[0]
        if newest is not None and newest != self._meas_cursor:
            if len(self._channels) < con.execute("SELECT COUNT(*) FROM channels").fetchone()[0]:
                self._channels = dict(con.execute("SELECT channel_id, name FROM channels"))
            start = (
                newest - self.window_ns
                if self._meas_cursor is None
                else max(self._meas_cursor - _OVERLAP_NS, newest - self.window_ns)
            )
            rows = con.execute(
                "SELECT t_ns, channel_id, value FROM measurements WHERE t_ns >= ?", (start,)
            ).fetchall()
            for t_ns, cid, value in rows:
                name = self._channels.get(cid)
                if name is None:
                    continue
                if t_ns > self._last_seen.get(name, -1):
                    self._last_seen[name] = t_ns
                if name.startswith("vm_pu."):
                    self._vm.setdefault(t_ns, {})[name[6:]] = value
            self._meas_cursor = newest
            cut = newest - self.window_ns
            for t in [t for t in self._vm if t < cut]:
                del self._vm[t]
            changed = True
        newest_cycle = con.execute("SELECT MAX(t_ns) FROM cycles").fetchone()[0]
        if newest_cycle is not None and newest_cycle != self._cycle_cursor:
            start = (
                newest_cycle - self.window_ns
                if self._cycle_cursor is None
                else max(self._cycle_cursor - _OVERLAP_NS, newest_cycle - self.window_ns)
            )
            for t_ns, cycle, duration_ms, status, detail in con.execute(
                "SELECT t_ns, cycle, duration_ms, status, detail FROM cycles WHERE t_ns >= ?",
                (start,),
            ).fetchall():
                self._cycles[t_ns] = _cycle_row(t_ns, cycle, duration_ms, status, detail)
            self._cycle_cursor = newest_cycle
            cut = newest_cycle - self.window_ns
            for t in [t for t in self._cycles if t < cut]:
                del self._cycles[t]
            # Totals over the whole log, counted once per cycle (cycles come in time order).
            for t_ns, status, detail in con.execute(
                "SELECT t_ns, status, detail FROM cycles WHERE t_ns > ? ORDER BY t_ns",
                (self._count_cursor,),
            ).fetchall():
                d = _loads(detail)
                self._n_cycles += 1
                if d.get("triggered"):
                    self._n_triggered += 1
                if bool(d.get("fallback", status == "fallback")):
                    reason = str(d.get("reason") or "unknown")
                    self._reasons[reason] = self._reasons.get(reason, 0) + 1
                self._count_cursor = t_ns
            row = con.execute("SELECT state FROM checkpoints WHERE name = 'loop'").fetchone()
            cp = _loads(row[0]) if row is not None else {}
            self._plants = [str(p) for p in cp.get("plants", [])]
            self._outputs = [str(o).split(".", 1)[-1] for o in cp.get("outputs", [])]
            scenario, controller = cp.get("scenario"), cp.get("controller")
            self._scenario = None if scenario is None else str(scenario)
            self._controller = None if controller is None else str(controller)
            changed = True
        return changed

    # -- documents -----------------------------------------------------------------------------
    def limits(self) -> Limits | None:
        """The limits drawn: given, else the checkpoint's scenario's (cached), else ``None``."""
        if self._limits is not None:
            return self._limits
        name = self._scenario
        if not name:
            return None
        if name not in self._scenario_limits:
            found = limits_of_scenario(name)
            if found is not None:
                found = Limits(
                    found.v_min_pu,
                    found.v_max_pu,
                    f"scenario {name} as built in (the run's --set overrides are not in the log)",
                )
            self._scenario_limits[name] = found
        return self._scenario_limits[name]

    def state(self) -> dict[str, Any]:
        """The state document (``GET /api/state``); refreshes first."""
        self.refresh()
        with self._lock:
            now_ns = int(self.clock())
            con = self._con
            doc: dict[str, Any] = {
                "schema": STATE_SCHEMA,
                "generated_at": iso(now_ns),
                "log": str(self.path),
                "scenario": self._scenario,
                "controller": self._controller,
            }
            if con is None:
                doc.update(
                    status={
                        "level": "waiting",
                        "banners": [{"kind": "no_log", "message": self._error or "no log"}],
                    },
                    run=None,
                    cycle=None,
                    limits=None,
                    margins_upper_pu={},
                    voltages=None,
                    pmus=[],
                    setpoints=[],
                    coefficients=None,
                    counters=self._counter_doc(None),
                    events=[],
                )
                return doc
            try:
                doc.update(self._state(con, now_ns))
            except sqlite3.OperationalError as exc:
                doc.update(
                    status={
                        "level": "error",
                        "banners": [{"kind": "read_error", "message": f"{self.path}: {exc}"}],
                    }
                )
            return doc

    def _state(self, con: sqlite3.Connection, now_ns: int) -> dict[str, Any]:
        last = self._cycles[max(self._cycles)] if self._cycles else None
        cycle = None
        if last is not None:
            cycle = {
                "timestamp": iso(last["t_ns"]),
                "cycle": last["cycle"],
                "status": last["status"],
                "fallback": last["fallback"],
                "reason": last["reason"] or None,
                "duration_ms": last["duration_ms"],
                "solve_ms": last["solve_ms"],
                "age_s": round((now_ns - last["t_ns"]) / _NS, 3),
            }
        lim = self.limits()
        latest_t = max(self._vm) if self._vm else None
        margins = (
            dict(zip(self._outputs, last["margin_upper_pu"], strict=False))
            if last is not None
            else {}
        )
        voltages = None
        if latest_t is not None:
            voltages = {
                "timestamp": iso(latest_t),
                "vm_pu": {b: _num(v) for b, v in sorted(self._vm[latest_t].items())},
            }
        pmus = []
        for name in sorted(n for n in self._last_seen if n.startswith("vm_pu.")):
            seen = self._last_seen[name]
            # The row of second t is complete at t + 1 s at the earliest.
            age_s = max((now_ns - seen) / _NS - 1.0, 0.0)
            pmus.append(
                {
                    "bus": name[6:],
                    "last": iso(seen),
                    "age_s": round(age_s, 3),
                    "silent": age_s > self.silent_after_s,
                }
            )
        setpoints = self._setpoints(con, last)
        coefficients = self._coefficients(con)
        events = [
            {
                "timestamp": iso(t),
                "severity": sev,
                "source": src,
                "message": msg,
            }
            for t, sev, src, msg in con.execute(
                "SELECT t_ns, severity, source, message FROM events "
                "WHERE severity IN ('warning', 'error', 'critical') "
                "ORDER BY event_id DESC LIMIT 20"
            ).fetchall()
        ]
        banners = []
        if cycle is not None and cycle["fallback"]:
            banners.append(
                {
                    "kind": "fallback",
                    "message": f"FALLBACK: cycle {cycle['cycle']} kept the previous setpoints "
                    f"({cycle['reason'] or 'no reason given'})",
                }
            )
        run_row = con.execute(
            "SELECT t_ns, message FROM events WHERE source = 'run' "
            "AND message IN ('run started', 'run stopped') ORDER BY event_id DESC LIMIT 1"
        ).fetchone()
        run = {
            "running": run_row is not None and run_row[1] == "run started",
            "since": None if run_row is None else iso(run_row[0]),
        }
        stopped = run_row is not None and not run["running"]
        if stopped:
            banners.append(
                {
                    "kind": "stopped",
                    "message": f"the run stopped at {iso(run_row[0])} UTC (the log shows its "
                    "last state)",
                }
            )
        silent = [p["bus"] for p in pmus if p["silent"]]
        if silent and not stopped:
            banners.append(
                {
                    "kind": "pmu_silent",
                    "message": "PMU silent: no measurement from "
                    + ", ".join(f"{p['bus']} for {p['age_s']:.0f} s" for p in pmus if p["silent"]),
                }
            )
        if (
            cycle is not None
            and cycle["status"] not in ("optimal", "fallback", "ok")
            and not (cycle["fallback"])
        ):
            banners.append({"kind": "status", "message": f"last cycle status: {cycle['status']}"})
        level = "ok"
        if silent:
            level = "pmu_silent"
        if cycle is not None and cycle["fallback"]:
            level = "fallback"
        if stopped:
            level = "stopped"
        if cycle is None and latest_t is None:
            level = "waiting"
        return {
            "status": {"level": level, "banners": banners},
            "run": run,
            "cycle": cycle,
            "limits": None
            if lim is None
            else {"v_min_pu": lim.v_min_pu, "v_max_pu": lim.v_max_pu, "source": lim.source},
            "margins_upper_pu": margins,
            "voltages": voltages,
            "pmus": pmus,
            "setpoints": setpoints,
            "coefficients": coefficients,
            "counters": self._counter_doc(con),
            "events": events,
        }

    def _setpoints(self, con: sqlite3.Connection, last: dict[str, Any] | None) -> list[Any]:
        rows = con.execute(
            "SELECT t_ns, plant, p_kw, q_kvar, valid_until_ns, source, status FROM setpoints "
            "WHERE t_ns = (SELECT MAX(t_ns) FROM setpoints) ORDER BY plant"
        ).fetchall()
        mpp = dict(zip(self._plants, last["p_mpp_kw"], strict=False)) if last else {}
        out = []
        for t_ns, plant, p_kw, q_kvar, valid_ns, source, status in rows:
            out.append(
                {
                    "plant": plant,
                    "timestamp": iso(t_ns),
                    "p_kw": _num(p_kw),  # null: no cap (inf)
                    "capped": math.isfinite(p_kw),
                    "q_kvar": _num(q_kvar),
                    "p_mpp_kw": mpp.get(plant),
                    "valid_until": iso(valid_ns),
                    "source": source,
                    "status": status,
                }
            )
        return out

    def _coefficients(self, con: sqlite3.Connection) -> dict[str, Any] | None:
        t = con.execute("SELECT MAX(t_ns) FROM estimates").fetchone()[0]
        if t is None:
            return None
        rows = con.execute(
            "SELECT bus, wrt_bus, kind, coef, half_width FROM estimates WHERE t_ns = ? "
            "ORDER BY kind, bus, wrt_bus",
            (t,),
        ).fetchall()
        return {
            "timestamp": iso(t),
            "units": {"p": "pu/kW", "q": "pu/kvar"},
            "rows": [
                {
                    "name": f"K{kind}[{bus},{wrt}]",
                    "bus": bus,
                    "wrt_bus": wrt,
                    "kind": kind,
                    "coef": _num(coef),
                    "half_width": _num(hw),
                }
                for bus, wrt, kind, coef, hw in rows
            ],
        }

    def _counter_doc(self, con: sqlite3.Connection | None) -> dict[str, Any]:
        if self._counters is not None:
            try:
                live = dict(self._counters())
            except Exception as exc:  # the run is stopping: fall back to the log
                live = {"error": str(exc)}
            else:
                return {"source": "run", **live}
        doc: dict[str, Any] = {
            "source": "log",
            "frames_received": None,
            "frames_rejected": None,
            "cycles": None,
            "fallbacks": None,
            "triggered_cycles": None,
            "fallback_reasons": {},
            "setpoints_sent": None,
            "setpoints_acked": None,
        }
        if con is None:
            return doc
        sent, acked = con.execute(
            "SELECT COUNT(*), COALESCE(SUM(status = 'acked'), 0) FROM setpoints"
        ).fetchone()
        doc.update(
            cycles=self._n_cycles,
            fallbacks=sum(self._reasons.values()),
            triggered_cycles=self._n_triggered,
            fallback_reasons=dict(sorted(self._reasons.items())),
            setpoints_sent=int(sent),
            setpoints_acked=int(acked),
        )
        # Frame counters live in the running process. The log has them in a "counters"
        # checkpoint if the writer keeps one, else as of the end of each session ("run
        # stopped" event).
        cp = con.execute("SELECT t_ns, state FROM checkpoints WHERE name = 'counters'").fetchone()
        if cp is not None:
            data = _loads(cp[1])
            doc.update(
                frames_received=data.get("frames_received"),
                frames_rejected=data.get("frames_rejected"),
                frames_as_of=iso(cp[0]),
            )
            return doc
        row = con.execute(
            "SELECT t_ns, data FROM events "
            "WHERE source = 'run' AND message = 'run stopped' ORDER BY event_id DESC LIMIT 1"
        ).fetchone()
        if row is not None:
            data = _loads(row[1])
            doc.update(
                frames_received=data.get("frames_received"),
                frames_rejected=data.get("frames_rejected"),
                frames_as_of=iso(row[0]),
            )
        return doc

    def history(self, since_ns: int | None = None) -> dict[str, Any]:
        """Chart series, time in Unix seconds, from ``since_ns`` (default: the whole window).

        ``voltages``: ``t`` and one list per PMU bus [pu]; ``cycles``: ``t``, the tightened
        upper limit ``v_max_pu − max(margin)``, and per plant the cap ``p_kw`` (``None`` =
        no cap), ``p_mpp_kw`` and ``q_kvar``.
        """
        self.refresh()
        with self._lock:
            lim = self.limits()
            ts = sorted(t for t in self._vm if since_ns is None or t >= since_ns)
            buses = sorted({b for t in ts for b in self._vm[t]})
            voltages = {
                "t": [t / _NS for t in ts],
                "buses": buses,
                "vm_pu": {b: [_num(self._vm[t].get(b)) for t in ts] for b in buses},
            }
            cs = sorted(t for t in self._cycles if since_ns is None or t >= since_ns)
            rows = [self._cycles[t] for t in cs]
            plants: dict[str, dict[str, list[float | None]]] = {}
            for k, name in enumerate(self._plants):
                plants[name] = {
                    key: [r[key][k] if k < len(r[key]) else None for r in rows]
                    for key in ("p_kw", "p_mpp_kw", "q_kvar")
                }
            v_eff = [
                None
                if lim is None
                else _num(lim.v_max_pu - max((m for m in r["margin_upper_pu"] if m), default=0.0))
                for r in rows
            ]
            return {
                "voltages": voltages,
                "cycles": {
                    "t": [t / _NS for t in cs],
                    "v_max_effective_pu": v_eff,
                    "fallback": [bool(r["fallback"]) for r in rows],
                    "duration_ms": [r["duration_ms"] for r in rows],
                    "plants": plants,
                },
            }

    def marks(self) -> tuple[int | None, int | None]:
        """Newest measurement and cycle times held [ns] (what a change is detected by)."""
        with self._lock:
            return self._meas_cursor, self._cycle_cursor


def _loads(text: str | None) -> dict[str, Any]:
    """A JSON object of the log (NaN and Infinity allowed, as the writer writes them), or
    ``{}`` for anything else."""
    try:
        value = json.loads(text) if text else {}
    except (json.JSONDecodeError, TypeError):
        return {}
    return value if isinstance(value, dict) else {}


def _cycle_row(
    t_ns: int, cycle: int, duration_ms: float | None, status: str, detail: str | None
) -> dict[str, Any]:
    d = _loads(detail)
    return {
        "t_ns": int(t_ns),
        "cycle": int(cycle),
        "duration_ms": _num(duration_ms),
        "status": str(status),
        "fallback": bool(d.get("fallback", status == "fallback")),
        "reason": str(d.get("reason") or ""),
        "solve_ms": _num(d.get("solve_ms")),
        "p_kw": _array(d.get("p_kw")),
        "q_kvar": _array(d.get("q_kvar")),
        "p_mpp_kw": _array(d.get("p_mpp_kw")),
        "margin_upper_pu": _array(d.get("margin_upper_pu")),
    }
