"""C37.118.2 codec: bit layouts, round trips (hypothesis), errors, fuzzing, pyc37 cross-checks.

The strategies defined here are reused by the other C37.118 test modules.
"""

from __future__ import annotations

import cmath
import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from voltsense.errors import ProtocolError
from voltsense.live.c37118 import (
    AnalogChannel,
    Command,
    CommandFrame,
    ConfigFrame,
    DataError,
    DataFormat,
    DataFrame,
    DigitalWord,
    FrameError,
    FrameType,
    HeaderFrame,
    PhasorChannel,
    PhasorSample,
    PmuConfig,
    Stat,
    Timestamp,
    crc_ccitt,
    crc_ccitt_bitwise,
    data_frame_size,
    decode_config,
    decode_data,
    decode_frame,
    encode_command,
    encode_config,
    encode_data,
    encode_frame,
    encode_header,
    peek_header,
)
from voltsense.live.c37118.common import REJECT_REASONS

pyc37_frame = pytest.importorskip("pyc37.frame")
pyc37_utils = pytest.importorskip("pyc37.utils")

# ----------------------------------------------------------------------------- strategies

NAME_CHARS = st.characters(min_codepoint=0x21, max_codepoint=0x7E)
names = st.text(NAME_CHARS, min_size=1, max_size=16)
short_names = st.sampled_from(["BRK1", "S", "ABCDEFGHIJKLMNOP", "trip 2"])
idcodes = st.integers(1, 65534)
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)


@st.composite
def timestamps(draw: st.DrawFn, time_base: int = 1_000_000) -> Timestamp:
    return Timestamp(
        draw(st.integers(0, 2**32 - 1)),
        draw(st.integers(0, time_base - 1)),
        draw(st.integers(0, 15)),
        draw(st.booleans()),
        draw(st.booleans()),
        draw(st.booleans()),
    )


stats = st.builds(
    Stat,
    data_error=st.integers(0, 3),
    in_sync=st.booleans(),
    sorted_by_arrival=st.booleans(),
    trigger=st.booleans(),
    config_change=st.booleans(),
    data_modified=st.booleans(),
    time_quality=st.integers(0, 7),
    unlocked_time=st.integers(0, 3),
    trigger_reason=st.integers(0, 15),
)
formats = st.builds(DataFormat, st.booleans(), st.booleans(), st.booleans(), st.booleans())


@st.composite
def pmu_configs(draw: st.DrawFn, idcode: int | None = None, max_channels: int = 4) -> PmuConfig:
    fmt = draw(formats)
    phasors = draw(
        st.lists(
            st.builds(
                PhasorChannel,
                names,
                st.sampled_from(["voltage", "current"]),
                st.integers(1, 0xFFFFFF),
            ),
            max_size=max_channels,
        )
    )
    analogs = draw(
        st.lists(
            st.builds(
                AnalogChannel,
                names,
                st.sampled_from([0, 1, 2, 65, 255]),
                st.integers(-0x800000, 0x7FFFFF).filter(bool),
            ),
            max_size=3,
        )
    )
    digitals = draw(
        st.lists(
            st.builds(
                DigitalWord,
                st.lists(short_names, min_size=16, max_size=16).map(tuple),
                st.integers(0, 0xFFFF),
                st.integers(0, 0xFFFF),
            ),
            max_size=1,
        )
    )
    return PmuConfig(
        draw(names),
        idcode if idcode is not None else draw(idcodes),
        fmt,
        tuple(phasors),
        tuple(analogs),
        tuple(digitals),
        draw(st.sampled_from([50, 60])),
        draw(st.integers(0, 0xFFFF)),
    )


@st.composite
def config_frames(draw: st.DrawFn, max_pmus: int = 3) -> ConfigFrame:
    n = draw(st.integers(1, max_pmus))
    idcode = draw(idcodes)
    pmus = [draw(pmu_configs(idcode if (n == 1) else None)) for _ in range(n)]
    time_base = draw(st.sampled_from([1, 1000, 1_000_000, 0xFFFFFF]) | st.integers(1, 0xFFFFFF))
    return ConfigFrame(
        idcode,
        tuple(pmus),
        time_base,
        draw(st.integers(-32767, 32767)),
        draw(timestamps(time_base)),
        draw(st.sampled_from([1, 2])),
        draw(st.sampled_from([1, 2])),
    )


def _exact_value(draw: st.DrawFn, is_float: bool, unit: float, lo: int, hi: int) -> float:
    """A value the codec carries exactly: a float32, or an integer multiple of ``unit``."""
    if is_float:
        return draw(f32)
    return draw(st.integers(lo, hi)) * unit


