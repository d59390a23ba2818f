"""A minimal CANopen master over a python-can bus: NMT, SYNC, heartbeat, expedited SDO.

Acyclic services only; the 1 kHz path (SYNC, PDOs) is the controller's own.
Errors name the node and what it said, or that it said nothing.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence

import can

from rig.drive import nmt, pdo, sdo, sync
from rig.drive.frame import CLASSICAL, RPDO1, SDO_TX, Frame, FrameFormat, check_node_id
from rig.drive.od import DataType, pack, size, unpack
from rig.drive.transport import (
    MAX_BATCH,
    classical_datagram,
    frame_sender,
    frame_wire_packer,
    to_frame,
    wire_head,
    wire_sender,
)
from rig.errors import RigError


class DriveError(RigError):
    """A drive that does not answer, refuses, or is in a state that forbids going on."""

    def __init__(self, node_id: int, message: str) -> None:
        super().__init__(f"node {node_id}: {message}")
        self.node_id = node_id
        self.reason = message


class SdoAbortError(DriveError):
    """The drive answered an SDO request with an abort (code: CiA 301's abort code)."""

    def __init__(self, node_id: int, message: str, code: int) -> None:
        super().__init__(node_id, message)
        self.code = code


class NoAnswerError(DriveError):
    """The drive did not answer an SDO request in time."""


def heard(bus: can.BusABC, seconds: float) -> list[Frame]:
    """Every classic data frame received on the bus for this long (listening before taking part)."""
    frames = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is not None and (f := to_frame(msg)) is not None:
            frames.append(f)
    return frames


#: a real drive answers an SDO request within milliseconds
SDO_TIMEOUT = 0.5

#: an RPDO1 on the loopback wire, from its wire_head, controlword and target torque
_RPDO1_WIRE = frame_wire_packer(pdo.RPDO1_DATA)
#: the SYNC of each counter on the loopback wire (index 0: none is sent with counter 0)
_SYNC_WIRE = (b"", *(classical_datagram([sync.encode(c)]) for c in range(1, sync.COUNTER_MAX + 1)))


class Master:
    def __init__(
        self, bus: can.BusABC, node_id: int = 127, backlog: int = 1024, frames: FrameFormat = CLASSICAL
    ) -> None:
        """frames: how this master's frames go on the wire (the bus's kind, rig.drive.budget)."""
        self.bus = bus
        self.node_id = node_id
        self.frames = frames
        #: frames received while waiting for something else (EMCY, heartbeats, ...)
        self.backlog: deque[Frame] = deque(maxlen=backlog)
        #: how long an SDO transfer waits for the drive's answer unless told, s
        self.sdo_timeout = SDO_TIMEOUT
        self.sync_counter = 0
        #: the bus's sender of frames in this master's format (rig.drive.transport.frame_sender)
        self._send_frames = frame_sender(bus, frames)
        #: the loopback bus's sender of datagrams as they are, for the cycle's RPDOs (None: as frames)
        self._send_wire: Callable[[bytes], None] | None = wire_sender(bus, frames)
        self._rpdo1_heads: dict[int, bytes] = {}

    def send(self, frame: Frame) -> None:
        self._send_frames((frame,))

    def send_all(self, frames: list[Frame]) -> None:
        """Frames in order, in one go where the transport can."""
        self._send_frames(frames)

    def recv(self, timeout: float) -> Frame | None:
        deadline = time.monotonic() + timeout
        while True:
            msg = self.bus.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                return None
            f = to_frame(msg)
            if f is not None:
                return f

    def send_nmt(self, command: nmt.NmtCommand, node_id: int = 0) -> None:
        self.send(nmt.encode_command(command, node_id))

    def send_heartbeat(self, state: nmt.NmtState = nmt.NmtState.OPERATIONAL) -> None:
        self.send(nmt.encode_heartbeat(self.node_id, state))

    def send_sync(self) -> int:
        self.sync_counter = sync.next_counter(self.sync_counter)
        self.send(sync.encode(self.sync_counter))
        return self.sync_counter

    def send_all_then_sync(self, frames: list[Frame]) -> int:
        """Frames, then the next SYNC, in order and in one go where the transport can (one
        datagram on the loopback bus): what send_all and send_sync would send, in one call."""
        self.sync_counter = sync.next_counter(self.sync_counter)
        self._send_frames([*frames, sync.encode(self.sync_counter)])
        return self.sync_counter

    def send_rpdo1s(
        self, nodes: Sequence[int], controlwords: Sequence[int], torques: Sequence[int], then_sync: bool
    ) -> None:
        """Each node's RPDO1 (pdo.encode_rpdo1), then the next SYNC if then_sync: what send_all
        or send_all_then_sync sends of those frames, and on the loopback bus the very datagram,
        packed with no Frame made (each cycle's: its cost is the cycle's)."""
        send_wire = self._send_wire
        if send_wire is None or len(nodes) >= MAX_BATCH:
            rpdo1s = zip(nodes, controlwords, torques, strict=True)
            frames = [pdo.encode_rpdo1(n, cw, t) for n, cw, t in rpdo1s]
            if then_sync:
                self.send_all_then_sync(frames)
            else:
                self.send_all(frames)
            return
        heads = self._rpdo1_heads
        wire = b"".join(
            [
                _RPDO1_WIRE.pack(heads.get(n) or self._rpdo1_head(n), cw, t)
                for n, cw, t in zip(nodes, controlwords, torques, strict=True)
            ]
        )
        if then_sync:
            self.sync_counter = sync.next_counter(self.sync_counter)
            wire += _SYNC_WIRE[self.sync_counter]
        send_wire(wire)

    def _rpdo1_head(self, node: int) -> bytes:
        head = self._rpdo1_heads[node] = wire_head(RPDO1 + check_node_id(node), pdo.RPDO1_DATA.size)
        return head

    def _transfer(
        self, node: int, request: Frame, index: int, sub: int, timeout: float | None
    ) -> sdo.Response:
        """One expedited SDO transfer; timeout None: the master's sdo_timeout."""
        timeout = self.sdo_timeout if timeout is None else timeout
        self.send(request)
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            f = self.recv(left)
            if f is None:
                break
            if f.can_id != SDO_TX + node:
                self.backlog.append(f)
                continue
            try:
                r = sdo.decode_response(f.data)
            except ValueError as exc:
                raise DriveError(node, f"malformed SDO answer for 0x{index:04X}:{sub}: {exc}") from None
            if (r.index, r.sub) != (index, sub):
                continue  # a late answer to an earlier request
            if r.kind == "abort":
                raise SdoAbortError(
                    node,
                    f"refused 0x{index:04X}:{sub}: SDO abort {sdo.describe_abort(r.abort_code)}",
                    r.abort_code,
                )
            return r
        raise NoAnswerError(
            node, f"no SDO answer for 0x{index:04X}:{sub} within {timeout:g} s (is it on the bus?)"
        )

    def upload(self, node: int, index: int, sub: int = 0, timeout: float | None = None) -> bytes:
        return self._transfer(node, sdo.upload_request(node, index, sub), index, sub, timeout).data

    def download(self, node: int, index: int, sub: int, data: bytes, timeout: float | None = None) -> None:
        self._transfer(node, sdo.download_request(node, index, sub, data), index, sub, timeout)

    def read(self, node: int, index: int, sub: int, dtype: DataType, timeout: float | None = None) -> int:
        data = self.upload(node, index, sub, timeout)
        if len(data) < size(dtype):
            raise DriveError(node, f"0x{index:04X}:{sub} answered {len(data)} bytes, expected {size(dtype)}")
        return unpack(dtype, data[: size(dtype)])

    def write(
        self, node: int, index: int, sub: int, dtype: DataType, value: int, timeout: float | None = None
    ) -> None:
        self.download(node, index, sub, pack(dtype, value), timeout)
