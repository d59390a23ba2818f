"""CAN transports, all behind python-can's `can.Bus`, chosen by one string.

    socketcan:vcan0          a kernel CAN interface (vcan0, can0, ...)
    virtual[:name]           python-can's in-process bus (tests)
    loopback[:group:port]    this project's fallback for kernels without CAN:
                             UDP multicast pinned to 127.0.0.1, between processes
                             (without group:port, the processes use the port of their
                             --rig-id: `loopback_spec`)

The loopback bus is registered as the python-can interface `rig_loopback`
(entry point group `can.interface`), so `can.Bus(interface="rig_loopback")`
opens it like any other backend. python-can's own `udp_multicast` is not used:
it joins on every interface with TTL 1 and so sends onto the local network.
Here the membership and the outgoing interface are 127.0.0.1, the TTL is 0 and
multicast loop is on, so no frame leaves the machine.

`LoopbackBus.send_many` puts several frames in one datagram (received as separate
frames, in order): a drive's TPDOs at a SYNC cost one system call and one wake-up of
each receiver instead of four. `send_all(bus, msgs)` uses it where a bus has it.
"""

from __future__ import annotations

import select
import socket
import struct
import time
import zlib
from collections import deque
from collections.abc import Sequence
from typing import Any

import can

DEFAULT_GROUP = "239.74.73.71"  # administratively scoped; only ever joined on 127.0.0.1
DEFAULT_PORT = 47100
_MAGIC = b"rigC"
# SocketCAN's struct can_frame: can_id (with EFF/RTR/ERR flags), len, pad, res0, len8_dlc, data[8]
_WIRE = struct.Struct("=4sIB3x8s")
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
# Linux: receive timestamps (struct timespec, CLOCK_REALTIME) as ancillary data, as SocketCAN has
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("=qq")


def encode_wire(msg: can.Message) -> bytes:
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id |= CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    return _WIRE.pack(_MAGIC, can_id, msg.dlc, bytes(msg.data))


def decode_wire(
    data: bytes, channel: str | None = None, timestamp: float | None = None
) -> can.Message | None:
    """A frame from the wire, or None for a datagram that is not one of ours."""
    if len(data) != _WIRE.size:
        return None
    magic, can_id, dlc, payload = _WIRE.unpack(data)
    if magic != _MAGIC or dlc > 8:
        return None
    return can.Message(
        timestamp=time.time() if timestamp is None else timestamp,
        arbitration_id=can_id & (0x1FFFFFFF if can_id & CAN_EFF_FLAG else 0x7FF),
        is_extended_id=bool(can_id & CAN_EFF_FLAG),
        is_remote_frame=bool(can_id & CAN_RTR_FLAG),
        is_error_frame=bool(can_id & CAN_ERR_FLAG),
        dlc=dlc,
        data=payload[:dlc],
        channel=channel,
    )


