"""One emulated CiA 402 servo drive in cyclic synchronous torque mode, as pure code.

Frames in, frames out; the caller passes the time (`now`, seconds, any
monotonic origin) and the joint's state, and routes SYNC through `on_sync`
(the plant emulator must step the physics around it). Nothing here raises on
bad input: a frame that cannot be used is counted under a named reason in
`rejected` and, where CANopen says so, answered (EMCY 0x8210, SDO abort).
"""

from __future__ import annotations

import functools
from collections import Counter
from collections.abc import Callable
from typing import NamedTuple

from rig.drive import emcy, nmt, pdo, sdo, sync
from rig.drive.cia402 import PowerState, PowerStateMachine
from rig.drive.emcy import ErrorCode, ErrorRegister
from rig.drive.frame import HEARTBEAT, NMT, RPDO1, SDO_RX, Frame, check_node_id, function_code
from rig.drive.mapping import JointMapping
from rig.drive.nmt import NmtCommand, NmtState
from rig.drive.objects import Obj
from rig.drive.od import (
    ERROR_HISTORY_LENGTH,
    MODE_CST,
    POLARITY_POSITION,
    POLARITY_VELOCITY,
    DriveSettings,
    ObjectDictionary,
    SdoError,
    drive_objects,
)
from rig.units import INT16_MAX, INT32_MAX, INT32_MIN

#: the objects the joint mapping is made of: a write to one rebuilds it
_MAPPING_OBJECTS = (Obj.POSITION_ENCODER_RESOLUTION, Obj.MOTOR_RATED_TORQUE, Obj.MAX_TORQUE, Obj.POLARITY)


def _key(index: Obj, sub: int = 0) -> tuple[int, int]:
    return (int(index), sub)


# The objects read or written at every SYNC and RPDO, as the dictionary's plain keys: looked up
# in ObjectDictionary.values directly, since an IntEnum member's lookup and the dictionary's own
# __getitem__ cost several times the dict lookup itself (Python 3.11), per drive and cycle.
_STATUSWORD = _key(Obj.STATUSWORD)
_CONTROLWORD = _key(Obj.CONTROLWORD)
_MODES_OF_OPERATION = _key(Obj.MODES_OF_OPERATION)
_TARGET_TORQUE = _key(Obj.TARGET_TORQUE)
_TORQUE_ACTUAL_VALUE = _key(Obj.TORQUE_ACTUAL_VALUE)
_POSITION_ACTUAL_VALUE = _key(Obj.POSITION_ACTUAL_VALUE)
_VELOCITY_ACTUAL_VALUE = _key(Obj.VELOCITY_ACTUAL_VALUE)
_MAX_TORQUE = _key(Obj.MAX_TORQUE)
_MAX_JOINT_VELOCITY = _key(Obj.MAX_JOINT_VELOCITY)
_POSITION_LIMIT_LOW = _key(Obj.SOFTWARE_POSITION_LIMIT, 1)
_POSITION_LIMIT_HIGH = _key(Obj.SOFTWARE_POSITION_LIMIT, 2)
_PRODUCER_HEARTBEAT_TIME = _key(Obj.PRODUCER_HEARTBEAT_TIME)
_COMMUNICATION_CYCLE_PERIOD = _key(Obj.COMMUNICATION_CYCLE_PERIOD)
_SYNC_LOSS_TOLERANCE = _key(Obj.SYNC_LOSS_TOLERANCE)
_CONSUMER_HEARTBEAT_TIME = _key(Obj.CONSUMER_HEARTBEAT_TIME, 1)
# The states asked at every SYNC, as plain names: an enum member's read costs about 90 ns a time
# (Python 3.11); members are singletons, so `is` compares them.
OPERATIONAL, STOPPED = NmtState.OPERATIONAL, NmtState.STOPPED
OPERATION_ENABLED, FAULT = PowerState.OPERATION_ENABLED, PowerState.FAULT


