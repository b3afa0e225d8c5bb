"""``voltsense simulate``'s progress: units people read, and lines around the silent steps."""

from __future__ import annotations

import io

from voltsense.cli.simulate import _progress, _Step


def _render(bar, n: int) -> str:
    bar.update(n)
    text = str(bar)
    bar.close()
    return text


def test_the_bar_counts_hours_of_the_simulated_day() -> None:
    factory = _progress(quiet=False)
    bar = factory(86400, "desl / robust")
    bar.fp = io.StringIO()
    text = _render(bar, 5 * 3600)
    assert "5.00/24.00 h of the day simulated" in text
    assert "s/s" not in text


def test_the_outer_bar_counts_controllers() -> None:
    bar = _progress(quiet=False)(5, "controllers")
    bar.fp = io.StringIO()
    text = _render(bar, 2)
    assert "5 controllers in parallel: 2/5 done" in text


def test_steps_say_what_and_how_long(capsys) -> None:
    with _Step(False, "preparing x"):
        pass
    err = capsys.readouterr().err
    assert "preparing x ..." in err and "preparing x: done in" in err
    with _Step(True, "quiet"):
        pass
    assert capsys.readouterr().err == ""
    assert _progress(quiet=True) is None
