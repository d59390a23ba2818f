"""The process data objects of a CST drive, and the mapping the rig uses.

RPDO1 (0x200+node): controlword 0x6040 U16, target torque 0x6071 I16 (per mille)
TPDO1 (0x180+node): statusword 0x6041 U16, position actual 0x6064 I32 (increments),
                    torque actual 0x6077 I16 (per mille)
TPDO2 (0x280+node): velocity actual 0x606C I32 (increments/s)

All three are synchronous (transmission type 1): TPDOs go out at every SYNC,
and the RPDO's torque takes effect at the next SYNC. The controller checks
this configuration at bring-up and writes it (CiA 301 procedure) where a
drive differs; the emulated drive accepts only this mapping.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

from rig.drive.frame import RPDO1, TPDO1, TPDO2, Frame, check_node_id, make_frame
from rig.drive.objects import Obj

# (index, subindex, bits) of each mapped object, in order: the one source for the
# codecs below, the object dictionary's mapping entries, the EDS and the DBC.
RPDO1_MAP = ((Obj.CONTROLWORD, 0, 16), (Obj.TARGET_TORQUE, 0, 16))
TPDO1_MAP = ((Obj.STATUSWORD, 0, 16), (Obj.POSITION_ACTUAL_VALUE, 0, 32), (Obj.TORQUE_ACTUAL_VALUE, 0, 16))
TPDO2_MAP = ((Obj.VELOCITY_ACTUAL_VALUE, 0, 32),)

#: bit 31 of a PDO COB-ID (0x1400/0x1800 sub 1): set = the PDO does not exist
COB_ID_INVALID = 1 << 31
#: bit 30: set = no remote request for this PDO. Drives fix it either way; the rig ignores it.
COB_ID_NO_RTR = 1 << 30
COB_ID_FRAME_AND_ID = (1 << 30) - 1  # bit 29 (29-bit frame) and the identifier


def cob_id_is(value: int, can_id: int) -> bool:
    """A PDO COB-ID entry that is valid and carries can_id in an 11-bit frame (bit 30 aside)."""
    return not value & COB_ID_INVALID and value & COB_ID_FRAME_AND_ID == can_id


SYNCHRONOUS = 1  # transmission type: every SYNC


class PdoSpec(NamedTuple):
    """One PDO of the rig: where its parameters live and what it carries."""

    name: str
    communication: Obj  # 0x1400+ (RPDO) or 0x1800+ (TPDO) record
    mapping: Obj  # 0x1600+ or 0x1A00+ record
    function_code: int
    objects: tuple[tuple[int, int, int], ...]

    def cob_id(self, node_id: int) -> int:
        return self.function_code + node_id

    def mapping_values(self) -> tuple[int, ...]:
        return tuple(mapping_value(*o) for o in self.objects)


RPDO1_SPEC = PdoSpec(
    "RPDO1", Obj.RPDO1_COMMUNICATION_PARAMETER, Obj.RPDO1_MAPPING_PARAMETER, RPDO1, RPDO1_MAP
)
TPDO1_SPEC = PdoSpec(
    "TPDO1", Obj.TPDO1_COMMUNICATION_PARAMETER, Obj.TPDO1_MAPPING_PARAMETER, TPDO1, TPDO1_MAP
)
TPDO2_SPEC = PdoSpec(
    "TPDO2", Obj.TPDO2_COMMUNICATION_PARAMETER, Obj.TPDO2_MAPPING_PARAMETER, TPDO2, TPDO2_MAP
)
RIG_PDOS = (RPDO1_SPEC, TPDO1_SPEC, TPDO2_SPEC)


def spec_of(index: int) -> PdoSpec | None:
    """The rig PDO whose communication or mapping record is at index, if any."""
    for p in RIG_PDOS:
        if index in (p.communication, p.mapping):
            return p
    return None


def describe_mapping(values: tuple[int, ...]) -> str:
    """Mapping entries as people read them: 0x6041:0/16, ..."""
    return "[" + ", ".join(f"0x{v >> 16:04X}:{(v >> 8) & 0xFF}/{v & 0xFF}" for v in values) + "]"


#: RPDO1's data (RPDO1_MAP): controlword, target torque
RPDO1_DATA = _RPDO1 = struct.Struct("<Hh")
_TPDO1 = struct.Struct("<Hih")
_TPDO2 = struct.Struct("<i")


class Rpdo1(NamedTuple):
    controlword: int
    target_torque: int


class Tpdo1(NamedTuple):
    statusword: int
    position: int
    torque: int


class Tpdo2(NamedTuple):
    velocity: int


def _unpack(s: struct.Struct, data: bytes, what: str) -> tuple[int, ...]:
    if len(data) != s.size:
        raise ValueError(f"{what} must have {s.size} bytes, got {len(data)}")
    return s.unpack(data)


def encode_rpdo1(node_id: int, controlword: int, target_torque: int) -> Frame:
    return make_frame((RPDO1 + check_node_id(node_id), _RPDO1.pack(controlword, target_torque)))


def decode_rpdo1(data: bytes) -> Rpdo1:
    return Rpdo1(*rpdo1_fields(data))


def rpdo1_fields(data: bytes) -> tuple[int, int]:
    """decode_rpdo1's (controlword, target torque) as a plain tuple: a drive decodes one a cycle."""
    return _unpack(_RPDO1, data, "RPDO1")  # type: ignore[return-value]


def encode_tpdo1(node_id: int, statusword: int, position: int, torque: int) -> Frame:
    return make_frame((TPDO1 + check_node_id(node_id), _TPDO1.pack(statusword, position, torque)))


def decode_tpdo1(data: bytes) -> Tpdo1:
    return Tpdo1(*tpdo1_fields(data))


def tpdo1_fields(data: bytes) -> tuple[int, int, int]:
    """decode_tpdo1's (statusword, position, torque) as a plain tuple: a master decodes one per
    drive and cycle."""
    return _unpack(_TPDO1, data, "TPDO1")  # type: ignore[return-value]


def encode_tpdo2(node_id: int, velocity: int) -> Frame:
    return make_frame((TPDO2 + check_node_id(node_id), _TPDO2.pack(velocity)))


def decode_tpdo2(data: bytes) -> Tpdo2:
    return Tpdo2(*_unpack(_TPDO2, data, "TPDO2"))


def mapping_value(index: int, sub: int, bits: int) -> int:
    """The U32 a PDO mapping entry (0x1600.., 0x1A00..) holds for one object."""
    return (index << 16) | (sub << 8) | bits
