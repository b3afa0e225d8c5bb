"""SunSpec Modbus TCP: the inverter-side server (emulator) and the controller-side client.

Register map: :mod:`voltsense.actuation.sunspec_map` (models 1, 103, 120, 121, 123, 126,
132 at 40000). Control goes through model 123 *Immediate Controls*:

* active power: ``WMaxLim_Ena = 1`` and ``WMaxLimPct`` [% of ``WMax``] cap the output
  (``WMaxLim_Ena = 0``: no cap) — exactly the semantics of a voltsense setpoint,
  ``p = min(p_set, p_available)``;
* reactive power: ``VArPct_Ena = 1`` with ``VArPct_Mod = 1`` and ``VArWMaxPct`` [% of
  ``WMax``], or ``VArPct_Mod = 2`` and ``VArMaxPct`` [% of ``VArMaxQ1``]; positive =
  injection (over-excited), the generator sign;
* ``WMaxLimPct_RvrtTms`` / ``VArPct_RvrtTms`` [s], when not 0, bound the validity of the
  control from the time of the write (the setpoint's ``valid_until``);
* ``Conn = 0`` disconnects (``p = q = 0``).

Why model 123 rather than 704: the legacy 12x models are what the installed base of
SunSpec inverters exposes (and what pysunspec2 and every SunSpec client know), the
percent-of-``WMax`` power limit *is* a cap like our setpoint, and its reactive-power
percentage takes an absolute value (``VArWMaxPct``), so a (P cap, Q) pair maps onto one
block of consecutive registers that the client writes in a single Modbus request (atomic
on the server). 704 (IEEE 1547-2018 "DER AC Controls") would need models 701/702 beside it
for the same result.

Not supported by the server (writes rejected with Modbus exception 3 and counted as
``rejected_unsupported``): fixed power factor (``OutPFSet_Ena = 1``) and
``VArPct_Mod = 3`` (percent of available vars). Writes outside model 123's writable points
(models 1, 103, 120, 121 are read-only here, as are scale factors) are rejected with
exception 2 and counted as ``rejected_readonly``; out-of-range values (limits beyond
0..100 %, reactive percentages beyond ±100 %, enums other than 0/1) with exception 3 as
``rejected_out_of_range``. Time windows and ramp times are stored but the emulated
inverter applies setpoints at once.

The local safety net (:mod:`voltsense.actuation.sunspec_curves`): models 132 (volt-watt)
and 126 (volt-var), one curve of up to four points each, written by
:meth:`SunSpecInverterClient.write_curves` and applied by the emulator
(:attr:`SunSpecServer.curves`); a curve is checked as a whole on every write (voltages
increasing, values in range) and refused like a control.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.constants import ExcCodes
from pymodbus.exceptions import ModbusException
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from voltsense._version import __version__
from voltsense.actuation.base import (
    ActuationError,
    Delivery,
    DeliveryStatus,
    RateLimitedLog,
    Setpoint,
    check_bind_host,
)
from voltsense.actuation.sunspec_curves import (
    CurvePoints,
    CurveStatus,
    CurveUnsupportedError,
    CurveWrite,
    CurveWriteError,
    curve_header_registers,
    curve_points_registers,
    curve_problems,
    decode_curve,
    volt_var_curve,
    volt_watt_curve,
)
from voltsense.actuation.sunspec_map import (
    BASE_ADDRESS,
    COMMON,
    CONTROLS,
    CURVE_POINTS,
    END_MODEL_ID,
    INVERTER_THREE_PHASE,
    MODELS,
    NAMEPLATE,
    SETTINGS,
    SUNS_MARKER,
    VOLT_VAR,
    VOLT_WATT,
    ModelLayout,
    Point,
    decode_value,
    encode_value,
)
from voltsense.control.safety_net import SafetyNetCurves
from voltsense.errors import ConfigError, ProtocolError

__all__ = [
    "InverterRating",
    "SunSpecDeviceInfo",
    "SunSpecInverterClient",
    "SunSpecServer",
]

_log = logging.getLogger(__name__)

_WRITE_CODES = {6, 16, 22, 23}
#: Coil and discrete-input functions: the SunSpec map is registers only. A coil write used
#: to reach the register image (``write_coil(40187, True)`` set ``WMaxLimPct`` to 0.01 %).
_BIT_CODES = {1, 2, 5, 15}
_SQRT3 = math.sqrt(3.0)

# Scale factors the server uses (fixed; the client reads them from the device).
_SF = {
    "A_SF": -2,
    "V_SF": -1,
    "Hz_SF": -2,
    "PF_SF": -2,
    "WH_SF": 0,
    "Tmp_SF": -1,
    "WMaxLimPct_SF": -2,
    "OutPFSet_SF": -3,
    "VArPct_SF": -2,
    "PFRtg_SF": -3,
    "PFMin_SF": -3,
    "VRef_SF": -1,
    "VRefOfs_SF": -1,
    "ECPNomHz_SF": -2,
    "V_SF_curve": -2,  # curve voltages [% VRef]: steps of 0.01 % (0.1 mV pu)
    "DeptRef_SF": -2,  # curve watts and vars [%]: steps of 0.01 %
}


def _raw_value(value: float, sf: int) -> int:
    """``round(value / 10**sf)``: a physical value as a raw register value."""
    return round(value / 10.0**sf)


def _power_sf(max_abs: float, limit: int) -> int:
    """Smallest scale factor (>= -2) such that ``max_abs / 10**sf`` fits under ``limit``."""
    sf = -2
    while max_abs / 10.0**sf > limit:
        sf += 1
    return sf


@dataclass(frozen=True, slots=True)
class InverterRating:
    """Ratings of the emulated inverter (nameplate and settings models).

    Attributes
    ----------
    s_kva : float
        Apparent-power rating [kVA]; also ``WMax``.
    pf_min : float
        Minimum power factor, ``0 < pf_min <= 1``.
    q_capable : bool
        Whether the converter controls reactive power (False: P only, ``VArMaxQ* = 0``).
    v_ll_nominal_v : float
        Nominal line-to-line voltage [V].
    f_nominal_hz : float
        Nominal frequency [Hz].
    """

    s_kva: float
    pf_min: float = 0.9
    q_capable: bool = True
    v_ll_nominal_v: float = 400.0
    f_nominal_hz: float = 50.0

    def __post_init__(self) -> None:
        problems = []
        if not (math.isfinite(self.s_kva) and 0 < self.s_kva <= 3000):
            problems.append(f"s_kva={self.s_kva!r}; allowed: 0 < s_kva <= 3000")
        if not 0 < self.pf_min <= 1:
            problems.append(f"pf_min={self.pf_min!r}; allowed: 0 < pf_min <= 1")
        if not self.v_ll_nominal_v > 0 or not self.f_nominal_hz > 0:
            problems.append("v_ll_nominal_v and f_nominal_hz must be > 0")
        if problems:
            raise ConfigError([f"InverterRating: {p}" for p in problems])

    @property
    def q_max_kvar(self) -> float:
        """Reactive-power capability at rated power [kvar] (``S·sin φ_min``)."""
        if not self.q_capable:
            return 0.0
        return self.s_kva * math.sqrt(1.0 - self.pf_min**2)


class _Image:
    """A register image of the whole map, addressed by (model id, point name)."""

    def __init__(self) -> None:
        self.start: dict[int, int] = {}
        addr = BASE_ADDRESS + 2
        for model in MODELS:
            self.start[model.model_id] = addr
            addr += 2 + model.length
        self.end_address = addr  # the end marker's ID register
        self.regs = [0] * (addr + 2 - BASE_ADDRESS)
        self.regs[0:2] = list(SUNS_MARKER)
        for model in MODELS:
            i = self.start[model.model_id] - BASE_ADDRESS
            self.regs[i : i + 2] = [model.model_id, model.length]
            for off, p in model.slots():
                self.regs[i + off : i + off + p.size] = encode_value(p, None)
        self.regs[-2:] = [END_MODEL_ID, 0]

    def index(self, model: ModelLayout, name: str, curve: int | None = None) -> int:
        return self.start[model.model_id] - BASE_ADDRESS + model.offset(name, curve)

    def set(
        self, model: ModelLayout, name: str, value: int | str | None, curve: int | None = None
    ) -> None:
        p = model.point(name, curve)
        i = self.index(model, name, curve)
        self.regs[i : i + p.size] = encode_value(p, value)

    def model_regs(self, model: ModelLayout, regs: list[int] | None = None) -> list[int]:
        """The registers of ``model`` from its ``ID`` register."""
        i = self.start[model.model_id] - BASE_ADDRESS
        return (self.regs if regs is None else regs)[i : i + 2 + model.length]

    def get(self, model: ModelLayout, name: str, regs: list[int] | None = None) -> int | None:
        p = model.point(name)
        i = self.index(model, name)
        value = decode_value(p, (self.regs if regs is None else regs)[i : i + p.size])
        return value if isinstance(value, int) or value is None else None


class _WriteRejected(Exception):
    def __init__(self, code: ExcCodes, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.code = code
        self.reason = reason
        self.detail = detail


class SunSpecServer:
    """Inverter-side SunSpec Modbus TCP server with a model-123 control interface.

    Parameters
    ----------
    plant : str
        Plant name put in setpoints (and in the common model's serial number).
    rating : InverterRating
        Nameplate and settings.
    on_setpoint : callable
        Called with the decoded :class:`~voltsense.actuation.base.Setpoint` after every
        accepted write to the control registers. If it raises, the write is answered with
        Modbus exception 4 and undone.
    unit_id : int
        Modbus unit id, 1..247. Requests for other ids get exception 11.
    clock : callable returning float
        Wall clock [s, Unix time] for validity times and energy (default :func:`time.time`).
    """

    def __init__(
        self,
        *,
        plant: str,
        rating: InverterRating,
        on_setpoint: Callable[[Setpoint], None],
        unit_id: int = 1,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if not isinstance(unit_id, int) or not 1 <= unit_id <= 247:
            raise ConfigError(f"SunSpecServer: unit_id={unit_id!r}; allowed: integer 1..247")
        if not plant or len(plant) > 32 or not plant.isascii():
            raise ConfigError(f"SunSpecServer: plant={plant!r}; allowed: 1..32 ASCII chars")
        self.plant = plant
        self.rating = rating
        self.unit_id = unit_id
        self._on_setpoint = on_setpoint
        self._clock = clock
        self._image = _Image()
        self._w_sf = _power_sf(rating.s_kva * 1000.0 * 1.2, 32767)
        self._fill_static()
        self._energy_wh = 0.0
        self._last_update: float | None = None
        self._setpoint = Setpoint(plant=plant, p_kw=math.inf, q_kvar=0.0)
        self._server: ModbusTcpServer | None = None
        self._counts = dict.fromkeys(
            (
                "reads",
                "writes",
                "setpoints_accepted",
                "rejected_readonly",
                "rejected_out_of_range",
                "rejected_unsupported",
                "rejected_apply_failed",
                "rejected_wrong_unit",
                "rejected_coil_function",
                "rejected_outside_map",
                "broadcasts_unanswered",
                "curves_accepted",
            ),
            0,
        )
        self._warn = RateLimitedLog(_log)
        self.update_measurements(p_kw=0.0, q_kvar=0.0)

    # -- register contents -----------------------------------------------------------
    def _fill_static(self) -> None:
        img, r = self._image, self.rating
        common = COMMON
        img.set(common, "Mn", "voltsense")
        img.set(common, "Md", "emulated PV inverter")
        img.set(common, "Vr", __version__[:16])
        img.set(common, "SN", self.plant)
        img.set(common, "DA", self.unit_id)
        w_sf = self._w_sf
        s_w = r.s_kva * 1000.0
        q_w = r.q_max_kvar * 1000.0
        a_rated = s_w / (_SQRT3 * r.v_ll_nominal_v)
        inv = INVERTER_THREE_PHASE
        for sf_name in ("W_SF", "VA_SF", "VAr_SF"):
            img.set(inv, sf_name, w_sf)
        for sf_name in ("A_SF", "V_SF", "Hz_SF", "PF_SF", "WH_SF", "Tmp_SF"):
            img.set(inv, sf_name, _SF[sf_name])
        img.set(inv, "TmpCab", _raw_value(35.0, _SF["Tmp_SF"]))
        img.set(inv, "Evt1", 0)
        img.set(inv, "Evt2", 0)
        nameplate = NAMEPLATE
        img.set(nameplate, "DERTyp", 4)  # PV
        for sf_name in ("WRtg_SF", "VARtg_SF", "VArRtg_SF"):
            img.set(nameplate, sf_name, w_sf)
        img.set(nameplate, "WRtg", _raw_value(s_w, w_sf))
        img.set(nameplate, "VARtg", _raw_value(s_w, w_sf))
        for quadrant, sign in (("Q1", 1), ("Q2", 1), ("Q3", -1), ("Q4", -1)):
            img.set(nameplate, f"VArRtg{quadrant}", sign * _raw_value(q_w, w_sf))
            img.set(nameplate, f"PFRtg{quadrant}", _raw_value(r.pf_min, _SF["PFRtg_SF"]))
        img.set(nameplate, "ARtg_SF", _SF["A_SF"])
        img.set(nameplate, "ARtg", _raw_value(a_rated, _SF["A_SF"]))
        img.set(nameplate, "PFRtg_SF", _SF["PFRtg_SF"])
        settings = SETTINGS
        for sf_name in ("WMax_SF", "VAMax_SF", "VArMax_SF"):
            img.set(settings, sf_name, w_sf)
        img.set(settings, "WMax", _raw_value(s_w, w_sf))
        img.set(settings, "VAMax", _raw_value(s_w, w_sf))
        for quadrant, sign in (("Q1", 1), ("Q2", 1), ("Q3", -1), ("Q4", -1)):
            img.set(settings, f"VArMax{quadrant}", sign * _raw_value(q_w, w_sf))
            img.set(settings, f"PFMin{quadrant}", _raw_value(r.pf_min, _SF["PFMin_SF"]))
        for sf_name in ("VRef_SF", "VRefOfs_SF", "PFMin_SF", "ECPNomHz_SF"):
            img.set(settings, sf_name, _SF[sf_name])
        img.set(settings, "VRef", _raw_value(r.v_ll_nominal_v / _SQRT3, _SF["VRef_SF"]))
        img.set(settings, "VRefOfs", 0)
        img.set(settings, "ECPNomHz", _raw_value(r.f_nominal_hz, _SF["ECPNomHz_SF"]))
        c = CONTROLS
        for name in (
            "Conn_WinTms",
            "Conn_RvrtTms",
            "WMaxLimPct_WinTms",
            "WMaxLimPct_RvrtTms",
            "WMaxLimPct_RmpTms",
            "OutPFSet_WinTms",
            "OutPFSet_RvrtTms",
            "OutPFSet_RmpTms",
            "VArPct_WinTms",
            "VArPct_RvrtTms",
            "VArPct_RmpTms",
            "WMaxLim_Ena",
            "OutPFSet_Ena",
            "VArPct_Ena",
            "VArWMaxPct",
            "VArMaxPct",
            "VArAvalPct",
        ):
            img.set(c, name, 0)
        img.set(c, "Conn", 1)
        img.set(c, "VArPct_Mod", 1)
        for sf_name in ("WMaxLimPct_SF", "OutPFSet_SF", "VArPct_SF"):
            img.set(c, sf_name, _SF[sf_name])
        img.set(c, "WMaxLimPct", _raw_value(100.0, _SF["WMaxLimPct_SF"]))
        img.set(c, "OutPFSet", _raw_value(1.0, _SF["OutPFSet_SF"]))
        self._fill_curves()

    def _fill_curves(self) -> None:
        """Models 126 and 132: one curve, disabled and empty, writable point by point."""
        img = self._image
        self._curve_models = tuple(m for m in (VOLT_VAR, VOLT_WATT) if m.model_id in img.start)
        for model in self._curve_models:  # a P-only plant refuses volt-var writes
            for name in ("ActCrv", "ModEna", "WinTms", "RvrtTms", "RmpTms"):
                img.set(model, name, 0)
            img.set(model, "NCrv", model.n_curves)
            img.set(model, "NPt", CURVE_POINTS)
            img.set(model, "V_SF", _SF["V_SF_curve"])
            img.set(model, "DeptRef_SF", _SF["DeptRef_SF"])
            for k in range(1, model.n_curves + 1):
                img.set(model, "ActPt", 0, k)
                img.set(model, "DeptRef", 2 if model is VOLT_WATT else 1, k)
                img.set(model, "ReadOnly", 0, k)
        # which registers a write may touch: the writable points of the curve models
        self._curve_writable: dict[int, set[int]] = {}
        for model in self._curve_models:
            first = img.start[model.model_id] - BASE_ADDRESS
            self._curve_writable[model.model_id] = {
                first + off + r for off, p in model.slots() if p.writable for r in range(p.size)
            }

    def update_measurements(
        self,
        *,
        p_kw: float,
        q_kvar: float,
        vm_pu: float = 1.0,
        f_hz: float | None = None,
    ) -> None:
        """Refresh model 103 with what the inverter delivers now.

        Parameters
        ----------
        p_kw, q_kvar : float
            Delivered active [kW] and reactive [kvar] power, generator sign.
        vm_pu : float
            Terminal voltage magnitude [pu of the nominal voltage].
        f_hz : float, optional
            Frequency [Hz] (default: nominal).
        """
        img, r, inv = self._image, self.rating, INVERTER_THREE_PHASE
        vals = [p_kw, q_kvar, vm_pu]
        if not all(math.isfinite(v) for v in vals):
            _log.warning("SunSpec %s: non-finite measurement %s ignored", self.plant, vals)
            return
        now = self._clock()
        if self._last_update is not None and now > self._last_update:
            self._energy_wh += max(p_kw, 0.0) * 1000.0 * (now - self._last_update) / 3600.0
        self._last_update = now
        s_w = math.hypot(p_kw, q_kvar) * 1000.0
        v_ll = vm_pu * r.v_ll_nominal_v
        v_ph = v_ll / _SQRT3
        amps = s_w / (_SQRT3 * v_ll) if v_ll > 0 else 0.0
        pf = (p_kw * 1000.0 / s_w) if s_w > 0 else 1.0

        def put(name: str, value: float, sf: int, lo: int, hi: int) -> None:
            img.set(inv, name, min(max(round(value / 10.0**sf), lo), hi))

        put("A", 3.0 * amps, _SF["A_SF"], 0, 0xFFFE)  # sum of the phase currents
        for name in ("AphA", "AphB", "AphC"):
            put(name, amps, _SF["A_SF"], 0, 0xFFFE)
        for name in ("PPVphAB", "PPVphBC", "PPVphCA"):
            put(name, v_ll, _SF["V_SF"], 0, 0xFFFE)
        for name in ("PhVphA", "PhVphB", "PhVphC"):
            put(name, v_ph, _SF["V_SF"], 0, 0xFFFE)
        put("W", p_kw * 1000.0, self._w_sf, -32767, 32767)
        put("VA", s_w, self._w_sf, -32767, 32767)
        put("VAr", q_kvar * 1000.0, self._w_sf, -32767, 32767)
        put("PF", 100.0 * pf, _SF["PF_SF"], -32767, 32767)
        put("Hz", r.f_nominal_hz if f_hz is None else f_hz, _SF["Hz_SF"], 0, 0xFFFE)
        img.set(inv, "WH", int(self._energy_wh) & 0xFFFFFFFF)
        c = CONTROLS
        if img.get(c, "Conn") == 0:
            state = 1  # OFF
        elif img.get(c, "WMaxLim_Ena") == 1:
            state = 5  # THROTTLED
        elif p_kw <= 0.0:
            state = 2  # SLEEPING
        else:
            state = 4  # MPPT
        img.set(inv, "St", state)

    # -- control decoding -------------------------------------------------------------
    def _decode(self, regs: list[int], now: float) -> Setpoint:
        """Validate the control registers ``regs`` and return the setpoint they mean."""
        img, c = self._image, CONTROLS

        def get(name: str) -> int | None:
            return img.get(c, name, regs)

        problems: list[tuple[ExcCodes, str, str]] = []
        for name in ("Conn", "WMaxLim_Ena", "OutPFSet_Ena", "VArPct_Ena"):
            if get(name) not in (0, 1):
                problems.append((ExcCodes.ILLEGAL_VALUE, "out_of_range", f"{name}={get(name)}"))
        mode = get("VArPct_Mod")
        if mode not in (0, 1, 2, 3):
            problems.append((ExcCodes.ILLEGAL_VALUE, "out_of_range", f"VArPct_Mod={mode}"))
        if get("OutPFSet_Ena") == 1:
            problems.append(
                (ExcCodes.ILLEGAL_VALUE, "unsupported", "fixed power factor (OutPFSet_Ena=1)")
            )
        lim_raw = get("WMaxLimPct")
        lim_pct = None if lim_raw is None else lim_raw * 10.0 ** _SF["WMaxLimPct_SF"]
        if get("WMaxLim_Ena") == 1 and (lim_pct is None or not 0.0 <= lim_pct <= 100.0):
            problems.append(
                (ExcCodes.ILLEGAL_VALUE, "out_of_range", f"WMaxLimPct={lim_pct}; allowed 0..100 %")
            )
        var_pct = 0.0
        var_ref_w = 0.0
        w_max_w = self.rating.s_kva * 1000.0
        if get("VArPct_Ena") == 1:
            if mode == 3:
                problems.append(
                    (ExcCodes.ILLEGAL_VALUE, "unsupported", "VArPct_Mod=3 (percent of VArAval)")
                )
            elif mode in (1, 2):
                name = "VArWMaxPct" if mode == 1 else "VArMaxPct"
                raw = get(name)
                var_pct = math.nan if raw is None else raw * 10.0 ** _SF["VArPct_SF"]
                var_ref_w = w_max_w if mode == 1 else self.rating.q_max_kvar * 1000.0
                if not -100.0 <= var_pct <= 100.0:
                    problems.append(
                        (
                            ExcCodes.ILLEGAL_VALUE,
                            "out_of_range",
                            f"{name}={var_pct}; allowed ±100 %",
                        )
                    )
                elif var_pct != 0.0 and not self.rating.q_capable:
                    problems.append(
                        (ExcCodes.ILLEGAL_VALUE, "unsupported", "reactive power on a P-only plant")
                    )
        if problems:
            code, reason, _ = problems[0]
            raise _WriteRejected(code, reason, "; ".join(p[2] for p in problems))
        if get("Conn") == 0:
            return Setpoint(plant=self.plant, p_kw=0.0, q_kvar=0.0)
        p_kw = math.inf
        timers = []
        if get("WMaxLim_Ena") == 1:
            assert lim_pct is not None
            p_kw = lim_pct / 100.0 * w_max_w / 1000.0
            timers.append(get("WMaxLimPct_RvrtTms") or 0)
        q_kvar = var_pct / 100.0 * var_ref_w / 1000.0
        if get("VArPct_Ena") == 1 and mode in (1, 2):
            timers.append(get("VArPct_RvrtTms") or 0)
        active = [t for t in timers if t > 0]
        valid_until = now + min(active) if active else None
        return Setpoint(plant=self.plant, p_kw=p_kw, q_kvar=q_kvar + 0.0, valid_until=valid_until)

    def _apply_write(self, address: int, values: Sequence[int]) -> str:
        """Validate and apply one write request; raise :class:`_WriteRejected` if refused.

        Returns what was written: ``"setpoint"`` (model 123) or ``"curve"`` (126, 132).
        """
        img, c = self._image, CONTROLS
        for curve_model in self._curve_models:
            start = img.start[curve_model.model_id] - BASE_ADDRESS
            first_reg = address - BASE_ADDRESS
            if start <= first_reg < start + 2 + curve_model.length:
                self._apply_curve_write(curve_model, first_reg, values)
                return "curve"
        lo = img.index(c, "Conn_WinTms")
        hi = img.index(c, "VArPct_Ena")  # last writable register
        first = address - BASE_ADDRESS
        last = first + len(values) - 1
        if first < lo or last > hi:
            raise _WriteRejected(
                ExcCodes.ILLEGAL_ADDRESS,
                "readonly",
                f"write to registers {address}..{address + len(values) - 1}; writable: "
                f"{BASE_ADDRESS + lo}..{BASE_ADDRESS + hi} (model 123 controls)",
            )
        candidate = list(img.regs)
        candidate[first : last + 1] = [int(v) & 0xFFFF for v in values]
        now = self._clock()
        setpoint = self._decode(candidate, now)
        previous = img.regs
        img.regs = candidate
        try:
            self._on_setpoint(setpoint)
        except Exception as exc:
            img.regs = previous
            _log.exception("SunSpec %s: on_setpoint failed for %s", self.plant, setpoint)
            raise _WriteRejected(ExcCodes.DEVICE_FAILURE, "apply_failed", str(exc)) from exc
        self._setpoint = setpoint
        return "setpoint"

    def _apply_curve_write(self, model: ModelLayout, first: int, values: Sequence[int]) -> None:
        """A write into model 126 or 132: every register writable, the curve valid as a whole."""
        img = self._image
        touched = range(first, first + len(values))
        writable = self._curve_writable[model.model_id]
        if not all(r in writable for r in touched) or (
            model is VOLT_VAR and not self.rating.q_capable
        ):
            raise _WriteRejected(
                ExcCodes.ILLEGAL_ADDRESS,
                "readonly",
                f"write to registers {BASE_ADDRESS + first}..{BASE_ADDRESS + touched[-1]}: "
                f"model {model.model_id} accepts writes to its controls and curve points only"
                + ("" if self.rating.q_capable else " (no volt-var on a P-only plant)"),
            )
        candidate = list(img.regs)
        candidate[first : first + len(values)] = [int(v) & 0xFFFF for v in values]
        problems = curve_problems(model, img.model_regs(model, candidate))
        if problems:
            reason = "unsupported" if any(r == "unsupported" for r, _ in problems) else None
            raise _WriteRejected(
                ExcCodes.ILLEGAL_VALUE,
                reason or "out_of_range",
                f"model {model.model_id}: " + "; ".join(d for _, d in problems),
            )
        img.regs = candidate
        _log.info("SunSpec %s: model %d curve now %s", self.plant, model.model_id, self.curves)

    @property
    def curves(self) -> dict[int, CurvePoints]:
        """The enabled curves by model id (132 volt-watt, 126 volt-var); empty: none."""
        out = {}
        for model in self._curve_models:
            active = decode_curve(model, self._image.model_regs(model))
            if active is not None:
                out[model.model_id] = active
        return out

    async def _action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        current_registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        if function_code in _BIT_CODES:
            self._counts["rejected_coil_function"] += 1
            self._warn.log(
                logging.WARNING,
                "coil",
                "SunSpec %s: Modbus function %d (coils) refused at %d",
                self.plant,
                function_code,
                address,
            )
            return ExcCodes.ILLEGAL_FUNCTION
        n = len(self._image.regs)
        span = count if set_values is None else max(len(set_values), 1)
        if address < BASE_ADDRESS or address + span > BASE_ADDRESS + n:
            self._counts["rejected_outside_map"] += 1
            self._warn.log(
                logging.WARNING,
                "outside",
                "SunSpec %s: function %d at %d..%d, outside the map %d..%d: refused",
                self.plant,
                function_code,
                address,
                address + span - 1,
                BASE_ADDRESS,
                BASE_ADDRESS + n - 1,
            )
            return ExcCodes.ILLEGAL_ADDRESS
        if set_values is not None and function_code in _WRITE_CODES:
            self._counts["writes"] += 1
            try:
                kind = self._apply_write(address, [int(v) for v in set_values])
            except _WriteRejected as exc:
                self._counts[f"rejected_{exc.reason}"] += 1
                self._warn.log(
                    logging.WARNING,
                    exc.reason,
                    "SunSpec %s: write rejected (%s): %s",
                    self.plant,
                    exc.reason,
                    exc,
                )
                return exc.code
            self._counts[f"{kind}s_accepted"] += 1
        else:
            self._counts["reads"] += 1
        # The image is authoritative: mirror it into pymodbus's store before it answers.
        offset = BASE_ADDRESS - start_address
        current_registers[offset : offset + len(self._image.regs)] = self._image.regs
        return None

    def _trace_packet(self, sending: bool, data: bytes) -> bytes:
        """Drop the reply to a broadcast (unit id 0, byte 6 of the MBAP header): Modbus
        answers no broadcast, and this server applies none (counted as a wrong unit)."""
        if sending and len(data) >= 7 and data[6] == 0:
            self._counts["broadcasts_unanswered"] += 1
            return b""
        return data

    async def _wrong_unit(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        current_registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        self._counts["rejected_wrong_unit"] += 1
        return ExcCodes.GATEWAY_NO_RESPONSE

    # -- lifecycle -------------------------------------------------------------------
    async def start(
        self, host: str = "127.0.0.1", port: int = 0, *, allow_non_loopback: bool = False
    ) -> tuple[str, int]:
        """Listen on ``host:port`` (``port=0``: a free port); return the bound address."""
        check_bind_host(host, allow_non_loopback=allow_non_loopback, where="SunSpecServer")
        device = SimDevice(  # the whole address space, so that every request is counted
            id=self.unit_id,
            simdata=[SimData(0, values=0, count=65535, datatype=DataType.REGISTERS)],
            action=self._action,
        )
        others = SimDevice(  # id 0 = every other unit id: refused, counted
            id=0,
            simdata=[SimData(0, values=0, count=65535, datatype=DataType.REGISTERS)],
            action=self._wrong_unit,
        )
        server = ModbusTcpServer(
            [device, others], address=(host, port), trace_packet=self._trace_packet
        )
        await server.serve_forever(background=True)
        self._server = server
        return self.address

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        if self._server is None:
            raise ActuationError("SunSpecServer is not started")
        sock = self._server.transport.sockets[0]  # type: ignore[attr-defined]
        name = sock.getsockname()
        return str(name[0]), int(name[1])

    async def close(self) -> None:
        """Stop listening and drop connections."""
        if self._server is not None:
            await self._server.shutdown()
            self._server = None

    @property
    def setpoint(self) -> Setpoint:
        """The setpoint decoded from the last accepted write (default: no cap, q = 0)."""
        return self._setpoint

    @property
    def counters(self) -> dict[str, int]:
        """``setpoints_accepted``, ``setpoints_rejected`` (total), ``rejected_<reason>``..."""
        out = dict(self._counts)
        out["setpoints_rejected"] = sum(v for k, v in self._counts.items() if k.startswith("rej"))
        return out


@dataclass(frozen=True, slots=True)
class SunSpecDeviceInfo:
    """What :meth:`SunSpecInverterClient.connect` found on the device.

    Attributes
    ----------
    base_address : int
        Register of the ``SunS`` marker.
    models : tuple of (int, int, int)
        ``(model id, address of its ID register, length L)`` in map order.
    w_max_w : float
        ``WMax`` [W] (model 121; model 120 ``WRtg`` if 121 is absent).
    var_max_var : float or None
        ``VArMaxQ1`` [var] if the device reports it.
    manufacturer, model, serial : str
        From the common model.
    """

    base_address: int
    models: tuple[tuple[int, int, int], ...]
    w_max_w: float
    var_max_var: float | None
    manufacturer: str
    model: str
    serial: str


class _AttemptFailed(Exception):
    def __init__(self, detail: str, *, retry: bool) -> None:
        super().__init__(detail)
        self.retry = retry


class SunSpecInverterClient:
    """Controller-side SunSpec actuator for one inverter: writes model-123 controls.

    Parameters
    ----------
    host, port : str, int
        The inverter's Modbus TCP address.
    plant : str
        The plant this inverter serves; setpoints for other plants are dropped and counted.
    unit_id : int
        Modbus unit id.
    timeout_s : float
        Timeout per Modbus request [s].
    retries : int
        Attempts after the first before a delivery is declared failed.
    reactive : bool
        Whether to control reactive power (False: ``VArPct_Ena`` is left 0).
    base_addresses : sequence of int
        Where to look for the ``SunS`` marker.
    on_delivery : callable, optional
        Called with every :class:`~voltsense.actuation.base.Delivery` outcome.
    clock : callable returning float
        Wall clock [s, Unix time] (default :func:`time.time`).

    Notes
    -----
    A setpoint is one Modbus "write multiple registers" request covering ``WMaxLimPct``
    to ``VArPct_Ena``, so the inverter sees P and Q change together. It is ``acked`` when
    the inverter confirms the write; a Modbus exception (the inverter refused the values)
    fails it at once, a timeout or lost connection is retried after reconnecting. While a
    write is in flight, a newer setpoint waits and older waiting ones are ``superseded``.
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        plant: str,
        unit_id: int = 1,
        timeout_s: float = 1.0,
        retries: int = 2,
        reactive: bool = True,
        base_addresses: Sequence[int] = (40000, 0, 50000),
        on_delivery: Callable[[Delivery], None] | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        problems = []
        if not 1 <= unit_id <= 247:
            problems.append(f"unit_id={unit_id!r}; allowed: 1..247")
        if not timeout_s > 0:
            problems.append(f"timeout_s={timeout_s!r}; allowed: > 0")
        if not isinstance(retries, int) or retries < 0:
            problems.append(f"retries={retries!r}; allowed: integer >= 0")
        if problems:
            raise ConfigError([f"SunSpecInverterClient: {p}" for p in problems])
        self.plant = plant
        self.unit_id = unit_id
        self._host, self._port = host, int(port)
        self._timeout_s = float(timeout_s)
        self._retries = retries
        self._reactive = reactive
        self._bases = tuple(base_addresses)
        self._on_delivery = on_delivery
        self._clock = clock
        self._client: AsyncModbusTcpClient | None = None
        self._info: SunSpecDeviceInfo | None = None
        self._controls_addr: int | None = None
        self._controls: list[int] = []
        self._sf: dict[str, int] = {}
        self._task: asyncio.Task[Delivery] | None = None
        self._queued: Setpoint | None = None
        self._counts = dict.fromkeys(
            (
                "setpoints_sent",
                "setpoints_acked",
                "setpoints_failed",
                "setpoints_superseded",
                "requests",
                "retries",
                "timeouts",
                "exceptions",
                "reconnects",
                "unknown_plant",
                "curves_written",
                "curves_failed",
                "curves_unsupported",
                "curve_mismatches",
            ),
            0,
        )

    # -- connection and discovery ------------------------------------------------------
    async def _request(self, op: str, address: int, arg: int | list[int]) -> list[int]:
        if self._client is None or not self._client.connected:
            await self._open()
        assert self._client is not None
        self._counts["requests"] += 1
        try:
            if op == "read":
                assert isinstance(arg, int)
                call = self._client.read_holding_registers(
                    address, count=arg, device_id=self.unit_id
                )
            else:
                assert isinstance(arg, list)
                call = self._client.write_registers(address, arg, device_id=self.unit_id)
            response = await asyncio.wait_for(call, self._timeout_s * 1.5)
        except TimeoutError as exc:
            self._counts["timeouts"] += 1
            self._drop()
            raise _AttemptFailed(f"timeout after {self._timeout_s} s", retry=True) from exc
        except (ModbusException, OSError) as exc:
            self._counts["timeouts"] += 1
            self._drop()
            raise _AttemptFailed(f"{type(exc).__name__}: {exc}", retry=True) from exc
        if response.isError():
            self._counts["exceptions"] += 1
            code = getattr(response, "exception_code", "?")
            raise _AttemptFailed(f"inverter answered Modbus exception {code}", retry=False)
        return list(response.registers) if op == "read" else []

    async def _open(self) -> None:
        self._drop()
        client = AsyncModbusTcpClient(
            self._host,
            port=self._port,
            timeout=self._timeout_s,
            retries=0,
            reconnect_delay=0,
        )
        self._counts["reconnects"] += 1
        try:
            ok = await asyncio.wait_for(client.connect(), self._timeout_s * 1.5)
        except (TimeoutError, OSError):
            ok = False
        if not ok:
            client.close()
            self._counts["timeouts"] += 1
            raise _AttemptFailed(f"cannot connect to {self._host}:{self._port}", retry=True)
        self._client = client

    def _drop(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    async def connect(self) -> SunSpecDeviceInfo:
        """Connect, find the SunSpec map and read ratings and scale factors.

        Raises
        ------
        ProtocolError
            No ``SunS`` marker, no model 123, or a model of unexpected length.
        voltsense.errors.VoltsenseError
            If the device cannot be reached.
        """
        try:
            return await self._discover()
        except _AttemptFailed as exc:
            raise ProtocolError(
                f"SunSpec inverter {self.plant} at {self._host}:{self._port}: {exc}"
            ) from None

    async def _discover(self) -> SunSpecDeviceInfo:
        base = None
        tried: list[str] = []
        for candidate in self._bases:
            try:
                regs = await self._request("read", candidate, 2)
            except _AttemptFailed as exc:
                if exc.retry:
                    raise
                tried.append(f"{candidate} ({exc})")
                continue
            if tuple(regs) == SUNS_MARKER:
                base = candidate
                break
            tried.append(f"{candidate} (found {regs})")
        where = f"SunSpec inverter {self.plant} at {self._host}:{self._port}"
        if base is None:
            raise ProtocolError(
                f"{where} (unit id {self.unit_id}): no 'SunS' marker at " + ", ".join(tried)
            )
        models: list[tuple[int, int, int]] = []
        addr = base + 2
        for _ in range(64):
            mid, length = await self._request("read", addr, 2)
            if mid == END_MODEL_ID:
                break
            models.append((mid, addr, length))
            addr += 2 + length
        else:
            raise ProtocolError(f"{where}: no end model within 64 models")
        found = {m[0]: m for m in models}
        if CONTROLS.model_id not in found:
            raise ProtocolError(f"{where}: no model 123 (immediate controls); has {list(found)}")
        for layout_ in (CONTROLS, SETTINGS):
            if layout_.model_id in found and found[layout_.model_id][2] != layout_.length:
                raise ProtocolError(
                    f"{where}: model {layout_.model_id} has length {found[layout_.model_id][2]}, "
                    f"expected {layout_.length}"
                )
        common = await self._read_model(found.get(1))
        w_max_w: float | None = None
        var_max: float | None = None
        if SETTINGS.model_id in found:
            s = await self._read_model(found[SETTINGS.model_id])
            w_max_w = _read_scaled(SETTINGS, s, "WMax", "WMax_SF")
            var_max = _read_scaled(SETTINGS, s, "VArMaxQ1", "VArMax_SF")
        if w_max_w is None and NAMEPLATE.model_id in found:
            n = await self._read_model(found[NAMEPLATE.model_id])
            w_max_w = _read_scaled(NAMEPLATE, n, "WRtg", "WRtg_SF")
        if w_max_w is None or not w_max_w > 0:
            raise ProtocolError(f"{where}: neither WMax (model 121) nor WRtg (model 120) is set")
        controls = await self._read_model(found[CONTROLS.model_id])
        for sf_name in ("WMaxLimPct_SF", "VArPct_SF"):
            sf = _raw(CONTROLS, controls, sf_name)
            if sf is None or not -10 <= sf <= 10:
                raise ProtocolError(f"{where}: model 123 {sf_name} is not implemented")
            self._sf[sf_name] = sf
        self._controls_addr = found[CONTROLS.model_id][1]
        self._controls = controls

        def text(name: str) -> str:
            if not common:
                return ""
            value = decode_value(COMMON.point(name), common[COMMON.offset(name) :])
            return value if isinstance(value, str) else ""

        self._info = SunSpecDeviceInfo(
            base_address=base,
            models=tuple(models),
            w_max_w=w_max_w,
            var_max_var=var_max,
            manufacturer=text("Mn"),
            model=text("Md"),
            serial=text("SN"),
        )
        return self._info

    async def _read_model(self, entry: tuple[int, int, int] | None) -> list[int]:
        if entry is None:
            return []
        _, addr, length = entry
        regs: list[int] = []
        total = length + 2
        while len(regs) < total:
            count = min(125, total - len(regs))
            regs += await self._request("read", addr + len(regs), count)
        return regs

    @property
    def info(self) -> SunSpecDeviceInfo | None:
        """What :meth:`connect` found, or ``None`` before."""
        return self._info

    # -- writing ---------------------------------------------------------------------
    def encode(self, setpoint: Setpoint) -> tuple[int, list[int]]:
        """``(address, registers)`` of the single write that applies ``setpoint``.

        Requires :meth:`connect` first. The P cap becomes ``WMaxLimPct`` (clipped to
        0..100 % of ``WMax``; ``inf`` disables the limit), Q becomes ``VArWMaxPct``
        (clipped to ±100 %), the validity becomes the revert timers (whole seconds,
        rounded up; 0 = none).
        """
        if self._info is None or self._controls_addr is None:
            raise ActuationError("SunSpecInverterClient.encode needs connect() first")
        c = CONTROLS
        regs = list(self._controls)
        w_max = self._info.w_max_w
        lim_sf = self._sf["WMaxLimPct_SF"]
        var_sf = self._sf["VArPct_SF"]

        def put(name: str, value: int) -> None:
            off = c.offset(name)
            regs[off : off + 1] = encode_value(c.point(name), value)

        rvrt = 0
        if setpoint.valid_until is not None:
            rvrt = min(max(math.ceil(setpoint.valid_until - self._clock()), 1), 0xFFFF)
        if math.isinf(setpoint.p_kw):
            put("WMaxLim_Ena", 0)
            put("WMaxLimPct", round(100.0 / 10.0**lim_sf))
        else:
            pct = min(max(setpoint.p_kw * 1000.0 / w_max * 100.0, 0.0), 100.0)
            put("WMaxLimPct", min(round(pct / 10.0**lim_sf), 0xFFFE))
            put("WMaxLim_Ena", 1)
        put("WMaxLimPct_RvrtTms", rvrt)
        put("OutPFSet_Ena", 0)
        if self._reactive:
            pct = min(max(setpoint.q_kvar * 1000.0 / w_max * 100.0, -100.0), 100.0)
            put("VArWMaxPct", max(min(round(pct / 10.0**var_sf), 0x7FFF), -0x7FFF))
            put("VArPct_Mod", 1)
            put("VArPct_Ena", 1)
            put("VArPct_RvrtTms", rvrt)
        first, last = c.offset("WMaxLimPct"), c.offset("VArPct_Ena")
        return self._controls_addr + first, regs[first : last + 1]

    async def write_setpoint(self, setpoint: Setpoint) -> Delivery:
        """Write one setpoint now, with timeout and retries; return its outcome."""
        attempts = 0
        error = ""
        while attempts <= self._retries:
            attempts += 1
            if attempts > 1:
                self._counts["retries"] += 1
            start = time.perf_counter()
            try:
                if self._info is None:
                    await self._discover()
                address, regs = self.encode(setpoint)
                await self._request("write", address, regs)
            except _AttemptFailed as exc:
                error = str(exc)
                if not exc.retry:
                    break
                continue
            except ProtocolError as exc:
                error = str(exc)
                break
            rtt = time.perf_counter() - start
            first = CONTROLS.offset("WMaxLimPct")
            self._controls[first : first + len(regs)] = regs
            return self._done(Delivery(setpoint, "acked", attempts, rtt_s=rtt))
        _log.warning("SunSpec setpoint for %s failed: %s", self.plant, error)
        return self._done(Delivery(setpoint, "failed", attempts, error=error))

    # -- the local safety net (models 132, 126) ----------------------------------------
    async def write_curves(
        self, curves: SafetyNetCurves | None, *, s_kva: float | None = None
    ) -> CurveWrite:
        """Write the safety net's curves to the inverter, enable them and read them back.

        Volt-watt goes to model 132, volt-var (if ``curves.volt_var`` and this client
        controls reactive power) to model 126, as :mod:`voltsense.actuation.sunspec_curves`
        describes; ``curves=None`` disables both where the inverter has them. Per model,
        the curve's points go in one request and ``ActCrv = 1``, ``ModEna = 1`` (timers 0:
        no revert) in a second; then the model is read back and compared register for
        register. A timeout, a lost connection or a read-back that differs is retried
        (``retries``); a Modbus exception (the inverter refused the values) fails at once.

        Parameters
        ----------
        curves : SafetyNetCurves or None
        s_kva : float, optional
            The plant's rating [kVA], which ``q_share`` refers to (default ``WMax``).

        Returns
        -------
        CurveWrite
            ``written``, ``unsupported`` (no model 132: no curve, control goes on) or
            ``failed``; counted (``curves_written``, ``curves_unsupported``,
            ``curves_failed``) and logged. :meth:`CurveWrite.raise_for_status` turns it
            into a typed error.
        """
        where = f"SunSpec inverter {self.plant}"
        attempts = 0
        written: dict[int, CurvePoints] = {}
        skipped: dict[int, str] = {}

        def finish(status: CurveStatus, error: str = "") -> CurveWrite:
            self._counts[f"curves_{status}"] += 1
            if status == "written":
                _log.info("%s: safety net %s", where, written or "disabled")
            else:
                _log.warning("%s: safety net %s: %s", where, status, error)
            return CurveWrite(self.plant, status, written, skipped, attempts, error)

        info = self._info
        while info is None:
            attempts += 1
            try:
                info = await self._discover()
            except _AttemptFailed as exc:
                if not exc.retry or attempts > self._retries:
                    return finish("failed", str(exc))
                self._counts["retries"] += 1
            except ProtocolError as exc:
                return finish("failed", str(exc))
        found = {m[0]: m for m in info.models}
        plan: list[tuple[ModelLayout, CurvePoints | None]] = []
        if VOLT_WATT.model_id not in found:
            if curves is None:
                return finish("written")
            return finish("unsupported", f"no model 132 (volt-watt); has {list(found)}")
        plan.append((VOLT_WATT, None if curves is None else volt_watt_curve(curves)))
        if not self._reactive:
            skipped[VOLT_VAR.model_id] = "the plant does not control reactive power"
        elif VOLT_VAR.model_id not in found:
            if curves is not None and curves.volt_var:
                skipped[VOLT_VAR.model_id] = "the inverter has no model 126 (volt-var)"
        elif curves is None or not curves.volt_var:
            plan.append((VOLT_VAR, None))
            if curves is not None:
                skipped[VOLT_VAR.model_id] = "volt_var = false: disabled"
        else:
            rating = info.w_max_w / 1000.0 if s_kva is None else s_kva
            vv = volt_var_curve(
                curves, s_kva=rating, w_max_w=info.w_max_w, var_max_var=info.var_max_var
            )
            plan.append((VOLT_VAR, vv))
        for model, points in plan:
            attempts = 0
            while True:
                attempts += 1
                try:
                    got = await self._write_curve(found[model.model_id], model, points)
                except _AttemptFailed as exc:
                    if not exc.retry or attempts > self._retries:
                        return finish("failed", f"model {model.model_id}: {exc}")
                    self._counts["retries"] += 1
                    continue
                except CurveWriteError as exc:
                    unsupported = isinstance(exc, CurveUnsupportedError)
                    return finish("unsupported" if unsupported else "failed", str(exc))
                if got is not None:
                    written[model.model_id] = got
                break
        return finish("written")

    async def _write_curve(
        self, entry: tuple[int, int, int], model: ModelLayout, points: CurvePoints | None
    ) -> CurvePoints | None:
        """One attempt at one curve model: write, enable (or disable), read back, compare."""
        mid, addr, length = entry
        fixed = sum(p.size for p in model.points)
        if length < fixed + model.curve_length:
            raise CurveUnsupportedError(
                f"model {mid} has length {length}; need at least {fixed + model.curve_length} "
                "(one curve)"
            )
        regs = await self._read_model(entry)

        def get(name: str, curve: int | None = None, source: list[int] = regs) -> int | None:
            p: Point = model.point(name, curve)
            off = model.offset(name, curve)
            value = decode_value(p, source[off : off + p.size])
            return value if isinstance(value, int) else None

        writes: list[tuple[int, list[int]]] = []
        if points is not None:
            n_curves, n_points = get("NCrv") or 0, get("NPt") or 0
            v_sf, y_sf = get("V_SF"), get("DeptRef_SF")
            if n_curves < 1 or n_points < len(points.v_pct):
                raise CurveUnsupportedError(
                    f"model {mid}: NCrv={n_curves}, NPt={n_points}; need a curve of "
                    f"{len(points.v_pct)} points"
                )
            if v_sf is None or y_sf is None:
                raise CurveUnsupportedError(f"model {mid}: V_SF or DeptRef_SF not implemented")
            if get("ReadOnly", 1) == 1:
                raise CurveUnsupportedError(f"model {mid}: curve 1 is read-only")
            writes.append(
                (
                    model.offset("ActPt", 1),
                    curve_points_registers(model, points, v_sf=v_sf, y_sf=y_sf),
                )
            )
        header = curve_header_registers(enabled=points is not None, active_curve=int(bool(points)))
        writes.append((model.offset("ActCrv"), header))
        for off, block in writes:
            await self._request("write", addr + off, block)
        back = await self._read_model(entry)
        for off, block in writes:
            if back[off : off + len(block)] != block:
                self._counts["curve_mismatches"] += 1
                raise _AttemptFailed(
                    f"read back {back[off : off + len(block)]} at {addr + off}, wrote {block}",
                    retry=True,
                )
        if points is None:
            return None
        got = decode_curve(model, back)
        if got is None:
            self._counts["curve_mismatches"] += 1
            raise _AttemptFailed(f"model {mid}: the curve read back is not enabled", retry=True)
        return got

    def _done(self, delivery: Delivery) -> Delivery:
        status: DeliveryStatus = delivery.status
        self._counts[f"setpoints_{status}"] += 1
        if self._on_delivery is not None:
            try:
                self._on_delivery(delivery)
            except Exception:
                _log.exception("on_delivery callback failed")
        return delivery

    # -- Actuator --------------------------------------------------------------------
    def send(self, setpoints: Sequence[Setpoint]) -> None:
        """Start writing the setpoint for this plant in the background (latest wins)."""
        for sp in setpoints:
            if sp.plant != self.plant:
                self._counts["unknown_plant"] += 1
                _log.warning("SunSpec client for %s: setpoint for %r dropped", self.plant, sp.plant)
                continue
            self._counts["setpoints_sent"] += 1
            if self._task is not None and not self._task.done():
                if self._queued is not None:
                    self._done(Delivery(self._queued, "superseded", 0))
                self._queued = sp
                continue
            self._task = asyncio.get_running_loop().create_task(self._run(sp))

    async def _run(self, setpoint: Setpoint) -> Delivery:
        delivery = await self.write_setpoint(setpoint)
        while self._queued is not None:
            nxt, self._queued = self._queued, None
            delivery = await self.write_setpoint(nxt)
        return delivery

    async def drain(self) -> None:
        """Wait until no write is in flight or waiting."""
        while self._task is not None and not self._task.done():
            await asyncio.shield(self._task)

    async def close(self) -> None:
        """Finish pending writes and close the connection."""
        try:
            await asyncio.wait_for(self.drain(), self._timeout_s * (self._retries + 2))
        except TimeoutError:
            if self._task is not None:
                self._task.cancel()
        self._drop()

    @property
    def counters(self) -> dict[str, int]:
        """``setpoints_sent``, ``setpoints_acked``, ``setpoints_failed``, ``retries``..."""
        return dict(self._counts)


def _raw(model: ModelLayout, regs: list[int], name: str) -> int | None:
    p = model.point(name)
    off = model.offset(name)
    value = decode_value(p, regs[off : off + p.size])
    return value if isinstance(value, int) else None


def _read_scaled(model: ModelLayout, regs: list[int], name: str, sf_name: str) -> float | None:
    value, sf = _raw(model, regs, name), _raw(model, regs, sf_name)
    if value is None or sf is None:
        return None
    return value * 10.0**sf
