"""Expedited SDO (CiA 301): upload and download of objects up to 4 bytes, and aborts.

Requests go to 0x600 + node, responses come from 0x580 + node. Segmented and
block transfers are not supported: a server answers them with an abort.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

from rig.drive.frame import SDO_RX, SDO_TX, Frame, check_node_id

_HEAD = struct.Struct("<BHB4s")


class AbortCode(IntEnum):
    TOGGLE_BIT = 0x05030000
    TIMEOUT = 0x05040000
    COMMAND_SPECIFIER = 0x05040001
    UNSUPPORTED_ACCESS = 0x06010000
    WRITE_ONLY = 0x06010001
    READ_ONLY = 0x06010002
    NO_OBJECT = 0x06020000
    NOT_MAPPABLE = 0x06040041
    PDO_LENGTH = 0x06040042  # the mapped objects exceed the PDO length
    INCOMPATIBLE = 0x06040047  # general internal incompatibility in the device
    LENGTH_MISMATCH = 0x06070010
    NO_SUBINDEX = 0x06090011
    VALUE_RANGE = 0x06090030
    VALUE_TOO_HIGH = 0x06090031
    VALUE_TOO_LOW = 0x06090032
    GENERAL = 0x08000000
    DEVICE_STATE = 0x08000022


def describe_abort(code: int) -> str:
    try:
        return f"0x{code:08X} ({AbortCode(code).name.lower().replace('_', ' ')})"
    except ValueError:
        return f"0x{code:08X}"


@dataclass(frozen=True, slots=True)
class Request:
    """What a client asks: kind is "upload" (read) or "download" (write, with data)."""

    kind: str
    index: int
    sub: int
    data: bytes


@dataclass(frozen=True, slots=True)
class Response:
    """What a server answers: kind is "upload" (with data), "download" or "abort" (with code)."""

    kind: str
    index: int
    sub: int
    data: bytes
    abort_code: int


class UnsupportedRequestError(ValueError):
    """A well-formed SDO request of a kind this codec does not serve (segmented, block)."""

    def __init__(self, index: int, sub: int, ccs: int) -> None:
        super().__init__(f"SDO command specifier {ccs} is not supported")
        self.index, self.sub = index, sub


# --- client side ------------------------------------------------------------


def upload_request(node_id: int, index: int, sub: int) -> Frame:
    return Frame(SDO_RX + check_node_id(node_id), _HEAD.pack(0x40, index, sub, b"\0" * 4))


def download_request(node_id: int, index: int, sub: int, data: bytes) -> Frame:
    n = len(data)
    if not 1 <= n <= 4:
        raise ValueError(f"expedited SDO download carries 1..4 bytes, got {n}")
    cmd = 0x23 | ((4 - n) << 2)
    return Frame(SDO_RX + check_node_id(node_id), _HEAD.pack(cmd, index, sub, data.ljust(4, b"\0")))


def decode_response(data: bytes) -> Response:
    """A server's answer; ValueError if it is not a well-formed expedited response."""
    if len(data) != 8:
        raise ValueError(f"SDO response must have 8 bytes, got {len(data)}")
    cmd, index, sub, payload = _HEAD.unpack(data)
    scs = cmd >> 5
    if scs == 4:
        return Response("abort", index, sub, b"", int.from_bytes(payload, "little"))
    if scs == 3:
        return Response("download", index, sub, b"", 0)
    if scs == 2 and cmd & 0x02:
        n = 4 - ((cmd >> 2) & 0x03) if cmd & 0x01 else 4
        return Response("upload", index, sub, payload[:n], 0)
    raise ValueError(f"SDO response command 0x{cmd:02X} is not an expedited response")


# --- server side ------------------------------------------------------------


def decode_request(data: bytes) -> Request:
    """A client's request. Raises UnsupportedRequestError for segmented/block transfers
    (answer with an abort) and ValueError for frames that are not SDO requests at all."""
    if len(data) != 8:
        raise ValueError(f"SDO request must have 8 bytes, got {len(data)}")
    cmd, index, sub, payload = _HEAD.unpack(data)
    ccs = cmd >> 5
    if ccs == 2:
        return Request("upload", index, sub, b"")
    if ccs == 1:
        if not cmd & 0x02:
            raise UnsupportedRequestError(index, sub, ccs)  # segmented download
        n = 4 - ((cmd >> 2) & 0x03) if cmd & 0x01 else 4
        return Request("download", index, sub, payload[:n])
    if ccs == 4:
        raise ValueError("SDO abort from the client")
    raise UnsupportedRequestError(index, sub, ccs)


def upload_response(node_id: int, index: int, sub: int, data: bytes) -> Frame:
    n = len(data)
    if not 1 <= n <= 4:
        raise ValueError(f"expedited SDO upload carries 1..4 bytes, got {n}")
    cmd = 0x43 | ((4 - n) << 2)
    return Frame(SDO_TX + check_node_id(node_id), _HEAD.pack(cmd, index, sub, data.ljust(4, b"\0")))


def download_response(node_id: int, index: int, sub: int) -> Frame:
    return Frame(SDO_TX + check_node_id(node_id), _HEAD.pack(0x60, index, sub, b"\0" * 4))


def abort(node_id: int, index: int, sub: int, code: int) -> Frame:
    return Frame(SDO_TX + check_node_id(node_id), _HEAD.pack(0x80, index, sub, code.to_bytes(4, "little")))
