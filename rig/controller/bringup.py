"""Bringing drives up as a CANopen master would, and taking them down in order.

Everything the controller needs to know of a drive it reads here over SDO
(encoder resolution, rated and maximum torque, supported modes): nothing is
assumed. A drive that does not answer, reports a fault or lacks CST stops the
bring-up with an error naming the node and what it said.
"""

from __future__ import annotations

import contextlib
import math
import time

from rig.controller.core import DriveInfo
from rig.drive import pdo
from rig.drive.cia402 import Command, PowerState, state_from_statusword
from rig.drive.mapping import JointSettings, MappingError, resolve
from rig.drive.master import DriveError, Master, SdoAbortError
from rig.drive.nmt import NmtCommand
from rig.drive.objects import Obj
from rig.drive.od import MODE_CST, DataType
from rig.drive.sdo import AbortCode
from rig.units import INT32_MAX, INT32_MIN

PROFILE_402 = 402
CST_BIT = 1 << 9
U8, U16, U32, I8 = DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED32, DataType.INTEGER8
I32 = DataType.INTEGER32


def identify(
    master: Master,
    node: int,
    reset_faults: bool = False,
    joint: JointSettings | None = None,
    gear_field: str = "drives.gear_ratio",
) -> DriveInfo:
    """Read and check one drive, and its joint mapping against the configured one (joint);
    set CST mode. Raises DriveError naming the node."""
    device_type = master.read(node, Obj.DEVICE_TYPE, 0, U32)
    if device_type & 0xFFFF != PROFILE_402:
        raise DriveError(node, f"device type 0x{device_type:08X} is not a CiA 402 drive")
    modes = master.read(node, Obj.SUPPORTED_DRIVE_MODES, 0, U32)
    if not modes & CST_BIT:
        raise DriveError(
            node, f"supported drive modes 0x{modes:08X} lack cyclic synchronous torque (mode 10)"
        )
    sw = master.read(node, Obj.STATUSWORD, 0, U16)
    state = state_from_statusword(sw)
    if state in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE):
        code = master.read(node, Obj.ERROR_CODE, 0, U16)
        if not reset_faults:
            raise DriveError(
                node,
                f"is in fault (statusword 0x{sw:04X}, error code 0x{code:04X}); "
                "clear the cause, then retry with --reset-faults",
            )
        master.write(node, Obj.CONTROLWORD, 0, U16, Command.DISABLE_VOLTAGE)
        master.write(node, Obj.CONTROLWORD, 0, U16, Command.FAULT_RESET)
        sw = master.read(node, Obj.STATUSWORD, 0, U16)
        if state_from_statusword(sw) == PowerState.FAULT:
            raise DriveError(node, f"fault reset did not clear the fault (error code 0x{code:04X})")
    increments = master.read(node, Obj.POSITION_ENCODER_RESOLUTION, 1, U32)
    revolutions = master.read(node, Obj.POSITION_ENCODER_RESOLUTION, 2, U32)
    rated_mNm = master.read(node, Obj.MOTOR_RATED_TORQUE, 0, U32)
    max_permille = master.read(node, Obj.MAX_TORQUE, 0, U16)
    try:
        mapping = resolve(
            joint or JointSettings(),
            increments,
            revolutions,
            rated_mNm,
            max_permille,
            read_gear_ratio(master, node),
            gear_field,
        )
    except MappingError as exc:
        raise DriveError(node, str(exc)) from None
    master.write(node, Obj.MODES_OF_OPERATION, 0, I8, MODE_CST)
    shown = master.read(node, Obj.MODES_OF_OPERATION_DISPLAY, 0, I8)
    if shown != MODE_CST:
        display = Obj.MODES_OF_OPERATION_DISPLAY.hex
        raise DriveError(node, f"mode {MODE_CST} (CST) written but {display} shows {shown}")
    return DriveInfo(node, mapping.increments_per_rev, mapping.rated_torque, max_permille, mapping)


