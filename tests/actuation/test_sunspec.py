"""SunSpec Modbus TCP: the register map against pysunspec2's model definitions, a pysunspec2
scan and writes against our server, and our pymodbus client (timeouts, retries, counters)."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Coroutine
from typing import Any

import pytest
import sunspec2.modbus.client as ss_client
from sunspec2 import device as ss_device

from voltsense.actuation.base import Actuator, Delivery, Setpoint
from voltsense.actuation.sunspec import InverterRating, SunSpecInverterClient, SunSpecServer
from voltsense.actuation.sunspec_map import MODELS, decode_value, encode_value, layout
from voltsense.errors import ConfigError, ProtocolError

RATING = InverterRating(s_kva=27.0, pf_min=0.85, q_capable=True)


def run(coro: Coroutine[Any, Any, Any]) -> Any:
    return asyncio.run(asyncio.wait_for(coro, 30))


async def _server(
    rating: InverterRating = RATING, unit_id: int = 1
) -> tuple[SunSpecServer, list[Setpoint]]:
    got: list[Setpoint] = []
    server = SunSpecServer(plant="PV2", rating=rating, on_setpoint=got.append, unit_id=unit_id)
    await server.start("127.0.0.1", 0)
    return server, got


def _pysunspec(server: SunSpecServer, unit_id: int = 1) -> ss_client.SunSpecModbusClientDeviceTCP:
    host, port = server.address
    return ss_client.SunSpecModbusClientDeviceTCP(
        slave_id=unit_id, ipaddr=host, ipport=port, timeout=2
    )


# -- the map itself ------------------------------------------------------------------------
@pytest.mark.parametrize("model", MODELS, ids=lambda m: str(m.model_id))
def test_map_matches_the_sunspec_model_definitions(model: Any) -> None:
    """Names, order, types, sizes, scale-factor references and L as pysunspec2 defines them."""
    mdef = ss_device.get_model_def(model.model_id)
    points = mdef["group"]["points"]
    assert [p["name"] for p in points[:2]] == ["ID", "L"]
    theirs = [(p["name"], p["type"], p["size"], p.get("sf")) for p in points[2:]]
    mine = [(p.name, p.type, p.size, p.sf) for p in model.points]
    assert mine == theirs
    groups = mdef["group"].get("groups", [])
    rw = {p["name"] for p in points if p.get("access") == "RW"}
    # Writable points are a subset of those SunSpec defines as read-write.
    assert {p.name for p in model.points if p.writable} <= rw
    if not groups:  # models 1..123: no repeating groups
        assert model.curve == () and model.n_curves == 0
        assert model.length == sum(p["size"] for p in points[2:])
        return
    # models 126, 132: a curve group of SunSpec's 20 points that repeats to fill L (count 0);
    # voltsense exposes one
    (group,) = groups
    assert group["count"] == 0 and model.n_curves == 1
    theirs_curve = [(p["name"], p["type"], p["size"], p.get("sf")) for p in group["points"]]
    assert [(p.name, p.type, p.size, p.sf) for p in model.curve] == theirs_curve
    fixed = sum(p["size"] for p in points[2:])
    assert model.length == fixed + sum(p["size"] for p in group["points"])
    rw_curve = {p["name"] for p in group["points"] if p.get("access") == "RW"}
    assert {p.name for p in model.curve if p.writable} <= rw_curve


def test_value_encoding_round_trip() -> None:
    controls = layout(123)
    for name, value in (("OutPFSet", -850), ("VArWMaxPct", -10000), ("WMaxLimPct", 10000)):
        p = controls.point(name)
        assert decode_value(p, encode_value(p, value)) == value
    p = controls.point("VArPct_SF")
    assert encode_value(p, -2) == [0xFFFE]
    assert decode_value(p, [0x8000]) is None  # not implemented
    common = layout(1)
    assert (
        decode_value(common.point("Mn"), encode_value(common.point("Mn"), "voltsense"))
        == "voltsense"
    )


# -- pysunspec2 against our server -------------------------------------------------------------
@pytest.mark.live
@pytest.mark.timeout(30)
def test_pysunspec2_scans_the_server_and_reads_every_model() -> None:
    async def main() -> None:
        server, _ = await _server()
        server.update_measurements(p_kw=12.34, q_kvar=-2.5, vm_pu=1.03, f_hz=50.02)

        def scan() -> dict[str, Any]:
            d = _pysunspec(server)
            d.scan()
            out = {
                "models": [m for m in d.models if isinstance(m, int)],
                "errors": {m: d.models[m][0].error_info for m in d.models if isinstance(m, int)},
                "lengths": {m: d.models[m][0].model_len for m in d.models if isinstance(m, int)},
                "Mn": d.common[0].Mn.value,
                "SN": d.common[0].SN.value,
                "W": d.inverter_three_phase[0].W.cvalue,
                "VAr": d.inverter_three_phase[0].VAr.cvalue,
                "PhVphA": d.inverter_three_phase[0].PhVphA.cvalue,
                "Hz": d.inverter_three_phase[0].Hz.cvalue,
                "St": d.inverter_three_phase[0].St.value,
                "WRtg": d.nameplate[0].WRtg.cvalue,
                "WMax": d.settings[0].WMax.cvalue,
                "VArMaxQ1": d.settings[0].VArMaxQ1.cvalue,
                "WMaxLimPct": d.controls[0].WMaxLimPct.cvalue,
                "WMaxLim_Ena": d.controls[0].WMaxLim_Ena.value,
            }
            d.close()
            return out

        info = await asyncio.to_thread(scan)
        await server.close()
        assert info["models"] == [1, 103, 120, 121, 123, 126, 132]
        assert all(e == "" for e in info["errors"].values()), info["errors"]
        assert info["lengths"] == {1: 66, 103: 50, 120: 26, 121: 30, 123: 24, 126: 64, 132: 64}
        assert (info["Mn"], info["SN"]) == ("voltsense", "PV2")
        assert info["W"] == pytest.approx(12340.0)
        assert info["VAr"] == pytest.approx(-2500.0)
        assert info["PhVphA"] == pytest.approx(1.03 * 400 / math.sqrt(3), abs=0.05)
        assert info["Hz"] == pytest.approx(50.02)
        assert info["St"] == 4  # MPPT
        assert info["WRtg"] == pytest.approx(27000.0)
        assert info["WMax"] == pytest.approx(27000.0)
        assert info["VArMaxQ1"] == pytest.approx(27000.0 * math.sqrt(1 - 0.85**2), abs=1.0)
        assert info["WMaxLimPct"] == pytest.approx(100.0)
        assert info["WMaxLim_Ena"] == 0

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
def test_pysunspec2_writes_controls_and_the_callback_sees_scaled_setpoints() -> None:
    async def main() -> None:
        server, got = await _server()

        def write() -> None:
            d = _pysunspec(server)
            d.scan()
            c = d.controls[0]
            c.WMaxLimPct.cvalue = 37.5
            c.WMaxLim_Ena.value = 1
            c.WMaxLimPct_RvrtTms.value = 60
            c.VArWMaxPct.cvalue = -12.25
            c.VArPct_Mod.value = 1
            c.VArPct_Ena.value = 1
            c.write()
            d.close()

        await asyncio.to_thread(write)
        last = got[-1]
        assert last.p_kw == pytest.approx(0.375 * 27.0)
        assert last.q_kvar == pytest.approx(-0.1225 * 27.0)
        assert last.valid_until is not None
        assert server.setpoint == last
        assert server.counters["setpoints_rejected"] == 0
        server.update_measurements(p_kw=10.0, q_kvar=-3.3)
        assert server.counters["setpoints_accepted"] >= 1

        def read_state() -> int:
            d = _pysunspec(server)
            d.scan()
            st = int(d.inverter_three_phase[0].St.value)
            d.close()
            return st

        assert await asyncio.to_thread(read_state) == 5  # THROTTLED
        await server.close()

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
@pytest.mark.parametrize(
    ("model", "point", "value", "reason"),
    [
        ("controls", "WMaxLimPct", 15000, "out_of_range"),  # 150 %, with WMaxLim_Ena = 1 below
        ("controls", "WMaxLim_Ena", 2, "out_of_range"),
        ("controls", "OutPFSet_Ena", 1, "unsupported"),
        ("controls", "VArPct_Mod", 3, "unsupported"),
        ("settings", "WMax", 1000, "readonly"),
        ("controls", "WMaxLimPct_SF", 0, "readonly"),
        ("common", "DA", 5, "readonly"),
    ],
)
def test_bad_writes_are_refused_counted_and_never_applied(
    model: str, point: str, value: int, reason: str
) -> None:
    async def main() -> None:
        server, got = await _server()

        def write() -> str:
            d = _pysunspec(server)
            d.scan()
            m = getattr(d, model)[0]
            getattr(m, point).value = value
            if point == "WMaxLimPct":
                m.WMaxLim_Ena.value = 1
            if point == "VArPct_Mod":
                m.VArPct_Ena.value = 1
            try:
                m.write()
            except Exception as exc:  # pysunspec2 raises on a Modbus exception response
                return str(exc)
            finally:
                d.close()
            return ""

        error = await asyncio.to_thread(write)
        assert error, "the server accepted a bad write"
        assert server.counters[f"rejected_{reason}"] >= 1
        assert all(sp.p_kw == math.inf for sp in got)  # nothing but defaults applied
        assert server.setpoint.p_kw == math.inf
        await server.close()

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
def test_p_only_inverter_refuses_reactive_power() -> None:
    async def main() -> None:
        server, got = await _server(InverterRating(s_kva=21.0, q_capable=False))
        client = SunSpecInverterClient(*server.address, plant="PV2", timeout_s=0.5, retries=0)
        d = await client.write_setpoint(Setpoint("PV2", 5.0, 1.0))
        assert d.status == "failed" and "exception 3" in (d.error or "")
        assert server.counters["rejected_unsupported"] == 1 and got == []
        d = await client.write_setpoint(Setpoint("PV2", 5.0, 0.0))
        assert d.status == "acked" and got[-1].p_kw == pytest.approx(5.0, abs=21.0 * 1e-4)
        await client.close()
        await server.close()

    run(main())


# -- our client ---------------------------------------------------------------------------------
@pytest.mark.live
@pytest.mark.timeout(30)
def test_client_writes_setpoints_that_pysunspec2_reads_back() -> None:
    async def main() -> None:
        server, got = await _server()
        deliveries: list[Delivery] = []
        client = SunSpecInverterClient(
            *server.address, plant="PV2", timeout_s=0.5, retries=1, on_delivery=deliveries.append
        )
        assert isinstance(client, Actuator)
        info = await client.connect()
        assert info.w_max_w == pytest.approx(27000.0)
        assert [m[0] for m in info.models] == [1, 103, 120, 121, 123, 126, 132]
        import time

        d = await client.write_setpoint(Setpoint("PV2", 9.87, -4.321, valid_until=time.time() + 90))
        assert d.status == "acked" and d.attempts == 1
        assert got[-1].p_kw == pytest.approx(9.87, abs=27.0 * 1e-4)  # 0.01 % of WMax
        assert got[-1].q_kvar == pytest.approx(-4.321, abs=27.0 * 1e-4)
        assert got[-1].valid_until == pytest.approx(time.time() + 90, abs=2)

        def read_back() -> dict[str, float]:
            dev = _pysunspec(server)
            dev.scan()
            c = dev.controls[0]
            out = {
                "WMaxLimPct": c.WMaxLimPct.cvalue,
                "WMaxLim_Ena": c.WMaxLim_Ena.value,
                "VArWMaxPct": c.VArWMaxPct.cvalue,
                "VArPct_Ena": c.VArPct_Ena.value,
                "VArPct_Mod": c.VArPct_Mod.value,
                "RvrtTms": c.WMaxLimPct_RvrtTms.value,
            }
            dev.close()
            return out

        regs = await asyncio.to_thread(read_back)
        assert regs["WMaxLimPct"] == pytest.approx(100 * 9.87 / 27.0, abs=0.006)
        assert regs["VArWMaxPct"] == pytest.approx(-100 * 4.321 / 27.0, abs=0.006)
        assert (regs["WMaxLim_Ena"], regs["VArPct_Ena"], regs["VArPct_Mod"]) == (1, 1, 1)
        assert 89 <= regs["RvrtTms"] <= 90

        # no cap: the limit is disabled
        d = await client.write_setpoint(Setpoint("PV2", math.inf, 0.0))
        assert d.status == "acked" and got[-1].p_kw == math.inf
        # the Actuator interface: background writes, latest wins
        client.send([Setpoint("PV2", 1.0), Setpoint("PV1", 1.0)])
        client.send([Setpoint("PV2", 2.0)])
        client.send([Setpoint("PV2", 3.0)])
        await client.drain()
        assert got[-1].p_kw == pytest.approx(3.0, abs=0.01)
        statuses = sorted((dl.setpoint.p_kw, dl.status) for dl in deliveries[-3:])
        assert statuses == [(1.0, "acked"), (2.0, "superseded"), (3.0, "acked")]
        c = client.counters
        assert c["unknown_plant"] == 1 and c["setpoints_superseded"] == 1
        assert c["setpoints_acked"] == 4 and c["setpoints_failed"] == 0
        await client.close()
        await server.close()

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
def test_client_times_out_and_retries_against_a_mute_device() -> None:
    async def main() -> None:
        async def mute(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            await reader.read(1 << 16)  # accept, read, never answer
            await asyncio.sleep(10)

        mute_server = await asyncio.start_server(mute, "127.0.0.1", 0)
        host, port = mute_server.sockets[0].getsockname()[:2]
        client = SunSpecInverterClient(host, port, plant="PV2", timeout_s=0.1, retries=2)
        d = await client.write_setpoint(Setpoint("PV2", 5.0))
        assert d.status == "failed" and d.attempts == 3
        c = client.counters
        assert c["retries"] == 2 and c["timeouts"] >= 3 and c["setpoints_failed"] == 1
        await client.close()
        mute_server.close()

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
def test_client_recovers_when_the_inverter_comes_back() -> None:
    async def main() -> None:
        server, got = await _server()
        host, port = server.address
        client = SunSpecInverterClient(host, port, plant="PV2", timeout_s=0.2, retries=0)
        assert (await client.write_setpoint(Setpoint("PV2", 5.0))).status == "acked"
        await server.close()
        assert (await client.write_setpoint(Setpoint("PV2", 6.0))).status == "failed"
        server2 = SunSpecServer(plant="PV2", rating=RATING, on_setpoint=got.append)
        await server2.start(host, port)
        d = await client.write_setpoint(Setpoint("PV2", 7.0))
        assert d.status == "acked" and got[-1].p_kw == pytest.approx(7.0, abs=0.01)
        assert client.counters["reconnects"] >= 2
        await client.close()
        await server2.close()

    run(main())


@pytest.mark.live
@pytest.mark.timeout(30)
def test_wrong_unit_id_gets_an_exception_and_a_count() -> None:
    async def main() -> None:
        server, _ = await _server(unit_id=3)
        client = SunSpecInverterClient(
            *server.address, plant="PV2", unit_id=4, timeout_s=0.3, retries=0
        )
        with pytest.raises(ProtocolError, match="SunS"):
            await client.connect()
        assert server.counters["rejected_wrong_unit"] >= 1
        await client.close()
        await server.close()

    run(main())


def test_options_are_checked() -> None:
    with pytest.raises(ConfigError):
        InverterRating(s_kva=-1.0)
    with pytest.raises(ConfigError):
        SunSpecServer(plant="PV2", rating=RATING, on_setpoint=print, unit_id=0)
    with pytest.raises(ConfigError) as info:
        SunSpecInverterClient("127.0.0.1", 502, plant="PV2", unit_id=300, timeout_s=0, retries=-1)
    assert len(info.value.problems) == 3
    with pytest.raises(TypeError):
        SunSpecInverterClient("127.0.0.1", 502, plant="PV2", timeout=1.0)  # type: ignore[call-arg]

    async def bind() -> None:
        s = SunSpecServer(plant="PV2", rating=RATING, on_setpoint=print)
        with pytest.raises(ConfigError, match="non-loopback"):
            await s.start("0.0.0.0", 0)

    run(bind())
