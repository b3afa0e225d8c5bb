"""One entry point to encode and decode any C37.118.2 frame."""

from __future__ import annotations

import struct

from voltsense.live.c37118.command import (
    CommandFrame,
    HeaderFrame,
    decode_command,
    decode_header,
    encode_command,
    encode_header,
)
from voltsense.live.c37118.common import FrameError, FrameType, check_frame
from voltsense.live.c37118.config import ConfigFrame, decode_config, encode_config
from voltsense.live.c37118.data import DataFrame, decode_data, encode_data

__all__ = ["Frame", "decode_frame", "encode_frame"]

Frame = DataFrame | ConfigFrame | CommandFrame | HeaderFrame


def decode_frame(
    buf: bytes | bytearray | memoryview, *, config: ConfigFrame | None = None
) -> Frame:
    """Decode one whole frame of any type.

    Parameters
    ----------
    buf : bytes-like
        Exactly one frame, from SYNC to CHK.
    config : ConfigFrame, optional
        The CFG-2 of the stream; needed for data frames only.

    Returns
    -------
    DataFrame, ConfigFrame, CommandFrame or HeaderFrame

    Raises
    ------
    FrameError
        A :class:`~voltsense.errors.ProtocolError` whose ``reason`` says what was wrong:
        ``bad_sync``, ``bad_size``, ``truncated``, ``bad_crc``, ``unknown_frame_type``,
        ``unsupported_version``, ``unsupported_frame`` (CFG-3), ``bad_field``,
        ``config_missing`` (a data frame without ``config``) or ``config_mismatch``.
        Nothing else is ever raised for any input bytes.
    """
    try:
        head = check_frame(buf)
        if head.frame_type == FrameType.DATA:
            if config is None:
                raise FrameError(
                    "config_missing", f"data frame of IDCODE {head.idcode} but no CFG-2 is known"
                )
            return decode_data(buf, config)
        if head.frame_type in (FrameType.CFG1, FrameType.CFG2):
            return decode_config(buf)
        if head.frame_type == FrameType.COMMAND:
            return decode_command(buf)
        if head.frame_type == FrameType.HEADER:
            return decode_header(buf)
        raise FrameError("unsupported_frame", "CFG-3 frames are not supported")
    except FrameError:
        raise
    except (struct.error, ValueError, IndexError, OverflowError) as exc:  # defence in depth
        raise FrameError("bad_field", f"undecodable field: {exc}") from None


def encode_frame(frame: Frame, *, config: ConfigFrame | None = None) -> bytes:
    """Encode any frame; data frames need the ``config`` that describes them.

    Raises
    ------
    FrameError
        ``config_missing`` for a data frame without ``config``; otherwise as the encoder
        of that frame type (``out_of_range``, ``config_mismatch``).
    """
    if isinstance(frame, DataFrame):
        if config is None:
            raise FrameError("config_missing", "encoding a data frame needs its CFG-2")
        return encode_data(frame, config)
    if isinstance(frame, ConfigFrame):
        return encode_config(frame)
    if isinstance(frame, CommandFrame):
        return encode_command(frame)
    if isinstance(frame, HeaderFrame):
        return encode_header(frame)
    raise TypeError(f"not a C37.118 frame: {type(frame).__name__}")