def read_gear_ratio(master: Master, node: int) -> tuple[int, int] | None:
    """0x6091 (motor revolutions, shaft revolutions), or None where the drive lacks it."""
    try:
        return master.read(node, Obj.GEAR_RATIO, 1, U32), master.read(node, Obj.GEAR_RATIO, 2, U32)
    except SdoAbortError as exc:
        if exc.code in (AbortCode.NO_OBJECT, AbortCode.NO_SUBINDEX):
            return None
        raise


def read_pdo(
    master: Master, node: int, spec: pdo.PdoSpec, timeout: float | None = None
) -> tuple[int, int, tuple[int, ...]]:
    """A drive's PDO as configured: (COB-ID, transmission type, mapping entries)."""
    cob_id = master.read(node, spec.communication, 1, U32, timeout)
    transmission = master.read(node, spec.communication, 2, U8, timeout)
    count = master.read(node, spec.mapping, 0, U8, timeout)
    entries = tuple(master.read(node, spec.mapping, i, U32, timeout) for i in range(1, count + 1))
    return cob_id, transmission, entries


def configure_pdos(master: Master, node: int) -> list[str]:
    """Check every PDO the rig uses and, where the drive differs, write the rig's by the
    CiA 301 procedure, then read it back. Returns the names of the PDOs it rewrote.
    A drive that refuses (a fixed mapping, another COB-ID) raises DriveError saying what
    it has and what the rig needs."""
    rewritten = []
    for spec in pdo.RIG_PDOS:
        wanted = (spec.cob_id(node), pdo.SYNCHRONOUS, spec.mapping_values())
        found = read_pdo(master, node, spec)
        if pdo_is_wanted(found, wanted):
            continue
        try:
            master.write(node, spec.communication, 1, U32, found[0] | pdo.COB_ID_INVALID)
            master.write(node, spec.mapping, 0, U8, 0)
            for i, v in enumerate(wanted[2], start=1):
                master.write(node, spec.mapping, i, U32, v)
            master.write(node, spec.mapping, 0, U8, len(wanted[2]))
            master.write(node, spec.communication, 2, U8, pdo.SYNCHRONOUS)
            # the drive's RTR bit (30) stays as it was: many drives accept only their own value
            master.write(node, spec.communication, 1, U32, (found[0] & pdo.COB_ID_NO_RTR) | wanted[0])
            after = read_pdo(master, node, spec)
        except DriveError as exc:
            raise DriveError(
                node,
                f"{pdo_text(spec, found)}, the rig needs {pdo_text(spec, wanted)}; "
                f"writing it failed: {exc.reason}. Map the drive as the README says",
            ) from None
        if not pdo_is_wanted(after, wanted):
            raise DriveError(
                node,
                f"{spec.name} reads back as {pdo_text(spec, after)} after writing {pdo_text(spec, wanted)}",
            )
        rewritten.append(spec.name)
    return rewritten


def pdo_is_wanted(found: tuple[int, int, tuple[int, ...]], wanted: tuple[int, int, tuple[int, ...]]) -> bool:
    return pdo.cob_id_is(found[0], wanted[0]) and found[1:] == wanted[1:]


def pdo_text(spec: pdo.PdoSpec, found: tuple[int, int, tuple[int, ...]]) -> str:
    cob_id, transmission, mapping = found
    valid = "" if not cob_id & pdo.COB_ID_INVALID else " (invalid)"
    can_id = cob_id & pdo.COB_ID_FRAME_AND_ID
    return (
        f"{spec.name} COB-ID 0x{can_id:X}{valid}, transmission type {transmission}, "
        f"mapping {pdo.describe_mapping(mapping)}"
    )


