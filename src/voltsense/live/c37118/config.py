"""Configuration frames CFG-1 and CFG-2 (C37.118.2-2011, Table 8).

After the common header a configuration frame carries::

    TIME_BASE(4) NUM_PMU(2)
    NUM_PMU x [ STN(16) IDCODE(2) FORMAT(2) PHNMR(2) ANNMR(2) DGNMR(2)
                CHNAM(16 x (PHNMR + ANNMR + 16 x DGNMR))
                PHUNIT(4 x PHNMR) ANUNIT(4 x ANNMR) DIGUNIT(4 x DGNMR)
                FNOM(2) CFGCNT(2) ]
    DATA_RATE(2)

CFG-2 describes the stream being sent, CFG-1 the device's capabilities; both share the
layout and are one class here (``kind`` 1 or 2). CFG-3 is not supported.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from typing import Any, Literal

from voltsense.live.c37118.common import (
    EPOCH,
    HEADER_SIZE,
    FrameError,
    FrameType,
    Timestamp,
    append_crc,
    check_frame,
    pack_common,
)

__all__ = [
    "AnalogChannel",
    "ConfigFrame",
    "DataFormat",
    "DigitalWord",
    "PhasorChannel",
    "PmuConfig",
    "decode_config",
    "encode_config",
]

PhasorKind = Literal["voltage", "current"]

_U16 = struct.Struct(">H")
_PMU_HEAD = struct.Struct(">16sHHHHH")
_TB_NUM = struct.Struct(">IH")


def _clean_name(name: str) -> str:
    return name.rstrip(" \x00")


@dataclass(frozen=True, slots=True)
class DataFormat:
    """The FORMAT word: how a PMU's values are written in data frames.

    Parameters
    ----------
    polar : bool
        Phasors as magnitude and angle (True) or real and imaginary parts (False). Bit 0.
    phasor_float : bool
        Phasors as IEEE 754 32-bit floats (True) or 16-bit integers (False). Bit 1.
    analog_float : bool
        Analog values as floats or 16-bit integers. Bit 2.
    freq_float : bool
        FREQ and DFREQ as floats or 16-bit integers. Bit 3.
    """

    polar: bool = True
    phasor_float: bool = True
    analog_float: bool = True
    freq_float: bool = False

    @property
    def word(self) -> int:
        """The 16-bit FORMAT word."""
        return (
            int(self.polar)
            | int(self.phasor_float) << 1
            | int(self.analog_float) << 2
            | int(self.freq_float) << 3
        )

    @classmethod
    def from_word(cls, word: int) -> DataFormat:
        """Decode a FORMAT word (bits 15-4 are unused and ignored)."""
        return cls(bool(word & 1), bool(word & 2), bool(word & 4), bool(word & 8))


@dataclass(frozen=True, slots=True)
class PhasorChannel:
    """One phasor channel: name, voltage or current, and PHUNIT scale.

    Parameters
    ----------
    name : str
        Channel name, at most 16 ASCII characters (trailing blanks are dropped).
    kind : {"voltage", "current"}
        The most significant byte of PHUNIT (0 = voltage, 1 = current).
    scale : int
        The 24-bit PHUNIT scale: 16-bit integer phasors are worth ``scale * 1e-5`` V (or A)
        per bit. Ignored for floating-point phasors, which are in V and A.
    """

    name: str
    kind: PhasorKind = "voltage"
    scale: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "name", _clean_name(self.name))

    @property
    def unit_per_bit(self) -> float:
        """Value of one integer step [V or A]."""
        return self.scale * 1e-5


@dataclass(frozen=True, slots=True)
class AnalogChannel:
    """One analog channel.

    Parameters
    ----------
    name : str
        At most 16 ASCII characters.
    kind : int
        Most significant byte of ANUNIT: 0 single point-on-wave, 1 rms, 2 peak,
        65-255 user defined.
    scale : int
        Signed 24-bit ANUNIT scale. Convention of this codec (the standard leaves it to
        the user): a 16-bit integer analog is worth ``raw * scale``.
    """

    name: str
    kind: int = 1
    scale: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "name", _clean_name(self.name))


@dataclass(frozen=True, slots=True)
class DigitalWord:
    """One 16-bit digital status word: 16 bit names and the DIGUNIT masks.

    Parameters
    ----------
    names : tuple of 16 str
        One name per bit, least significant bit first as in CHNAM.
    normal : int
        16-bit mask of the normal state of the inputs.
    valid : int
        16-bit mask of the inputs in use.
    """

    names: tuple[str, ...]
    normal: int = 0
    valid: int = 0xFFFF

    def __post_init__(self) -> None:
        object.__setattr__(self, "names", tuple(_clean_name(n) for n in self.names))


@dataclass(frozen=True, slots=True)
class PmuConfig:
    """The configuration block of one PMU (one data stream) in a configuration frame.

    Parameters
    ----------
    station_name : str
        STN, at most 16 ASCII characters.
    idcode : int
        IDCODE of the data source (1..65534).
    data_format : DataFormat
        FORMAT of this PMU's values in data frames.
    phasors, analogs, digitals : tuple
        Channel definitions, in the order values appear in data frames.
    nominal_frequency_hz : {50, 60}
        FNOM.
    cfg_count : int
        CFGCNT, the configuration change count.
    """

    station_name: str
    idcode: int
    data_format: DataFormat = DataFormat()
    phasors: tuple[PhasorChannel, ...] = ()
    analogs: tuple[AnalogChannel, ...] = ()
    digitals: tuple[DigitalWord, ...] = ()
    nominal_frequency_hz: Literal[50, 60] = 50
    cfg_count: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "station_name", _clean_name(self.station_name))
        object.__setattr__(self, "phasors", tuple(self.phasors))
        object.__setattr__(self, "analogs", tuple(self.analogs))
        object.__setattr__(self, "digitals", tuple(self.digitals))

    @property
    def voltage_indices(self) -> tuple[int, ...]:
        """Positions of the voltage phasors among :attr:`phasors`."""
        return tuple(i for i, p in enumerate(self.phasors) if p.kind == "voltage")

    @property
    def current_indices(self) -> tuple[int, ...]:
        """Positions of the current phasors among :attr:`phasors`."""
        return tuple(i for i, p in enumerate(self.phasors) if p.kind == "current")


@dataclass(frozen=True)
class ConfigFrame:
    """A CFG-1 or CFG-2 frame.

    Parameters
    ----------
    idcode : int
        IDCODE of the stream source (the PMU, or the PDC for a combined stream).
    pmus : tuple of PmuConfig
        One block per PMU in the stream (NUM_PMU = ``len(pmus)``).
    time_base : int
        TIME_BASE: FRACSEC counts in units of ``1 / time_base`` s (24-bit).
    data_rate : int
        DATA_RATE: frames per second if positive, seconds per frame if negative.
    timestamp : Timestamp
        When the frame was sent.
    kind : {1, 2}
        CFG-1 (capabilities) or CFG-2 (the stream being sent).
    version : int
        Version nibble of SYNC (1 = 2005, 2 = 2011).
    """

    idcode: int
    pmus: tuple[PmuConfig, ...]
    time_base: int = 1_000_000
    data_rate: int = 10
    timestamp: Timestamp = EPOCH
    kind: Literal[1, 2] = 2
    version: int = 2
    #: Scratch space for derived, cached things (the data-frame layout); not compared.
    _cache: dict[str, Any] = field(
        default_factory=dict, init=False, repr=False, compare=False, hash=False
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "pmus", tuple(self.pmus))

    @property
    def frame_type(self) -> FrameType:
        """:attr:`FrameType.CFG1` or :attr:`FrameType.CFG2`."""
        return FrameType.CFG1 if self.kind == 1 else FrameType.CFG2

    @property
    def num_pmu(self) -> int:
        """NUM_PMU."""
        return len(self.pmus)

    @property
    def frame_period_s(self) -> float:
        """Seconds between data frames (from DATA_RATE; ``nan`` if DATA_RATE is 0)."""
        if self.data_rate > 0:
            return 1.0 / self.data_rate
        if self.data_rate < 0:
            return float(-self.data_rate)
        return math.nan

    def pmu(self, idcode: int) -> PmuConfig:
        """The block of the PMU with this IDCODE (``KeyError`` if absent)."""
        for p in self.pmus:
            if p.idcode == idcode:
                return p
        raise KeyError(idcode)

    def with_timestamp(self, timestamp: Timestamp) -> ConfigFrame:
        """The same configuration with another timestamp."""
        return ConfigFrame(
            self.idcode,
            self.pmus,
            self.time_base,
            self.data_rate,
            timestamp,
            self.kind,
            self.version,
        )

    def problems(self) -> list[str]:
        """Every reason this configuration cannot be encoded (empty if it can)."""
        return _config_problems(self)


def _name_problems(where: str, name: str) -> list[str]:
    problems = []
    if len(name) > 16:
        problems.append(f"{where} {name!r} is longer than 16 characters")
    if not name.isascii():
        problems.append(f"{where} {name!r} is not ASCII")
    return problems


def _config_problems(cfg: ConfigFrame) -> list[str]:
    problems = cfg.timestamp.validate()
    if cfg.kind not in (1, 2):
        problems.append(f"kind {cfg.kind!r} is not 1 (CFG-1) or 2 (CFG-2)")
    if not 1 <= cfg.idcode <= 65534:
        problems.append(f"IDCODE {cfg.idcode} outside 1..65534")
    if not 1 <= cfg.time_base <= 0xFFFFFF:
        problems.append(f"TIME_BASE {cfg.time_base} outside 1..16777215")
    if not -32767 <= cfg.data_rate <= 32767:
        problems.append(f"DATA_RATE {cfg.data_rate} outside -32767..32767")
    if not 1 <= len(cfg.pmus) <= 65535:
        problems.append(f"NUM_PMU {len(cfg.pmus)} outside 1..65535")
    for k, pmu in enumerate(cfg.pmus):
        where = f"PMU {k} ({pmu.station_name!r})"
        problems += _name_problems(f"{where}: station name", pmu.station_name)
        if not 1 <= pmu.idcode <= 65534:
            problems.append(f"{where}: IDCODE {pmu.idcode} outside 1..65534")
        if pmu.nominal_frequency_hz not in (50, 60):
            problems.append(f"{where}: nominal frequency {pmu.nominal_frequency_hz} not 50 or 60")
        if not 0 <= pmu.cfg_count <= 0xFFFF:
            problems.append(f"{where}: CFGCNT {pmu.cfg_count} outside 0..65535")
        counts = (("phasors", pmu.phasors), ("analogs", pmu.analogs), ("digitals", pmu.digitals))
        for what, seq in counts:
            if len(seq) > 0xFFFF:
                problems.append(f"{where}: {len(seq)} {what}, more than 65535")
        for ph in pmu.phasors:
            problems += _name_problems(f"{where}: phasor name", ph.name)
            if ph.kind not in ("voltage", "current"):
                problems.append(f"{where}: phasor {ph.name!r} kind {ph.kind!r} not voltage/current")
            low = 0 if pmu.data_format.phasor_float else 1
            if not low <= ph.scale <= 0xFFFFFF:
                problems.append(
                    f"{where}: phasor {ph.name!r} PHUNIT {ph.scale} outside {low}..16777215"
                )
        for an in pmu.analogs:
            problems += _name_problems(f"{where}: analog name", an.name)
            if not 0 <= an.kind <= 255:
                problems.append(f"{where}: analog {an.name!r} kind {an.kind} outside 0..255")
            if not -0x800000 <= an.scale <= 0x7FFFFF:
                problems.append(f"{where}: analog {an.name!r} ANUNIT {an.scale} not signed 24-bit")
        for dg in pmu.digitals:
            if len(dg.names) != 16:
                problems.append(f"{where}: a digital word has {len(dg.names)} names, not 16")
            for nm in dg.names:
                problems += _name_problems(f"{where}: digital name", nm)
            for mask_name, mask in (("normal", dg.normal), ("valid", dg.valid)):
                if not 0 <= mask <= 0xFFFF:
                    problems.append(f"{where}: digital {mask_name} mask {mask} not 16-bit")
    return problems


def _name_bytes(name: str) -> bytes:
    return name.encode("ascii").ljust(16, b" ")


def encode_config(cfg: ConfigFrame) -> bytes:
    """Encode a CFG-1 or CFG-2 frame.

    Raises
    ------
    FrameError
        ``out_of_range`` listing every field that does not fit.
    """
    problems = _config_problems(cfg)
    if problems:
        raise FrameError("out_of_range", "; ".join(problems))
    parts = [_TB_NUM.pack(cfg.time_base, len(cfg.pmus))]
    for pmu in cfg.pmus:
        parts.append(
            _PMU_HEAD.pack(
                _name_bytes(pmu.station_name),
                pmu.idcode,
                pmu.data_format.word,
                len(pmu.phasors),
                len(pmu.analogs),
                len(pmu.digitals),
            )
        )
        names = [p.name for p in pmu.phasors] + [a.name for a in pmu.analogs]
        for dg in pmu.digitals:
            names += list(dg.names)
        parts.append(b"".join(_name_bytes(n) for n in names))
        parts += [
            (((1 if p.kind == "current" else 0) << 24) | p.scale).to_bytes(4, "big")
            for p in pmu.phasors
        ]
        parts += [((a.kind << 24) | (a.scale & 0xFFFFFF)).to_bytes(4, "big") for a in pmu.analogs]
        parts += [((d.normal << 16) | d.valid).to_bytes(4, "big") for d in pmu.digitals]
        parts.append(_U16.pack(1 if pmu.nominal_frequency_hz == 50 else 0))
        parts.append(_U16.pack(pmu.cfg_count))
    parts.append(cfg.data_rate.to_bytes(2, "big", signed=True))
    body = b"".join(parts)
    size = HEADER_SIZE + len(body) + 2
    head = pack_common(cfg.frame_type, cfg.version, size, cfg.idcode, cfg.timestamp)
    return append_crc(head + body)


def _name(raw: bytes) -> str:
    return _clean_name(raw.decode("latin-1"))


def decode_config(buf: bytes | bytearray | memoryview) -> ConfigFrame:
    """Decode a CFG-1 or CFG-2 frame (whole frame, CRC included).

    Raises
    ------
    FrameError
        Any reason of :func:`~voltsense.live.c37118.common.check_frame`;
        ``unsupported_frame`` if the frame is not CFG-1 or CFG-2; ``bad_size`` if the
        channel counts do not add up to FRAMESIZE; ``bad_field`` for NUM_PMU = 0,
        TIME_BASE = 0 or a PHUNIT type other than voltage/current.
    """
    data = bytes(buf)
    head = check_frame(data)
    if head.frame_type not in (FrameType.CFG1, FrameType.CFG2):
        raise FrameError("unsupported_frame", f"{head.frame_type.name} is not CFG-1 or CFG-2")
    end = len(data) - 2
    if end < HEADER_SIZE + 6 + 2:
        raise FrameError("bad_size", f"configuration frame of {len(data)} bytes is too short")
    tb_word, num_pmu = _TB_NUM.unpack_from(data, HEADER_SIZE)
    time_base = tb_word & 0xFFFFFF
    if time_base == 0:
        raise FrameError("bad_field", "TIME_BASE is 0")
    if num_pmu == 0:
        raise FrameError("bad_field", "NUM_PMU is 0")
    pos = HEADER_SIZE + 6
    pmus = []
    for k in range(num_pmu):
        if pos + _PMU_HEAD.size > end:
            raise FrameError(
                "bad_size", f"frame ends inside the block of PMU {k} of {num_pmu} (NUM_PMU)"
            )
        stn, idcode, fmt_word, phnmr, annmr, dgnmr = _PMU_HEAD.unpack_from(data, pos)
        pos += _PMU_HEAD.size
        n_names = phnmr + annmr + 16 * dgnmr
        need = 16 * n_names + 4 * (phnmr + annmr + dgnmr) + 4
        if pos + need > end:
            raise FrameError(
                "bad_size",
                f"PMU {k} declares {phnmr} phasors, {annmr} analogs and {dgnmr} digital words"
                f" ({need} more bytes) but the frame ends {end - pos} bytes later",
            )
        names = [_name(data[pos + 16 * i : pos + 16 * i + 16]) for i in range(n_names)]
        pos += 16 * n_names
        units = struct.unpack_from(f">{phnmr + annmr + dgnmr}I", data, pos)
        pos += 4 * (phnmr + annmr + dgnmr)
        fnom_word, cfg_count = struct.unpack_from(">HH", data, pos)
        pos += 4
        fmt = DataFormat.from_word(fmt_word)
        phasors = []
        for i in range(phnmr):
            unit = units[i]
            ptype = unit >> 24
            if ptype > 1:
                raise FrameError(
                    "bad_field", f"PMU {k} phasor {i}: PHUNIT type {ptype} is not 0 (V) or 1 (A)"
                )
            phasors.append(
                PhasorChannel(names[i], "current" if ptype else "voltage", unit & 0xFFFFFF)
            )
        analogs = []
        for i in range(annmr):
            unit = units[phnmr + i]
            scale = unit & 0xFFFFFF
            if scale & 0x800000:
                scale -= 0x1000000
            analogs.append(AnalogChannel(names[phnmr + i], unit >> 24, scale))
        digitals = []
        for i in range(dgnmr):
            unit = units[phnmr + annmr + i]
            first = phnmr + annmr + 16 * i
            word_names = tuple(names[first : first + 16])
            digitals.append(DigitalWord(word_names, unit >> 16, unit & 0xFFFF))
        pmus.append(
            PmuConfig(
                _name(stn),
                idcode,
                fmt,
                tuple(phasors),
                tuple(analogs),
                tuple(digitals),
                50 if fnom_word & 1 else 60,
                cfg_count,
            )
        )
    if pos + 2 != end:
        raise FrameError(
            "bad_size",
            f"{end - pos - 2} bytes left over after the {num_pmu} PMU block(s) and DATA_RATE",
        )
    data_rate = int.from_bytes(data[pos : pos + 2], "big", signed=True)
    kind: Literal[1, 2] = 1 if head.frame_type == FrameType.CFG1 else 2
    return ConfigFrame(
        head.idcode, tuple(pmus), time_base, data_rate, head.timestamp, kind, head.version
    )
