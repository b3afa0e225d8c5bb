"""Data frames (C37.118.2-2011, Table 5), encoded and decoded against their CFG-2.

After the common header a data frame carries, for each PMU of the configuration::

    STAT(2) PHASORS(4 or 8 each) FREQ(2/4) DFREQ(2/4) ANALOG(2/4 each) DIGITAL(2 each)

Values are held in engineering units and converted on the way in and out:

- phasors are complex numbers in V and A. 16-bit integer phasors are scaled by PHUNIT
  (``scale * 1e-5`` per bit); polar integers carry the angle in 1e-4 rad.
- ``freq_hz`` is the actual frequency. As a 16-bit integer, FREQ is the deviation from
  nominal in mHz; as a float it is the frequency itself.
- ``rocof_hz_per_s``: as a 16-bit integer, DFREQ is ROCOF x 100; as a float, ROCOF.
- 16-bit integer analogs are ``raw * ANUNIT scale``.
- Absent values: NaN in a float field; 0x8000 (-32768) in a 16-bit integer field, which
  decodes to NaN (for polar integers, an angle of -32768 marks the whole phasor absent).
"""

from __future__ import annotations

import cmath
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from voltsense.live.c37118.common import (
    SUPPORTED_VERSIONS,
    FrameError,
    FrameType,
    Timestamp,
    check_frame,
)
from voltsense.live.c37118.config import ConfigFrame
from voltsense.live.c37118.crc import crc_ccitt
from voltsense.live.c37118.stat import Stat

__all__ = ["DataFrame", "PhasorSample", "data_frame_size", "decode_data", "encode_data"]

_ABSENT = -32768
_NAN = math.nan
_TWO_PI = 2.0 * math.pi
_DEFAULT_STAT = Stat()


@dataclass(frozen=True, slots=True)
class PhasorSample:
    """The measurements of one PMU at one instant: one PMU block of a data frame.

    Parameters
    ----------
    phasors : sequence of complex
        Phasors in configuration order [V] or [A] (complex: real + j imaginary).
    freq_hz : float
        Frequency [Hz].
    rocof_hz_per_s : float
        Rate of change of frequency [Hz/s].
    analogs : sequence of float
        Analog values in configuration order.
    digitals : sequence of int
        16-bit digital status words.
    stat : Stat
        The STAT word.
    """

    phasors: tuple[complex, ...]
    freq_hz: float
    rocof_hz_per_s: float = 0.0
    analogs: tuple[float, ...] = ()
    digitals: tuple[int, ...] = ()
    stat: Stat = _DEFAULT_STAT

    def __post_init__(self) -> None:
        if type(self.phasors) is not tuple:
            object.__setattr__(self, "phasors", tuple(self.phasors))
        if type(self.analogs) is not tuple:
            object.__setattr__(self, "analogs", tuple(self.analogs))
        if type(self.digitals) is not tuple:
            object.__setattr__(self, "digitals", tuple(self.digitals))

    @property
    def magnitudes(self) -> tuple[float, ...]:
        """Phasor magnitudes [V] or [A]."""
        return tuple(abs(z) for z in self.phasors)

    @property
    def angles_rad(self) -> tuple[float, ...]:
        """Phasor angles [rad] in (-pi, pi]."""
        return tuple(cmath.phase(z) for z in self.phasors)


@dataclass(frozen=True, slots=True)
class DataFrame:
    """A data frame: one timestamp and one :class:`PhasorSample` per PMU of the CFG-2.

    Parameters
    ----------
    idcode : int
        IDCODE of the stream source (equal to the CFG-2 IDCODE).
    timestamp : Timestamp
        SOC, FRACSEC and message time quality.
    pmus : sequence of PhasorSample
        One block per PMU, in configuration order.
    version : int
        Version nibble of SYNC.
    """

    idcode: int
    timestamp: Timestamp
    pmus: tuple[PhasorSample, ...]
    version: int = 2

    def __post_init__(self) -> None:
        if type(self.pmus) is not tuple:
            object.__setattr__(self, "pmus", tuple(self.pmus))

    @property
    def frame_type(self) -> FrameType:
        """Always :attr:`FrameType.DATA`."""
        return FrameType.DATA