class LoopbackBus(can.BusABC):
    """Classic CAN frames between processes on one machine, over multicast on 127.0.0.1.

    Like SocketCAN, a bus does not receive its own frames unless
    `receive_own_messages` is set; every other bus on the same group and port
    receives every frame.
    """

    def __init__(
        self,
        channel: Any = None,
        receive_own_messages: bool = False,
        receive_buffer: int = 8 << 20,
        busy_poll: float = 0.0,
        **kwargs: Any,
    ) -> None:
        group, port = DEFAULT_GROUP, DEFAULT_PORT
        if channel:
            group, _, p = str(channel).rpartition(":")
            if not group:
                group, p = str(channel), str(DEFAULT_PORT)
            try:
                port = int(p)
                socket.inet_aton(group)
            except (ValueError, OSError):
                raise can.CanInitializationError(
                    f"rig_loopback channel must be 'group:port' "
                    f"(e.g. {DEFAULT_GROUP}:{DEFAULT_PORT}), got {channel!r}"
                ) from None
            if not 0 < port <= 0xFFFF:
                raise can.CanInitializationError(f"rig_loopback port {port} is not 1..65535")
            if not 224 <= int(group.split(".")[0]) <= 239:
                raise can.CanInitializationError(f"rig_loopback group {group} is not a multicast address")
        self.channel_info = f"rig_loopback:{group}:{port}"  # no spaces: the .log format splits on them
        self._dest = (group, port)
        self._receive_own = receive_own_messages
        # Waking a process blocked in select() costs ~100 us on a VM; polling the
        # socket for up to `busy_poll` seconds first takes p99 latency under 100 us
        # at the price of CPU time.
        self._busy_poll = max(0.0, float(busy_poll))
        lo = socket.inet_aton("127.0.0.1")
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "SO_REUSEPORT"):
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer)
        rx.bind((group, port))
        rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + lo)
        try:  # a frame's timestamp is when the kernel received it, as on SocketCAN
            rx.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            self._ancillary = socket.CMSG_SPACE(_TIMESPEC.size)
        except OSError:
            self._ancillary = 0
        rx.setblocking(False)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, lo)
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        tx.bind(("127.0.0.1", 0))
        self._own = tx.getsockname()
        self._rx, self._tx = rx, tx
        self._pending: deque[can.Message] = deque()  # the rest of a datagram of several frames
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self._tx.sendto(encode_wire(msg), self._dest)
        except OSError as exc:
            raise can.CanOperationError(f"rig_loopback send failed: {exc}") from exc

    def send_many(self, msgs: Sequence[can.Message]) -> None:
        """Several frames at once, in one datagram (at most MAX_BATCH)."""
        for i in range(0, len(msgs), MAX_BATCH):
            try:
                self._tx.sendto(b"".join(encode_wire(m) for m in msgs[i : i + MAX_BATCH]), self._dest)
            except OSError as exc:
                raise can.CanOperationError(f"rig_loopback send failed: {exc}") from exc

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._pending:
            return self._pending.popleft(), False
        now = time.monotonic()
        deadline = None if timeout is None else now + timeout
        spin_until = now + self._busy_poll
        if deadline is not None:
            spin_until = min(spin_until, deadline)
        while True:
            try:
                data, anc, _, sender = self._rx.recvmsg(_WIRE.size * MAX_BATCH, self._ancillary)
            except BlockingIOError:
                now = time.monotonic()
                if now < spin_until:
                    continue
                left = None if deadline is None else deadline - now
                if left is not None and left <= 0:
                    return None, False
                ready, _, _ = select.select([self._rx], [], [], left)
                if not ready:
                    return None, False
                continue
            if sender == self._own and not self._receive_own:
                continue
            stamp = None
            for level, kind, value in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(value) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(value)
                    stamp = sec + nsec * 1e-9
            if len(data) == _WIRE.size:
                msg = decode_wire(data, self.channel_info, stamp)
                if msg is not None:
                    return msg, False
                continue
            n = len(data) // _WIRE.size
            if n * _WIRE.size != len(data):
                continue
            for k in range(n):
                frame = decode_wire(data[k * _WIRE.size : (k + 1) * _WIRE.size], self.channel_info, stamp)
                if frame is not None:
                    self._pending.append(frame)
            if self._pending:
                return self._pending.popleft(), False

    def fileno(self) -> int:
        return self._rx.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self._rx.close()
        self._tx.close()


#: frames per datagram: a burst of a few drives' PDOs, far below the 64 KiB datagram limit
MAX_BATCH = 32


def send_all(bus: can.BusABC, msgs: Sequence[can.Message]) -> None:
    """Send frames in order: in one go where the bus can (rig_loopback), else one by one."""
    many = getattr(bus, "send_many", None)
    if many is not None and len(msgs) > 1:
        many(msgs)
        return
    for msg in msgs:
        bus.send(msg)


def loopback_spec(rig_id: str) -> str:
    """The loopback bus of a rig id: rigs with different ids on one machine keep apart by default
    (a port per id; two ids may share one, 1 in 1000: then the rig's bus supervision tells)."""
    return f"loopback:{DEFAULT_GROUP}:{DEFAULT_PORT + zlib.crc32(rig_id.encode()) % 1000}"


def open_bus(spec: str, **kwargs: Any) -> can.BusABC:
    """Open a bus from a spec such as 'socketcan:vcan0', 'virtual:test' or 'loopback'."""
    kind, _, channel = spec.partition(":")
    if kind == "socketcan":
        if not channel:
            raise ValueError("socketcan needs an interface name, e.g. socketcan:vcan0")
        return can.Bus(interface="socketcan", channel=channel, **kwargs)
    if kind == "virtual":
        return can.Bus(interface="virtual", channel=channel or "rig", **kwargs)
    if kind == "loopback":
        return can.Bus(interface="rig_loopback", channel=channel or None, **kwargs)
    raise ValueError(
        f"unknown CAN transport {kind!r} in {spec!r}: use socketcan:IFACE, virtual[:NAME] or loopback"
    )


def socketcan_available(interface: str = "vcan0") -> bool:
    """Whether the kernel has this CAN interface (so `rig up` can prefer it)."""
    try:
        with socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((interface,))
        return True
    except (OSError, AttributeError):
        return False
