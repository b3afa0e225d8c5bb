"""The SunSpec register map voltsense exposes and reads: models, points, offsets, encodings.

The map starts at Modbus holding register 40000 with the marker ``"SunS"`` and holds, in
order:

* model 1, *common* (manufacturer, model, version, serial number, device address);
* model 103, *three-phase inverter* (currents, voltages, W, VA, var, PF, Hz, energy, state);
* model 120, *nameplate* (ratings: W, VA, var per quadrant, A, PF per quadrant);
* model 121, *basic settings* (``WMax``, ``VAMax``, ``VArMaxQ1..4``, ``PFMinQ1..4``...);
* model 123, *immediate controls* (``Conn``, ``WMaxLimPct``, ``WMaxLim_Ena``,
  ``OutPFSet``/``OutPFSet_Ena``, ``VArWMaxPct``/``VArMaxPct``/``VArAvalPct``,
  ``VArPct_Mod``, ``VArPct_Ena`` with their time-window, revert and ramp timers and the
  scale factors ``WMaxLimPct_SF``, ``OutPFSet_SF``, ``VArPct_SF``);
* model 126, *static volt-var* and model 132, *volt-watt* (the local safety net,
  :mod:`voltsense.actuation.sunspec_curves`): a header (``ActCrv``, ``ModEna``, timers,
  ``NCrv``, ``NPt``, ``V_SF``, ``DeptRef_SF``, ``RmpIncDec_SF``) and ``NCrv`` repeated
  curve groups of SunSpec's fixed 20 points each (``ActPt``, ``DeptRef``, ``V1``, ``W1``
  or ``VAr1``, ... ``V20``, ``CrvNam``, ramps, ``ReadOnly``); voltsense exposes one curve
  (``NCrv = 1``) and supports :data:`CURVE_POINTS` points of it (``NPt``);
* the end marker ``0xFFFF`` with length 0.

Point names, order and sizes follow the SunSpec Information Model; the test suite checks
them against the model definitions shipped with pysunspec2. Every model's length ``L``
excludes its two header registers (``ID``, ``L``). Values are ``value × 10^SF``; a point
that is not implemented holds the SunSpec "not implemented" value of its type
(:data:`NOT_IMPLEMENTED`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from voltsense.errors import InputDataError, VoltsenseError

__all__ = [
    "BASE_ADDRESS",
    "CURVE_POINTS",
    "END_MODEL_ID",
    "MODELS",
    "NOT_IMPLEMENTED",
    "SUNS_MARKER",
    "VOLT_VAR",
    "VOLT_WATT",
    "ModelLayout",
    "Point",
    "PointType",
    "UnknownPointError",
    "decode_value",
    "encode_value",
    "layout",
]

BASE_ADDRESS = 40000
SUNS_MARKER = (0x5375, 0x6E53)  # "SunS"
END_MODEL_ID = 0xFFFF

PointType = Literal[
    "uint16",
    "int16",
    "enum16",
    "bitfield16",
    "sunssf",
    "pad",
    "acc32",
    "uint32",
    "bitfield32",
    "string",
]

#: The "not implemented" value per point type (strings: all registers 0).
NOT_IMPLEMENTED: dict[str, int] = {
    "uint16": 0xFFFF,
    "int16": 0x8000,
    "enum16": 0xFFFF,
    "bitfield16": 0xFFFF,
    "sunssf": 0x8000,
    "pad": 0x8000,
    "acc32": 0,
    "uint32": 0xFFFFFFFF,
    "bitfield32": 0xFFFFFFFF,
    "string": 0,
}


class UnknownPointError(VoltsenseError, KeyError):
    """A SunSpec model or point that the map does not have."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True, slots=True)
class Point:
    """One SunSpec point.

    Attributes
    ----------
    name : str
        SunSpec point name.
    type : str
        SunSpec type (``uint16``, ``int16``, ``enum16``, ``sunssf``, ``pad``, ``acc32``,
        ``uint32``, ``bitfield32``, ``string``).
    size : int
        Registers.
    sf : str or None
        Name of its scale-factor point.
    writable : bool
        Whether voltsense's server accepts writes to it.
    """

    name: str
    type: PointType
    size: int = 1
    sf: str | None = None
    writable: bool = False


