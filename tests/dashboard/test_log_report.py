"""``voltsense log report``: one offline page of a live run from its log."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from voltsense.actuation.base import Setpoint
from voltsense.cli.main import main
from voltsense.live.log import RunLog
from voltsense.report.live import PlantInfo, report_coefficients

from .conftest import T0_S, write_recorded_log

SITE = Path(__file__).resolve().parents[2] / "examples" / "site-loopback.toml"
PNG = b"\x89PNG\r\n\x1a\n"


def test_log_report_is_one_offline_page(recorded, tmp_path, capsys):
    path, facts = recorded
    out = tmp_path / "live.html"
    assert main(["log", "report", str(path), "--out", str(out), "--v-max", "1.04"]) == 0
    assert str(out) in capsys.readouterr().out
    page = out.read_text()
    # Everything embedded: no script, no stylesheet or image fetched from anywhere.
    assert "<script" not in page
    assert not re.search(r"""(src|href)=["'](?!data:)""", page)
    # voltages, coefficients with bands, setpoints against the MPP, cycle times
    assert page.count("data:image/png;base64,") == 4
    assert "<h2>Coefficients with their intervals</h2>" in page
    # The plants' buses come from the scenario the checkpoint names (PV1 at B11, PV2 at B09).
    assert "The controllable plants&#x27; own coefficients (plants from scenario " in page
    assert "6 of 54 estimated" in page
    assert "<h2>Setpoints against the MPP forecast and the measured P at the plant" in page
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


def test_the_coefficients_drawn_are_the_plants_own(recorded) -> None:
    path, _ = recorded
    with RunLog(path, readonly=True) as lg:
        est, meas = lg.estimates(), lg.measurements()
    plants = [PlantInfo("PV1", "B11", False), PlantInfo("PV2", "B09", True)]
    labels, note = report_coefficients(est, plants, meas)
    # Kp[j,j] and Kp[w,j] (w = B13, the highest measured voltage), Kq for the 4-quadrant PV2.
    assert labels == [
        ("p", "B11", "B11"),
        ("p", "B13", "B11"),
        ("p", "B09", "B09"),
        ("p", "B13", "B09"),
        ("q", "B09", "B09"),
        ("q", "B13", "B09"),
    ]
    assert "plants' own" in note
    labels, note = report_coefficients(est, None, meas)  # buses unknown: the diagonals
    assert labels == [
        ("p", "B03", "B03"),
        ("p", "B05", "B05"),
        ("p", "B09", "B09"),
        ("p", "B11", "B11"),
        ("q", "B03", "B03"),
        ("q", "B05", "B05"),
        ("q", "B09", "B09"),
    ]
    assert "not in the log (give --site)" in note
    many = [PlantInfo(f"P{k}", b, True) for k, b in enumerate(("B03", "B05", "B09", "B11"))]
    assert len(report_coefficients(est, many, meas)[0]) == 8  # at most eight panels


@pytest.mark.parametrize("out_name", ["report-dir", "existing-dir"])
def test_log_report_to_a_directory_writes_the_figures_beside(
    recorded, tmp_path, capsys, out_name
) -> None:
    path, _ = recorded
    out = tmp_path / out_name
    if out_name == "existing-dir":
        out.mkdir()
    args = ["log", "report", str(path), "--out", str(out), "--site", str(SITE)]
    assert main(args) == 0
    assert capsys.readouterr().out.strip() == f"report: {out / 'report.html'}"
    names = sorted(p.name for p in out.iterdir())
    assert names == ["coefficients.png", "cycle_time.png", "pv.png", "report.html", "voltages.png"]
    for name in ("coefficients.png", "cycle_time.png", "pv.png", "voltages.png"):
        assert (out / name).read_bytes().startswith(PNG), name
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 4  # still one offline page
    assert f"(plants from the site file {SITE})" in page


def test_log_report_without_mpp_or_known_plants(tmp_path, capsys) -> None:
    """A log whose cycles carry no MPP forecast and whose checkpoint names no readable
    scenario: the setpoints are drawn against the measured P (with --site) and the titles
    say what is missing."""
    path = tmp_path / "run.sqlite"
    with RunLog(path) as lg:
        for k in range(120):
            lg.add_measurement_row(
                T0_S + k,
                {"vm_pu.B01": 1.0, "vm_pu.B11": 1.02 + 1e-4 * k, "p_kw.B11": 5.0 + k / 60},
            )
            if (k + 1) % 30 == 0:
                t = T0_S + k + 1
                lg.add_cycle(
                    t,
                    cycle=(k + 1) // 30,
                    duration_ms=2.0,
                    status="optimal",
                    detail={"fallback": False, "reason": ""},
                )
                lg.add_estimates(
                    t, bus=["B11"], wrt_bus=["B11"], kind=["p"], coef=[5e-4], half_width=[1e-4]
                )
                lg.add_setpoints(t, [Setpoint("PV1", 6.0, 0.0)])
                lg.set_checkpoint(
                    "loop", {"plants": ["PV1"], "scenario": "no-such-site"}, timestamp=t
                )
            lg.commit()
    out = tmp_path / "plain.html"
    assert main(["log", "report", str(path), "--out", str(out)]) == 0
    page = out.read_text()
    assert "The plants&#x27; buses are not in the log (give --site)" in page
    assert (
        "<h2>Setpoints (no MPP forecast in the log; plant buses unknown: give --site)</h2>" in page
    )
    assert main(["log", "report", str(path), "--out", str(out), "--site", str(SITE)]) == 0
    page = out.read_text()
    assert (
        "<h2>No MPP forecast in the log: setpoints against the measured P at the plant&#x27;s "
        "bus</h2>" in page
    )
    assert page.count("data:image/png;base64,") == 4
    capsys.readouterr()


def test_log_report_bad_out_and_site_are_one_line(recorded, tmp_path, capsys) -> None:
    path, _ = recorded
    taken = tmp_path / "taken"
    taken.write_text("a file")
    assert main(["log", "report", str(path), "--out", str(taken)]) == 1
    err = capsys.readouterr().err
    assert f"--out {taken}: is a file" in err and len(err.strip().splitlines()) == 1
    assert main(["log", "report", str(path), "--out", str(taken / "below.html")]) == 1
    err = capsys.readouterr().err
    assert f"--out {taken / 'below.html'}: cannot write it" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    missing = tmp_path / "none.toml"
    assert (
        main(["log", "report", str(path), "--out", str(tmp_path / "r"), "--site", str(missing)])
        == 1
    )
    assert "cannot read site file" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # nothing written on a bad site file


def test_the_plants_buses_come_from_the_runs_checkpoint(tmp_path) -> None:
    """A log whose checkpoint has ``plant_buses`` (as ``run`` writes it) needs no --site and
    no scenario: here the checkpoint names a site, which is no scenario."""
    path = tmp_path / "run.sqlite"
    write_recorded_log(path)
    with RunLog(path) as lg:
        state = dict(lg.checkpoint("loop").state)
        state.update(
            scenario="my-site",
            plant_buses=["B11", "B09"],
            plant_q_control=[False, True],
        )
        lg.set_checkpoint("loop", state, timestamp=T0_S + 300)
        lg.commit()
    out = tmp_path / "report.html"
    assert main(["log", "report", str(path), "--out", str(out)]) == 0
    page = out.read_text()
    assert (
        "The controllable plants&#x27; own coefficients (plants from the run&#x27;s checkpoint"
        in page
    )
    assert "6 of 54 estimated" in page  # Kp, Kp of B11; Kp, Kp, Kq, Kq of the 4-quadrant B09