class _PmuLayout:
    __slots__ = (
        "an_float",
        "an_scales",
        "fnom",
        "fr_float",
        "idcode",
        "n_an",
        "n_dg",
        "n_ph",
        "name",
        "ph_float",
        "ph_scales",
        "polar",
    )

    def __init__(self, cfg: ConfigFrame, k: int) -> None:
        pmu = cfg.pmus[k]
        fmt = pmu.data_format
        self.name = pmu.station_name
        self.idcode = pmu.idcode
        self.n_ph = len(pmu.phasors)
        self.n_an = len(pmu.analogs)
        self.n_dg = len(pmu.digitals)
        self.polar = fmt.polar
        self.ph_float = fmt.phasor_float
        self.an_float = fmt.analog_float
        self.fr_float = fmt.freq_float
        self.ph_scales = tuple(p.scale * 1e-5 for p in pmu.phasors)
        self.an_scales = tuple(float(a.scale) for a in pmu.analogs)
        self.fnom = float(pmu.nominal_frequency_hz)

    def fmt(self) -> str:
        ph = "ff" if self.ph_float else ("Hh" if self.polar else "hh")
        fr = "f" if self.fr_float else "h"
        an = "f" if self.an_float else "h"
        return "H" + ph * self.n_ph + fr * 2 + an * self.n_an + "H" * self.n_dg


class _Layout:
    __slots__ = ("pmus", "size", "struct")

    def __init__(self, cfg: ConfigFrame) -> None:
        self.pmus = tuple(_PmuLayout(cfg, k) for k in range(len(cfg.pmus)))
        self.struct = struct.Struct(">BBHHII" + "".join(p.fmt() for p in self.pmus))
        self.size = self.struct.size + 2


def _layout(cfg: ConfigFrame) -> _Layout:
    layout = cfg._cache.get("data_layout")
    if layout is None:
        layout = _Layout(cfg)
        cfg._cache["data_layout"] = layout
    assert isinstance(layout, _Layout)
    return layout


def data_frame_size(config: ConfigFrame) -> int:
    """FRAMESIZE of every data frame of this configuration [bytes]."""
    return _layout(config).size


def _int16(value: float, where: str) -> int:
    if value != value:  # NaN: absent data
        return _ABSENT
    raw = round(value)
    if not -32767 <= raw <= 32767:
        raise FrameError("out_of_range", f"{where}: {value!r} does not fit a 16-bit integer")
    return raw


def _encode_pmu(out: list[float | int], sample: PhasorSample, pl: _PmuLayout, k: int) -> None:
    if (
        len(sample.phasors) != pl.n_ph
        or len(sample.analogs) != pl.n_an
        or len(sample.digitals) != pl.n_dg
    ):
        raise FrameError(
            "config_mismatch",
            f"PMU {k} ({pl.name!r}) has {len(sample.phasors)} phasors, {len(sample.analogs)}"
            f" analogs and {len(sample.digitals)} digital words; its configuration says"
            f" {pl.n_ph}, {pl.n_an} and {pl.n_dg}",
        )
    out.append(sample.stat.word)
    if pl.ph_float:
        if pl.polar:
            for z in sample.phasors:
                out.append(abs(z))
                out.append(cmath.phase(z))
        else:
            for z in sample.phasors:
                out.append(z.real)
                out.append(z.imag)
    else:
        for i, z in enumerate(sample.phasors):
            s = pl.ph_scales[i]
            where = f"PMU {k} ({pl.name!r}) phasor {i}"
            if pl.polar:
                m = abs(z)
                if m != m:
                    out.append(0)
                    out.append(_ABSENT)
                    continue
                raw_m = round(m / s)
                if raw_m > 0xFFFF:
                    raise FrameError(
                        "out_of_range", f"{where}: magnitude {m!r} exceeds 65535 x {s!r}"
                    )
                out.append(raw_m)
                out.append(max(-31416, min(31416, round(cmath.phase(z) * 1e4))))
            else:
                out.append(_int16(z.real / s, where))
                out.append(_int16(z.imag / s, where))
    if pl.fr_float:
        out.append(sample.freq_hz)
        out.append(sample.rocof_hz_per_s)
    else:
        out.append(_int16((sample.freq_hz - pl.fnom) * 1000.0, f"PMU {k} FREQ deviation [mHz]"))
        out.append(_int16(sample.rocof_hz_per_s * 100.0, f"PMU {k} DFREQ x 100"))
    if pl.an_float:
        out.extend(sample.analogs)
    else:
        for i, v in enumerate(sample.analogs):
            scale = pl.an_scales[i]
            out.append(_int16(v / scale if scale else _NAN, f"PMU {k} analog {i}"))
    for i, d in enumerate(sample.digitals):
        if not 0 <= d <= 0xFFFF:
            raise FrameError("out_of_range", f"PMU {k} digital word {i}: {d} is not 16-bit")
        out.append(d)