@st.composite
def samples_for(draw: st.DrawFn, pmu: PmuConfig) -> PhasorSample:
    """Sample values exactly representable in ``pmu``'s formats (rectangular), or any
    reasonable values (polar, compared approximately)."""
    fmt = pmu.data_format
    phasors = []
    for ch in pmu.phasors:
        if fmt.polar:
            if fmt.phasor_float:
                mag = draw(st.floats(0, 1e5, width=32))
            else:
                mag = draw(st.integers(0, 0xFFFF)) * ch.unit_per_bit
            ang = draw(st.floats(-3.14159, 3.14159))
            phasors.append(cmath.rect(mag, ang))
        else:
            re = _exact_value(draw, fmt.phasor_float, ch.unit_per_bit, -32767, 32767)
            im = _exact_value(draw, fmt.phasor_float, ch.unit_per_bit, -32767, 32767)
            phasors.append(complex(re, im))
    if fmt.freq_float:
        freq = draw(st.floats(40, 70, width=32))
        rocof = draw(st.floats(-10, 10, width=32))
    else:
        freq = pmu.nominal_frequency_hz + draw(st.integers(-32767, 32767)) / 1000.0
        rocof = draw(st.integers(-32767, 32767)) / 100.0
    analogs = [
        _exact_value(
            draw, fmt.analog_float, float(a.scale), -32767 // abs(a.scale), 32767 // abs(a.scale)
        )
        for a in pmu.analogs
    ]
    digitals = [draw(st.integers(0, 0xFFFF)) for _ in pmu.digitals]
    return PhasorSample(tuple(phasors), freq, rocof, tuple(analogs), tuple(digitals), draw(stats))


@st.composite
def config_and_data(draw: st.DrawFn, max_pmus: int = 3) -> tuple[ConfigFrame, DataFrame]:
    cfg = draw(config_frames(max_pmus))
    frame = DataFrame(
        cfg.idcode,
        draw(timestamps(cfg.time_base)),
        tuple(draw(samples_for(p)) for p in cfg.pmus),
        draw(st.sampled_from([1, 2])),
    )
    return cfg, frame


def simple_config(
    *,
    idcode: int = 7,
    fmt: DataFormat | None = None,
    n_v: int = 3,
    n_i: int = 3,
    data_rate: int = 10,
    station: str = "B03",
) -> ConfigFrame:
    """A one-PMU CFG-2 with ``n_v`` voltage and ``n_i`` current phasors."""
    phasors = tuple(PhasorChannel(f"V{k}", "voltage", 1000) for k in range(n_v)) + tuple(
        PhasorChannel(f"I{k}", "current", 100) for k in range(n_i)
    )
    pmu = PmuConfig(station, idcode, fmt or DataFormat(), phasors)
    return ConfigFrame(idcode, (pmu,), 1_000_000, data_rate, Timestamp(1_658_102_400, 0))


def assert_sample_close(got: PhasorSample, want: PhasorSample, pmu: PmuConfig) -> None:
    fmt = pmu.data_format
    assert got.stat == want.stat
    assert got.digitals == want.digitals
    for ch, g, w in zip(pmu.phasors, got.phasors, want.phasors, strict=True):
        if fmt.polar:
            # angle to float32 or 1e-4 rad, magnitude to float32 or one step
            tol_m = abs(w) * 1e-6 + (0 if fmt.phasor_float else ch.unit_per_bit * 0.5) + 1e-9
            assert abs(abs(g) - abs(w)) <= tol_m * 1.01
            tol_a = 1e-6 if fmt.phasor_float else 0.5e-4
            assert abs(g - w) <= abs(w) * tol_a * 1.01 + tol_m * 1.01 + 1e-9
        else:
            assert g == w
    if fmt.freq_float:
        assert got.freq_hz == want.freq_hz and got.rocof_hz_per_s == want.rocof_hz_per_s
    else:
        assert got.freq_hz == pytest.approx(want.freq_hz, abs=1e-9)
        assert got.rocof_hz_per_s == pytest.approx(want.rocof_hz_per_s, abs=1e-9)
    assert got.analogs == pytest.approx(want.analogs, abs=1e-9, rel=1e-12)


# ----------------------------------------------------------------------------- CRC


def test_crc_check_value() -> None:
    # CRC-16/CCITT-FALSE catalogue check value (poly 0x1021, init 0xFFFF, no reflection)
    assert crc_ccitt(b"123456789") == 0x29B1
    assert crc_ccitt_bitwise(b"123456789") == 0x29B1
    assert crc_ccitt(b"") == 0xFFFF


@given(st.binary(max_size=300))
def test_crc_matches_bitwise_reference_and_pyc37(data: bytes) -> None:
    want = crc_ccitt_bitwise(data)
    assert crc_ccitt(data) == want
    assert pyc37_utils.crc16xmodem(data, 0xFFFF) == want


# ----------------------------------------------------------------------------- bit layouts


def test_stat_bit_positions() -> None:
    assert Stat().word == 0
    assert Stat(data_error=DataError.TEST_MODE).word == 0x8000
    assert Stat(data_error=DataError.PMU_ERROR).word == 0x4000
    assert Stat(in_sync=False).word == 0x2000
    assert Stat(sorted_by_arrival=True).word == 0x1000
    assert Stat(trigger=True).word == 0x0800
    assert Stat(config_change=True).word == 0x0400
    assert Stat(data_modified=True).word == 0x0200
    assert Stat(time_quality=7).word == 0x01C0
    assert Stat(time_quality=1).word == 0x0040
    assert Stat(unlocked_time=3).word == 0x0030
    assert Stat(trigger_reason=15).word == 0x000F
    assert not Stat(data_error=3).usable and Stat().usable


