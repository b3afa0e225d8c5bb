"""Command frames (C37.118.2-2011, Table 15) and header frames (Table 14).

A command frame carries a 16-bit CMD word and optional extended data; a header frame
carries human-readable ASCII text. Both have only the common header around them.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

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
    "Command",
    "CommandFrame",
    "HeaderFrame",
    "decode_command",
    "decode_header",
    "encode_command",
    "encode_header",
]


class Command(IntEnum):
    """CMD codes of the standard (0x0100-0x0FFF are user designated, others reserved)."""

    TURN_OFF = 1
    TURN_ON = 2
    SEND_HEADER = 3
    SEND_CFG1 = 4
    SEND_CFG2 = 5
    SEND_CFG3 = 6
    EXTENDED = 8


@dataclass(frozen=True, slots=True)
class CommandFrame:
    """A command from a PDC to a PMU.

    Parameters
    ----------
    idcode : int
        IDCODE of the destination data stream.
    command : int
        The CMD word (see :class:`Command`); any 16-bit value is carried.
    timestamp : Timestamp
        When the command was sent.
    extended : bytes
        Extended frame data (an even number of bytes, user defined).
    version : int
        Version nibble of SYNC.
    """

    idcode: int
    command: int
    timestamp: Timestamp = EPOCH
    extended: bytes = b""
    version: int = 2

    @property
    def frame_type(self) -> FrameType:
        """Always :attr:`FrameType.COMMAND`."""
        return FrameType.COMMAND

    @property
    def known(self) -> Command | None:
        """The standard command this CMD word is, or None for other codes."""
        try:
            return Command(self.command)
        except ValueError:
            return None


@dataclass(frozen=True, slots=True)
class HeaderFrame:
    """A header frame: free ASCII text about the PMU or the stream.

    Parameters
    ----------
    idcode : int
        IDCODE of the stream source.
    text : str
        The text (ASCII; bytes above 127 decode as Latin-1).
    timestamp : Timestamp
        When the frame was sent.
    version : int
        Version nibble of SYNC.
    """

    idcode: int
    text: str
    timestamp: Timestamp = EPOCH
    version: int = 2

    @property
    def frame_type(self) -> FrameType:
        """Always :attr:`FrameType.HEADER`."""
        return FrameType.HEADER


def encode_command(frame: CommandFrame) -> bytes:
    """Encode a command frame.

    Raises
    ------
    FrameError
        ``out_of_range`` if CMD is not 16-bit or the extended data is odd-sized or too long.
    """
    if not 0 <= frame.command <= 0xFFFF:
        raise FrameError("out_of_range", f"CMD {frame.command} is not a 16-bit word")
    if len(frame.extended) % 2 or len(frame.extended) > 65518:
        raise FrameError(
            "out_of_range",
            f"extended data of {len(frame.extended)} bytes: must be 16-bit words, at most 65518",
        )
    body = frame.command.to_bytes(2, "big") + bytes(frame.extended)
    size = HEADER_SIZE + len(body) + 2
    head = pack_common(FrameType.COMMAND, frame.version, size, frame.idcode, frame.timestamp)
    return append_crc(head + body)


def decode_command(buf: bytes | bytearray | memoryview) -> CommandFrame:
    """Decode a command frame.

    Raises
    ------
    FrameError
        Any reason of :func:`~voltsense.live.c37118.common.check_frame`;
        ``unsupported_frame`` if it is another frame type; ``bad_size`` if it has no CMD
        word or odd-sized extended data.
    """
    data = bytes(buf)
    head = check_frame(data)
    if head.frame_type != FrameType.COMMAND:
        raise FrameError("unsupported_frame", f"{head.frame_type.name} is not a command frame")
    if len(data) < HEADER_SIZE + 4:
        raise FrameError("bad_size", f"command frame of {len(data)} bytes has no CMD word")
    if (len(data) - HEADER_SIZE - 4) % 2:
        raise FrameError("bad_size", "extended command data is not a whole number of words")
    command = int.from_bytes(data[HEADER_SIZE : HEADER_SIZE + 2], "big")
    return CommandFrame(
        head.idcode, command, head.timestamp, data[HEADER_SIZE + 2 : -2], head.version
    )


def encode_header(frame: HeaderFrame) -> bytes:
    """Encode a header frame.

    Raises
    ------
    FrameError
        ``out_of_range`` if the text is not ASCII or too long for one frame.
    """
    try:
        body = frame.text.encode("ascii")
    except UnicodeEncodeError:
        raise FrameError("out_of_range", "header text is not ASCII") from None
    size = HEADER_SIZE + len(body) + 2
    head = pack_common(FrameType.HEADER, frame.version, size, frame.idcode, frame.timestamp)
    return append_crc(head + body)


def decode_header(buf: bytes | bytearray | memoryview) -> HeaderFrame:
    """Decode a header frame (the text may be empty).

    Raises
    ------
    FrameError
        Any reason of :func:`~voltsense.live.c37118.common.check_frame`;
        ``unsupported_frame`` if it is another frame type.
    """
    data = bytes(buf)
    head = check_frame(data)
    if head.frame_type != FrameType.HEADER:
        raise FrameError("unsupported_frame", f"{head.frame_type.name} is not a header frame")
    text = data[HEADER_SIZE:-2].decode("latin-1")
    return HeaderFrame(head.idcode, text, head.timestamp, head.version)
