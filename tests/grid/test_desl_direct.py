"""The DESL network built without pandapower (issue 13) is the one read from its pandapower net."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd

from voltsense.grid.library import desl_microgrid, desl_pandapower
from voltsense.grid.network import Network


def test_direct_build_equals_the_pandapower_import_bit_for_bit() -> None:
    direct = desl_microgrid()
    imported = Network.from_pandapower(desl_pandapower(), name="desl-microgrid")
    assert direct.__dict__.keys() == imported.__dict__.keys()
    for part in ("data", "indices", "indptr"):
        a, b = getattr(direct.ybus, part), getattr(imported.ybus, part)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), part
    pd.testing.assert_frame_equal(direct.lines, imported.lines, check_exact=True)
    for name, value in direct.__dict__.items():
        other = imported.__dict__[name]
        if isinstance(value, np.ndarray):
            assert value.dtype == other.dtype and value.tobytes() == other.tobytes(), name
        elif name not in ("ybus", "lines"):
            assert value == other and type(value) is type(other), name


def test_preparing_the_default_scenario_does_not_import_pandapower() -> None:
    code = (
        "import sys\n"
        "from voltsense.simulation.engine import prepare\n"
        "prepare('desl-2022-07-18', overrides=['time.start_s=41400', 'time.duration_s=60'])\n"
        "print('pandapower' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "False"