def test_stat_every_word_round_trips() -> None:
    for word in range(0x10000):
        assert Stat.from_word(word).word == word


def test_stat_rejects_out_of_range_fields() -> None:
    with pytest.raises(FrameError, match="time_quality=8"):
        Stat(time_quality=8)
    with pytest.raises(ProtocolError):
        Stat(data_error=4, trigger_reason=16)


@given(
    st.just("ok"),
    st.booleans(),
    st.sampled_from(["timestamp", "arrival"]),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.integers(0, 7),
    st.integers(0, 3),
    st.integers(0, 7),
)
def test_stat_word_matches_pyc37(
    status: str,
    sync: bool,
    sorting: str,
    trigger: bool,
    cfg_change: bool,
    modified: bool,
    tq: int,
    unlocked: int,
    reason: int,
) -> None:
    theirs = pyc37_frame.DataFrame._stat2int(
        status, sync, sorting, trigger, cfg_change, modified, tq, unlocked, reason
    )
    ours = Stat(
        0,
        sync,
        sorting == "arrival",
        trigger,
        cfg_change,
        modified,
        tq,
        unlocked,
        reason,
    )
    assert ours.word == theirs


def test_pyc37_misplaces_the_data_error_bits() -> None:
    """pyc37 shifts its measurement status one bit too far: its "error" (1) lands on bit 15,
    which the standard (and we) read as 0b10, "test mode / do not use". Documented here so
    a fix in pyc37 shows up; only data_error = 0 is compared in the test above."""
    word = pyc37_frame.DataFrame._stat2int("error", True, "timestamp", False, False, False, 0)
    assert word == 0x8000
    assert Stat.from_word(word).data_error == DataError.TEST_MODE


def test_fracsec_word_layout() -> None:
    ts = Timestamp(0, 0x123456, time_quality=0xB, leap_second_pending=True)
    assert ts.fracsec_word == 0x1B123456
    assert Timestamp(0, 1, leap_second_occurred=True).fracsec_word == 0x20000001
    assert Timestamp(0, 1, leap_second_delete=True).fracsec_word == 0x40000001


@given(st.integers(0, 2**31 - 1), st.integers(0, 2**32 - 1))
def test_fracsec_word_round_trips(word: int, soc: int) -> None:
    assert Timestamp.from_words(soc, word).fracsec_word == word


@given(
    st.integers(0, 0xFFFFFF),
    st.sampled_from(["+", "-"]),
    st.booleans(),
    st.booleans(),
    st.sampled_from([0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 15]),
)
def test_fracsec_word_matches_pyc37(fr: int, leap_dir: str, occ: bool, pen: bool, tq: int) -> None:
    frame = pyc37_frame.CommandFrame(1, "start")
    frame.set_frasec(fr, leap_dir, occ, pen, tq)
    ours = Timestamp(0, fr, tq, pen, occ, leap_dir == "-")
    assert ours.fracsec_word == frame._frasec


def test_unix_time_conversion() -> None:
    ts = Timestamp.from_unix_ns(1_658_102_400_123_456_789, 1_000_000)
    assert (ts.soc, ts.fracsec) == (1_658_102_400, 123_456)
    assert ts.to_unix_ns(1_000_000) == 1_658_102_400_123_456_000
    assert ts.seconds(1_000_000) == pytest.approx(1_658_102_400.123456)
    assert Timestamp(10, 1, 0).to_unix_ns(3) == 10_333_333_333


def test_format_word_matches_pyc37() -> None:
    for word in range(16):
        fmt = DataFormat.from_word(word)
        assert fmt.word == word
        assert (
            pyc37_frame.CommonFrame._format2int(
                fmt.polar, fmt.phasor_float, fmt.analog_float, fmt.freq_float
            )
            == word
        )
    assert DataFormat.from_word(0xFFF0 | 5) == DataFormat.from_word(5)


# ----------------------------------------------------------------------------- round trips


@settings(max_examples=80, suppress_health_check=[HealthCheck.too_slow])
@given(config_frames())
def test_config_round_trip(cfg: ConfigFrame) -> None:
    raw = encode_config(cfg)
    assert len(raw) == int.from_bytes(raw[2:4], "big")
    back = decode_frame(raw)
    assert back == cfg
    assert encode_frame(back) == raw
    assert peek_header(raw).frame_type == (FrameType.CFG1 if cfg.kind == 1 else FrameType.CFG2)