class _PdoKeys(NamedTuple):
    """Where a PDO's validity is read: its COB-ID, its mapping's entry count, and the count it needs."""

    cob_id: tuple[int, int]
    mapped: tuple[int, int]
    entries: int


def _pdo_keys(spec: pdo.PdoSpec) -> _PdoKeys:
    return _PdoKeys(_key(spec.communication, 1), _key(spec.mapping), len(spec.objects))


_RPDO1 = _pdo_keys(pdo.RPDO1_SPEC)
_TPDO1 = _pdo_keys(pdo.TPDO1_SPEC)
_TPDO2 = _pdo_keys(pdo.TPDO2_SPEC)


class JointSample(NamedTuple):
    """The joint's true state at a SYNC, in SI units (a tuple: one is made per drive and SYNC)."""

    position: float  # rad
    velocity: float  # rad/s


#: make_sample((position, velocity)) is JointSample(position, velocity), made as the tuple it is
#: (rig.drive.frame.make_frame says why)
make_sample: Callable[[tuple[float, float]], JointSample] = functools.partial(tuple.__new__, JointSample)


class EmulatedDrive:
    def __init__(self, node_id: int, settings: DriveSettings | None = None) -> None:
        self.node_id = check_node_id(node_id)
        self.settings = settings or DriveSettings()
        self.rejected: Counter[str] = Counter()
        self.emcy_sent: Counter[int] = Counter()
        #: SYNC periods in which this drive, enabled and fed by RPDOs, got none (torque acted late)
        self.late_rpdo = 0
        self._rpdo_fresh = False
        self._rpdo_seen = False
        #: SYNC-loss supervision (0x2001 x 0x1006). Off under the emulator's lockstep clock, where
        #: plant time advances only by SYNC: a master that pauses between trials loses nothing.
        self.supervise_sync = True
        self._power_on()

    # --- state ------------------------------------------------------------

    def _power_on(self) -> None:
        self.od = ObjectDictionary(drive_objects(self.node_id, self.settings))
        self.psm = PowerStateMachine()
        self.nmt_state = NmtState.BOOTUP
        self.target_permille = 0  # last target torque received (RPDO or SDO)
        self.active_permille = 0  # what the power stage produces, latched at SYNC
        self.last_sync: float | None = None
        self.sync_counter: int | None = None
        self.master_seen: float | None = None
        self.next_heartbeat: float | None = None
        self.fault_reason: str | None = None
        self._remap()

    def boot(self, now: float) -> list[Frame]:
        """Power-on or reset: the boot-up message, then pre-operational."""
        self.nmt_state = NmtState.PRE_OPERATIONAL
        self.next_heartbeat = now
        return [nmt.encode_heartbeat(self.node_id, NmtState.BOOTUP)]

    @property
    def operational(self) -> bool:
        return self.nmt_state is OPERATIONAL

    @property
    def torque_on(self) -> bool:
        return self.nmt_state is OPERATIONAL and self.psm.state is OPERATION_ENABLED

    @property
    def rated_torque(self) -> float:
        """N m (0x6076 is in mN m)."""
        return self.od[Obj.MOTOR_RATED_TORQUE] / 1000.0

    @property
    def increments_per_rev(self) -> int:
        return self.od[Obj.POSITION_ENCODER_RESOLUTION, 1]

    def _remap(self) -> None:
        """The joint behind this drive, from its settings and the objects a master may write
        (_MAPPING_OBJECTS); rebuilt when they change, not per SYNC."""
        s = self.settings
        self.mapping = JointMapping(
            self.increments_per_rev,
            self.rated_torque,
            self.od[Obj.MAX_TORQUE],
            s.gear_ratio,
            s.direction,
            s.zero_offset,
            s.efficiency,
        )
        polarity = self.od[Obj.POLARITY]
        self._position_sign = -1 if polarity & POLARITY_POSITION else 1
        self._velocity_sign = -1 if polarity & POLARITY_VELOCITY else 1

    @property
    def applied_torque(self) -> float:
        """The torque acting on the joint now, N m."""
        if self.nmt_state is not OPERATIONAL or self.psm.state is not OPERATION_ENABLED:
            return 0.0
        return self.mapping.torque(self._position_sign * self.active_permille)

    @property
    def braked(self) -> bool:
        """The joint held by its brake: one it has, while the drive applies no torque."""
        return self.settings.brake and not self.torque_on

    def observe(self, sample: JointSample) -> tuple[int, int]:
        """Take the joint's state into 0x6064 and 0x606C (as the drive reports them)."""
        position = self.mapping.increments(self._position_sign * sample.position)
        velocity = self.mapping.velocity_increments(self._velocity_sign * sample.velocity)
        v = self.od.values
        # clamped as max(INT32_MIN, min(INT32_MAX, x)) would, without the two calls (each SYNC)
        v[_POSITION_ACTUAL_VALUE] = (
            position if INT32_MIN <= position <= INT32_MAX else INT32_MIN if position < 0 else INT32_MAX
        )
        v[_VELOCITY_ACTUAL_VALUE] = (
            velocity if INT32_MIN <= velocity <= INT32_MAX else INT32_MIN if velocity < 0 else INT32_MAX
        )
        return position, velocity

    # --- faults -----------------------------------------------------------

    def _emcy(self, code: int, register: int, vendor: bytes = b"") -> Frame:
        """An emergency message; only faults (raise_fault) keep 0x1001 set, one-off events do not."""
        self.emcy_sent[code] += 1
        if code != ErrorCode.NO_ERROR:
            self._record_error(code)
        return emcy.encode(self.node_id, code, register, vendor)

    def _record_error(self, code: int) -> None:
        """Push an EMCY code onto 0x1003, newest at sub 1; the oldest falls off a full history."""
        history = Obj.PRE_DEFINED_ERROR_FIELD
        n = min(self.od[history] + 1, ERROR_HISTORY_LENGTH)
        for i in range(n, 1, -1):
            self.od[history, i] = self.od[history, i - 1]
        self.od[history, 1] = code
        self.od[history] = n

    def raise_fault(self, code: ErrorCode, reason: str) -> list[Frame]:
        """Enter fault (torque off), record why, and send the EMCY, unless already in fault."""
        if self.psm.state in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE):
            return []
        self.psm.fault()
        self.active_permille = self.target_permille = 0
        self.fault_reason = reason
        self.od[Obj.ERROR_CODE] = int(code)
        register = ErrorRegister.GENERIC | (
            ErrorRegister.COMMUNICATION if code in (ErrorCode.SYNC_LOST, ErrorCode.HEARTBEAT_LOST) else 0
        )
        self.od[Obj.ERROR_REGISTER] = register
        return [self._emcy(code, register)]

    # --- frames -----------------------------------------------------------

    def receive(self, frame: Frame, now: float) -> list[Frame]:
        """Any frame but SYNC; returns the frames to send in answer."""
        code, node = function_code(frame.can_id)
        if frame.can_id == NMT:
            return self._nmt(frame.data, now)
        if code == HEARTBEAT and self._consumer_node() == node and node != self.node_id:
            self.master_seen = now
            return []
        if node != self.node_id:
            return []  # another node's traffic (the plant emulator routes frames; this is a guard)
        if code == RPDO1:
            return self.rpdo1(frame.data)
        if self.nmt_state == NmtState.STOPPED:
            self.rejected["nmt_stopped"] += 1
            return []
        if code == SDO_RX:
            return self._sdo(frame.data)
        self.rejected["unknown_cob_id"] += 1
        return []

    def rpdo1(self, data: bytes) -> list[Frame]:
        """This drive's RPDO1 (the plant emulator routes it here by its COB-ID, once a cycle)."""
        state = self.nmt_state
        if state is STOPPED:
            self.rejected["nmt_stopped"] += 1
            return []
        if state is not OPERATIONAL:
            self.rejected["pdo_not_operational"] += 1
            return []
        if not self._pdo_valid(_RPDO1):
            self.rejected["pdo_invalid"] += 1
            return []
        try:
            cw, torque = pdo.rpdo1_fields(data)
        except ValueError:
            self.rejected["pdo_length"] += 1
            return [self._emcy(ErrorCode.PDO_LENGTH, ErrorRegister.COMMUNICATION, bytes([len(data)]))]
        self.od.values[_TARGET_TORQUE] = torque
        self.target_permille = torque
        self._rpdo_fresh = self._rpdo_seen = True
        return self._controlword(cw)

    def _consumer_node(self) -> int:
        return (self.od.values[_CONSUMER_HEARTBEAT_TIME] >> 16) & 0x7F

    def _nmt(self, data: bytes, now: float) -> list[Frame]:
        try:
            command, target = nmt.decode_command(data)
        except ValueError:
            self.rejected["nmt_malformed"] += 1
            return []
        if target not in (0, self.node_id):
            return []
        if command == NmtCommand.START:
            self.nmt_state = NmtState.OPERATIONAL
            self.last_sync = None  # SYNC supervision starts at the first SYNC
        elif command == NmtCommand.STOP:
            self.nmt_state = NmtState.STOPPED
        elif command == NmtCommand.ENTER_PRE_OPERATIONAL:
            self.nmt_state = NmtState.PRE_OPERATIONAL
        elif command == NmtCommand.RESET_NODE:
            counters, sent = self.rejected, self.emcy_sent
            self._power_on()
            self.rejected, self.emcy_sent = counters, sent
            return self.boot(now)
        else:  # reset communication
            self.master_seen = None
            return self.boot(now)
        return []

    def _controlword(self, cw: int) -> list[Frame]:
        before = self.psm.state
        v = self.od.values
        v[_CONTROLWORD] = cw
        after = self.psm.controlword(cw)
        out: list[Frame] = []
        if before is FAULT and after is not FAULT:
            self.fault_reason = None
            self.od[Obj.ERROR_CODE] = self.od[Obj.ERROR_REGISTER] = 0
            out.append(self._emcy(ErrorCode.NO_ERROR, 0))  # CiA 301: error reset
        if after is OPERATION_ENABLED and v[_MODES_OF_OPERATION] != MODE_CST:
            # A drive told to enable with no (or another) mode set refuses the torque.
            self.psm.state = PowerState.SWITCHED_ON
        v[_STATUSWORD] = self.psm.statusword
        return out

    def _sdo(self, data: bytes) -> list[Frame]:
        n = self.node_id
        try:
            req = sdo.decode_request(data)
        except sdo.UnsupportedRequestError as exc:
            self.rejected["sdo_unsupported"] += 1
            return [sdo.abort(n, exc.index, exc.sub, sdo.AbortCode.COMMAND_SPECIFIER)]
        except ValueError:
            self.rejected["sdo_malformed"] += 1
            return []
        try:
            if req.kind == "upload":
                self.od[Obj.STATUSWORD] = self.psm.statusword
                return [sdo.upload_response(n, req.index, req.sub, self.od.read(req.index, req.sub))]
            value = self.od.decode_write(req.index, req.sub, req.data, self.psm.torque_enabled)
            out = self._apply_write(req.index, req.sub, value)
            return [*out, sdo.download_response(n, req.index, req.sub)]
        except SdoError as exc:
            self.rejected["sdo_refused"] += 1
            return [sdo.abort(n, req.index, req.sub, exc.code)]

    def _pdo_valid(self, keys: _PdoKeys) -> bool:
        """The PDO exists (COB-ID bit 31 clear) and carries its whole mapping."""
        v = self.od.values
        return not v[keys.cob_id] & pdo.COB_ID_INVALID and v[keys.mapped] == keys.entries

    def _check_pdo_write(self, spec: pdo.PdoSpec, index: int, sub: int, value: int) -> None:
        """CiA 301's order for changing a PDO: invalidate it (COB-ID bit 31), set the mapping
        count to 0, write the entries, set the count, make it valid. This drive's codecs know
        one mapping: a count that would activate another is refused."""
        A = sdo.AbortCode
        if index == spec.communication:
            if sub == 1 and value & ~(pdo.COB_ID_INVALID | pdo.COB_ID_NO_RTR) != spec.cob_id(self.node_id):
                raise SdoError(A.VALUE_RANGE, f"{spec.name} COB-ID must be 0x{spec.cob_id(self.node_id):X}")
            if sub == 2 and value != pdo.SYNCHRONOUS:
                raise SdoError(A.VALUE_RANGE, f"{spec.name} supports transmission type 1 only")
            return
        invalid = self.od[spec.communication, 1] & pdo.COB_ID_INVALID
        if not invalid:
            raise SdoError(A.DEVICE_STATE, f"{spec.name} mapping changes only while the PDO is invalid")
        if sub > 0:
            if self.od[spec.mapping, 0] != 0:
                raise SdoError(A.DEVICE_STATE, f"{spec.name} entries change only while the count is 0")
            entry_index, entry_sub = value >> 16, (value >> 8) & 0xFF
            try:
                mappable = self.od.entry(entry_index, entry_sub).pdo_mappable
            except SdoError:
                mappable = False
            if not mappable:
                raise SdoError(A.NOT_MAPPABLE, f"0x{entry_index:04X}:{entry_sub} cannot be mapped")
            return
        mapped = tuple(self.od[spec.mapping, i] for i in range(1, value + 1))
        if sum(v & 0xFF for v in mapped) > 64:
            raise SdoError(A.PDO_LENGTH, f"{spec.name} mapping exceeds 64 bits")
        if value and mapped != spec.mapping_values():
            raise SdoError(
                A.INCOMPATIBLE, f"{spec.name} supports only {pdo.describe_mapping(spec.mapping_values())}"
            )

    def _apply_write(self, index: int, sub: int, value: int) -> list[Frame]:
        if (spec := pdo.spec_of(index)) is not None:
            self._check_pdo_write(spec, index, sub, value)
        if index == Obj.MODES_OF_OPERATION and value != MODE_CST:
            raise SdoError(sdo.AbortCode.VALUE_RANGE, f"mode {value} is not supported (only CST, 10)")
        self.od[index, sub] = value
        if index == Obj.MODES_OF_OPERATION:
            self.od[Obj.MODES_OF_OPERATION_DISPLAY] = value
        elif index == Obj.CONTROLWORD:
            return self._controlword(value)
        elif index == Obj.TARGET_TORQUE:
            self.target_permille = value
        elif index in _MAPPING_OBJECTS:
            self._remap()
        elif index == Obj.PRE_DEFINED_ERROR_FIELD:  # only 0 gets here: clear the history
            for i in range(1, ERROR_HISTORY_LENGTH + 1):
                self.od[Obj.PRE_DEFINED_ERROR_FIELD, i] = 0
        elif index == Obj.CONSUMER_HEARTBEAT_TIME:
            self.master_seen = None  # supervision restarts at the next heartbeat
        return []

    # --- cyclic -----------------------------------------------------------

    def latch(self) -> list[Frame]:
        """Take the target torque into the power stage, limited by 0x6072 (at SYNC)."""
        psm = self.psm
        torque_on = self.nmt_state is OPERATIONAL and psm.state is OPERATION_ENABLED
        if torque_on and self._rpdo_seen and not self._rpdo_fresh:
            self.late_rpdo += 1
        self._rpdo_fresh = False
        v = self.od.values
        limit = min(v[_MAX_TORQUE], INT16_MAX)
        t = self.target_permille
        limited = max(-limit, min(limit, t))
        out: list[Frame] = []
        was = psm.internal_limit
        psm.internal_limit = limited != t and torque_on
        if psm.internal_limit and not was:
            out.append(
                self._emcy(
                    ErrorCode.EXCESS_TORQUE, ErrorRegister.CURRENT, t.to_bytes(2, "little", signed=True)
                )
            )
        self.active_permille = limited if torque_on else 0
        v[_TORQUE_ACTUAL_VALUE] = self.active_permille
        return out

    def on_sync(self, counter: int | None, now: float, sample: JointSample) -> list[Frame]:
        """A SYNC, by its counter (None: a SYNC without one; the bus's owner decodes it once for
        every drive on it): sample the joint and send TPDO1 and TPDO2 (when operational)."""
        out: list[Frame] = []
        operational = self.nmt_state is OPERATIONAL
        previous, self.sync_counter = self.sync_counter, counter
        if (
            operational
            and self.last_sync is not None
            and counter is not None
            and previous is not None
            and counter != sync.next_counter(previous)
        ):
            # what a drive sees of a second SYNC producer: the counter jumps
            self.rejected["sync_out_of_sequence"] += 1
            jump = bytes([previous, counter])
            out.append(self._emcy(ErrorCode.SYNC_SEQUENCE, ErrorRegister.COMMUNICATION, jump))
        self.last_sync = now
        position, velocity = self.observe(sample)
        v = self.od.values
        psm = self.psm
        v[_STATUSWORD] = sw = psm.statusword
        torque_on = operational and psm.state is OPERATION_ENABLED
        if abs(velocity) > v[_MAX_JOINT_VELOCITY] and torque_on:
            out += self.raise_fault(
                ErrorCode.VELOCITY_LIMIT, f"joint speed {sample.velocity:.2f} rad/s over the limit"
            )
            v[_STATUSWORD] = sw = psm.statusword
            torque_on = False  # a fault takes the torque off
        low, high = v[_POSITION_LIMIT_LOW], v[_POSITION_LIMIT_HIGH]
        if not low <= position <= high and torque_on:
            out += self.raise_fault(
                ErrorCode.POSITION_LIMIT, f"position {position} outside the software limits [{low}, {high}]"
            )
            v[_STATUSWORD] = sw = psm.statusword
        if not operational:
            return out
        # the mapped objects, as observe() left them
        if self._pdo_valid(_TPDO1):
            out.append(pdo.encode_tpdo1(self.node_id, sw, v[_POSITION_ACTUAL_VALUE], self.active_permille))
        if self._pdo_valid(_TPDO2):
            out.append(pdo.encode_tpdo2(self.node_id, v[_VELOCITY_ACTUAL_VALUE]))
        return out

    def tick(self, now: float) -> list[Frame]:
        """Time-driven duties: heartbeat production and SYNC / master-heartbeat supervision."""
        out: list[Frame] = []
        v = self.od.values
        period_ms = v[_PRODUCER_HEARTBEAT_TIME]
        if self.next_heartbeat is not None and period_ms and now >= self.next_heartbeat:
            out.append(nmt.encode_heartbeat(self.node_id, self.nmt_state))
            self.next_heartbeat = max(self.next_heartbeat + period_ms / 1000.0, now)
        if self.supervise_sync and self.operational and self.last_sync is not None:
            window = v[_COMMUNICATION_CYCLE_PERIOD] * 1e-6 * v[_SYNC_LOSS_TOLERANCE]
            if window > 0 and now - self.last_sync > window:
                out += self.raise_fault(
                    ErrorCode.SYNC_LOST, f"no SYNC for {(now - self.last_sync) * 1e3:.1f} ms"
                )
                self.last_sync = None
        consumer_ms = v[_CONSUMER_HEARTBEAT_TIME] & 0xFFFF
        if consumer_ms and self.master_seen is not None and now - self.master_seen > consumer_ms / 1000.0:
            out += self.raise_fault(
                ErrorCode.HEARTBEAT_LOST,
                f"master heartbeat (node {self._consumer_node()}) lost for "
                f"{(now - self.master_seen) * 1e3:.0f} ms",
            )
            self.master_seen = None
        return out
