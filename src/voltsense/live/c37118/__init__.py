"""IEEE C37.118.2-2011 synchrophasor frames: typed, pure encoders and decoders.

Frames are frozen dataclasses (:class:`DataFrame`, :class:`ConfigFrame`,
:class:`CommandFrame`, :class:`HeaderFrame`); :func:`encode_frame` and
:func:`decode_frame` turn them into bytes and back. Data frames are only meaningful with
the CFG-2 that describes them, so their codec takes it as an argument. Anything that is
not a valid frame raises :class:`FrameError`, a :class:`voltsense.errors.ProtocolError`
with a machine-readable ``reason``. :class:`FrameReassembler` cuts a TCP byte stream into
whole frames. No I/O happens here; see :mod:`voltsense.live.pmu_server` and
:mod:`voltsense.live.pdc_client` for the network side.
"""

from voltsense.live.c37118.codec import Frame, decode_frame, encode_frame
from voltsense.live.c37118.command import (
    Command,
    CommandFrame,
    HeaderFrame,
    decode_command,
    decode_header,
    encode_command,
    encode_header,
)
from voltsense.live.c37118.common import (
    REJECT_REASONS,
    FrameError,
    FrameHeader,
    FrameType,
    RejectReason,
    Timestamp,
    check_frame,
    peek_header,
)
from voltsense.live.c37118.config import (
    AnalogChannel,
    ConfigFrame,
    DataFormat,
    DigitalWord,
    PhasorChannel,
    PmuConfig,
    decode_config,
    encode_config,
)
from voltsense.live.c37118.crc import crc_ccitt, crc_ccitt_bitwise
from voltsense.live.c37118.data import (
    DataFrame,
    PhasorSample,
    data_frame_size,
    decode_data,
    encode_data,
)
from voltsense.live.c37118.stat import DataError, Stat, TriggerReason
from voltsense.live.c37118.stream import FrameReassembler, StreamCounters

__all__ = [
    "REJECT_REASONS",
    "AnalogChannel",
    "Command",
    "CommandFrame",
    "ConfigFrame",
    "DataError",
    "DataFormat",
    "DataFrame",
    "DigitalWord",
    "Frame",
    "FrameError",
    "FrameHeader",
    "FrameReassembler",
    "FrameType",
    "HeaderFrame",
    "PhasorChannel",
    "PhasorSample",
    "PmuConfig",
    "RejectReason",
    "Stat",
    "StreamCounters",
    "Timestamp",
    "TriggerReason",
    "check_frame",
    "crc_ccitt",
    "crc_ccitt_bitwise",
    "data_frame_size",
    "decode_command",
    "decode_config",
    "decode_data",
    "decode_frame",
    "decode_header",
    "encode_command",
    "encode_config",
    "encode_data",
    "encode_frame",
    "encode_header",
    "peek_header",
]