@dataclass(frozen=True)
class ModelLayout:
    """A model's points and their offsets.

    Attributes
    ----------
    model_id : int
        SunSpec model id.
    name : str
        SunSpec group name.
    points : tuple of Point
        Fixed points after the ``ID`` and ``L`` header, in register order.
    curve : tuple of Point
        Points of the repeating group (the curve of models 126 and 132), if any.
    n_curves : int
        How many repeating groups follow the fixed points (``NCrv``).
    """

    model_id: int
    name: str
    points: tuple[Point, ...]
    curve: tuple[Point, ...] = ()
    n_curves: int = 0

    @property
    def curve_length(self) -> int:
        """Registers of one repeating group (0 without one)."""
        return sum(p.size for p in self.curve)

    @property
    def length(self) -> int:
        """``L``: registers after the two header registers."""
        return sum(p.size for p in self.points) + self.n_curves * self.curve_length

    def offset(self, name: str, curve: int | None = None) -> int:
        """Offset of point ``name`` from the model's ``ID`` register (``ID`` = 0, ``L`` = 1).

        ``curve`` (1-based) picks a point of that repeating group; ``None``, a fixed point.
        """
        off = 2
        if curve is not None:
            if not 1 <= curve <= self.n_curves:
                raise UnknownPointError(
                    f"model {self.model_id} has no curve {curve}; it has {self.n_curves}"
                )
            off += sum(p.size for p in self.points) + (curve - 1) * self.curve_length
        for p in self.points if curve is None else self.curve:
            if p.name == name:
                return off
            off += p.size
        where = "" if curve is None else f" in curve {curve}"
        raise UnknownPointError(f"model {self.model_id} has no point {name!r}{where}")

    def point(self, name: str, curve: int | None = None) -> Point:
        """The point called ``name`` (of repeating group ``curve`` if given)."""
        for p in self.points if curve is None else self.curve:
            if p.name == name:
                return p
        raise UnknownPointError(f"model {self.model_id} has no point {name!r}")

    def slots(self) -> tuple[tuple[int, Point], ...]:
        """Every register-holding point as ``(offset, point)``: fixed, then each curve's."""
        out: list[tuple[int, Point]] = []
        off = 2
        for group in (self.points, *([self.curve] * self.n_curves)):
            for p in group:
                out.append((off, p))
                off += p.size
        return tuple(out)


def _u(name: str, sf: str | None = None, *, w: bool = False) -> Point:
    return Point(name, "uint16", 1, sf, w)


def _i(name: str, sf: str | None = None, *, w: bool = False) -> Point:
    return Point(name, "int16", 1, sf, w)


def _e(name: str, *, w: bool = False) -> Point:
    return Point(name, "enum16", 1, None, w)


def _sf(name: str) -> Point:
    return Point(name, "sunssf")


def _s(name: str, size: int) -> Point:
    return Point(name, "string", size)


COMMON = ModelLayout(
    1,
    "common",
    (
        _s("Mn", 16),
        _s("Md", 16),
        _s("Opt", 8),
        _s("Vr", 8),
        _s("SN", 16),
        _u("DA"),
        Point("Pad", "pad"),
    ),
)

INVERTER_THREE_PHASE = ModelLayout(
    103,
    "inverter_three_phase",
    (
        _u("A", "A_SF"),
        _u("AphA", "A_SF"),
        _u("AphB", "A_SF"),
        _u("AphC", "A_SF"),
        _sf("A_SF"),
        _u("PPVphAB", "V_SF"),
        _u("PPVphBC", "V_SF"),
        _u("PPVphCA", "V_SF"),
        _u("PhVphA", "V_SF"),
        _u("PhVphB", "V_SF"),
        _u("PhVphC", "V_SF"),
        _sf("V_SF"),
        _i("W", "W_SF"),
        _sf("W_SF"),
        _u("Hz", "Hz_SF"),
        _sf("Hz_SF"),
        _i("VA", "VA_SF"),
        _sf("VA_SF"),
        _i("VAr", "VAr_SF"),
        _sf("VAr_SF"),
        _i("PF", "PF_SF"),
        _sf("PF_SF"),
        Point("WH", "acc32", 2, "WH_SF"),
        _sf("WH_SF"),
        _u("DCA", "DCA_SF"),
        _sf("DCA_SF"),
        _u("DCV", "DCV_SF"),
        _sf("DCV_SF"),
        _i("DCW", "DCW_SF"),
        _sf("DCW_SF"),
        _i("TmpCab", "Tmp_SF"),
        _i("TmpSnk", "Tmp_SF"),
        _i("TmpTrns", "Tmp_SF"),
        _i("TmpOt", "Tmp_SF"),
        _sf("Tmp_SF"),
        _e("St"),
        _e("StVnd"),
        Point("Evt1", "bitfield32", 2),
        Point("Evt2", "bitfield32", 2),
        Point("EvtVnd1", "bitfield32", 2),
        Point("EvtVnd2", "bitfield32", 2),
        Point("EvtVnd3", "bitfield32", 2),
        Point("EvtVnd4", "bitfield32", 2),
    ),
)

