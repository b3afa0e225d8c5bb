"""The import boundary of issue 10: ``run`` and ``record`` need no grid model.

Only ``live/emulator.py`` (and ``voltsense emulate``) may import :mod:`voltsense.simulation`,
:mod:`voltsense.grid` or pandapower. Checked twice: statically (no import of them anywhere in
the model-less modules, lazy ones included) and by starting ``run`` and ``record`` on
loopback in a child process whose import system refuses those modules.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import BLOCKED, BLOCKER
from .test_live_inprocess import WINDOW, free_ports, site_text

SRC = Path(__file__).resolve().parents[2] / "src" / "voltsense"

#: The modules ``run`` and ``record`` are made of (with the top-level package).
MODEL_LESS = (
    "__init__.py",
    "live/runner.py",
    "live/channels.py",
    "live/site.py",
    "live/seed.py",
    "live/setup.py",
    "live/recorder.py",
    "loop/setup.py",
    "forecast/site.py",
    "cli/run.py",
    "cli/record.py",
    "cli/main.py",
)


def _imports(path: Path) -> list[str]:
    """Every module a file imports at run time, at any depth (``if TYPE_CHECKING:`` blocks,
    which never run, left out)."""
    names: list[str] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            names.extend(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(encoding="utf-8")))
    return names


@pytest.mark.parametrize("module", MODEL_LESS)
def test_no_model_less_module_imports_the_model(module: str) -> None:
    found = [
        name
        for name in _imports(SRC / module)
        if any(name == b or name.startswith(b + ".") for b in BLOCKED)
    ]
    assert found == [], f"{module} imports {found}"


def test_the_static_check_sees_an_import(tmp_path: Path) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import voltsense.grid\n"
        "def f():\n    from voltsense.simulation.engine import prepare\n"
    )
    assert _imports(probe) == ["typing", "voltsense.simulation.engine"]


_CHILD = (
    BLOCKER
    + """
import json
from voltsense.cli.main import main
code = main(sys.argv[1:])
loaded = sorted(m for m in sys.modules
                if any(m == b or m.startswith(b + ".") for b in BLOCKED))
print(json.dumps({"code": code, "loaded": loaded,
                  "live": sorted(m for m in sys.modules if m.startswith("voltsense.live"))}))
"""
)


def _child(args: list[str]) -> tuple[dict[str, object], str]:
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


def test_the_blocker_refuses_the_model() -> None:
    proc = subprocess.run(
        [sys.executable, "-c", BLOCKER + "import voltsense.grid\n"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode != 0
    assert "blocked by the import-boundary test: voltsense.grid" in proc.stderr


@pytest.mark.timeout(180)
def test_run_and_record_start_with_the_model_blocked(tmp_path: Path) -> None:
    """Both start on loopback (no PMU answers: they reconnect with backoff), run a few
    seconds and stop cleanly, with simulation, grid and pandapower unimportable."""
    site = tmp_path / "site.toml"
    site.write_text(site_text(free_ports(9), tmp_path / "run.sqlite", WINDOW))
    ran, err = _child(["run", "--site", str(site), "--duration", "3", "--quiet"])
    assert ran["code"] == 0 and ran["loaded"] == []
    assert "voltsense.live.runner" in ran["live"]  # it did import the runner
    assert "voltsense run: ready" in err
    recorded, err = _child(
        ["record", "--site", str(site), "--duration", "2", "--out", str(tmp_path / "r.parquet")]
    )
    assert recorded["code"] == 0 and recorded["loaded"] == []
    assert "voltsense.live.recorder" in recorded["live"]
    assert "voltsense record: ready" in err
