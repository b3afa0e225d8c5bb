"""Reading users' measurement tables: every kind of bad row counted, never fatal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from voltsense.errors import ConfigError, InputDataError
from voltsense.measurement.table import read_measurement_table

HEADER = "timestamp,vm_pu.B01,vm_pu.B03,p_kw.B03,q_kvar.B03"


def _write(tmp_path: Path, lines: list[str], name: str = "m.csv") -> Path:
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def test_clean_table(tmp_path: Path) -> None:
    path = _write(
        tmp_path,
        [
            HEADER,
            "2022-07-18T00:00:00Z,1.02,1.01,1.5,0.1",
            "2022-07-18T02:00:01+02:00,1.02,1.011,2.0,0.2",  # = 00:00:01Z
            "2022-07-18T00:00:02.000Z,1.021,1.012,2.5,0.3",
        ],
    )
    t = read_measurement_table(path)
    assert list(t.vm_pu.columns) == ["B01", "B03"] and list(t.p_kw.columns) == ["B03"]
    assert t.injection_buses == ["B03"]
    assert str(t.timestamp.tz) == "UTC"
    assert t.timestamp[1] == pd.Timestamp("2022-07-18T00:00:01Z")
    assert t.p_kw["B03"].tolist() == [1.5, 2.0, 2.5]
    r = t.report
    assert (r.rows_read, r.rows_usable, r.gaps, r.sampling_period_s) == (3, 3, 0, 1.0)
    assert r.unparsable_cells == r.nan_cells == r.duplicate_timestamps == 0


def test_every_defect_is_counted(tmp_path: Path) -> None:
    path = _write(
        tmp_path,
        [
            HEADER + ",note",
            "2022-07-18T00:00:00Z,1.02,1.01,1.0,0.1,x",
            "2022-07-18T00:00:01Z,1.02,abc,1.0,0.1,",  # unparsable cell
            "2022-07-18T00:00:01Z,1.02,1.01,1.0,0.1,",  # duplicate
            "2022-07-18T00:00:02,1.02,,1.0,0.1,",  # naive timestamp, empty cell
            "2022-07-18T00:00:01.5Z,1.02,1.01,1.0,0.1,",  # out of order
            "yesterday,1.02,1.01,1.0,0.1,",  # unparsable timestamp
            "2022-07-18T00:00:03Z,1.02,1.01,inf,0.1,",  # infinite
            "2022-07-18T00:00:09Z,-999,1.01,1.0,0.1,",  # out-of-range voltage, after a gap
            "2022-07-18T00:00:10Z,1.02,1.01,1.0,0.1,",
        ],
    )
    t = read_measurement_table(path)
    r = t.report
    assert r.rows_read == 9 and r.rows_usable == 6
    assert (r.unparsable_timestamps, r.duplicate_timestamps, r.out_of_order) == (1, 1, 1)
    assert (r.unparsable_cells, r.nan_cells, r.out_of_range_cells) == (1, 1, 2)
    assert r.naive_timestamps == 1
    assert r.rows_with_missing == 4
    assert (r.gaps, r.gap_seconds) == (1, 5.0)
    assert r.ignored_columns == ("note",)
    assert np.isnan(t.vm_pu["B03"].iloc[1]) and np.isnan(t.vm_pu["B01"].iloc[4])
    text = "\n".join(r.lines())
    assert "duplicate timestamp (dropped): 1" in text and "gaps: 1 (5 s missing)" in text
    assert r.as_dict()["ignored_columns"] == ["note"]


def test_parquet_with_typed_timestamps(tmp_path: Path) -> None:
    ts = pd.date_range("2022-07-18T00:00:00", periods=5, freq="1s", tz="Europe/Zurich")
    frame = pd.DataFrame(
        {"timestamp": ts, "vm_pu.B01": 1.02, "vm_pu.B03": [1.0, 1.01, np.nan, 1.0, 1.0]}
    )
    frame["p_kw.B03"] = np.arange(5.0)
    frame["q_kvar.B03"] = ["0.1", "0.2", "x", "0.4", "0.5"]  # strings in a parquet column
    path = tmp_path / "m.parquet"
    frame.to_parquet(path)
    t = read_measurement_table(path)
    assert t.timestamp[0] == pd.Timestamp("2022-07-17T22:00:00Z")
    assert t.report.nan_cells == 1 and t.report.unparsable_cells == 1
    naive = frame.assign(timestamp=ts.tz_localize(None))
    naive.to_parquet(path)
    assert read_measurement_table(path).report.naive_timestamps == 5


def test_fatal_problems_are_named(tmp_path: Path) -> None:
    with pytest.raises(InputDataError, match="no such file"):
        read_measurement_table(tmp_path / "missing.csv")
    no_ts = _write(tmp_path, ["time,vm_pu.B01", "2022-07-18T00:00:00Z,1.0"])
    with pytest.raises(InputDataError, match=r"no 'timestamp' column; columns found: time"):
        read_measurement_table(no_ts)
    no_vm = _write(tmp_path, ["timestamp,p_kw.B03", "2022-07-18T00:00:00Z,1.0"])
    with pytest.raises(InputDataError, match=r"no 'vm_pu\.<bus>' column"):
        read_measurement_table(no_vm)
    dup = _write(tmp_path, ["timestamp,vm_pu.B01,vm_pu.B01", "2022-07-18T00:00:00Z,1.0,1.0"])
    with pytest.raises(InputDataError, match=r"more than once: vm_pu\.B01"):
        read_measurement_table(dup)
    empty_bus = _write(tmp_path, ["timestamp,vm_pu.", "2022-07-18T00:00:00Z,1.0"])
    with pytest.raises(InputDataError, match="empty bus name"):
        read_measurement_table(empty_bus)
    garbage = _write(tmp_path, [HEADER, "x,1,1,1,1", "y,1,1,1,1", "2022-07-18T00:00:00Z,1,1,1,1"])
    with pytest.raises(InputDataError, match=r"fewer than two usable rows.*2 unparsable"):
        read_measurement_table(garbage)
    numeric = _write(tmp_path, ["timestamp,vm_pu.B01", "1658102400,1.0", "1658102401,1.0"])
    with pytest.raises(InputDataError, match="holds numbers"):
        read_measurement_table(numeric)
    with pytest.raises(ConfigError, match="unknown option"):
        read_measurement_table(numeric, sep=";")  # type: ignore[call-arg]