@settings(max_examples=120, suppress_health_check=[HealthCheck.too_slow])
@given(config_and_data())
def test_data_round_trip(pair: tuple[ConfigFrame, DataFrame]) -> None:
    cfg, frame = pair
    raw = encode_data(frame, cfg)
    assert len(raw) == data_frame_size(cfg)
    back = decode_frame(raw, config=cfg)
    assert isinstance(back, DataFrame)
    assert back.idcode == frame.idcode
    assert back.timestamp == frame.timestamp
    assert back.version == frame.version
    for pmu, got, want in zip(cfg.pmus, back.pmus, frame.pmus, strict=True):
        assert_sample_close(got, want, pmu)
    # the bytes are a fixed point once decoded: decode(encode(x)) re-encodes identically
    # (polar values may move by one rounding step, so compare the rectangular ones only)
    if not any(p.data_format.polar for p in cfg.pmus):
        assert encode_data(back, cfg) == raw


@given(
    idcodes,
    st.integers(0, 0xFFFF),
    timestamps(),
    st.binary(max_size=40).map(lambda b: b[: len(b) // 2 * 2]),
    st.sampled_from([1, 2]),
)
def test_command_round_trip(idcode: int, cmd: int, ts: Timestamp, ext: bytes, ver: int) -> None:
    frame = CommandFrame(idcode, cmd, ts, ext, ver)
    assert decode_frame(encode_frame(frame)) == frame


@given(idcodes, st.text(st.characters(max_codepoint=127), max_size=200), timestamps())
def test_header_round_trip(idcode: int, text: str, ts: Timestamp) -> None:
    frame = HeaderFrame(idcode, text, ts)
    assert decode_frame(encode_frame(frame)) == frame


def test_command_known_codes() -> None:
    assert CommandFrame(1, 5).known is Command.SEND_CFG2
    assert CommandFrame(1, 0x0123).known is None
    assert encode_command(CommandFrame(1, Command.TURN_ON))[14:16] == b"\x00\x02"


def test_absent_values_round_trip_as_nan() -> None:
    for fmt in (DataFormat(False, False, False, False), DataFormat(True, False, False, False)):
        cfg = ConfigFrame(
            3,
            (PmuConfig("X", 3, fmt, (PhasorChannel("V"),), (AnalogChannel("A", 1, 2),)),),
        )
        nan = math.nan
        frame = DataFrame(
            3, Timestamp(5, 0), (PhasorSample((complex(nan, nan),), nan, nan, (nan,)),)
        )
        raw = encode_data(frame, cfg)
        assert raw.count(b"\x80\x00") >= 4
        got = decode_data(raw, cfg).pmus[0]
        assert cmath.isnan(got.phasors[0])
        assert math.isnan(got.freq_hz) and math.isnan(got.rocof_hz_per_s)
        assert math.isnan(got.analogs[0])


def test_integer_scaling_follows_phunit() -> None:
    fmt = DataFormat(polar=False, phasor_float=False, analog_float=False, freq_float=False)
    cfg = ConfigFrame(
        9,
        (
            PmuConfig(
                "S",
                9,
                fmt,
                (PhasorChannel("V", "voltage", 1000), PhasorChannel("I", "current", 20)),
                (AnalogChannel("A", 1, 3),),
                nominal_frequency_hz=60,
            ),
        ),
    )
    sample = PhasorSample((complex(230.0, -1.5), complex(0.1, 0.2)), 59.95, -0.5, (30.0,))
    raw = encode_data(DataFrame(9, Timestamp(1, 0), (sample,)), cfg)
    words = struct.unpack(">hhhhhhh", raw[16:30])
    # 0.01 V per bit, 0.0002 A per bit, FREQ in mHz from 60 Hz, DFREQ x 100, analog / 3
    assert words == (23000, -150, 500, 1000, -50, -50, 10)


def test_polar_integer_angle_units() -> None:
    fmt = DataFormat(polar=True, phasor_float=False)
    cfg = ConfigFrame(9, (PmuConfig("S", 9, fmt, (PhasorChannel("V", "voltage", 1000),)),))
    raw = encode_data(
        DataFrame(9, Timestamp(1, 0), (PhasorSample((cmath.rect(230.0, -2.0),), 50.0),)), cfg
    )
    assert struct.unpack(">Hh", raw[16:20]) == (23000, -20000)


@settings(max_examples=30, suppress_health_check=[HealthCheck.too_slow])
@given(config_and_data(max_pmus=3))
def test_multi_pmu_blocks_decode_in_order(pair: tuple[ConfigFrame, DataFrame]) -> None:
    cfg, frame = pair
    back = decode_data(encode_data(frame, cfg), cfg)
    assert len(back.pmus) == cfg.num_pmu
    assert [s.stat for s in back.pmus] == [s.stat for s in frame.pmus]


# ----------------------------------------------------------------------------- errors


def _cmd_bytes() -> bytes:
    return encode_command(CommandFrame(7, Command.SEND_CFG2, Timestamp(10, 0)))


def _with_crc(body: bytes) -> bytes:
    return body + crc_ccitt(body).to_bytes(2, "big")


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda b: b"\x55" + b[1:], "bad_sync"),
        (lambda b: _with_crc(b[:1] + bytes([b[1] | 0x80]) + b[2:-2]), "bad_sync"),
        (lambda b: _with_crc(b[:1] + b"\x64" + b[2:-2]), "unknown_frame_type"),
        (lambda b: _with_crc(b[:1] + b"\x73" + b[2:-2]), "unknown_frame_type"),
        (lambda b: _with_crc(b[:1] + b"\x40" + b[2:-2]), "unsupported_version"),
        (lambda b: _with_crc(b[:1] + b"\x43" + b[2:-2]), "unsupported_version"),
        (lambda b: _with_crc(b[:2] + b"\x00\x0f" + b[4:-2]), "bad_size"),
        (lambda b: b[:10], "truncated"),
        (lambda b: b[:-1], "truncated"),
        (lambda b: b + b"\x00", "bad_size"),
        (lambda b: b[:-1] + bytes([b[-1] ^ 1]), "bad_crc"),
        (lambda b: b[:15] + bytes([b[15] ^ 0x10]) + b[16:], "bad_crc"),
        (lambda b: _with_crc(b[:1] + b"\x52" + b[2:-2]), "unsupported_frame"),
        (lambda b: _with_crc(b[:1] + b"\x42" + b"\x00\x11" + b[4:-2] + b"\x00"), "bad_size"),
    ],
)
def test_decode_errors_name_the_reason(mutate: object, reason: str) -> None:
    raw = mutate(_cmd_bytes())  # type: ignore[operator]
    with pytest.raises(FrameError) as info:
        decode_frame(raw)
    assert info.value.reason == reason
    assert isinstance(info.value, ProtocolError)
    assert reason.replace("_", " ") in str(info.value)


