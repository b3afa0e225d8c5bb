"""One task of a sweep: prepare a (scenario, grid row, seed) once, run its controllers.

:func:`run_group` is what a Dask worker executes. It is a pure function of its group (and
the output settings): it reads nothing but the scenario, and writes each controller's run
folder atomically as soon as that run finishes, so a task that is lost with its worker and
retried elsewhere skips what was already written.
"""

from __future__ import annotations

import datetime as dt
import os
import socket
import time
import traceback
from pathlib import Path
from typing import Any

from voltsense.simulation.result import Outputs
from voltsense.sweep.spec import Group, RunRow
from voltsense.sweep.store import read_record, record_of, write_run_dir

__all__ = ["run_group", "warm_up"]


def warm_up() -> None:
    """Import what a task needs (run on every worker before the first task)."""
    import voltsense.simulation.engine
    import voltsense.simulation.outputs  # noqa: F401


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


def _failure(row: RunRow, exc: BaseException, *, stage: str, started: str) -> dict[str, Any]:
    return {
        **record_of(row),
        "status": "failed",
        "error_type": type(exc).__name__,
        "error": str(exc),
        "stage": stage,
        "traceback": "".join(traceback.format_exception(exc)),
        "started_at": started,
        "finished_at": _now(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
    }


def run_group(group: Group, out_dir: str, outputs: Outputs) -> list[dict[str, Any]]:
    """Run the controllers of ``group`` that are not finished in ``out_dir``.

    Returns the records (``run.json`` content) of every run of the group, finished before or
    now. An exception of the preparation fails every run of the group; an exception of one
    controller fails that run only; neither escapes.
    """
    from voltsense.simulation.engine import prepare, simulate
    from voltsense.simulation.outputs import write_run

    out = Path(out_dir)
    records: dict[str, dict[str, Any]] = {}
    todo: list[RunRow] = []
    for row in group.runs:
        rec = read_record(out, row.run_id)
        if rec is None:
            todo.append(row)
        else:
            records[row.run_id] = rec
    if todo:
        started = _now()
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            prep = prepare(group.scenario_ref, overrides=group.overrides)
        except Exception as exc:  # recorded with the runs; the sweep goes on
            for row in todo:
                rec = _failure(row, exc, stage="prepare", started=started)
                write_run_dir(out, row, rec)
                records[row.run_id] = rec
        else:
            prepare_s, prepare_cpu_s = time.perf_counter() - t0, time.process_time() - c0
            for row in todo:
                started = _now()
                t1, c1 = time.perf_counter(), time.process_time()
                try:
                    result = simulate(prep, row.controller)
                except Exception as exc:  # recorded with the run; the sweep goes on
                    rec = _failure(row, exc, stage="simulate", started=started)
                    write_run_dir(out, row, rec)
                    records[row.run_id] = rec
                    continue
                rec = {
                    **record_of(row),
                    "status": "ok",
                    "error_type": None,
                    "error": None,
                    "outputs": outputs,
                    "prepare_s": prepare_s,  # [s] wall, shared by the group's runs
                    "prepare_cpu_s": prepare_cpu_s,  # [s] CPU of this process
                    "simulate_s": time.perf_counter() - t1,
                    "simulate_cpu_s": time.process_time() - c1,
                    "started_at": started,
                    "finished_at": _now(),
                    "host": socket.gethostname(),
                    "pid": os.getpid(),
                }

                def write(folder: Path, result: Any = result, rec: dict[str, Any] = rec) -> None:
                    t2, c2 = time.perf_counter(), time.process_time()
                    write_run(folder, result, outputs=outputs)
                    rec["write_s"] = time.perf_counter() - t2  # before run.json is written
                    rec["write_cpu_s"] = time.process_time() - c2

                write_run_dir(out, row, rec, write)
                records[row.run_id] = rec
    return [records[row.run_id] for row in group.runs]
