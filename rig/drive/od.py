"""The object dictionary of the emulated CiA 402 servo drive: the one source for the
emulator's SDO server, the controller's expectations, the EDS and the DBC.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import IntEnum

from rig.drive import pdo
from rig.drive.objects import Obj
from rig.drive.sdo import AbortCode


class DataType(IntEnum):
    """CiA 301 data type codes (as EDS files spell them)."""

    BOOLEAN = 0x0001
    INTEGER8 = 0x0002
    INTEGER16 = 0x0003
    INTEGER32 = 0x0004
    UNSIGNED8 = 0x0005
    UNSIGNED16 = 0x0006
    UNSIGNED32 = 0x0007


_FORMAT = {
    DataType.BOOLEAN: "<B",
    DataType.INTEGER8: "<b",
    DataType.INTEGER16: "<h",
    DataType.INTEGER32: "<i",
    DataType.UNSIGNED8: "<B",
    DataType.UNSIGNED16: "<H",
    DataType.UNSIGNED32: "<I",
}


def size(dtype: DataType) -> int:
    return struct.calcsize(_FORMAT[dtype])


def type_range(dtype: DataType) -> tuple[int, int]:
    if dtype == DataType.BOOLEAN:
        return 0, 1
    bits = 8 * size(dtype)
    if dtype in (DataType.INTEGER8, DataType.INTEGER16, DataType.INTEGER32):
        return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    return 0, (1 << bits) - 1


def pack(dtype: DataType, value: int) -> bytes:
    return struct.pack(_FORMAT[dtype], value)


def unpack(dtype: DataType, data: bytes) -> int:
    return int(struct.unpack(_FORMAT[dtype], data)[0])


class ObjectCode(IntEnum):
    VAR = 0x7
    ARRAY = 0x8
    RECORD = 0x9


@dataclass(frozen=True)
class Entry:
    """One sub-object."""

    index: int
    sub: int
    name: str
    dtype: DataType
    access: str  # "ro", "rw", "const"
    default: int
    pdo_mappable: bool = False
    low: int | None = None
    high: int | None = None
    #: EDS DefaultValue spelled relative to the node id ($NODEID+0x180), if any
    node_relative: int | None = None
    #: writable only while the drive is not in operation enabled
    locked_when_enabled: bool = False

    def limits(self) -> tuple[int, int]:
        lo, hi = type_range(self.dtype)
        return (lo if self.low is None else self.low, hi if self.high is None else self.high)


@dataclass(frozen=True)
class Object:
    """An index: a VAR (one entry at sub 0) or an ARRAY/RECORD of entries."""

    index: int
    name: str
    code: ObjectCode
    entries: tuple[Entry, ...]


class SdoError(Exception):
    """An access the dictionary refuses, carrying the SDO abort code to answer with."""

    def __init__(self, code: AbortCode, message: str) -> None:
        super().__init__(message)
        self.code = code


def velocity_increments(speed: float, increments_per_rev: int) -> int:
    """A joint speed in rad/s as the drive's velocity unit (increments/s), rounded: the one
    conversion the device, its EDS and the scenario's limit all use."""
    return round(speed * increments_per_rev / math.tau)


