"""Series read from CSV and Parquet: resampling to 1 s, garbage counted and skipped, errors."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from voltsense.errors import InputDataError
from voltsense.scenario import build_series, load_scenario
from voltsense.scenario.inputs import read_series
from voltsense.scenario.weather import day_index

DAY = pd.Timestamp("2022-07-18").date()


def _two_days_minutes() -> pd.DatetimeIndex:
    return pd.date_range("2022-07-17", "2022-07-19", freq="1min", tz="UTC")


def test_minute_data_interpolated_to_seconds(tmp_path: Path) -> None:
    t = _two_days_minutes()
    ghi = np.maximum(0, 900 * np.sin(np.linspace(0, 4 * np.pi, len(t))))
    f = tmp_path / "w.csv"
    pd.DataFrame(
        {"timestamp": t.strftime("%Y-%m-%dT%H:%M:%S%z"), "ghi": ghi, "temp_air": 20.0}
    ).to_csv(f, index=False)
    idx = day_index(DAY)
    table = read_series(f, idx, columns=("ghi", "temp_air"), required=("ghi",))
    g = table.columns["ghi"]
    assert g.shape == (86400,)
    exact = np.interp(idx.asi8 / 1e9, t.asi8 / 1e9, ghi)
    assert np.allclose(g, exact)
    assert np.array_equal(g[::60], ghi[1440:2880])  # the minutes themselves are kept


def test_sub_second_data_averaged_per_second(tmp_path: Path) -> None:
    t = pd.date_range("2022-07-18T09:59:59Z", periods=40, freq="100ms")
    v = np.arange(40, dtype=float)
    f = tmp_path / "v.parquet"
    pd.DataFrame({"vm_pu": 1.0 + v / 1000}, index=t).to_parquet(f)
    idx = pd.date_range("2022-07-18T10:00:00Z", periods=2, freq="1s")
    got = read_series(f, idx, columns=("vm_pu",)).columns["vm_pu"]
    assert np.allclose(got, 1.0 + np.array([v[10:20].mean(), v[20:30].mean()]) / 1000)


def test_garbage_is_counted_logged_and_skipped(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    rows = [
        "timestamp,ghi,temp_air",
        "2022-07-18T10:00:00Z,100,20",
        "not a time,5,5",
        "2022-07-18T10:00:10Z,abc,21",
        "2022-07-18T10:00:20Z,inf,22",
        "2022-07-18T10:00:30Z,99999,23",
        "2022-07-18T10:00:40Z,200,999",
        "2022-07-18T10:00:40Z,300,24",  # duplicate: first kept
        "2022-07-18T10:00:50Z,300,25",
    ]
    f = tmp_path / "w.csv"
    f.write_text("\n".join(rows) + "\n")
    idx = pd.date_range("2022-07-18T10:00:00Z", periods=51, freq="1s")
    with caplog.at_level(logging.INFO):
        table = read_series(f, idx, columns=("ghi", "temp_air"))
    assert table.dropped == {"ghi": 3, "temp_air": 1}
    g = table.columns["ghi"]
    assert g[0] == 100 and g[40] == 200 and g[50] == 300
    assert g[20] == pytest.approx(100 + (200 - 100) * 20 / 40)  # bridged linearly
    t = table.columns["temp_air"]
    assert t[40] == pytest.approx(20 + 5 * 40 / 50)  # implausible 999 dropped
    text = caplog.text
    assert "unparsable timestamps" in text and "duplicate timestamp" in text
    assert "column ghi: 3 unusable value" in text


def test_naive_timestamps_are_utc(tmp_path: Path) -> None:
    f = tmp_path / "w.csv"
    f.write_text("timestamp,ghi\n2022-07-18 10:00:00,1\n2022-07-18 10:00:02,3\n")
    idx = pd.date_range("2022-07-18T10:00:00Z", periods=3, freq="1s")
    assert read_series(f, idx, columns=("ghi",)).columns["ghi"].tolist() == [1.0, 2.0, 3.0]
    aware = tmp_path / "a.csv"
    aware.write_text("timestamp,ghi\n2022-07-18T12:00:00+02:00,1\n2022-07-18T12:00:02+02:00,3\n")
    assert read_series(aware, idx, columns=("ghi",)).columns["ghi"].tolist() == [1.0, 2.0, 3.0]


def test_errors_name_file_column_and_window(tmp_path: Path) -> None:
    idx = pd.date_range("2022-07-18T10:00:00Z", periods=60, freq="1s")
    short = tmp_path / "s.csv"
    short.write_text("timestamp,ghi,temp_air\n2022-07-18T10:00:00Z,1,x\n2022-07-18T10:00:30Z,2,y\n")
    with pytest.raises(InputDataError) as exc:
        read_series(short, idx, columns=("ghi", "temp_air"))
    msg = str(exc.value)
    assert "s.csv: column ghi: covers" in msg and "10:00:59" in msg
    assert "column temp_air: no usable value" in msg
    with pytest.raises(InputDataError, match="missing column"):
        read_series(short, idx, columns=("ghi",), required=("wind_speed",))
    none = tmp_path / "n.csv"
    none.write_text("time,ghi\n1,2\n")
    with pytest.raises(InputDataError, match="no 'timestamp' column"):
        read_series(none, idx, columns=("ghi",))
    with pytest.raises(InputDataError, match="cannot read"):
        read_series(tmp_path / "absent.csv", idx)


def test_scenario_reads_its_inputs(tmp_path: Path) -> None:
    t = pd.date_range("2022-07-17T10:00:00Z", "2022-07-18T12:00:00Z", freq="10s")
    hours = (t - t[0]).total_seconds().to_numpy() / 3600
    pd.DataFrame(
        {"timestamp": t, "ghi": 500 + 10 * hours, "temp_air": 25.0, "wind_speed": 3.0}
    ).to_parquet(tmp_path / "weather.parquet")
    pd.DataFrame({"timestamp": t, "p_kw.B03": -4.0, "q_kvar.B03": -1.0, "p_kw.B12": -2.0}).to_csv(
        tmp_path / "inj.csv", index=False
    )
    pd.DataFrame({"timestamp": t, "vm_pu": 1.01}).to_csv(tmp_path / "slack.csv", index=False)
    f = tmp_path / "s.toml"
    f.write_text(
        'extends = "desl-2022-07-18"\n[time]\nstart_s = 39600\nduration_s = 600\n'
        '[inputs]\nweather = "weather.parquet"\ninjections = "inj.csv"\nslack = "slack.csv"\n'
    )
    s = load_scenario(f)
    day = build_series(s, s.time.date)
    assert np.all(day.temp_air == 25.0) and np.all(day.wind_speed == 3.0)
    assert np.all(day.vm_slack_pu == 1.01)
    assert np.all(day.p_kw[:, 2] == -4.0) and np.all(day.q_kvar[:, 2] == -1.0)
    assert np.all(day.p_kw[:, 11] == -2.0) and np.all(day.q_kvar[:, 11] == 0.0)
    assert np.all(day.p_kw[:, 13] < 0)  # L2 at B14 still generated
    assert day.ghi[0] == pytest.approx(500 + 10 * 25)
    assert np.all(day.p_mpp_kw > 0)
    # the previous day is read from the same files: 10:00 onwards exists
    prev = build_series(s, pd.Timestamp("2022-07-17").date())
    assert prev.ghi[0] == pytest.approx(500 + 10 * 1)
    bad = tmp_path / "bad.csv"
    pd.DataFrame({"timestamp": t, "p_kw.B99": 1.0}).to_csv(bad, index=False)
    s2 = load_scenario(f, overrides=[f"inputs.injections={bad}"])
    with pytest.raises(InputDataError, match=r"unknown bus.*'B99'"):
        build_series(s2, s2.time.date)
    early = load_scenario(f, overrides=["time.date=2022-07-19"])
    with pytest.raises(InputDataError, match=r"weather\.parquet: column ghi: covers"):
        build_series(early, early.time.date)
