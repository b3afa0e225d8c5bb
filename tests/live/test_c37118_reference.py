"""Decode the reference frames of tests/data/c37118 (made by pyc37) to their known content."""

from __future__ import annotations

import cmath
from pathlib import Path

import pytest

from voltsense.live.c37118 import (
    CommandFrame,
    ConfigFrame,
    DataFrame,
    FrameReassembler,
    HeaderFrame,
    decode_frame,
    encode_frame,
)

DATA = Path(__file__).resolve().parents[1] / "data" / "c37118"


def hexfile(name: str) -> bytes:
    return bytes.fromhex((DATA / name).read_text().strip())


def test_ieee_sample_configuration() -> None:
    raw = hexfile("pyc37_ieee_sample_cfg2.hex")
    cfg = decode_frame(raw)
    assert isinstance(cfg, ConfigFrame)
    assert (cfg.kind, cfg.version, cfg.idcode, cfg.time_base, cfg.data_rate) == (
        2,
        1,
        7734,
        1_000_000,
        30,
    )
    assert (cfg.timestamp.soc, cfg.timestamp.fracsec) == (1_149_577_200, 463_000)
    (pmu,) = cfg.pmus
    assert pmu.station_name == "Station A" and pmu.idcode == 7734
    assert pmu.data_format.word == 0x0004
    assert [(p.name, p.kind, p.scale) for p in pmu.phasors] == [
        ("VA", "voltage", 915527),
        ("VB", "voltage", 915527),
        ("VC", "voltage", 915527),
        ("I1", "current", 45776),
    ]
    assert [(a.name, a.kind, a.scale) for a in pmu.analogs] == [
        ("ANALOG1", 0, 1),
        ("ANALOG2", 1, 1),
        ("ANALOG3", 2, 1),
    ]
    (dig,) = pmu.digitals
    assert dig.names[0] == "BREAKER 1 STATUS" and dig.names[-1] == "BREAKER G STATUS"
    assert (dig.normal, dig.valid) == (0x0000, 0xFFFF)
    assert pmu.nominal_frequency_hz == 60 and pmu.cfg_count == 22
    assert encode_frame(cfg) == raw  # and we write the same bytes back


def test_ieee_sample_data_frame() -> None:
    cfg = decode_frame(hexfile("pyc37_ieee_sample_cfg2.hex"))
    assert isinstance(cfg, ConfigFrame)
    raw = hexfile("pyc37_ieee_sample_data.hex")
    frame = decode_frame(raw, config=cfg)
    assert isinstance(frame, DataFrame)
    assert (frame.timestamp.soc, frame.timestamp.fracsec) == (1_149_591_600, 16_817)
    (s,) = frame.pmus
    v, i = 915527e-5, 45776e-5
    want = [complex(14635, 0) * v, complex(-7318, -12676) * v, complex(-7318, 12675) * v]
    want.append(complex(1092, 0) * i)
    for got, w in zip(s.phasors, want, strict=True):
        assert got == pytest.approx(w, rel=1e-12)
    assert abs(s.phasors[0]) == pytest.approx(133_987.4, abs=0.1)  # a 134 kV phase voltage
    assert cmath.phase(s.phasors[1]) == pytest.approx(-2.0944, abs=1e-4)  # -120 degrees
    assert s.freq_hz == pytest.approx(62.5) and s.rocof_hz_per_s == 0.0
    assert s.analogs == (100.0, 1000.0, 10000.0) and s.digitals == (0x3C12,)
    assert s.stat.word == 0
    assert encode_frame(frame, config=cfg) == raw


def test_command_and_header() -> None:
    cmd = decode_frame(hexfile("pyc37_command_cfg2.hex"))
    assert isinstance(cmd, CommandFrame) and cmd.command == 5 and cmd.idcode == 7734
    hdr = decode_frame(hexfile("pyc37_header.hex"))
    assert isinstance(hdr, HeaderFrame) and hdr.text == "Hello I'm a PMU"
    assert hdr.timestamp.fracsec == 5


def test_tcp_capture_of_a_pyc37_pmu() -> None:
    stream = (DATA / "pyc37_pmu_tcp_capture.bin").read_bytes()
    r = FrameReassembler()
    frames = []
    for k in range(0, len(stream), 13):  # in awkward chunks, as TCP might deliver them
        frames += r.feed(stream[k : k + 13])
    assert r.counters.bytes_discarded == 0 and r.pending == 0
    header, cfg, *data = (decode_frame(f) if f[1] >> 4 else f for f in frames)
    assert isinstance(header, HeaderFrame) and header.text == "pyc37 test PMU"
    assert isinstance(cfg, ConfigFrame) and cfg.pmus[0].station_name == "PYC37 PMU"
    assert len(data) == 9
    previous, t_prev = -1, 0.0
    for raw in data:
        assert isinstance(raw, bytes)
        frame = decode_frame(raw, config=cfg)
        assert isinstance(frame, DataFrame)
        s = frame.pmus[0]
        (k,) = s.digitals
        assert s.analogs == (float(k),)
        want = [(230.0 + (k % 100) / 10, 0.25), (229.0, -2.0), (10.0 + k % 7, 0.5)]
        for z, (mag, ang) in zip(s.phasors, want, strict=True):
            assert abs(z) == pytest.approx(mag, rel=1e-6)
            assert cmath.phase(z) == pytest.approx(ang, abs=1e-6)
        assert s.freq_hz == pytest.approx(50 + (k % 100 - 50) / 1000)
        if previous >= 0:
            assert k == previous + 1
            assert frame.timestamp.seconds(cfg.time_base) > t_prev
        previous, t_prev = k, frame.timestamp.seconds(cfg.time_base)