def write_position_limits(master: Master, info: DriveInfo, limits: tuple[float, float]) -> bool:
    """The joint's range as the drive's software position limits (0x607D, in its increments, so
    through the joint mapping), where the drive has them; False where it has not."""
    low, high = (max(INT32_MIN, min(INT32_MAX, v)) for v in sorted(info.joint.increments(q) for q in limits))
    try:
        master.write(info.node_id, Obj.SOFTWARE_POSITION_LIMIT, 1, I32, low)
    except SdoAbortError as exc:
        if exc.code in (AbortCode.NO_OBJECT, AbortCode.NO_SUBINDEX):
            return False
        raise
    master.write(info.node_id, Obj.SOFTWARE_POSITION_LIMIT, 2, I32, high)
    return True


def configure_supervision(master: Master, node: int, period: float, heartbeat_ms: int) -> None:
    """Tell the drive the SYNC period and to watch the master's heartbeat."""
    master.write(node, Obj.COMMUNICATION_CYCLE_PERIOD, 0, U32, round(period * 1e6))
    if heartbeat_ms:
        master.write(node, Obj.CONSUMER_HEARTBEAT_TIME, 1, U32, (master.node_id << 16) | heartbeat_ms)


def wait_for(master: Master, nodes: tuple[int, ...], timeout: float) -> None:
    """Wait until every node answers SDO (drives boot at their own pace); DriveError names the missing."""
    deadline = time.monotonic() + timeout
    missing = list(nodes)
    while True:
        for n in list(missing):
            try:
                master.read(n, Obj.DEVICE_TYPE, 0, U32, timeout=0.2)
                missing.remove(n)
            except DriveError:
                if time.monotonic() >= deadline:
                    raise DriveError(
                        n, f"no answer to SDO within {timeout:g} s: is it powered and on the bus?"
                    ) from None
        if not missing:
            return
        time.sleep(0.05)


def configure(
    master: Master,
    nodes: tuple[int, ...],
    period: float,
    consumer_heartbeat_ms: int = 500,
    reset_faults: bool = False,
    wait: float = 0.0,
    joints: tuple[JointSettings, ...] | None = None,
    position_limits: tuple[tuple[float, float], ...] | None = None,
    gear_fields: tuple[str, ...] | None = None,
) -> tuple[DriveInfo, ...]:
    """The drives of one bus identified and configured, not yet started. joints: each joint's
    configured mapping (the scenario's [drives]); None: gear 1, ... position_limits: each
    joint's range (rad), written to the drives' 0x607D where they have it. gear_fields: each
    joint's gear-ratio field, for messages (None: joints[j] in this order)."""
    if wait > 0:
        wait_for(master, nodes, wait)
    js = joints or tuple(JointSettings() for _ in nodes)
    fields = gear_fields or tuple(f"joints[{j}].gear_ratio" for j in range(len(nodes)))
    infos = tuple(identify(master, n, reset_faults, js[j], fields[j]) for j, n in enumerate(nodes))
    for j, n in enumerate(nodes):
        configure_pdos(master, n)
        configure_supervision(master, n, period, consumer_heartbeat_ms)
        if position_limits and all(math.isfinite(v) for v in position_limits[j]):
            write_position_limits(master, infos[j], position_limits[j])
    return infos


def start(master: Master) -> None:
    """The master's first heartbeat (the drives' watchdog of it starts here) and NMT start."""
    master.send_heartbeat()
    master.send_nmt(NmtCommand.START)


def shut_down(master: Master, nodes: tuple[int, ...]) -> None:
    """Orderly: quick stop, disable voltage (both by SDO, confirmed), then NMT stop."""
    for cw in (Command.QUICK_STOP, Command.DISABLE_VOLTAGE):
        for n in nodes:
            # a dead drive cannot be stopped by us; NMT stop still goes out
            with contextlib.suppress(DriveError):
                master.write(n, Obj.CONTROLWORD, 0, U16, cw, timeout=0.2)
        time.sleep(0.002)
    master.send_nmt(NmtCommand.STOP)
