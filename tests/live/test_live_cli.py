"""The live commands' parsers."""

from __future__ import annotations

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
