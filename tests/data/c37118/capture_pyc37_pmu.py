"""Capture the raw TCP bytes of a running pyc37 PMU (the PYC37_PMU script of the tests).

Usage: ``.venv/bin/python tests/data/c37118/capture_pyc37_pmu.py OUT.bin``
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))

from tests.live.test_pdc_client import PYC37_PMU, free_port

from voltsense.live.c37118 import CommandFrame, Timestamp, encode_command


def main(out: Path) -> None:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-c", PYC37_PMU, str(port)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert proc.stdout is not None and proc.stdin is not None
    while "READY" not in proc.stdout.readline():
        pass
    got = b""
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.settimeout(3)

        def command(code: int) -> None:
            s.sendall(encode_command(CommandFrame(1410, code, Timestamp(1_700_000_000, 0))))

        for code in (3, 5):  # send header, send CFG-2: one at a time, pyc37 needs that
            command(code)
            time.sleep(0.3)
            got += s.recv(65536)
        command(2)  # turn on
        end = time.time() + 1.2
        while time.time() < end:
            try:
                got += s.recv(65536)
            except TimeoutError:
                break
    proc.stdin.close()
    proc.wait(10)
    out.write_bytes(got)
    print(f"{len(got)} bytes")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
