"""The local safety net on SunSpec: models 132 (volt-watt) and 126 (volt-var).

The curves voltsense derives from ``SafetyNetCurves``, our client writing, enabling and
verifying them against our server (read back by pysunspec2 too), the server refusing bad
curves, an inverter without the models, failures that are retried and counted, and the
emulated inverter's response (the curve can only lower the central setpoint).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Coroutine
from typing import Any

import numpy as np
import pytest
import sunspec2.modbus.client as ss_client

from voltsense.actuation import sunspec as sunspec_module
from voltsense.actuation.base import Setpoint
from voltsense.actuation.sunspec import InverterRating, SunSpecInverterClient, SunSpecServer
from voltsense.actuation.sunspec_curves import (
    CurvePoints,
    CurveUnsupportedError,
    CurveWriteError,
    WrittenCurves,
    curve_problems,
    volt_var_curve,
    volt_watt_curve,
)
from voltsense.actuation.sunspec_map import (
    BASE_ADDRESS,
    MODELS,
    VOLT_VAR,
    VOLT_WATT,
    encode_value,
)
from voltsense.control.safety_net import SafetyNet, SafetyNetCurves
from voltsense.errors import ConfigError

RATING = InverterRating(s_kva=27.0, pf_min=0.85, q_capable=True)
CURVES = SafetyNetCurves.above(1.04, offset_pu=0.0005, width_pu=0.004, q_share=0.44)


def run(coro: Coroutine[Any, Any, Any]) -> Any:
    return asyncio.run(asyncio.wait_for(coro, 30))


async def _server(rating: InverterRating = RATING) -> SunSpecServer:
    server = SunSpecServer(plant="PV2", rating=rating, on_setpoint=lambda sp: None)
    await server.start("127.0.0.1", 0)
    return server


def _client(server: SunSpecServer, **kw: Any) -> SunSpecInverterClient:
    kw.setdefault("timeout_s", 0.5)
    kw.setdefault("retries", 1)
    return SunSpecInverterClient(*server.address, plant="PV2", **kw)


# -- the curves voltsense writes ---------------------------------------------------------------
def test_points_of_the_written_curves() -> None:
    vw = volt_watt_curve(CURVES)
    assert (vw.model_id, vw.dept_ref) == (132, 2)  # % of the available power
    assert vw.v_pct == pytest.approx((104.05, 104.45)) and vw.y_pct == (100.0, 0.0)
    vv = volt_var_curve(CURVES, s_kva=27.0, w_max_w=27000.0, var_max_var=14223.0)
    assert (vv.model_id, vv.dept_ref) == (126, 1)  # % of WMax, like VArWMaxPct
    assert vv.v_pct == pytest.approx((104.05, 104.45))
    assert vv.y_pct == pytest.approx((100 * 14223 / 27000, -44.0))
    # flat beyond its ends, linear between
    assert vw.at([90.0, 104.05, 104.25, 104.45, 120.0]) == pytest.approx([100, 100, 50, 0, 0])
    with pytest.raises(ConfigError, match="increase strictly"):
        CurvePoints(132, 2, (104.0, 104.0), (100.0, 0.0))
    with pytest.raises(ConfigError, match="dept_ref"):
        CurvePoints(126, 3, (104.0, 105.0), (0.0, -44.0))


def test_written_curves_only_lower_the_central_setpoint_and_where_they_differ() -> None:
    """The emulated SunSpec inverter: ``min(p_set, f(V)·p_avail)``, ``min(q_set, q_vv(V))``.

    It never delivers more than the central setpoint; it equals simulation's
    ``f(V)·min(p_set, p_avail)`` at and below V1, at and above V2 and wherever the central
    setpoint does not curtail, and lowers less than it in between while it curtails.
    """
    s_kva, q_max = np.array([27.0, 20.0]), np.array([14.2, 0.0])
    q_capable = np.array([True, False])
    vv = volt_var_curve(CURVES, s_kva=27.0, w_max_w=27000.0, var_max_var=14200.0)
    vw = volt_watt_curve(CURVES)
    written = WrittenCurves(
        volt_watt=[vw, vw], volt_var=[vv, None], s_kva=s_kva, q_max_kvar=q_max, q_capable=q_capable
    )
    sim = SafetyNet(CURVES, s_kva=s_kva, q_capable=q_capable)
    rng = np.random.default_rng(7)
    n = 2000
    v = rng.uniform(1.03, 1.05, (n, 2))
    avail = rng.uniform(0.0, 1.0, (n, 2)) * s_kva
    p_set = np.where(rng.random((n, 2)) < 0.3, np.inf, rng.uniform(0.0, 1.2, (n, 2)) * s_kva)
    q_set = rng.uniform(-1.0, 1.0, (n, 2)) * q_max
    p, q = written.limits(v, p_set, q_set, avail)
    allowed = np.minimum(np.minimum(p_set, avail), s_kva)
    assert np.all(p <= allowed + 1e-12) and np.all(p >= 0.0)
    assert np.all(q <= q_set + 1e-12)
    p_sim, q_sim = sim.limits(v, p_set, q_set, avail)
    below, above = v <= CURVES.v1_pu, v >= CURVES.v2_pu
    assert np.allclose(p[below], allowed[below]) and np.allclose(q[below], q_set[below])
    assert np.allclose(p[above], 0.0)
    hi = above[:, 0]
    assert np.allclose(q[hi, 0], np.minimum(q_set[hi, 0], -0.44 * 27.0))
    assert np.allclose(q[:, 1], q_set[:, 1])  # P-only: no volt-var
    no_curtailment = p_set >= avail
    assert np.allclose(p[no_curtailment], p_sim[no_curtailment], atol=1e-9)
    assert np.all(p >= p_sim - 1e-9)  # weaker in between while the central setpoint curtails
    between = ~below & ~above & ~no_curtailment & (avail > 1.0)
    assert np.any(p[between] > p_sim[between] + 0.1)
    assert written.acts([[1.0401, 1.0]]).tolist() == [False]
    assert written.acts([[1.0406, 1.0]]).tolist() == [True]
    assert np.all(q_sim <= q_set + 1e-12)


# -- client and server ---------------------------------------------------------------------------
@pytest.mark.live
@pytest.mark.timeout(30)
def test_client_writes_enables_and_verifies_the_curves_pysunspec2_reads_them() -> None:
    async def main() -> None:
        server = await _server()
        assert server.curves == {}
        client = _client(server)
        result = await client.write_curves(CURVES, s_kva=27.0)
        assert result.status == "written", result.error
        result.raise_for_status()
        assert set(result.curves) == {126, 132}
        assert result.curves[132].v_pct == pytest.approx((104.05, 104.45))
        assert server.curves == result.curves  # what the inverter applies is what was verified
        assert client.counters["curves_written"] == 1

        def read() -> dict[str, Any]:
            host, port = server.address
            d = ss_client.SunSpecModbusClientDeviceTCP(
                slave_id=1, ipaddr=host, ipport=port, timeout=2
            )
            d.scan()
            vw, vv = d.volt_watt[0], d.volt_var[0]
            out = {
                "vw": (vw.ModEna.value, vw.ActCrv.value, vw.NCrv.value, vw.NPt.value),
                "vw_curve": (
                    vw.curve[0].ActPt.value,
                    vw.curve[0].DeptRef.value,
                    vw.curve[0].V1.cvalue,
                    vw.curve[0].W1.cvalue,
                    vw.curve[0].V2.cvalue,
                    vw.curve[0].W2.cvalue,
                ),
                "vv_curve": (
                    vv.ModEna.value,
                    vv.curve[0].DeptRef.value,
                    vv.curve[0].V2.cvalue,
                    vv.curve[0].VAr2.cvalue,
                ),
                "rvrt": vw.RvrtTms.value,
            }
            d.close()
            return out

        got = await asyncio.to_thread(read)
        assert got["vw"] == (1, 1, 1, 4)
        assert got["vw_curve"] == pytest.approx((2, 2, 104.05, 100.0, 104.45, 0.0))
        assert got["vv_curve"] == pytest.approx((1, 1, 104.45, -44.0))
        assert got["rvrt"] == 0  # the curve outlives a loss of communication
        # setpoints still go through model 123 beside the curves
        assert (await client.write_setpoint(Setpoint("PV2", 5.0))).status == "acked"
        # volt_var = false disables model 126; None disables both
        result = await client.write_curves(
            SafetyNetCurves.above(1.04, offset_pu=0.001, width_pu=0.01, volt_var=False)
        )
        assert result.status == "written" and set(server.curves) == {132}
        assert server.curves[132].v_pct == pytest.approx((104.1, 105.1))
        assert "volt_var" in result.skipped[126]
        assert (await client.write_curves(None)).status == "written"
        assert server.curves == {}
        await client.close()
        await server.close()

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
def test_p_only_plant_gets_volt_watt_and_refuses_volt_var() -> None:
    async def main() -> None:
        server = await _server(InverterRating(s_kva=20.0, q_capable=False))
        client = _client(server, reactive=False)
        result = await client.write_curves(CURVES)
        assert result.status == "written" and set(server.curves) == {132}
        assert "reactive" in result.skipped[126]
        # a volt-var write anyway is refused
        await client.connect()
        address = server._image.start[126] + VOLT_VAR.offset("ActCrv")
        assert client._info is not None
        with pytest.raises(Exception, match="exception"):
            await client._request("write", address, [1, 1, 0, 0, 0])
        assert server.counters["rejected_readonly"] == 1
        await client.close()
        await server.close()

    run(main())


def _curve_regs(model: Any, *, n: int, dept: int, points: list[tuple[int, int]]) -> list[int]:
    regs = [0, 0] + [0] * model.length
    for off, p in model.slots():
        regs[off : off + p.size] = encode_value(p, None)

    def put(name: str, value: int, curve: int | None = None) -> None:
        p, off = model.point(name, curve), model.offset(name, curve)
        regs[off : off + p.size] = encode_value(p, value)

    for name, value in (("ActCrv", 1), ("ModEna", 1), ("NCrv", 1), ("NPt", 4)):
        put(name, value)
    put("V_SF", -2)
    put("DeptRef_SF", -2)
    put("ActPt", n, 1)
    put("DeptRef", dept, 1)
    y = "W" if model is VOLT_WATT else "VAr"
    for k, (v, w) in enumerate(points, start=1):
        put(f"V{k}", v, 1)
        put(f"{y}{k}", w, 1)
    return regs


@pytest.mark.parametrize(
    ("model", "n", "dept", "points", "reason", "match"),
    [
        (VOLT_WATT, 2, 2, [(10405, 10000), (10405, 0)], "out_of_range", "must increase"),
        (VOLT_WATT, 2, 2, [(10405, 12000), (10445, 0)], "out_of_range", "W1=120"),
        (VOLT_WATT, 2, 2, [(10405, 10000), (10445, -100)], "out_of_range", "W2=-1"),
        (VOLT_WATT, 5, 2, [(10405, 10000), (10445, 0)], "out_of_range", "ActPt=5"),
        (VOLT_WATT, 2, 3, [(10405, 10000), (10445, 0)], "out_of_range", "DeptRef=3"),
        (VOLT_VAR, 2, 3, [(10405, 5000), (10445, -4400)], "unsupported", "DeptRef=3"),
        (VOLT_VAR, 0, 1, [], "out_of_range", "no points"),
    ],
)
def test_curve_problems(
    model: Any, n: int, dept: int, points: list[tuple[int, int]], reason: str, match: str
) -> None:
    problems = curve_problems(model, _curve_regs(model, n=n, dept=dept, points=points))
    assert problems and problems[0][0] == reason
    assert match in "; ".join(d for _, d in problems)
    good = _curve_regs(model, n=2, dept=1, points=[(10405, 5000), (10445, 0)])
    assert curve_problems(model, good) == []


@pytest.mark.live
@pytest.mark.timeout(30)
def test_bad_curve_writes_are_refused_counted_and_never_applied() -> None:
    async def main() -> None:
        server = await _server()
        client = _client(server)
        assert (await client.write_curves(CURVES, s_kva=27.0)).status == "written"
        before = server.curves
        start = server._image.start[132]
        bad = [
            # voltages not increasing
            (start + VOLT_WATT.offset("V2", 1), [10400]),
            # more than 100 % of the available power
            (start + VOLT_WATT.offset("W1", 1), [12000]),
            # NCrv and NPt are read-only, as is the write spanning them
            (start + VOLT_WATT.offset("NCrv"), [2]),
            (start + VOLT_WATT.offset("ActCrv"), [1] * 12),
            # ModEna bits other than "enabled"
            (start + VOLT_WATT.offset("ModEna"), [3]),
        ]
        for address, values in bad:
            with pytest.raises(Exception, match="exception"):
                await client._request("write", address, values)
        c = server.counters
        assert c["rejected_out_of_range"] == 3 and c["rejected_readonly"] == 2
        assert server.curves == before
        await client.close()
        await server.close()

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
def test_an_inverter_without_the_curve_models_is_reported_and_control_goes_on(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    legacy = tuple(m for m in MODELS if m.model_id not in (126, 132))
    monkeypatch.setattr(sunspec_module, "MODELS", legacy)

    async def main() -> None:
        server = await _server()
        client = _client(server)
        result = await client.write_curves(CURVES, s_kva=27.0)
        assert result.status == "unsupported" and "no model 132" in result.error
        assert result.curves == {}
        with pytest.raises(CurveUnsupportedError, match="PV2"):
            result.raise_for_status()
        assert client.counters["curves_unsupported"] == 1
        assert (await client.write_setpoint(Setpoint("PV2", 5.0))).status == "acked"
        await client.close()
        await server.close()

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
def test_a_curve_that_reads_back_different_is_retried_then_failed() -> None:
    async def main() -> None:
        server = await _server()
        calls: list[int] = []

        def forgetful(model: Any, first: int, values: Any) -> None:
            calls.append(first)  # accepted, never stored: the read-back differs

        server._apply_curve_write = forgetful  # type: ignore[method-assign]
        client = _client(server, retries=2)
        result = await client.write_curves(CURVES, s_kva=27.0)
        assert result.status == "failed" and result.attempts == 3
        assert "read back" in result.error
        with pytest.raises(CurveWriteError):
            result.raise_for_status()
        c = client.counters
        assert c["curve_mismatches"] == 3 and c["retries"] == 2 and c["curves_failed"] == 1
        assert len(calls) == 6  # points and header, three times
        await client.close()
        await server.close()

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
def test_a_mute_inverter_fails_after_bounded_retries() -> None:
    async def main() -> None:
        async def mute(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            await reader.read(1 << 16)
            await asyncio.sleep(10)

        mute_server = await asyncio.start_server(mute, "127.0.0.1", 0)
        host, port = mute_server.sockets[0].getsockname()[:2]
        client = SunSpecInverterClient(host, port, plant="PV2", timeout_s=0.1, retries=2)
        result = await client.write_curves(CURVES)
        assert result.status == "failed" and result.attempts == 3
        assert client.counters["curves_failed"] == 1 and client.counters["retries"] == 2
        await client.close()
        mute_server.close()

    run(main())


def test_server_address_of_curves_is_inside_the_map() -> None:
    server = SunSpecServer(plant="PV2", rating=RATING, on_setpoint=lambda sp: None)
    img = server._image
    assert img.start[126] < img.start[132] < img.end_address
    assert img.start[132] + 2 + VOLT_WATT.length == img.end_address
    assert img.regs[img.start[132] - BASE_ADDRESS] == 132
    assert math.isclose(VOLT_WATT.length, 64)