# Settings the emulated drive takes from the scenario's [drives] section.
@dataclass(frozen=True)
class DriveSettings:
    rated_torque_mNm: int = 100_000
    max_torque_permille: int = 32767
    encoder_increments: int = 1 << 20
    max_velocity_increments: int = velocity_increments(50.0, 1 << 20)  # 50 rad/s
    sync_loss_periods: int = 10
    cycle_period_us: int = 1000
    producer_heartbeat_ms: int = 100
    #: 0x6091: motor revolutions per shaft (joint) revolution, as the integer ratio a drive holds
    gear_motor_revolutions: int = 1
    gear_shaft_revolutions: int = 1
    #: 0x607E: bit 7 inverts position (and, in this drive, torque), bit 6 velocity
    polarity: int = 0
    #: the motor behind the joint (rig/drive/mapping.py): -1 mounted the other way round
    direction: int = 1
    #: position (increments) the drive reports at the joint's zero
    zero_offset: int = 0
    #: joint torque per motor torque beyond the gear ratio
    efficiency: float = 1.0
    #: the drive's CAN controller in CAN FD mode with this data-phase rate, bit/s (None: classical
    #: CAN); the object dictionary is the same either way, the EDS says which
    fd_data_rate: int | None = None
    #: the joint has a holding brake, which the drive applies whenever it applies no torque (not
    #: in operation enabled), as an industrial arm's drives do; False: the joint is free then
    brake: bool = True

    @property
    def gear_ratio(self) -> float:
        return self.gear_motor_revolutions / self.gear_shaft_revolutions


MODE_CST = 10
SUPPORTED_MODES_CST = 1 << 9  # 0x6502 bit 9: cyclic synchronous torque
DEVICE_TYPE_SERVO_402 = 0x00020192
VENDOR_ID = 0x00000000  # no CiA-assigned vendor id: an emulator
PRODUCT_CODE = 0x52494701  # "RIG\x01"
REVISION = 0x00010000
#: 0x1003 holds this many errors, newest at sub 1
ERROR_HISTORY_LENGTH = 8
POLARITY_POSITION = 1 << 7
POLARITY_VELOCITY = 1 << 6


SubSpec = tuple[str, DataType, str, int, dict[str, object]]


def _var(index: Obj, name: str, dtype: DataType, access: str, default: int, **kw: object) -> Object:
    return Object(index, name, ObjectCode.VAR, (Entry(index, 0, name, dtype, access, default, **kw),))  # type: ignore[arg-type]


def _record(
    index: Obj, name: str, code: ObjectCode, subs: list[tuple[str, DataType, str, int, dict[str, object]]]
) -> Object:
    entries = [Entry(index, 0, "Highest sub-index supported", DataType.UNSIGNED8, "const", len(subs))]
    for i, (n, t, a, d, kw) in enumerate(subs, start=1):
        entries.append(Entry(index, i, n, t, a, d, **kw))  # type: ignore[arg-type]
    return Object(index, name, code, tuple(entries))


def _mapping(p: pdo.PdoSpec) -> Object:
    """A PDO mapping record: sub 0 the number of mapped objects, then the entries. Writable
    by the CiA 301 procedure, whose order the device enforces."""
    n, index = len(p.objects), p.mapping
    entries = [Entry(index, 0, "Number of mapped objects", DataType.UNSIGNED8, "rw", n, high=n)]
    entries += [
        Entry(index, i, f"Mapped object {i}", DataType.UNSIGNED32, "rw", v)
        for i, v in enumerate(p.mapping_values(), start=1)
    ]
    return Object(index, f"{p.name} mapping parameter", ObjectCode.RECORD, tuple(entries))


def _pdo_comm(p: pdo.PdoSpec, node_id: int) -> Object:
    subs: list[SubSpec] = [
        ("COB-ID", DataType.UNSIGNED32, "rw", p.cob_id(node_id), {"node_relative": p.function_code}),
        # the one transmission type this drive takes (synchronous, every SYNC), declared as such
        (
            "Transmission type",
            DataType.UNSIGNED8,
            "rw",
            pdo.SYNCHRONOUS,
            {"low": pdo.SYNCHRONOUS, "high": pdo.SYNCHRONOUS},
        ),
    ]
    return _record(p.communication, f"{p.name} communication parameter", ObjectCode.RECORD, subs)


