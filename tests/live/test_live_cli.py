"""The live commands' parsers."""

from __future__ import annotations

from pathlib import Path

import pytest

from voltsense.cli import run as run_cli
from voltsense.cli.main import build_parser
from voltsense.live.runner import LIVE_CONTROLLERS


def test_cli_offers_the_runners_controllers():
    assert run_cli.LIVE_CONTROLLERS == LIVE_CONTROLLERS


@pytest.mark.parametrize("command", ["emulate", "run"])
def test_site_is_required(command, capsys):
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args([command])
    assert info.value.code == 2
    assert "--site" in capsys.readouterr().err


def test_run_prints_one_short_line_per_cycle(tmp_path: Path) -> None:
    """Issue 10: time, max measured voltage, setpoints, status, fallbacks (--quiet: none)."""
    from voltsense.cli.main import build_parser
    from voltsense.cli.run import format_cycle
    from voltsense.live.runner import Runner

    from .conftest import setup_with_twin_seed
    from .test_live_inprocess import WINDOW, make_site, prepared

    site = make_site(tmp_path, WINDOW)
    runner = Runner(setup_with_twin_seed(prepared(site), site), site)
    runner.last_vm_max_pu = 1.0412
    rec = runner._guarded_cycle(1_797_552_000)  # no data yet: a stale fallback
    line = format_cycle(runner, rec)
    assert line.startswith("voltsense run: 00:00:00 cycle 1: max |V| 1.0412 pu; PV1 ")
    assert "fallback (stale); fallbacks 1" in line
    args = build_parser().parse_args(["run", "--site", "s.toml", "--quiet"])
    assert args.quiet is True
