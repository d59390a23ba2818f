"""NMT commands (COB-ID 0x000) and heartbeat/boot-up (0x700 + node)."""

from __future__ import annotations

from enum import IntEnum

from rig.drive.frame import HEARTBEAT, NMT, Frame, check_node_id


class NmtCommand(IntEnum):
    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """Heartbeat state byte."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


def encode_command(command: NmtCommand, node_id: int) -> Frame:
    """node_id 0 addresses every node."""
    if not 0 <= node_id <= 127:
        raise ValueError(f"NMT node id must be 0 (all) or 1..127, got {node_id}")
    return Frame(NMT, bytes([int(command), node_id]))


def decode_command(data: bytes) -> tuple[NmtCommand, int]:
    """Raises ValueError for a wrong length or an unknown command."""
    if len(data) != 2:
        raise ValueError(f"NMT frame must have 2 bytes, got {len(data)}")
    try:
        return NmtCommand(data[0]), data[1]
    except ValueError:
        raise ValueError(f"unknown NMT command 0x{data[0]:02X}") from None


def encode_heartbeat(node_id: int, state: NmtState) -> Frame:
    return Frame(HEARTBEAT + check_node_id(node_id), bytes([int(state)]))


def decode_heartbeat(data: bytes) -> NmtState:
    if len(data) != 1:
        raise ValueError(f"heartbeat must have 1 byte, got {len(data)}")
    try:
        return NmtState(data[0] & 0x7F)
    except ValueError:
        raise ValueError(f"unknown NMT state 0x{data[0]:02X} in heartbeat") from None
