"""CRC-CCITT as C37.118.2-2011 uses it (CHK word of every frame).

The check word is the CRC-CCITT of every byte of the frame before CHK: generator
polynomial ``x^16 + x^12 + x^5 + 1`` (0x1021), initial value 0xFFFF, no reflection,
no final XOR (the catalogue name is CRC-16/CCITT-FALSE; check value 0x29B1 for the
ASCII bytes ``123456789``).
"""

from __future__ import annotations

import binascii

__all__ = ["crc_ccitt", "crc_ccitt_bitwise"]

_POLY = 0x1021
_INIT = 0xFFFF


def crc_ccitt(data: bytes | bytearray | memoryview) -> int:
    """CRC-CCITT (poly 0x1021, init 0xFFFF) of ``data``.

    Uses :func:`binascii.crc_hqx` from the standard library, which implements the same
    non-reflected 0x1021 polynomial in C; :func:`crc_ccitt_bitwise` is the readable
    reference it is tested against.

    Parameters
    ----------
    data : bytes-like
        The bytes to check.

    Returns
    -------
    int
        The 16-bit check word.
    """
    return binascii.crc_hqx(data, _INIT)


def crc_ccitt_bitwise(data: bytes | bytearray | memoryview) -> int:
    """Bit-by-bit CRC-CCITT, a slow reference for :func:`crc_ccitt`."""
    crc = _INIT
    for byte in bytes(data):
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc
