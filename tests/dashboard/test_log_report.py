"""``voltsense log report``: one offline page of a live run from its log."""

from __future__ import annotations

import re

from voltsense.cli.main import main

from .conftest import write_recorded_log


def test_log_report_is_one_offline_page(recorded, tmp_path, capsys):
    path, facts = recorded
    out = tmp_path / "live.html"
    assert main(["log", "report", str(path), "--out", str(out), "--v-max", "1.04"]) == 0
    assert str(out) in capsys.readouterr().out
    page = out.read_text()
    # Everything embedded: no script, no stylesheet or image fetched from anywhere.
    assert "<script" not in page
    assert not re.search(r"""(src|href)=["'](?!data:)""", page)
    assert page.count("data:image/png;base64,") == 3  # voltages, setpoints, cycle times
    # The numbers the log holds.
    assert f"<td>{facts['cycles']}</td>" in page
    assert "stale: 1" in page  # the recorded fallback, by reason
    assert "run stopped" in page  # the latest events


def test_log_report_of_a_log_cut_short_and_of_no_file(tmp_path, capsys):
    cut = tmp_path / "cut.sqlite"
    write_recorded_log(cut, seconds=40, fallback_at=None, stop=False)
    out = tmp_path / "cut.html"
    assert main(["log", "report", str(cut), "--out", str(out)]) == 0
    assert "<td>1</td>" in out.read_text()  # one cycle in 40 s
    assert main(["log", "report", str(tmp_path / "nothing.sqlite"), "--out", str(out)]) == 1
    assert "no such file" in capsys.readouterr().err
