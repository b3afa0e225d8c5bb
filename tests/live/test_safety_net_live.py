"""Live on loopback: ``run`` writes the safety net to the SunSpec inverter, and it holds.

The site's ``[safety_net]`` (validated like the scenario's ``[control.safety_net]``) sets
the curves; ``run`` writes them to PV2's SunSpec inverter at start, reads them back and
logs them, and logs that PV1 (UDP) gets none. After the run stops (the central setpoints
are stale from then on) a slack step pushes the twin above the curve's first breakpoint:
the emulated inverter lowers PV2 along the written curve, so the voltage at its bus stays
between V1 and V2 where, without the curve, it would have gone well beyond V2.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from voltsense.actuation.simulated import deliver_injection
from voltsense.actuation.sunspec import SunSpecInverterClient
from voltsense.errors import ConfigError
from voltsense.live.emulator import Emulator
from voltsense.live.log import RunLog
from voltsense.live.runner import Runner
from voltsense.live.site import load_site, parse_site
from voltsense.scenario.config import SafetyNetSettings
from voltsense.scenario.day import with_pv

from .conftest import setup_with_twin_seed
from .test_live_inprocess import WINDOW, free_ports, prepared, site_text

PERIOD_S = 4
WIDTH_PU = 0.006  # the site's, not the scenario's default (0.004)


def _minimal(**tables: Any) -> dict[str, Any]:
    return {"pmu": [{"bus": "B01", "port": 27001, "idcode": 1}], **tables}


def test_site_safety_net_keys_default_to_the_scenario_and_are_checked() -> None:
    site = parse_site(_minimal())
    assert site.safety_net == {}
    assert site.safety_net_settings() == SafetyNetSettings()
    scenario = SafetyNetSettings(enabled=False, width_pu=0.01)
    assert site.safety_net_settings(scenario) == scenario  # nothing given: the scenario's
    site = parse_site(_minimal(safety_net={"offset_pu": 0.001, "volt_var": False}))
    assert site.safety_net == {"offset_pu": 0.001, "volt_var": False}
    assert site.safety_net_settings(scenario) == SafetyNetSettings(
        enabled=False, offset_pu=0.001, width_pu=0.01, volt_var=False
    )
    with pytest.raises(ConfigError) as err:
        parse_site(
            _minimal(
                safety_net={
                    "enabled": "yes",
                    "offset_pu": -0.001,
                    "width_pu": 0,
                    "q_share": 1.5,
                    "v1_pu": 1.04,
                }
            )
        )
    problems = err.value.problems
    expected = {
        "safety_net.enabled": "expected true or false",
        "safety_net.offset_pu": "allowed: [0, 0.1]",
        "safety_net.width_pu": "allowed: (0, 0.2]",
        "safety_net.q_share": "allowed: [0, 1]",
        "safety_net.v1_pu": "allowed: enabled, offset_pu, width_pu, volt_var, q_share",
    }
    for key, text in expected.items():
        assert any(p.startswith(f"{key}:") and text in p for p in problems), (key, problems)
    with pytest.raises(ConfigError, match=r"safety_net: expected a table"):
        parse_site(_minimal(safety_net=3))


async def _run(prep: Any, site: Any) -> dict[str, Any]:
    emulator = Emulator(prep, site, start_s=43200 + 60)
    # the twin's sun, not the wall clock's (at night the PV model would forecast no power)
    runner = Runner(
        setup_with_twin_seed(prep, site), site, stale_after_s=3.0, sun_clock=emulator.sun_time
    )
    flow = prep.network.power_flow
    step = {"pu": 0.0}

    def stepped(p: Any, q: Any, *, vm_slack_pu: Any, **kwargs: Any) -> Any:
        return flow(p, q, vm_slack_pu=vm_slack_pu + step["pu"], **kwargs)

    prep.network.power_flow = stepped
    out: dict[str, Any] = {}
    try:
        async with emulator:
            out["counters"] = await runner.run(duration_s=2.5 * PERIOD_S)
            # the run has stopped: the setpoints in force are stale from now on
            server = emulator._sunspec["PV2"]
            out["curves"] = server.curves
            host, port = server.address
            reader = SunSpecInverterClient(host, port, plant="PV2", timeout_s=0.5)
            out["read_back"] = await _read_curve(reader)
            await reader.close()
            out.update(_excursion(emulator, prep, step))
            out["emulator"] = emulator.counters
    finally:
        del prep.network.power_flow
    return out


async def _read_curve(client: SunSpecInverterClient) -> dict[int, tuple[float, ...]]:
    """Model 132's and 126's curve 1 as an independent client reads them."""
    from voltsense.actuation.sunspec_curves import decode_curve
    from voltsense.actuation.sunspec_map import VOLT_VAR, VOLT_WATT

    info = await client.connect()
    out = {}
    for model in (VOLT_WATT, VOLT_VAR):
        entry = next(m for m in info.models if m[0] == model.model_id)
        curve = decode_curve(model, await client._read_model(entry))
        assert curve is not None, f"model {model.model_id} is not enabled"
        out[model.model_id] = (*curve.v_pct, *curve.y_pct)
    return out


def _excursion(emulator: Emulator, prep: Any, step: dict[str, float]) -> dict[str, Any]:
    """A slack step sized to put PV2's bus 8 mV above V1 without the curve; the twin's
    second with the curve, and the same second without it."""
    day = prep.inputs.day
    j = [p.name for p in prep.plants].index("PV2")
    bus = emulator._plant_bus
    soc = emulator.clock() // 1_000_000_000 + 5
    pos = emulator.twin_clock.position(soc)
    caps = emulator.actuator.setpoints(now=float(soc))
    p_mpp = np.asarray(day.p_mpp_kw[pos], dtype=float)
    plants = prep.plants

    def without_curve(extra_pu: float) -> tuple[float, Any]:
        out = deliver_injection(
            caps.p_kw,
            caps.q_kvar,
            p_mpp,
            s_kva=np.array([p.s_kva for p in plants]),
            pf_min=np.array([p.pf_min for p in plants]),
            q_capable=np.array([p.q_control for p in plants]),
        )
        p, q = with_pv(
            day.p_kw[pos],
            day.q_kvar[pos],
            p_pv_kw=out.p_kw,
            q_pv_kvar=out.q_kvar,
            bus_index=prep.inputs.plant_bus_index,
        )
        step["pu"] = extra_pu
        res = prep.network.power_flow(p, q, vm_slack_pu=float(day.vm_slack_pu[pos]))
        return float(np.asarray(res.vm_pu)[bus[j]]), out

    v0, _ = without_curve(0.0)
    v1 = prep.scenario.control.v_max_pu + 0.0005
    v_free, free = without_curve(v1 + 0.008 - v0)
    st = emulator.state(soc)  # the step stays on: the twin's second under the curve
    return {
        "v1_pu": v1,
        "v_free_pu": v_free,
        "p_free_kw": float(free.p_kw[j]),
        "v_curve_pu": float(st.vm_pu[bus[j]]),
        "p_curve_kw": float(st.p_pv_kw[j]),
        "p_cap_kw": float(caps.p_kw[j]),
        "p_mpp_kw": float(p_mpp[j]),
        "p_other_kw": (float(st.p_pv_kw[1 - j]), float(free.p_kw[1 - j])),
    }


@pytest.mark.live
@pytest.mark.timeout(180)
def test_run_writes_the_curve_and_it_limits_an_excursion_while_setpoints_are_stale(
    tmp_path: Path,
) -> None:
    path = tmp_path / "site.toml"
    overrides = {
        **WINDOW,
        "control.period_s": PERIOD_S,
        "control.deadline_s": 1.0,
        "measurement.errors": False,
    }
    text = site_text(free_ports(9), tmp_path / "run.sqlite", overrides)
    path.write_text(text + f"\n[safety_net]\nwidth_pu = {WIDTH_PU}\n")
    site = load_site(path)
    prep = prepared(site)
    out = asyncio.run(_run(prep, site))

    v1 = 100.0 * (prep.scenario.control.v_max_pu + 0.0005)
    v2 = v1 + 100.0 * WIDTH_PU
    # written by run, with the site's width, and read back by an independent client
    assert set(out["curves"]) == {126, 132}
    assert out["read_back"][132] == pytest.approx((v1, v2, 100.0, 0.0))
    assert out["read_back"][126][:2] == pytest.approx((v1, v2))
    assert out["read_back"][126][3] == pytest.approx(-44.0)  # q_share of S = WMax
    counters = out["counters"]
    assert counters["curves_written"] == 1 and counters["curves_failed"] == 0
    with RunLog(site.log_path, readonly=True) as lg:
        events = lg.events()
    messages = [str(m) for m in events["message"]]
    assert any("PV2: safety net written, read back: model 126" in m for m in messages), messages
    assert any("PV1 (udp): no safety-net curve" in m for m in messages), messages

    # the excursion: well beyond V2 without the curve, held between V1 and V2 with it
    assert out["v_free_pu"] == pytest.approx(out["v1_pu"] + 0.008, abs=2e-4)
    assert out["v_free_pu"] > v2 / 100.0 + 0.001
    assert v1 / 100.0 - 1e-4 < out["v_curve_pu"] < v2 / 100.0
    assert out["p_curve_kw"] < out["p_free_kw"] - 1.0
    # never above the central cap (stale or not) nor the available power
    assert out["p_curve_kw"] <= min(out["p_cap_kw"], out["p_mpp_kw"]) + 1e-9
    # PV1 (UDP) has no curve: it delivers what it would without one
    p_other, p_other_free = out["p_other_kw"]
    assert math.isclose(p_other, p_other_free, abs_tol=1e-9)
    assert out["emulator"]["safety_net_seconds"] >= 1


@pytest.mark.live
@pytest.mark.timeout(180)
def test_an_inverter_down_at_start_gets_its_curve_when_it_comes_back(tmp_path: Path) -> None:
    """The first write fails (nothing listens yet): a warning, control goes on, and the write
    is tried again until the inverter answers."""
    path = tmp_path / "site.toml"
    overrides = {**WINDOW, "control.period_s": PERIOD_S, "measurement.errors": False}
    path.write_text(site_text(free_ports(9), tmp_path / "run.sqlite", overrides))
    site = load_site(path)
    prep = prepared(site)

    async def main() -> tuple[dict[str, Any], dict[int, Any]]:
        runner = Runner(setup_with_twin_seed(prep, site), site, stale_after_s=3.0)
        task = asyncio.create_task(runner.run(duration_s=7.0))
        await asyncio.sleep(1.0)  # the first write has failed by now
        async with Emulator(prep, site, start_s=43200 + 60) as emulator:
            counters = await task
            return counters, emulator._sunspec["PV2"].curves

    counters, curves = asyncio.run(main())
    assert set(curves) == {126, 132}
    assert counters["curves_written"] == 1 and counters["curves_failed"] >= 1
    with RunLog(site.log_path, readonly=True) as lg:
        events = lg.events()
    messages = [str(m) for m in events["message"] if "safety" in str(m)]
    failed = [i for i, m in enumerate(messages) if "PV2: no safety-net curve (failed)" in m]
    written = [i for i, m in enumerate(messages) if "PV2: safety net written" in m]
    assert failed and written and failed[0] < written[0], messages