def encode_data(frame: DataFrame, config: ConfigFrame) -> bytes:
    """Encode a data frame with the formats and scales of its configuration.

    Raises
    ------
    FrameError
        ``config_mismatch`` if the frame's IDCODE, number of PMUs or channel counts differ
        from the configuration; ``out_of_range`` if a value does not fit its field.
    """
    layout = _layout(config)
    ts = frame.timestamp
    if frame.idcode != config.idcode:
        raise FrameError(
            "config_mismatch",
            f"data frame IDCODE {frame.idcode} but the configuration is for {config.idcode}",
        )
    if len(frame.pmus) != len(layout.pmus):
        raise FrameError(
            "config_mismatch",
            f"data frame has {len(frame.pmus)} PMU blocks, its configuration {len(layout.pmus)}",
        )
    if not 0 <= ts.fracsec < config.time_base or not 0 <= ts.time_quality <= 15:
        raise FrameError(
            "out_of_range",
            f"FRACSEC {ts.fracsec} outside 0..TIME_BASE-1 ({config.time_base - 1})"
            f" or time quality {ts.time_quality} outside 0..15",
        )
    if frame.version not in SUPPORTED_VERSIONS or not 1 <= frame.idcode <= 65534:
        raise FrameError(
            "out_of_range", f"version {frame.version} or IDCODE {frame.idcode} out of range"
        )
    values: list[float | int] = [0xAA, frame.version, layout.size, frame.idcode, ts.soc]
    values.append(ts.fracsec_word)
    for k, (sample, pl) in enumerate(zip(frame.pmus, layout.pmus, strict=True)):
        _encode_pmu(values, sample, pl, k)
    try:
        body = layout.struct.pack(*values)
    except (struct.error, OverflowError) as exc:
        raise FrameError("out_of_range", f"a value does not fit its field: {exc}") from None
    return body + crc_ccitt(body).to_bytes(2, "big")


def _polar(magnitude: float, angle: float, pl: _PmuLayout, k: int) -> complex:
    """A float polar phasor; NaN in either field is absent data (NaN + NaN j).

    Raises
    ------
    FrameError
        ``bad_field`` for a negative or infinite magnitude or an infinite angle, or one
        beyond ±2π: values no PMU sends, which would otherwise flip or poison the phasor.
    """
    if magnitude != magnitude or angle != angle:
        return complex(_NAN, _NAN)
    if not (0.0 <= magnitude < math.inf and -_TWO_PI <= angle <= _TWO_PI):
        raise FrameError(
            "bad_field",
            f"PMU {pl.name!r} phasor {k // 2}: magnitude {magnitude!r}, angle {angle!r} rad; "
            "allowed: a magnitude >= 0 and finite, an angle within ±2π",
        )
    return cmath.rect(magnitude, angle)