NAMEPLATE = ModelLayout(
    120,
    "nameplate",
    (
        _e("DERTyp"),
        _u("WRtg", "WRtg_SF"),
        _sf("WRtg_SF"),
        _u("VARtg", "VARtg_SF"),
        _sf("VARtg_SF"),
        _i("VArRtgQ1", "VArRtg_SF"),
        _i("VArRtgQ2", "VArRtg_SF"),
        _i("VArRtgQ3", "VArRtg_SF"),
        _i("VArRtgQ4", "VArRtg_SF"),
        _sf("VArRtg_SF"),
        _u("ARtg", "ARtg_SF"),
        _sf("ARtg_SF"),
        _i("PFRtgQ1", "PFRtg_SF"),
        _i("PFRtgQ2", "PFRtg_SF"),
        _i("PFRtgQ3", "PFRtg_SF"),
        _i("PFRtgQ4", "PFRtg_SF"),
        _sf("PFRtg_SF"),
        _u("WHRtg", "WHRtg_SF"),
        _sf("WHRtg_SF"),
        _u("AhrRtg", "AhrRtg_SF"),
        _sf("AhrRtg_SF"),
        _u("MaxChaRte", "MaxChaRte_SF"),
        _sf("MaxChaRte_SF"),
        _u("MaxDisChaRte", "MaxDisChaRte_SF"),
        _sf("MaxDisChaRte_SF"),
        Point("Pad", "pad"),
    ),
)

SETTINGS = ModelLayout(
    121,
    "settings",
    (
        _u("WMax", "WMax_SF"),
        _u("VRef", "VRef_SF"),
        _i("VRefOfs", "VRefOfs_SF"),
        _u("VMax", "VMinMax_SF"),
        _u("VMin", "VMinMax_SF"),
        _u("VAMax", "VAMax_SF"),
        _i("VArMaxQ1", "VArMax_SF"),
        _i("VArMaxQ2", "VArMax_SF"),
        _i("VArMaxQ3", "VArMax_SF"),
        _i("VArMaxQ4", "VArMax_SF"),
        _u("WGra", "WGra_SF"),
        _i("PFMinQ1", "PFMin_SF"),
        _i("PFMinQ2", "PFMin_SF"),
        _i("PFMinQ3", "PFMin_SF"),
        _i("PFMinQ4", "PFMin_SF"),
        _e("VArAct"),
        _e("ClcTotVA"),
        _u("MaxRmpRte", "MaxRmpRte_SF"),
        _u("ECPNomHz", "ECPNomHz_SF"),
        _e("ConnPh"),
        _sf("WMax_SF"),
        _sf("VRef_SF"),
        _sf("VRefOfs_SF"),
        _sf("VMinMax_SF"),
        _sf("VAMax_SF"),
        _sf("VArMax_SF"),
        _sf("WGra_SF"),
        _sf("PFMin_SF"),
        _sf("MaxRmpRte_SF"),
        _sf("ECPNomHz_SF"),
    ),
)

CONTROLS = ModelLayout(
    123,
    "controls",
    (
        _u("Conn_WinTms", w=True),
        _u("Conn_RvrtTms", w=True),
        _e("Conn", w=True),
        _u("WMaxLimPct", "WMaxLimPct_SF", w=True),
        _u("WMaxLimPct_WinTms", w=True),
        _u("WMaxLimPct_RvrtTms", w=True),
        _u("WMaxLimPct_RmpTms", w=True),
        _e("WMaxLim_Ena", w=True),
        _i("OutPFSet", "OutPFSet_SF", w=True),
        _u("OutPFSet_WinTms", w=True),
        _u("OutPFSet_RvrtTms", w=True),
        _u("OutPFSet_RmpTms", w=True),
        _e("OutPFSet_Ena", w=True),
        _i("VArWMaxPct", "VArPct_SF", w=True),
        _i("VArMaxPct", "VArPct_SF", w=True),
        _i("VArAvalPct", "VArPct_SF", w=True),
        _u("VArPct_WinTms", w=True),
        _u("VArPct_RvrtTms", w=True),
        _u("VArPct_RmpTms", w=True),
        _e("VArPct_Mod", w=True),
        _e("VArPct_Ena", w=True),
        _sf("WMaxLimPct_SF"),
        _sf("OutPFSet_SF"),
        _sf("VArPct_SF"),
    ),
)