def _error_history() -> Object:
    """0x1003, CiA 301's pre-defined error field: sub 0 the number of errors recorded (writing
    0 clears them, other values are refused), sub 1 the newest error's EMCY code."""
    index, u32 = Obj.PRE_DEFINED_ERROR_FIELD, DataType.UNSIGNED32
    entries = [Entry(index, 0, "Number of errors", DataType.UNSIGNED8, "rw", 0, high=0)]
    entries += [
        Entry(index, i, f"Standard error field {i}", u32, "ro", 0) for i in range(1, ERROR_HISTORY_LENGTH + 1)
    ]
    return Object(index, "Pre-defined error field", ObjectCode.ARRAY, tuple(entries))


def drive_objects(node_id: int, s: DriveSettings) -> tuple[Object, ...]:
    """Every object of the emulated drive, in index order."""
    u8, u16, u32 = DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED32
    i8, i16, i32 = DataType.INTEGER8, DataType.INTEGER16, DataType.INTEGER32
    gear: dict[str, object] = {"low": 1, "locked_when_enabled": True}  # 0x6091's two entries
    objects = (
        _var(Obj.DEVICE_TYPE, "Device type", u32, "const", DEVICE_TYPE_SERVO_402),
        _var(Obj.ERROR_REGISTER, "Error register", u8, "ro", 0),
        _error_history(),
        _var(Obj.COMMUNICATION_CYCLE_PERIOD, "Communication cycle period", u32, "rw", s.cycle_period_us),
        _record(
            Obj.CONSUMER_HEARTBEAT_TIME,
            "Consumer heartbeat time",
            ObjectCode.ARRAY,
            [("Consumer heartbeat time 1", u32, "rw", 0, {})],
        ),
        _var(Obj.PRODUCER_HEARTBEAT_TIME, "Producer heartbeat time", u16, "rw", s.producer_heartbeat_ms),
        _record(
            Obj.IDENTITY_OBJECT,
            "Identity object",
            ObjectCode.RECORD,
            [
                ("Vendor-ID", u32, "ro", VENDOR_ID, {}),
                ("Product code", u32, "ro", PRODUCT_CODE, {}),
                ("Revision number", u32, "ro", REVISION, {}),
                ("Serial number", u32, "ro", node_id, {}),
            ],
        ),
        *(_pdo_comm(p, node_id) for p in pdo.RIG_PDOS),
        *(_mapping(p) for p in pdo.RIG_PDOS),
        _var(Obj.MAX_JOINT_VELOCITY, "Max joint velocity", u32, "rw", s.max_velocity_increments, low=1),
        _var(Obj.SYNC_LOSS_TOLERANCE, "SYNC loss tolerance", u8, "rw", s.sync_loss_periods, low=1),
        _var(Obj.ERROR_CODE, "Error code", u16, "ro", 0),
        _var(Obj.CONTROLWORD, "Controlword", u16, "rw", 0, pdo_mappable=True),
        _var(Obj.STATUSWORD, "Statusword", u16, "ro", 0, pdo_mappable=True),
        _var(Obj.MODES_OF_OPERATION, "Modes of operation", i8, "rw", 0, locked_when_enabled=True),
        _var(Obj.MODES_OF_OPERATION_DISPLAY, "Modes of operation display", i8, "ro", 0),
        _var(Obj.POSITION_ACTUAL_VALUE, "Position actual value", i32, "ro", 0, pdo_mappable=True),
        _var(Obj.VELOCITY_ACTUAL_VALUE, "Velocity actual value", i32, "ro", 0, pdo_mappable=True),
        _var(Obj.TARGET_TORQUE, "Target torque", i16, "rw", 0, pdo_mappable=True),
        _var(Obj.MAX_TORQUE, "Max torque", u16, "rw", s.max_torque_permille, high=32767),
        _var(Obj.POLARITY, "Polarity", u8, "rw", s.polarity, locked_when_enabled=True),
        # the drive faults (EMCY 0x8612) when its position leaves this range with torque on
        _record(
            Obj.SOFTWARE_POSITION_LIMIT,
            "Software position limit",
            ObjectCode.ARRAY,
            [
                ("Min position limit", i32, "rw", -(2**31), {}),
                ("Max position limit", i32, "rw", 2**31 - 1, {}),
            ],
        ),
        _var(
            Obj.MOTOR_RATED_TORQUE,
            "Motor rated torque",
            u32,
            "rw",
            s.rated_torque_mNm,
            low=1,
            locked_when_enabled=True,
        ),
        _var(Obj.TORQUE_ACTUAL_VALUE, "Torque actual value", i16, "ro", 0, pdo_mappable=True),
        _record(
            Obj.POSITION_ENCODER_RESOLUTION,
            "Position encoder resolution",
            ObjectCode.RECORD,
            [
                (
                    "Encoder increments",
                    u32,
                    "rw",
                    s.encoder_increments,
                    {"low": 1, "locked_when_enabled": True},
                ),
                ("Motor revolutions", u32, "ro", 1, {}),
            ],
        ),
        # what the drive is told of the gearbox behind it (its mechanics are DriveSettings')
        _record(
            Obj.GEAR_RATIO,
            "Gear ratio",
            ObjectCode.RECORD,
            [
                ("Motor revolutions", u32, "rw", s.gear_motor_revolutions, gear),
                ("Shaft revolutions", u32, "rw", s.gear_shaft_revolutions, gear),
            ],
        ),
        _var(Obj.SUPPORTED_DRIVE_MODES, "Supported drive modes", u32, "ro", SUPPORTED_MODES_CST),
    )
    return tuple(sorted(objects, key=lambda o: o.index))