def test_data_frame_needs_its_config() -> None:
    cfg = simple_config()
    other = simple_config(idcode=8)
    bigger = simple_config(n_v=4)
    frame = DataFrame(7, Timestamp(100, 0), (PhasorSample((230j,) * 3 + (1,) * 3, 50.0),))
    raw = encode_data(frame, cfg)
    with pytest.raises(FrameError) as info:
        decode_frame(raw)
    assert info.value.reason == "config_missing"
    with pytest.raises(FrameError, match="IDCODE 7") as info:
        decode_frame(raw, config=other)
    assert info.value.reason == "config_mismatch"
    with pytest.raises(FrameError, match="implies") as info:
        decode_frame(raw, config=bigger)
    assert info.value.reason == "config_mismatch"
    with pytest.raises(FrameError) as info:
        decode_data(encode_config(cfg), cfg)
    assert info.value.reason == "unsupported_frame"


def test_fracsec_beyond_time_base_is_rejected() -> None:
    cfg = simple_config()
    frame = DataFrame(7, Timestamp(100, 0), (PhasorSample((230j,) * 3 + (1,) * 3, 50.0),))
    raw = bytearray(encode_data(frame, cfg))
    raw[11:14] = (1_000_000).to_bytes(3, "big")
    with pytest.raises(FrameError) as info:
        decode_data(_with_crc(bytes(raw[:-2])), cfg)
    assert info.value.reason == "bad_field"


def test_config_with_inconsistent_counts_is_rejected() -> None:
    raw = encode_config(simple_config())
    body = bytearray(raw[:-2])
    body[20 + 16 + 2 + 2 : 20 + 16 + 2 + 4] = (7).to_bytes(2, "big")  # PHNMR 6 -> 7
    with pytest.raises(FrameError, match="declares 7 phasors") as info:
        decode_config(_with_crc(bytes(body)))
    assert info.value.reason == "bad_size"
    body = bytearray(raw[:-2])
    body[18:20] = (0).to_bytes(2, "big")  # NUM_PMU = 0
    with pytest.raises(FrameError, match="NUM_PMU is 0"):
        decode_config(_with_crc(bytes(body)))
    body = bytearray(raw[:-2])
    phunit_at = 20 + 26 + 16 * 6
    body[phunit_at] = 7  # PHUNIT type 7
    with pytest.raises(FrameError, match="PHUNIT type 7") as info:
        decode_config(_with_crc(bytes(body)))
    assert info.value.reason == "bad_field"


