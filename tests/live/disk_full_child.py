"""Child process of ``test_a_full_disk_does_not_stop_control_and_the_log_recovers``.

Run inside a private mount namespace with a 1-MB tmpfs at ``DISK``: emulator and runner
in one event loop, the run log on the tmpfs, which is filled at the start and freed 7 s
later. Prints one JSON line: the run's counters, the times, and what the log holds.

Usage: ``python disk_full_child.py REPO_ROOT DISK TMP``
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, sys.argv[1])

from tests.live.hostile import HARDENING_SET, emulate_and_run, two_sites
from voltsense.live.log import RunLog
from voltsense.simulation.engine import prepare

DISK = Path(sys.argv[2])
MARKS: dict[str, Any] = {}


def fill() -> int:
    """Fill the tmpfs to the last byte; return the bytes written."""
    n = 0
    fd = os.open(DISK / "filler", os.O_WRONLY | os.O_CREAT)
    try:
        for size in (1 << 16, 1 << 12, 1 << 8, 1):
            while True:
                try:
                    n += os.write(fd, b"\0" * size)
                except OSError:
                    break
    finally:
        os.close(fd)
    return n


async def during(emulator: Any, runner: Any) -> None:
    await asyncio.sleep(0.3)  # before the first row: its channels are in the failed commits
    MARKS["full_at"] = time.time()
    MARKS["filled"] = fill()
    MARKS["accepted_at_full"] = emulator.counters["setpoints_accepted"]
    await asyncio.sleep(7.0)
    MARKS["accepted_at_free"] = emulator.counters["setpoints_accepted"]
    MARKS["log_errors_at_free"] = runner.counters["log_errors"]
    os.unlink(DISK / "filler")
    MARKS["free_at"] = time.time()


def main() -> None:
    overrides = [f"{k}={str(v).lower()}" for k, v in HARDENING_SET.items()]
    prep = prepare("desl-2022-07-18", overrides=overrides)
    emu_site, run_site, _ = two_sites(Path(sys.argv[3]))
    run_site = dataclasses.replace(run_site, log_path=DISK / "run.sqlite")
    counters, _, _ = asyncio.run(emulate_and_run(prep, emu_site, run_site, 18.0, during=during))
    with RunLog(run_site.log_path, readonly=True) as lg:
        meas = lg.measurements()
        events = lg.events()
        cycle_s = lg.cycles()["timestamp"].astype("int64") / 1e9
        out = {
            "integrity": lg.integrity_check(),
            "last_measurement": meas.index.max().timestamp(),
            "cycles_after_free": int((cycle_s > MARKS["free_at"]).sum()),
            "recovered_events": int(events["message"].str.contains("written again").sum()),
        }
    print(json.dumps({"counters": counters, "marks": MARKS, "log": out}))


if __name__ == "__main__":
    main()
