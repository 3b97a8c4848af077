"""zenoh transport, confined here: session options, publishers, latest-wins input, wire format."""

from service.transport.config import DEFAULT_ENDPOINT, ZenohMode, ZenohOptions, build_config
from service.transport.mailbox import LatestMailbox
from service.transport.meta import (
    META_ENCODING,
    META_SCHEMA,
    CalibrationReport,
    CalibrationStdReport,
    FrameMeta,
)
from service.transport.session import (
    Channel,
    LatestSubscription,
    Message,
    Publisher,
    Subscription,
    Transport,
    TransportCancelled,
    TransportError,
)
from service.transport.wire import (
    MAX_DIMENSION,
    MAX_PAYLOAD_BYTES,
    DecodedFrame,
    EncodedFrame,
    FrameEncoding,
    FrameHeader,
    RejectReason,
    WireError,
    decode_frame,
    encode_frame,
)

__all__ = [
    "DEFAULT_ENDPOINT",
    "MAX_DIMENSION",
    "MAX_PAYLOAD_BYTES",
    "META_ENCODING",
    "META_SCHEMA",
    "CalibrationReport",
    "CalibrationStdReport",
    "Channel",
    "DecodedFrame",
    "EncodedFrame",
    "FrameEncoding",
    "FrameHeader",
    "FrameMeta",
    "LatestMailbox",
    "LatestSubscription",
    "Message",
    "Publisher",
    "RejectReason",
    "Subscription",
    "Transport",
    "TransportCancelled",
    "TransportError",
    "WireError",
    "ZenohMode",
    "ZenohOptions",
    "build_config",
    "decode_frame",
    "encode_frame",
]
