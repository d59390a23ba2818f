"""A CAN frame as the pure protocol code sees it, and the CANopen COB-ID layout."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple


class Frame(NamedTuple):
    """An 11-bit CAN data frame: the protocol code's only input and output."""

    can_id: int
    data: bytes


#: make_frame((can_id, data)) is Frame(can_id, data), the tuple made at once: a NamedTuple's own
#: constructor is Python code, twice the time (0.4 and 0.2 us), for the frames each cycle makes
make_frame: Callable[[tuple[int, bytes]], Frame] = functools.partial(tuple.__new__, Frame)


class FrameFormat(NamedTuple):
    """How the rig puts its frames on the wire: classical CAN, or CAN FD in the base format
    (with bit-rate switching where the data rate is above the nominal one). The payloads are
    CiA 301's either way (0..8 bytes): an FD frame here carries what a classical one would."""

    fd: bool = False
    brs: bool = False


CLASSICAL = FrameFormat()


# Function codes (CiA 301 predefined connection set); COB-ID = code + node id.
NMT = 0x000
SYNC = 0x080
EMCY = 0x080
TPDO1 = 0x180
RPDO1 = 0x200
TPDO2 = 0x280
SDO_TX = 0x580  # server (drive) -> client
SDO_RX = 0x600  # client -> server (drive)
HEARTBEAT = 0x700


def function_code(can_id: int) -> tuple[int, int]:
    """(function code, node id) of a COB-ID; NMT and SYNC have node id 0."""
    return can_id & 0x780, can_id & 0x07F


def check_node_id(node_id: int) -> int:
    if not 1 <= node_id <= 127:
        raise ValueError(f"CANopen node id must be 1..127, got {node_id}")
    return node_id