#: Curve points voltsense's server supports per curve (``NPt``; SunSpec's groups hold 20).
CURVE_POINTS = 4


def _curve_header() -> tuple[Point, ...]:
    return (
        _u("ActCrv", w=True),
        Point("ModEna", "bitfield16", 1, None, True),
        _u("WinTms", w=True),
        _u("RvrtTms", w=True),
        _u("RmpTms", w=True),
        _u("NCrv"),
        _u("NPt"),
        _sf("V_SF"),
        _sf("DeptRef_SF"),
        _sf("RmpIncDec_SF"),
    )


def _curve(y: str, ramp: str) -> tuple[Point, ...]:
    pairs: list[Point] = []
    for k in range(1, 21):
        pairs += [_u(f"V{k}", "V_SF", w=True), _i(f"{y}{k}", "DeptRef_SF", w=True)]
    return (
        _u("ActPt", w=True),
        _e("DeptRef", w=True),
        *pairs,
        Point("CrvNam", "string", 8, None, True),
        _u(ramp, w=True),
        _u("RmpDecTmm", "RmpIncDec_SF", w=True),
        _u("RmpIncTmm", "RmpIncDec_SF", w=True),
        _e("ReadOnly"),
    )


VOLT_VAR = ModelLayout(126, "volt_var", _curve_header(), _curve("VAr", "RmpTms"), n_curves=1)
VOLT_WATT = ModelLayout(132, "volt_watt", _curve_header(), _curve("W", "RmpPt1Tms"), n_curves=1)

#: The models of the map, in register order.
MODELS: tuple[ModelLayout, ...] = (
    COMMON,
    INVERTER_THREE_PHASE,
    NAMEPLATE,
    SETTINGS,
    CONTROLS,
    VOLT_VAR,
    VOLT_WATT,
)


def layout(model_id: int) -> ModelLayout:
    """The :class:`ModelLayout` of ``model_id`` (one of :data:`MODELS`)."""
    for m in MODELS:
        if m.model_id == model_id:
            return m
    raise UnknownPointError(f"no layout for SunSpec model {model_id}")


def encode_value(point: Point, value: int | str | None) -> list[int]:
    """Registers for one raw point value (``None`` = not implemented).

    Integers are the already scaled raw values; signed types use two's complement.
    """
    if point.type == "string":
        raw = b"" if value is None else str(value).encode("ascii")
        if len(raw) > 2 * point.size:
            raise InputDataError(f"{point.name}: {value!r} longer than {2 * point.size} bytes")
        raw = raw.ljust(2 * point.size, b"\x00")
        return [int.from_bytes(raw[i : i + 2], "big") for i in range(0, len(raw), 2)]
    raw_int = NOT_IMPLEMENTED[point.type] if value is None else int(value)
    if point.size == 1:
        if point.type in {"int16", "sunssf"}:
            if not -0x8000 <= raw_int <= 0x7FFF and raw_int != 0x8000:
                raise InputDataError(f"{point.name}: {raw_int} out of int16 range")
            return [raw_int & 0xFFFF]
        if not 0 <= raw_int <= 0xFFFF:
            raise InputDataError(f"{point.name}: {raw_int} out of uint16 range")
        return [raw_int]
    if not 0 <= raw_int <= 0xFFFFFFFF:
        raise InputDataError(f"{point.name}: {raw_int} out of 32-bit range")
    return [(raw_int >> 16) & 0xFFFF, raw_int & 0xFFFF]


def decode_value(point: Point, registers: Sequence[int]) -> int | str | None:
    """Raw value of one point from its registers (``None`` if not implemented)."""
    regs = list(registers[: point.size])
    if point.type == "string":
        raw = b"".join(r.to_bytes(2, "big") for r in regs).rstrip(b"\x00")
        return raw.decode("ascii", errors="replace") if raw else None
    if point.size == 1:
        value = regs[0]
        if value == NOT_IMPLEMENTED[point.type] and point.type != "pad":
            return None
        if point.type in {"int16", "sunssf"} and value >= 0x8000:
            return value - 0x10000
        return value
    value = (regs[0] << 16) | regs[1]
    if point.type != "acc32" and value == NOT_IMPLEMENTED[point.type]:
        return None
    return value