@dataclass
class ObjectDictionary:
    """Values of a drive's objects, with the access rules an SDO server applies."""

    objects: tuple[Object, ...]
    values: dict[tuple[int, int], int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._entries = {(e.index, e.sub): e for o in self.objects for e in o.entries}
        self._indices = {o.index for o in self.objects}
        for key, e in self._entries.items():
            self.values.setdefault(key, e.default)

    def entries(self) -> Iterator[Entry]:
        return iter(self._entries.values())

    def entry(self, index: int, sub: int) -> Entry:
        e = self._entries.get((index, sub))
        if e is None:
            if index in self._indices:
                raise SdoError(AbortCode.NO_SUBINDEX, f"object 0x{index:04X} has no sub-index {sub}")
            raise SdoError(AbortCode.NO_OBJECT, f"no object 0x{index:04X}")
        return e

    def __getitem__(self, key: int | tuple[int, int]) -> int:
        return self.values[key if isinstance(key, tuple) else (key, 0)]

    def __setitem__(self, key: int | tuple[int, int], value: int) -> None:
        """Set by the device itself (no access check)."""
        self.values[key if isinstance(key, tuple) else (key, 0)] = value

    def read(self, index: int, sub: int) -> bytes:
        """The SDO server's upload: the value's bytes, or SdoError."""
        return pack(self.entry(index, sub).dtype, self.values[(index, sub)])

    def decode_write(self, index: int, sub: int, data: bytes, operation_enabled: bool) -> int:
        """Check an SDO download and return the value; the caller applies it. Raises SdoError."""
        e = self.entry(index, sub)
        if e.access != "rw":
            raise SdoError(AbortCode.READ_ONLY, f"0x{index:04X}:{sub} {e.name} is read-only")
        if len(data) != size(e.dtype):
            raise SdoError(
                AbortCode.LENGTH_MISMATCH,
                f"0x{index:04X}:{sub} {e.name} takes {size(e.dtype)} bytes, got {len(data)}",
            )
        value = unpack(e.dtype, data)
        lo, hi = e.limits()
        if value > hi:
            raise SdoError(AbortCode.VALUE_TOO_HIGH, f"{e.name} {value} > {hi}")
        if value < lo:
            raise SdoError(AbortCode.VALUE_TOO_LOW, f"{e.name} {value} < {lo}")
        if e.locked_when_enabled and operation_enabled:
            raise SdoError(AbortCode.DEVICE_STATE, f"{e.name} cannot change while operation is enabled")
        return value
