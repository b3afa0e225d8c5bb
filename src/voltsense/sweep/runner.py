"""``run_sweep``: every run of a spec on a Dask cluster, resumable, failures recorded."""

from __future__ import annotations

import hashlib
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from voltsense.errors import ConfigError
from voltsense.simulation.result import OUTPUTS, Outputs
from voltsense.sweep.spec import SweepSpec, load_spec
from voltsense.sweep.store import (
    RUNS_FILE,
    clean_partial,
    finished_runs,
    read_record,
    record_of,
    run_dir,
    runs_frame,
    write_runs_file,
)

__all__ = ["SweepSummary", "run_sweep"]

_POLL_S = 1.0  # [s] how often the progress bar looks for finished run folders


@dataclass(frozen=True)
class SweepSummary:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    total : int
        Runs in the spec.
    done : int
        Runs finished successfully by this call.
    failed : int
        Runs that failed in this call (recorded with their error in ``runs.parquet``).
    skipped : int
        Runs finished before this call (ok or failed), left as they were.
    runs_path : Path
        ``DIR/runs.parquet``.
    wall_s : float
        Wall-clock time of the call [s].
    run_s : float
        Wall-clock time from the first task's submission to the last result [s]: ``wall_s``
        without starting and stopping the cluster (0 with nothing to do).
    """

    total: int
    done: int
    failed: int
    skipped: int
    runs_path: Path
    wall_s: float
    run_s: float = 0.0

    @property
    def runs_per_minute(self) -> float:
        """Runs finished (ok or failed) per minute of ``run_s``."""
        n = self.done + self.failed
        return 60.0 * n / self.run_s if self.run_s > 0 else 0.0

    @property
    def nothing_to_do(self) -> bool:
        """True if every run was finished before the call (nothing was run)."""
        return self.done + self.failed == 0

    def __str__(self) -> str:
        if self.nothing_to_do:
            return f"nothing to do: all {self.total} runs are finished in {self.runs_path.parent}"
        return (
            f"{self.total} runs: {self.done} done, {self.failed} failed, {self.skipped} skipped "
            f"(finished before) in {self.wall_s:.1f} s; {self.runs_path}"
        )


def _progress_bar(total: int, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(
        total=total,
        desc="sweep",
        unit="run",
        disable=not enabled,
        file=sys.stderr,
        dynamic_ncols=True,
        mininterval=0.5,
    )


def _lost(row: Any, exc: BaseException | None) -> dict[str, Any]:
    """The record of a run whose task was lost (not written: a rerun tries it again)."""
    return {
        **record_of(row),
        "status": "failed",
        "error_type": type(exc).__name__ if exc is not None else "CancelledError",
        "error": str(exc) if exc is not None else "the task was cancelled",
        "stage": "cluster",
    }


def run_sweep(
    spec: SweepSpec | str | Path,
    out_dir: str | Path,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    outputs: Outputs = "light",
    progress: bool = True,
    retry_failed: bool = False,
) -> SweepSummary:
    """Run every run of ``spec`` that is not finished in ``out_dir``, on a Dask cluster.

    Parameters
    ----------
    spec : SweepSpec or path
        A spec from :func:`~voltsense.sweep.load_spec` (or its file).
    out_dir : path
        The sweep's directory: ``runs/<run_id>/`` per run and ``runs.parquet`` (created).
        On a cluster of several machines it must be on a file system all of them share.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://HOST:PORT``); default a LocalCluster.
    workers : int, optional
        Worker processes of the LocalCluster (default: one per core).
    outputs : {"light", "metrics", "full"}
        What each run writes into its folder (see :mod:`voltsense.simulation.outputs`).
    progress : bool
        A progress bar on stderr (runs done, failed, ETA).
    retry_failed : bool
        Run the runs recorded as failed again (default: a failed run is finished).

    Returns
    -------
    SweepSummary
        Counts and the path of ``runs.parquet``. With nothing to do, no cluster is started
        and nothing is written (``runs.parquet`` only if it is missing).

    One task per (scenario, grid row, seed) prepares the day once and runs its controllers;
    a run that raises is recorded as failed with its error and the sweep goes on; a task
    whose worker dies is retried on another (Dask), skipping the runs already written.
    """
    start = time.perf_counter()
    if not isinstance(spec, SweepSpec):
        spec = load_spec(spec)
    if outputs not in OUTPUTS:
        raise ConfigError(f"outputs: {outputs!r} is not allowed; allowed: {', '.join(OUTPUTS)}")
    out = Path(out_dir).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    runs = spec.runs()
    finished = finished_runs(out, runs)
    if retry_failed:
        for rid, rec in list(finished.items()):
            if rec.get("status") != "ok":
                shutil.rmtree(run_dir(out, rid), ignore_errors=True)
                del finished[rid]
    runs_path = out / RUNS_FILE
    groups = [g for g in spec.groups() if any(r.run_id not in finished for r in g.runs)]
    spec_path = out / "spec.toml"
    same_spec = spec_path.is_file() and spec_path.read_text(encoding="utf-8") == spec.text
    if not groups:
        # the same sweep again touches nothing; another spec whose runs are all in DIR
        # (a subset, say) gets its own spec.toml and runs.parquet
        if not same_spec or not runs_path.is_file():
            spec_path.write_text(spec.text, encoding="utf-8")
            write_runs_file(out, runs_frame(spec, finished, out))
        return SweepSummary(
            total=len(runs),
            done=0,
            failed=0,
            skipped=len(runs),
            runs_path=runs_path,
            wall_s=time.perf_counter() - start,
        )

    from distributed import wait

    from voltsense.sweep.cluster import open_client
    from voltsense.sweep.task import run_group, warm_up

    clean_partial(out)
    spec_path.write_text(spec.text, encoding="utf-8")
    token = hashlib.sha256(f"{out}|{outputs}".encode()).hexdigest()[:8]
    lost: dict[str, dict[str, Any]] = {}
    n_done = n_failed = 0  # of this call's runs, counted when the last task is back
    n_todo = sum(1 for r in runs if r.run_id not in finished)
    run_s = 0.0
    try:
        with open_client(scheduler=scheduler, workers=workers) as client:
            client.run(warm_up)  # imports stay out of run_s
            submitted = time.perf_counter()
            futures = {
                client.submit(
                    run_group, g, str(out), outputs, key=f"voltsense-sweep-{g.group_id}-{token}"
                ): g
                for g in groups
            }
            status: dict[str, str] = {}  # run id -> "ok" | "failed", this call's runs

            def show(bar: Any) -> None:
                bar.n = len(status)
                bar.set_postfix(failed=sum(v != "ok" for v in status.values()), refresh=False)
                bar.refresh()

            with _progress_bar(n_todo, progress) as bar:
                pending = set(futures)
                while pending:
                    try:  # a run is counted as soon as its folder appears, not its task
                        completed, pending = wait(
                            pending, timeout=_POLL_S, return_when="FIRST_COMPLETED"
                        )
                    except TimeoutError:
                        completed = set()
                    for future in completed:
                        group = futures[future]
                        todo = [r for r in group.runs if r.run_id not in finished]
                        if future.status == "finished":
                            ids = {r.run_id for r in todo}
                            for rec in future.result():
                                if rec["run_id"] in ids:
                                    status[rec["run_id"]] = str(rec.get("status"))
                        else:  # the task was lost (KilledWorker after too many deaths...)
                            exc = future.exception() if future.status == "error" else None
                            for r in todo:
                                on_disk = read_record(out, r.run_id)
                                if on_disk is None:
                                    on_disk = lost[r.run_id] = _lost(r, exc)
                                status[r.run_id] = str(on_disk.get("status"))
                        future.release()
                    for future in pending:
                        for r in futures[future].runs:
                            if r.run_id not in finished and r.run_id not in status:
                                found = read_record(out, r.run_id)
                                if found is not None:
                                    status[r.run_id] = str(found.get("status"))
                    show(bar)
            n_done = sum(v == "ok" for v in status.values())
            n_failed = len(status) - n_done
            run_s = time.perf_counter() - submitted
    finally:
        records = {**finished_runs(out, runs), **lost}
        write_runs_file(out, runs_frame(spec, records, out))
    return SweepSummary(
        total=len(runs),
        done=n_done,
        failed=n_failed,
        skipped=len(runs) - n_todo,
        runs_path=runs_path,
        wall_s=time.perf_counter() - start,
        run_s=run_s,
    )