def decode_data(buf: bytes | bytearray | memoryview, config: ConfigFrame) -> DataFrame:
    """Decode a data frame with its configuration.

    Raises
    ------
    FrameError
        Any reason of :func:`~voltsense.live.c37118.common.check_frame`;
        ``unsupported_frame`` if it is not a data frame; ``config_mismatch`` if its IDCODE
        or size differs from what the configuration implies; ``bad_field`` if FRACSEC is
        not below TIME_BASE.
    """
    layout = _layout(config)
    n = len(buf)
    if (
        n < 16
        or buf[0] != 0xAA
        or buf[1] not in (1, 2)
        or ((buf[2] << 8) | buf[3]) != n
        or crc_ccitt(memoryview(buf)[: n - 2]) != ((buf[n - 2] << 8) | buf[n - 1])
    ):
        head = check_frame(buf)  # raises the precise reason
        raise FrameError("unsupported_frame", f"{head.frame_type.name} frame, not a data frame")
    idcode = (buf[4] << 8) | buf[5]
    if idcode != config.idcode:
        raise FrameError(
            "config_mismatch",
            f"data frame IDCODE {idcode} but the configuration is for IDCODE {config.idcode}",
        )
    if n != layout.size:
        raise FrameError(
            "config_mismatch",
            f"data frame of {n} bytes but the configuration of IDCODE {config.idcode}"
            f" implies {layout.size}",
        )
    vals = layout.struct.unpack_from(buf, 0)
    ts = Timestamp.from_words(vals[4], vals[5])
    if ts.fracsec >= config.time_base:
        raise FrameError(
            "bad_field", f"FRACSEC {ts.fracsec} is not below TIME_BASE {config.time_base}"
        )
    try:
        pmus = _decode_blocks(vals, layout)
    except FrameError:
        raise
    except (ValueError, OverflowError, ArithmeticError) as exc:  # never escapes undecoded
        raise FrameError("bad_field", f"a value cannot be decoded: {exc}") from None
    return DataFrame(idcode, ts, tuple(pmus), buf[1] & 0x0F)


def _decode_blocks(vals: tuple[Any, ...], layout: _Layout) -> list[PhasorSample]:
    """The PMU blocks of an unpacked data frame."""
    i = 6
    pmus = []
    rect = cmath.rect
    for pl in layout.pmus:
        stat = Stat.from_word(vals[i])
        i += 1
        n_ph = pl.n_ph
        if pl.ph_float:
            if pl.polar:
                ph = tuple(
                    _polar(vals[j], vals[j + 1], pl, j - i) for j in range(i, i + 2 * n_ph, 2)
                )
            else:
                ph = tuple(complex(vals[j], vals[j + 1]) for j in range(i, i + 2 * n_ph, 2))
        else:
            phl = []
            for c in range(n_ph):
                a = vals[i + 2 * c]
                b = vals[i + 2 * c + 1]
                s = pl.ph_scales[c]
                if pl.polar:
                    if b == _ABSENT:
                        phl.append(complex(_NAN, _NAN))
                    else:
                        phl.append(rect(a * s, b * 1e-4))
                else:
                    phl.append(
                        complex(_NAN if a == _ABSENT else a * s, _NAN if b == _ABSENT else b * s)
                    )
            ph = tuple(phl)
        i += 2 * n_ph
        f_raw, df_raw = vals[i], vals[i + 1]
        i += 2
        if pl.fr_float:
            freq, rocof = f_raw, df_raw
        else:
            freq = _NAN if f_raw == _ABSENT else pl.fnom + f_raw / 1000.0
            rocof = _NAN if df_raw == _ABSENT else df_raw / 100.0
        if pl.an_float:
            an = tuple(vals[i : i + pl.n_an])
        else:
            an = tuple(
                _NAN if vals[i + c] == _ABSENT else vals[i + c] * pl.an_scales[c]
                for c in range(pl.n_an)
            )
        i += pl.n_an
        dg = tuple(vals[i : i + pl.n_dg])
        i += pl.n_dg
        pmus.append(PhasorSample(ph, freq, rocof, an, dg, stat))
    return pmus


def samples_of(frame: DataFrame, config: ConfigFrame) -> Sequence[tuple[int, PhasorSample]]:
    """Pairs ``(pmu idcode, sample)`` of a data frame, using the configuration's IDCODEs."""
    return [(p.idcode, s) for p, s in zip(config.pmus, frame.pmus, strict=True)]
