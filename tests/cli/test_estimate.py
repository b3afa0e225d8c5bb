"""``voltsense estimate`` on the reference case and on generated defective files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from voltsense.cli.main import main

CASE = Path(__file__).resolve().parents[1] / "data" / "estimate"


def _model_frame(
    rows: int = 1500,
    seed: int = 0,
    buses: tuple[str, ...] = ("B03", "B05"),
    step_kw: float = 1.0,
) -> tuple[pd.DataFrame, np.ndarray]:
    """A clean 1-s table following the linear model (P, Q random walks of ``step_kw``-sized
    steps); returns it and Kp (out × inj)."""
    rng = np.random.default_rng(seed)
    n = len(buses)
    kp = 1e-3 * (np.eye(n) * 2.0 + 0.5)
    kq = 0.3 * kp
    p = np.cumsum(rng.normal(0, step_kw, size=(rows, n)), axis=0)
    q = np.cumsum(rng.normal(0, 0.5 * step_kw, size=(rows, n)), axis=0)
    v0 = 1.02 + np.cumsum(rng.normal(0, 2e-5, rows))
    v = 1.0 + p @ kp.T + q @ kq.T + (v0 - 1.02)[:, None] + rng.normal(0, 3e-5, (rows, n))
    frame = pd.DataFrame(
        {
            "timestamp": (
                pd.Timestamp("2022-07-18T08:00:00Z") + pd.to_timedelta(np.arange(rows), unit="s")
            ).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "vm_pu.B01": v0,
        }
    )
    for k, b in enumerate(buses):
        frame[f"vm_pu.{b}"] = v[:, k]
    for k, b in enumerate(buses):
        frame[f"p_kw.{b}"] = p[:, k]
        frame[f"q_kvar.{b}"] = q[:, k]
    return frame, kp


def _run(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(["estimate", *args, "--no-progress"])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_reference_case(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    expected = json.loads((CASE / "expected.json").read_text())
    out = tmp_path / "est"
    code, stdout, _ = _run(
        [str(CASE / "measurements.csv"), "--out", str(out), "--seed-hours", "0.2"], capsys
    )
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    report = summary["input"]
    for key in (
        "rows_read",
        "rows_usable",
        "unparsable_timestamps",
        "duplicate_timestamps",
        "out_of_order",
        "unparsable_cells",
        "nan_cells",
        "out_of_range_cells",
        "gaps",
        "gap_seconds",
        "ignored_columns",
    ):
        assert report[key] == expected[key], key
    assert summary["slack_bus"] == expected["slack_bus"]
    assert summary["output_buses"] == expected["output_buses"]
    assert "duplicate timestamp (dropped): 4" in stdout and "Kp[B03,B03]" in stdout

    frame = pd.read_parquet(out / "coefficients.parquet")
    assert list(frame.columns) == [
        "timestamp",
        "bus",
        "wrt_bus",
        "kind",
        "coef",
        "half_width",
        "identifiable",
    ]
    assert str(frame["timestamp"].dt.tz) == "UTC"
    last = frame[frame["timestamp"] == frame["timestamp"].max()].set_index(
        ["bus", "kind", "wrt_bus"]
    )
    truth = {
        "p": np.array(expected["kp_pu_per_kw"]),
        "q": np.array(expected["kq_pu_per_kvar"]),
    }
    buses = ["B03", "B05"]
    for kind, k in truth.items():
        for i, bus in enumerate(buses):
            for j, wrt in enumerate(buses):
                row = last.loc[(bus, kind, wrt)]
                assert abs(row["coef"] - k[i, j]) <= row["half_width"], (bus, kind, wrt)
                assert abs(row["coef"] - k[i, j]) <= 0.05 * k[i, j]
    # The slack coefficient is not checked: its regressor, the change of a *measured*
    # slack voltage, is dominated by measurement noise between tap steps (errors in
    # variables), which biases the estimate towards 0 (docs/estimation.md).
    assert set(last.xs("vm", level="kind").index.get_level_values("wrt_bus")) == {"B01"}
    assert (out / "coefficients.png").stat().st_size > 10_000


def test_generated_file_with_gaps_garbage_duplicates(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    frame, kp = _model_frame()
    frame = frame.astype(object)
    frame.loc[100, "vm_pu.B03"] = "garbage"
    frame.loc[200, "p_kw.B05"] = "NaN"
    frame.loc[300, "timestamp"] = "??"
    frame = pd.concat([frame.iloc[:500], frame.iloc[[499]], frame.iloc[600:]])  # gap + dup
    path = tmp_path / "m.csv"
    frame.to_csv(path, index=False)
    out = tmp_path / "est"
    code, stdout, _ = _run(
        [str(path), "--out", str(out), "--seed-hours", "0.1", "--format", "csv"], capsys
    )
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    r = summary["input"]
    assert (r["unparsable_cells"], r["nan_cells"], r["unparsable_timestamps"]) == (1, 1, 1)
    # The 100-s hole and the 1-s hole left by the dropped "??" row.
    assert (r["duplicate_timestamps"], r["gaps"], r["gap_seconds"]) == (1, 2, 101.0)
    coefs = pd.read_csv(out / "coefficients.csv")
    assert coefs["timestamp"].iloc[0].endswith("Z")
    assert set(coefs["kind"]) == {"p", "q", "vm"}
    # Reported every 30 s, but not in the 100-s gap (periods without samples).
    ts = pd.to_datetime(coefs["timestamp"]).drop_duplicates()
    assert (ts.diff().dropna() >= pd.Timedelta("30s")).all()
    assert (ts.diff().dropna() > pd.Timedelta("30s")).sum() == 1
    final = coefs[coefs["timestamp"] == coefs["timestamp"].max()]
    diag = final[(final["kind"] == "p") & (final["bus"] == final["wrt_bus"])]
    np.testing.assert_allclose(diag["coef"].to_numpy(), np.diag(kp), rtol=0.03)
    assert "gaps: 2 (101 s missing)" in stdout


def test_parquet_input_method_f_and_slack_choices(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    frame, _ = _model_frame(rows=900)
    path = tmp_path / "m.parquet"
    frame.to_parquet(path)
    out = tmp_path / "f"
    code, _, _ = _run(
        [str(path), "--out", str(out), "--method", "f", "--every", "1min", "--no-plots"], capsys
    )
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "f" and summary["options"]["every_s"] == 60.0
    assert 300 <= summary["seed"]["samples"] <= 450  # capped at half the data
    assert not (out / "coefficients.png").exists()
    # --slack none: every vm_pu bus is an output, no slack regressor.
    out2 = tmp_path / "none"
    code, _, _ = _run([str(path), "--out", str(out2), "--slack", "none", "--no-plots"], capsys)
    assert code == 0
    s2 = json.loads((out2 / "summary.json").read_text())
    assert s2["output_buses"] == ["B01", "B03", "B05"] and not s2["slack_regressor"]
    # The paper's variant: slack excluded from outputs, no slack regressor.
    out3 = tmp_path / "paper"
    code, _, _ = _run([str(path), "--out", str(out3), "--no-slack-regressor", "--no-plots"], capsys)
    s3 = json.loads((out3 / "summary.json").read_text())
    assert code == 0 and "vm_pu.B01" not in s3["features"] and s3["output_buses"] == ["B03", "B05"]


def test_constant_injection_is_not_estimated(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    frame, _ = _model_frame(rows=900)
    frame["q_kvar.B05"] = 0.0  # a P-only converter that reports q = 0
    path = tmp_path / "m.csv"
    frame.to_csv(path, index=False)
    out = tmp_path / "est"
    code, stdout, _ = _run([str(path), "--out", str(out), "--no-plots"], capsys)
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["not_estimated"] == ["q_kvar.B05"]
    assert "q_kvar.B05" not in summary["features"]
    assert "not estimated (no excitation): q_kvar.B05" in stdout


def test_errors_are_clear(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    frame, _ = _model_frame(rows=300)
    path = tmp_path / "m.csv"
    frame.to_csv(path, index=False)
    code, _, err = _run([str(path), "--out", str(tmp_path / "a"), "--slack", "B99"], capsys)
    assert code == 1 and "--slack B99: no column vm_pu.B99" in err and "B01, B03, B05" in err
    # Every vm_pu bus has injections and no --slack: ambiguous.
    amb = frame.drop(columns=["vm_pu.B01"])
    amb.to_csv(path, index=False)
    code, _, err = _run([str(path), "--out", str(tmp_path / "b")], capsys)
    assert code == 1 and "cannot choose the slack bus" in err
    # No vm_pu column.
    frame[["timestamp", "p_kw.B03"]].to_csv(path, index=False)
    code, _, err = _run([str(path), "--out", str(tmp_path / "c")], capsys)
    assert code == 1 and "no 'vm_pu.<bus>' column" in err
    # Nothing usable: every voltage is garbage.
    bad = frame.astype(object)
    bad[["vm_pu.B03", "vm_pu.B05"]] = "x"
    bad.to_csv(path, index=False)
    code, _, err = _run([str(path), "--out", str(tmp_path / "d")], capsys)
    assert code == 1 and "no usable sample pair" in err
    # Too short for a seed.
    frame.iloc[:12].to_csv(path, index=False)
    code, _, err = _run([str(path), "--out", str(tmp_path / "e")], capsys)
    assert code == 1 and "seed period" in err
    # Bad option values.
    frame.to_csv(path, index=False)
    code, _, err = _run([str(path), "--out", str(tmp_path / "f"), "--every", "often"], capsys)
    assert code == 1 and "--every 'often': not a duration" in err
    code, _, err = _run([str(path), "--out", str(tmp_path / "g"), "--forgetting", "0.9"], capsys)
    assert code == 1 and "--forgetting applies to --method f" in err
    code, _, err = _run([str(path), "--out", str(tmp_path / "h"), "--model-error", "1.5"], capsys)
    assert code == 1 and "--model-error 1.5: must lie in [0, 1)" in err


def test_help_lists_examples(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["estimate", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "voltsense estimate pmu.csv --out out/est" in text and "--seed-hours" in text


def test_p_mw_q_mvar_columns_are_converted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    """pandapower's units: p_mw/q_mvar columns give the same coefficients as p_kw/q_kvar."""
    frame, _ = _model_frame(rows=900)
    in_mw = frame.copy()
    for col in [c for c in frame.columns if c.startswith(("p_kw.", "q_kvar."))]:
        kind, bus = col.split(".", 1)
        in_mw = in_mw.rename(columns={col: f"{'p_mw' if kind == 'p_kw' else 'q_mvar'}.{bus}"})
        in_mw[f"{'p_mw' if kind == 'p_kw' else 'q_mvar'}.{bus}"] = frame[col] / 1000.0
    frame.to_csv(tmp_path / "kw.csv", index=False)
    in_mw.to_csv(tmp_path / "mw.csv", index=False)
    with caplog.at_level("WARNING"):
        for name in ("kw", "mw"):
            code, _, _ = _run(
                [str(tmp_path / f"{name}.csv"), "--out", str(tmp_path / name)], capsys
            )
            assert code == 0
    assert any("converted to kW/kvar" in r.getMessage() for r in caplog.records)
    assert not any("ignoring columns" in r.getMessage() for r in caplog.records)
    kw = pd.read_parquet(tmp_path / "kw" / "coefficients.parquet")
    mw = pd.read_parquet(tmp_path / "mw" / "coefficients.parquet")
    np.testing.assert_allclose(mw["coef"], kw["coef"], rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(mw["half_width"], kw["half_width"], rtol=1e-5, atol=1e-9)


def test_a_bus_in_kw_and_in_mw_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    frame, _ = _model_frame(rows=200)
    frame["p_mw.B03"] = frame["p_kw.B03"] / 1000.0
    frame.to_csv(tmp_path / "both.csv", index=False)
    code, _, err = _run([str(tmp_path / "both.csv"), "--out", str(tmp_path / "o")], capsys)
    assert code != 0
    assert "'B03' has both p_kw.<bus> and a MW/Mvar column" in err


def test_sf_decouples_by_default_and_reports_powers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """RLS-SF regresses on P/|v| as simulate does, and maps the coefficients back to powers
    at each snapshot: on data linear in the powers both bases recover Kp."""
    # steps of 0.1 kW: the voltages move about 1 % in the estimator's memory, as on a feeder
    # (the decoupled fit is mapped back to first order at each snapshot's operating point;
    # with 1-kW steps they move 9 % and the mapped Kp is 11 % low)
    frame, kp = _model_frame(rows=1200, seed=3, step_kw=0.1)
    path = tmp_path / "m.parquet"
    frame.to_parquet(path)
    diag = {}
    for flag in ("--decouple", "--no-decouple"):
        out = tmp_path / flag
        code, _, _ = _run(
            [str(path), "--out", str(out), "--method", "sf", flag, "--no-plots"], capsys
        )
        assert code == 0
        summary = json.loads((out / "summary.json").read_text())
        assert summary["options"]["decouple"] is (flag == "--decouple")
        coefs = pd.read_parquet(out / "coefficients.parquet")
        last = coefs[(coefs.timestamp == coefs.timestamp.max()) & (coefs.kind == "p")]
        diag[flag] = last[last.bus == last.wrt_bus].sort_values("bus")
    np.testing.assert_allclose(diag["--decouple"]["coef"].to_numpy(), np.diag(kp), rtol=0.03)
    np.testing.assert_allclose(
        diag["--decouple"]["coef"].to_numpy(), diag["--no-decouple"]["coef"].to_numpy(), rtol=0.03
    )
    default = tmp_path / "default"
    code, _, _ = _run([str(path), "--out", str(default), "--method", "sf", "--no-plots"], capsys)
    assert json.loads((default / "summary.json").read_text())["options"]["decouple"] is True
    # bc corrects the shared noise itself: decoupling it is refused, and off by default
    code, _, err = _run([str(path), "--out", str(tmp_path / "bc"), "--decouple"], capsys)
    assert code == 1 and "--decouple applies to --method sf|f" in err
    code, _, _ = _run([str(path), "--out", str(tmp_path / "bc2"), "--no-plots"], capsys)
    assert (
        json.loads((tmp_path / "bc2" / "summary.json").read_text())["options"]["decouple"] is False
    )
