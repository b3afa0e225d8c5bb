"""C37.118.2 data-frame codec throughput: voltsense against pyc37, same content, same run.

A realistic PMU block: 3 voltage and 3 current phasors (polar float), integer FREQ/DFREQ,
one analog, one digital word. Each figure is frames per second through encode, decode,
and encode + decode; the ratio is voltsense / pyc37.
"""

from __future__ import annotations

import cmath
import logging
import time
from collections.abc import Callable

from voltsense.live.c37118 import (
    AnalogChannel,
    ConfigFrame,
    DataFormat,
    DataFrame,
    DigitalWord,
    PhasorChannel,
    PhasorSample,
    PmuConfig,
    Timestamp,
    decode_data,
    encode_config,
    encode_data,
)

SOC = 1_658_102_400
FMT = (True, True, True, False)  # polar, float phasors, float analogs, integer FREQ
NAMES = ["VA", "VB", "VC", "IA", "IB", "IC"]
PHASORS = [(230.1, 0.01), (229.8, -2.09), (230.4, 2.10), (12.5, -0.2), (11.9, -2.3), (12.2, 1.9)]


def _ours() -> tuple[Callable[[int], bytes], Callable[[bytes], object], int]:
    phasors = tuple(PhasorChannel(n, "voltage" if n[0] == "V" else "current", 1) for n in NAMES)
    pmu = PmuConfig(
        "B03",
        3,
        DataFormat(*FMT),
        phasors,
        (AnalogChannel("P", 1, 1),),
        (DigitalWord(tuple(f"D{k}" for k in range(16))),),
    )
    cfg = ConfigFrame(3, (pmu,), 1_000_000, 10, Timestamp(SOC, 0))
    values = tuple(cmath.rect(m, a) for m, a in PHASORS)

    def encode(k: int) -> bytes:
        sample = PhasorSample(values, 50.01, 0.02, (12.5,), (k & 0xFFFF,))
        ts = Timestamp(SOC + k // 10, (k % 10) * 100_000)
        return encode_data(DataFrame(3, ts, (sample,)), cfg)

    def decode(raw: bytes) -> object:
        return decode_data(raw, cfg)

    return encode, decode, len(encode_config(cfg))


def _pyc37() -> tuple[Callable[[int], bytes], Callable[[bytes], object]]:
    import pyc37.frame as pf

    logging.getLogger("pyc37").setLevel(logging.WARNING)
    cfg = pf.ConfigFrame2(
        3,
        1_000_000,
        1,
        "B03",
        3,
        FMT,
        6,
        1,
        1,
        NAMES + ["P"] + [f"D{k}" for k in range(16)],
        [(1, "v" if n[0] == "V" else "i") for n in NAMES],
        [(1, "rms")],
        [(0x0000, 0xFFFF)],
        50,
        0,
        10,
        SOC,
        1,
    )
    stat = ("ok", True, "timestamp", False, False, False, 0, "<10", 0)

    def encode(k: int) -> bytes:
        frame = pf.DataFrame(
            3,
            stat,
            PHASORS,
            10,
            2,
            [12.5],
            [k & 0xFFFF],
            cfg,
            SOC + k // 10,
            (k % 10) * 100_000 + 1,
        )
        return frame.convert2bytes()

    def decode(raw: bytes) -> object:
        return pf.CommonFrame.convert2frame(raw, cfg)

    return encode, decode


def _rate(fn: Callable[[int], object], n: int) -> float:
    start = time.perf_counter()
    for k in range(n):
        fn(k)
    return n / (time.perf_counter() - start)


def _measure(
    encode: Callable[[int], bytes], decode: Callable[[bytes], object], n: int
) -> tuple[float, float, float]:
    frames = [encode(k) for k in range(n)]
    enc = _rate(encode, n)
    dec = _rate(lambda k: decode(frames[k]), n)
    both = _rate(lambda k: decode(encode(k)), n)
    return enc, dec, both


def run() -> None:
    ours_enc, ours_dec, _ = _ours()
    theirs_enc, theirs_dec = _pyc37()
    # same content: both decoders read both encoders' frames
    assert ours_dec(theirs_enc(7)) is not None and theirs_dec(ours_enc(7)) is not None
    ours = _measure(ours_enc, ours_dec, 20_000)
    theirs = _measure(theirs_enc, theirs_dec, 3_000)
    print("data frames per second (1 PMU, 6 polar float phasors, 1 analog, 1 digital)")
    print(f"{'':16s}{'voltsense':>12s}{'pyc37':>12s}{'ratio':>8s}")
    for name, a, b in zip(("encode", "decode", "encode+decode"), ours, theirs, strict=True):
        print(f"{name:16s}{a:12,.0f}{b:12,.0f}{a / b:8.1f}")


if __name__ == "__main__":
    run()