def test_encode_rejects_what_does_not_fit() -> None:
    fmt = DataFormat(polar=False, phasor_float=False)
    cfg = simple_config(fmt=fmt, n_v=1, n_i=0)
    big = DataFrame(7, Timestamp(1, 0), (PhasorSample((complex(400.0, 0),), 50.0),))
    with pytest.raises(FrameError, match="phasor 0") as info:
        encode_data(big, cfg)
    assert info.value.reason == "out_of_range"
    wrong = DataFrame(7, Timestamp(1, 0), (PhasorSample((1j, 1j), 50.0),))
    with pytest.raises(FrameError, match="2 phasors") as info:
        encode_data(wrong, cfg)
    assert info.value.reason == "config_mismatch"
    late = DataFrame(7, Timestamp(1, 1_000_000), (PhasorSample((1j,), 50.0),))
    with pytest.raises(FrameError, match="FRACSEC"):
        encode_data(late, cfg)
    off = DataFrame(7, Timestamp(1, 0), (PhasorSample((1j,), 90.0),))
    with pytest.raises(FrameError, match="FREQ"):
        encode_data(off, cfg)
    bad_names = ConfigFrame(
        0,
        (
            PmuConfig(
                "a station name that is too long",
                70000,
                DataFormat(),
                (PhasorChannel("Ü"), PhasorChannel("I", "current", 0)),
            ),
        ),
        time_base=0,
    )
    with pytest.raises(FrameError) as info:
        encode_config(bad_names)
    message = str(info.value)
    for part in ("IDCODE 0", "TIME_BASE 0", "longer than 16", "not ASCII", "IDCODE 70000"):
        assert part in message
    with pytest.raises(FrameError, match="not ASCII"):
        encode_header(HeaderFrame(1, "µ"))
    with pytest.raises(FrameError, match="16-bit"):
        encode_command(CommandFrame(1, 70000))
    with pytest.raises(FrameError, match="IDCODE 0"):
        encode_command(CommandFrame(0, 1))
    with pytest.raises(FrameError, match="needs its CFG-2"):
        encode_frame(big)


def test_every_reason_is_documented() -> None:
    assert "bad_crc" in REJECT_REASONS and "config_mismatch" in REJECT_REASONS


# ----------------------------------------------------------------------------- fuzzing


FUZZ_CFG = simple_config(fmt=DataFormat(True, False, False, False), n_v=2, n_i=1)


@settings(max_examples=400)
@given(st.binary(max_size=120))
def test_garbage_raises_only_frame_errors(data: bytes) -> None:
    for config in (None, FUZZ_CFG):
        try:
            decode_frame(data, config=config)
        except FrameError as exc:
            assert exc.reason in REJECT_REASONS


@settings(max_examples=400)
@given(
    st.integers(0, 7),
    st.integers(0, 15),
    st.integers(0, 65534),
    st.binary(min_size=0, max_size=300),
)
def test_garbage_with_valid_crc_raises_only_frame_errors(
    ftype: int, version: int, idcode: int, body: bytes
) -> None:
    """A correct header and CRC around random bytes exercises the body parsers."""
    times, rest = body[:8].ljust(8, b"\0"), body[8:]
    size = 16 + len(rest)
    head = bytes([0xAA, (ftype << 4) | version]) + size.to_bytes(2, "big")
    raw = _with_crc(head + idcode.to_bytes(2, "big") + times + rest)
    assert len(raw) == size
    for config in (None, FUZZ_CFG):
        try:
            decode_frame(raw, config=config)
        except FrameError as exc:
            assert exc.reason in REJECT_REASONS


@settings(max_examples=100, suppress_health_check=[HealthCheck.too_slow])
@given(config_and_data(max_pmus=2), st.data())
def test_mutated_frames_raise_only_frame_errors(
    pair: tuple[ConfigFrame, DataFrame], data: st.DataObject
) -> None:
    cfg, frame = pair
    raws = [encode_data(frame, cfg), encode_config(cfg)]
    for raw in raws:
        pos = data.draw(st.integers(0, len(raw) - 1))
        flip = data.draw(st.integers(1, 255))
        bad = bytearray(raw)
        bad[pos] ^= flip
        recrc = data.draw(st.booleans())
        if recrc and pos < len(raw) - 2:
            bad = bytearray(_with_crc(bytes(bad[:-2])))
        try:
            decode_frame(bytes(bad), config=cfg)
        except FrameError as exc:
            assert exc.reason in REJECT_REASONS
            if not recrc:
                assert exc.reason != "config_missing"


# ----------------------------------------------------------------------------- pyc37


def _pyc37_cfg(fmt: tuple[bool, bool, bool, bool], *, soc: int, frasec: int) -> object:
    return pyc37_frame.ConfigFrame2(
        7734,
        1_000_000,
        1,
        "Station A",
        7734,
        fmt,
        4,
        3,
        1,
        ["VA", "VB", "VC", "I1", "ANALOG1", "ANALOG2", "ANALOG3"]
        + [f"BREAKER {k} STATUS" for k in "123456789ABCDEFG"],
        [(915527, "v"), (915527, "v"), (915527, "v"), (45776, "i")],
        [(1, "pow"), (1, "rms"), (1, "peak")],
        [(0x0000, 0xFFFF)],
        60,
        22,
        30,
        soc,
        frasec,
    )


def _our_cfg(fmt: tuple[bool, bool, bool, bool], *, soc: int, frasec: int) -> ConfigFrame:
    phasors = (
        PhasorChannel("VA", "voltage", 915527),
        PhasorChannel("VB", "voltage", 915527),
        PhasorChannel("VC", "voltage", 915527),
        PhasorChannel("I1", "current", 45776),
    )
    analogs = (
        AnalogChannel("ANALOG1", 0, 1),
        AnalogChannel("ANALOG2", 1, 1),
        AnalogChannel("ANALOG3", 2, 1),
    )
    digital = DigitalWord(tuple(f"BREAKER {k} STATUS" for k in "123456789ABCDEFG"), 0, 0xFFFF)
    pmu = PmuConfig("Station A", 7734, DataFormat(*fmt), phasors, analogs, (digital,), 60, 22)
    return ConfigFrame(7734, (pmu,), 1_000_000, 30, Timestamp(soc, frasec), kind=2, version=1)


