"""Write the .hex reference frames of this folder with pyc37 1.0.2 (an independent codec).

Usage: ``.venv/bin/python tests/data/c37118/generate_with_pyc37.py tests/data/c37118``
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import pyc37.frame as pf
from pyc37.pmu import Pmu


def main(out: Path) -> None:
    Pmu.logger.setLevel(logging.WARNING)
    sample = Pmu(pmu_id=7734, data_rate=30, port=1, ip="127.0.0.1")  # never started
    cfg = sample.ieee_cfg2_sample
    cfg.__class__ = pf.ConfigFrame2  # pyc37 casts it to CFG-1 in its constructor
    cfg.set_time(1149577200, 463000)
    (out / "pyc37_ieee_sample_cfg2.hex").write_text(cfg.convert2bytes().hex() + "\n")
    data = sample.ieee_data_sample
    data.set_time(1149591600, 16817)
    (out / "pyc37_ieee_sample_data.hex").write_text(data.convert2bytes().hex() + "\n")
    cmd = pf.CommandFrame(7734, "cfg2", None, 1149580800, 1)
    (out / "pyc37_command_cfg2.hex").write_text(cmd.convert2bytes().hex() + "\n")
    hdr = pf.HeaderFrame(7734, "Hello I'm a PMU", 1149580800, 5)
    (out / "pyc37_header.hex").write_text(hdr.convert2bytes().hex() + "\n")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