FORMATS = [
    (False, False, True, False),  # the IEEE sample: rectangular integer phasors
    (True, True, True, False),  # polar float phasors
    (False, True, False, False),  # rectangular float phasors, integer analogs
    (True, False, True, False),  # polar integer phasors
]


@pytest.mark.parametrize("fmt", FORMATS)
def test_config_bytes_equal_pyc37(fmt: tuple[bool, bool, bool, bool]) -> None:
    theirs = _pyc37_cfg(fmt, soc=1_149_577_200, frasec=463_000).convert2bytes()  # type: ignore[attr-defined]
    ours = encode_config(_our_cfg(fmt, soc=1_149_577_200, frasec=463_000))
    assert ours == theirs
    assert decode_config(theirs) == _our_cfg(fmt, soc=1_149_577_200, frasec=463_000)


@pytest.mark.parametrize("fmt", FORMATS)
def test_data_bytes_equal_pyc37(fmt: tuple[bool, bool, bool, bool]) -> None:
    polar, ph_float, an_float, _ = fmt
    cfg_theirs = _pyc37_cfg(fmt, soc=1_149_577_200, frasec=463_000)
    cfg_ours = _our_cfg(fmt, soc=1_149_577_200, frasec=463_000)
    if ph_float and polar:
        raw_ph = [(14635.5, 0.25), (7318.25, -1.5), (7318.0, 2.75), (1092.5, -0.125)]
    elif ph_float:
        raw_ph = [(14635.5, 0.25), (-7318.25, -1.5), (7318.0, 2.75), (1092.5, -0.125)]
    elif polar:
        raw_ph = [(14635, 0), (7318, -12676), (7318, 12675), (1092, 31415)]
    else:
        raw_ph = [(14635, 0), (-7318, -12676), (-7318, 12675), (1092, 0)]
    analog = [100.5, 1000.0, 10000.25] if an_float else [100, -1000, 10000]
    stat = ("ok", True, "timestamp", False, True, False, 0, "<10", 3)
    theirs_frame = pyc37_frame.DataFrame(
        7734, stat, raw_ph, 2500, -150, analog, [0x3C12], cfg_theirs, 1_149_591_600, 16_817
    )
    theirs = theirs_frame.convert2bytes()

    def phasor(raw: tuple[float, float], unit: float) -> complex:
        if ph_float:
            return cmath.rect(*raw) if polar else complex(*raw)
        if polar:
            return cmath.rect(raw[0] * unit, raw[1] * 1e-4)
        return complex(raw[0] * unit, raw[1] * unit)

    units = [ch.unit_per_bit for ch in cfg_ours.pmus[0].phasors]
    sample = PhasorSample(
        tuple(phasor(r, u) for r, u in zip(raw_ph, units, strict=True)),
        62.5,
        -1.5,
        tuple(float(a) for a in analog),
        (0x3C12,),
        Stat(config_change=True, trigger_reason=3),
    )
    ours_frame = DataFrame(7734, Timestamp(1_149_591_600, 16_817), (sample,), version=1)
    ours = encode_data(ours_frame, cfg_ours)
    if polar and ph_float:
        # rect() then abs()/phase() may move a float32 by one ulp: compare the decoded words
        assert len(ours) == len(theirs) and ours[:16] == theirs[:16]
        ours_words = struct.unpack(">" + "f" * 8, ours[16:48])
        their_words = struct.unpack(">" + "f" * 8, theirs[16:48])
        assert ours_words == pytest.approx(their_words, rel=1e-6, abs=1e-6)
    else:
        assert ours == theirs
    # and we read pyc37's bytes back to the same content
    back = decode_data(theirs, cfg_ours)
    assert back.version == 1
    assert_sample_close(back.pmus[0], sample, cfg_ours.pmus[0])


def test_pyc37_reads_our_multi_pmu_frames() -> None:
    fmt_a = DataFormat(True, True, True, False)
    fmt_b = DataFormat(False, False, False, False)
    cfg = ConfigFrame(
        100,
        (
            PmuConfig("PMU A", 11, fmt_a, (PhasorChannel("VA"), PhasorChannel("IA", "current"))),
            PmuConfig(
                "PMU B",
                12,
                fmt_b,
                (PhasorChannel("VB", "voltage", 1000),),
                (AnalogChannel("P", 1, 2),),
                nominal_frequency_hz=60,
            ),
        ),
        time_base=1_000_000,
        data_rate=50,
        timestamp=Timestamp(1_700_000_000, 0),
    )
    frame = DataFrame(
        100,
        Timestamp(1_700_000_000, 20_000),
        (
            PhasorSample((cmath.rect(231.0, 0.5), cmath.rect(12.0, -0.25)), 50.01, 0.25),
            PhasorSample((complex(229.5, -3.25),), 59.98, -0.5, (42.0,), (), Stat(trigger=True)),
        ),
    )
    cfg_theirs = pyc37_frame.CommonFrame.convert2frame(encode_config(cfg))
    assert cfg_theirs.get_num_pmu() == 2
    assert cfg_theirs.get_stream_id_code() == [11, 12]
    assert [s.strip() for s in cfg_theirs.get_station_name()] == ["PMU A", "PMU B"]
    assert cfg_theirs.get_fnom() == [50, 60]
    theirs = pyc37_frame.CommonFrame.convert2frame(encode_data(frame, cfg), cfg_theirs)
    ph = theirs.get_phasors()
    assert ph[0][0] == pytest.approx((231.0, 0.5), rel=1e-6)
    assert ph[0][1] == pytest.approx((12.0, -0.25), rel=1e-6)
    assert ph[1][0] == pytest.approx((abs(229.5 - 3.25j), cmath.phase(229.5 - 3.25j)), rel=1e-6)
    assert theirs.get_freq() == [10, -20]  # mHz from nominal
    assert theirs.get_dfreq() == [25, -50]  # ROCOF x 100
    assert theirs.get_analog() == [[], [21]]  # 42 / ANUNIT 2
    assert theirs.get_stat()[1][3] is True  # trigger
    # and our decoder reads pyc37's re-encoding of its own decoded frame
    again = decode_data(theirs.convert2bytes(), cfg)
    assert again.pmus[1].stat.trigger
    assert again.pmus[1].analogs == (42.0,)


def test_pyc37_command_and_header_bytes() -> None:
    for word, code in (("start", 2), ("stop", 1), ("header", 3), ("cfg1", 4), ("cfg2", 5)):
        theirs = pyc37_frame.CommandFrame(7734, word, None, 1_149_580_800, 1).convert2bytes()
        ours = encode_command(CommandFrame(7734, code, Timestamp(1_149_580_800, 1), version=1))
        assert ours == theirs
        back = decode_frame(theirs)
        assert isinstance(back, CommandFrame) and back.command == code
    theirs = pyc37_frame.HeaderFrame(7734, "Hello I'm a PMU", 1_149_580_800, 5).convert2bytes()
    ours = encode_header(HeaderFrame(7734, "Hello I'm a PMU", Timestamp(1_149_580_800, 5), 1))
    assert ours == theirs


@settings(max_examples=200)
@given(st.binary(min_size=8, max_size=8), st.binary())
def test_random_bodies_of_the_right_size_decode_or_fail_cleanly(times: bytes, seed: bytes) -> None:
    n_body = data_frame_size(FUZZ_CFG) - 16
    body = (seed * (n_body // max(len(seed), 1) + 1))[:n_body] if seed else bytes(n_body)
    raw = _with_crc(
        b"\xaa\x02" + data_frame_size(FUZZ_CFG).to_bytes(2, "big") + b"\x00\x07" + times + body
    )
    try:
        frame = decode_data(raw, FUZZ_CFG)
    except FrameError as exc:
        assert exc.reason == "bad_field"  # FRACSEC >= TIME_BASE, nothing else can be wrong
    else:
        assert len(frame.pmus[0].phasors) == 3


def test_pyc37_deviations_documented_in_the_docs() -> None:
    """The pyc37 limitations docs/c37118.md lists; a fixed pyc37 makes this test fail."""

    def frame_for(fmt: DataFormat, stat: Stat | None = None) -> tuple[bytes, bytes]:
        cfg = ConfigFrame(5, (PmuConfig("S", 5, fmt, (PhasorChannel("V", "voltage", 1000),)),))
        sample = PhasorSample((cmath.rect(230.0, 1.0),), 50.0, 0.0, stat=stat or Stat())
        return encode_config(cfg), encode_data(DataFrame(5, Timestamp(9, 0), (sample,)), cfg)

    def pyc37_decode(pair: tuple[bytes, bytes]) -> object:
        cfg = pyc37_frame.CommonFrame.convert2frame(pair[0])
        return pyc37_frame.CommonFrame.convert2frame(pair[1], cfg)

    with pytest.raises(pyc37_frame.FrameError):  # float FREQ = 50 Hz, as the standard says
        pyc37_decode(frame_for(DataFormat(freq_float=True)))
    with pytest.raises(pyc37_frame.FrameError):  # PMU time quality bits set
        pyc37_decode(frame_for(DataFormat(), Stat(time_quality=5)))
    polar_int = pyc37_decode(frame_for(DataFormat(polar=True, phasor_float=False)))
    ((mag, ang),) = polar_int.get_phasors()  # type: ignore[attr-defined]
    assert mag == pytest.approx(230.0)
    assert ang == pytest.approx(10000 * 1000 * 1e-5)  # angle scaled by PHUNIT, not 1e-4
    assert pyc37_decode(frame_for(DataFormat())) is not None  # the defaults work
