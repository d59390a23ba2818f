"""CAN transports, all behind python-can's `can.Bus`, chosen by one string.

    socketcan:vcan0          a kernel CAN interface (vcan0, can0, ...)
    virtual[:name]           python-can's in-process bus (tests)
    loopback[:group:port]    this project's fallback for kernels without CAN:
                             UDP multicast pinned to 127.0.0.1, between processes
                             (without group:port, the processes use the port of their
                             --rig-id: `loopback_spec`)
    python-can:IFACE[:CH]    any other python-can interface (pcan, kvaser, slcan, ...),
                             configured as python-can configures it (its config file)

`open_bus(spec, fd=True)` opens a bus for CAN FD frames (SocketCAN's CAN_RAW_FD_FRAMES,
python-can's `fd=True`) and refuses, with FdUnsupportedError, one that cannot carry them:
a kernel interface whose MTU is not CANFD_MTU (72), or an interface that opens as
classical CAN (python-can's `BusABC.protocol`).

The loopback bus is registered as the python-can interface `rig_loopback`
(entry point group `can.interface`), so `can.Bus(interface="rig_loopback")`
opens it like any other backend. python-can's own `udp_multicast` is not used:
it joins on every interface with TTL 1 and so sends onto the local network.
Here the membership and the outgoing interface are 127.0.0.1, the TTL is 0 and
multicast loop is on, so no frame leaves the machine.

The loopback bus carries classical frames as SocketCAN's struct can_frame and FD frames as
its struct canfd_frame (with the FD flags), each behind a magic of its own; a bus opened
without `fd`, like a SocketCAN socket without CAN_RAW_FD_FRAMES, neither sends nor receives
FD frames.

`LoopbackBus.send_many` puts several frames in one datagram (received as separate
frames, in order): a drive's TPDOs at a SYNC cost one system call and one wake-up of
each receiver instead of four. `send_all(bus, msgs)` uses it where a bus has it.

The rig's own loops take and give the protocol code's frames (rig.drive.frame.Frame), not
python-can's messages: `frame_sender(bus, fmt)` and `frame_source(bus)`. On the loopback
bus they go straight between Frames and the datagram's bytes (`send_frames`, `recv_frame`):
a can.Message made, filtered and read again for each of a lockstep cycle's seven frames cost
several times what the bytes do (docs/performance.md); on every other bus they go through
python-can's messages (`to_message`, `to_frame`), as before. The wire format is written once either
way (_WIRE, _WIRE_FD: unpack_wire and the two packers), and tests/test_can_transport.py
holds the two paths to the same frames, byte for byte.
"""

from __future__ import annotations

import ctypes
import functools
import select
import socket
import struct
import time
import zlib
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import can
from can.typechecking import CanFilters

from rig.drive.frame import CLASSICAL, Frame, FrameFormat, make_frame

DEFAULT_GROUP = "239.74.73.71"  # administratively scoped; only ever joined on 127.0.0.1
DEFAULT_PORT = 47100
_MAGIC = b"rigC"
_MAGIC_FD = b"rigF"
# SocketCAN's struct can_frame: can_id (with EFF/RTR/ERR flags), len, pad, res0, len8_dlc, data[8]
_WIRE = struct.Struct("=4sIB3x8s")
_DLC_AT = 8  # the length byte's offset in it
_DATA_AT = 12  # the data's
# SocketCAN's struct canfd_frame: can_id, len, flags (BRS, ESI, FDF), res0, res1, data[64]
_WIRE_FD = struct.Struct("=4sIBB2x64s")
_WIRES = {_MAGIC: _WIRE, _MAGIC_FD: _WIRE_FD}
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CANFD_BRS = 0x01  # bit-rate switch: the data phase at the data rate
CANFD_ESI = 0x02  # error state indicator: the sender is error passive
CANFD_FDF = 0x04  # an FD frame (struct canfd_frame's dual use)
#: the data lengths a CAN FD frame has (ISO 11898-1 DLC 0..15); SocketCAN pads to the next one
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
#: Linux's CANFD_MTU: a kernel interface carries FD frames only with this MTU
CANFD_MTU = 72
# Linux: receive timestamps (struct timespec, CLOCK_REALTIME) as ancillary data, as SocketCAN has
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


SO_ATTACH_FILTER = 26  # linux/asm-generic/socket.h


def drop_own_datagrams(rx: socket.socket, own: tuple[str, int]) -> bool:
    """Have the kernel drop, at rx, the datagrams rx's bus sent itself (from `own`, its sending
    socket's 127.0.0.1 address): multicast loopback delivers a sender's datagrams to its own
    receiving socket too, which would wake the process for a frame it then discards. A classic
    BPF socket filter (on a UDP socket it sees the UDP header at 0 and the IP header at the
    network offset); False where the kernel does not take one (the check in recv still holds)."""
    net = -0x100000  # SKF_NET_OFF
    program = [  # (code, jump if true, jump if false, k)
        (0x28, 0, 0, 0),  # ldh [0]: the UDP source port
        (0x15, 0, 3, own[1]),  # jeq own port
        (0x20, 0, 0, (net + 12) & 0xFFFFFFFF),  # ld [net + 12]: the IP source address
        (0x15, 0, 1, int.from_bytes(socket.inet_aton(own[0]), "big")),  # jeq own address
        (0x06, 0, 0, 0),  # ret 0: drop
        (0x06, 0, 0, 0xFFFFFFFF),  # ret all: keep
    ]
    code = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *i) for i in program))
    try:  # the kernel copies the program during the call
        rx.setsockopt(
            socket.SOL_SOCKET, SO_ATTACH_FILTER, struct.pack("HL", len(program), ctypes.addressof(code))
        )
    except OSError:
        return False
    return True


_TIMESPEC = struct.Struct("=qq")


#: a frame as the loopback wire carries it: SocketCAN's can_id (the identifier with the EFF, RTR
#: and ERR flags), the length code, the FD flags (0: a classical frame) and the data (dlc bytes)
WireFrame = tuple[int, int, int, bytes]
#: the can_id flags of a frame that is not a data frame in the base format (CANopen's frames)
NOT_BASE_DATA = CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG
#: the FD length a frame of n data bytes is padded to, for n = 0..64
_FD_SIZE = tuple(next(size for size in FD_LENGTHS if size >= n) for n in range(FD_LENGTHS[-1] + 1))


def _classical_wire(can_id: int, dlc: int, data: bytes) -> bytes:
    if len(data) > 8:
        raise ValueError(f"a classical CAN frame carries at most 8 data bytes, got {len(data)}")
    return _WIRE.pack(_MAGIC, can_id, dlc, data)


def _fd_wire(can_id: int, flags: int, data: bytes) -> bytes:
    if len(data) > FD_LENGTHS[-1]:
        raise ValueError(f"a CAN FD frame carries at most 64 data bytes, got {len(data)}")
    return _WIRE_FD.pack(_MAGIC_FD, can_id, _FD_SIZE[len(data)], flags, data)


def encode_wire(msg: can.Message) -> bytes:
    """A frame as the loopback bus sends it: a classical frame as struct can_frame, an FD frame
    (data padded to the next FD length, as SocketCAN does) as struct canfd_frame. ValueError
    for data the frame format cannot carry."""
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id |= CAN_EFF_FLAG
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    data = bytes(msg.data)
    if msg.is_fd:
        if msg.is_remote_frame:
            raise ValueError("CAN FD has no remote frames")
        flags = CANFD_FDF | (CANFD_BRS if msg.bitrate_switch else 0)
        flags |= CANFD_ESI if msg.error_state_indicator else 0
        return _fd_wire(can_id, flags, data)
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    return _classical_wire(can_id, msg.dlc, data)


def encode_frame(f: Frame, fmt: FrameFormat = CLASSICAL) -> bytes:
    """A data frame of the protocol code as the loopback bus sends it, in the bus's frame format:
    encode_wire(to_message(f, fmt)), without the can.Message in between."""
    if fmt.fd:
        return _fd_wire(f.can_id, (CANFD_FDF | CANFD_BRS) if fmt.brs else CANFD_FDF, f.data)
    return _classical_wire(f.can_id, len(f.data), f.data)


def unpack_wire(data: bytes) -> WireFrame | None:
    """One frame from the wire, or None for bytes that are not one of ours."""
    wire = _WIRES.get(data[:4])
    if wire is None or len(data) != wire.size:
        return None
    if wire is _WIRE_FD:
        _, can_id, dlc, flags, payload = wire.unpack(data)
        if dlc not in FD_LENGTHS or not flags & CANFD_FDF or can_id & CAN_RTR_FLAG:
            return None
        return can_id, dlc, flags, payload[:dlc]
    _, can_id, dlc, payload = wire.unpack(data)
    if dlc > 8:
        return None
    return can_id, dlc, 0, payload[:dlc]


def unpack_datagram(data: bytes) -> list[WireFrame]:
    """The frames of a datagram, in order: each one as unpack_wire reads it, those it does not
    read left out; none of a datagram that is not a whole number of the rig's frames
    (split_datagram). A datagram of classical frames only (the rig's own bursts) is read in one
    pass: where every frame-sized piece starts with the classical magic, split_datagram cuts
    it at the same places."""
    if len(data) % _WIRE.size == 0:
        out = []
        for magic, can_id, dlc, payload in _WIRE.iter_unpack(data):
            if magic != _MAGIC:
                break
            if dlc <= 8:
                out.append((can_id, dlc, 0, payload[:dlc]))
        else:
            return out
    return [f for part in split_datagram(data) or () if (f := unpack_wire(part)) is not None]


def base_frames(data: bytes) -> list[Frame] | None:
    """The frames of a datagram of classical data frames in the base format only (the rig's
    own bursts), as the protocol code takes them: what recv_frame makes of unpack_datagram's
    frames, in one pass. None for any other datagram (unpack_datagram reads it)."""
    if len(data) % _WIRE.size:
        return None
    out = []
    for magic, can_id, dlc, payload in _WIRE.iter_unpack(data):
        if magic != _MAGIC or dlc > 8 or can_id > 0x7FF:  # (flags are bits above the identifier)
            return None
        out.append(make_frame((can_id, payload[:dlc])))
    return out


def wire_head(can_id: int, dlc: int) -> bytes:
    """The first bytes of a classical frame on the loopback wire (magic, identifier, length):
    what frame_wire_packer's struct packs a frame's data behind."""
    return _WIRE.pack(_MAGIC, can_id, dlc, b"")[:_DATA_AT]


def frame_wire_packer(data: struct.Struct) -> struct.Struct:
    """A struct that packs one classical frame of the loopback wire from its wire_head and its
    data's fields, as `data` (little-endian, CANopen's order; at most 8 bytes) packs them: the
    bytes encode_frame makes of the frame of data.pack(fields), in one call, with no Frame."""
    if not data.format.startswith("<") or data.size > 8:
        raise ValueError(f"a frame's data packs little-endian into at most 8 bytes, not {data.format!r}")
    return struct.Struct(f"<{_DATA_AT}s{data.format[1:]}{8 - data.size}x")


def _too_long(frames: Sequence[Frame]) -> ValueError:
    longest = max(len(data) for _, data in frames)
    return ValueError(f"a classical CAN frame carries at most 8 data bytes, got {longest}")


def classical_datagram(frames: Sequence[Frame]) -> bytes:
    """Data frames in the base format as one datagram of the classical wire, in order: the
    encode_frame of each, joined. ValueError for more than 8 data bytes."""
    try:
        wire = b"".join([_WIRE.pack(_MAGIC, can_id, len(data), data) for can_id, data in frames])
    except struct.error:  # a length over 255, or an identifier over 32 bits
        if any(len(data) > 8 for _, data in frames):
            raise _too_long(frames) from None
        raise
    # the pack cuts the data to 8 bytes and keeps its length: each frame's length byte, checked
    if wire and max(wire[_DLC_AT :: _WIRE.size]) > 8:
        raise _too_long(frames)
    return wire


def wire_message(f: WireFrame, channel: str | None = None, timestamp: float | None = None) -> can.Message:
    """A frame from the wire as python-can hands it on."""
    can_id, dlc, flags, data = f
    return can.Message(
        timestamp=time.time() if timestamp is None else timestamp,
        arbitration_id=can_id & (0x1FFFFFFF if can_id & CAN_EFF_FLAG else 0x7FF),
        is_extended_id=bool(can_id & CAN_EFF_FLAG),
        is_remote_frame=bool(can_id & CAN_RTR_FLAG),
        is_error_frame=bool(can_id & CAN_ERR_FLAG),
        is_fd=bool(flags & CANFD_FDF),
        bitrate_switch=bool(flags & CANFD_BRS),
        error_state_indicator=bool(flags & CANFD_ESI),
        dlc=dlc,
        data=data,
        channel=channel,
    )


def wire_frame(f: WireFrame) -> Frame | None:
    """A frame from the wire as the protocol code takes it: to_frame(wire_message(f)), without
    the can.Message in between (None for error, remote and extended frames)."""
    can_id, _, _, data = f
    return None if can_id & NOT_BASE_DATA else Frame(can_id & 0x7FF, data)


def decode_wire(
    data: bytes, channel: str | None = None, timestamp: float | None = None
) -> can.Message | None:
    """A frame from the wire, or None for a datagram that is not one of ours."""
    f = unpack_wire(data)
    return None if f is None else wire_message(f, channel, timestamp)


def split_datagram(data: bytes) -> list[bytes] | None:
    """The frames of a datagram of several, classical and FD in any order (None: a datagram that
    is not a whole number of the rig's frames)."""
    frames = []
    at = 0
    while at < len(data):
        wire = _WIRES.get(data[at : at + 4])
        if wire is None or at + wire.size > len(data):
            return None
        frames.append(data[at : at + wire.size])
        at += wire.size
    return frames


def to_message(f: Frame, fmt: FrameFormat = CLASSICAL) -> can.Message:
    """A frame as python-can sends it, in the bus's frame format."""
    return can.Message(
        arbitration_id=f.can_id, data=f.data, is_extended_id=False, is_fd=fmt.fd, bitrate_switch=fmt.brs
    )


def to_frame(msg: can.Message) -> Frame | None:
    """A data frame in the base format, classical or FD (CANopen FD allows either on an FD bus),
    or None for error, remote and extended frames."""
    if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
        return None
    return Frame(msg.arbitration_id, bytes(msg.data))


class LoopbackBus(can.BusABC):
    """CAN frames between processes on one machine, over multicast on 127.0.0.1.

    Like SocketCAN, a bus does not receive its own frames unless
    `receive_own_messages` is set; every other bus on the same group and port
    receives every frame; and only a bus opened with `fd` sends and receives CAN FD
    frames (the others never see them, as a socket without CAN_RAW_FD_FRAMES).
    """

    def __init__(
        self,
        channel: Any = None,
        receive_own_messages: bool = False,
        receive_buffer: int = 8 << 20,
        busy_poll: float = 0.0,
        fd: bool = False,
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
        #: frames its filters dropped (COB-IDs its owner does not take): the traffic a kernel
        #: filter would hide, counted where the rig can see it
        self.filtered = 0
        self._fd = bool(fd)
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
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
        # connected to the group: each send reuses the route found here instead of looking it
        # up again (a system call in each cycle's path, three times a lockstep cycle)
        try:
            tx.connect(self._dest)
            self._connected = True
        except OSError:
            self._connected = False
        if not receive_own_messages:
            drop_own_datagrams(rx, self._own)
        self._rx, self._tx = rx, tx
        #: the rest of the datagram being read (of several frames): a datagram of classical
        #: base-format frames as Frames (base_frames), any other as the wire has them; only
        #: frames this bus takes are kept (_takes)
        self._pending: deque[Frame | WireFrame] = deque()
        #: the ancillary data of that datagram (its receive timestamp)
        self._ancillary_data: list[tuple[int, int, bytes]] = []
        #: which base-format identifiers the filters pass (None: every frame; _apply_filters)
        self._base_ids: bytes | None = None
        #: frames received that are not data frames in the base format (remote, error, extended):
        #: recv_frame passes them over, counted
        self.other_frames = 0
        super().__init__(channel=channel, **kwargs)

    # --- filters ------------------------------------------------------------------------------

    def _apply_filters(self, filters: CanFilters | None) -> None:
        """python-can's filters, as a table of the 2048 base-format identifiers they pass, made by
        python-can's own matching (BusABC._matches_filters); an extended frame is matched by it
        frame by frame."""
        if not filters:
            self._base_ids = None
            return
        self._base_ids = bytes(
            self._matches_filters(can.Message(arbitration_id=i, is_extended_id=False)) for i in range(0x800)
        )

    def _takes(self, f: WireFrame) -> bool:
        """Whether this bus receives the frame: not FD on a classical bus, and through its filters.
        Filtered here, as a kernel filter does, and not in python-can's recv: there a rejected
        frame ends recv(0) while frames of the same datagram wait in _pending, which select() on
        fileno() cannot see."""
        can_id, _, flags, _ = f
        if flags and not self._fd:
            return False
        if self._base_ids is None:
            return True
        if can_id & CAN_EFF_FLAG:
            taken = self._matches_filters(wire_message(f))
        else:
            taken = bool(self._base_ids[can_id & 0x7FF])
        if not taken:
            self.filtered += 1
        return taken

    # --- sending ------------------------------------------------------------------------------

    def _encode(self, msg: can.Message) -> bytes:
        if msg.is_fd and not self._fd:
            raise can.CanOperationError(
                "rig_loopback: a CAN FD frame on a bus opened for classical CAN (open it with fd=True)"
            )
        try:
            return encode_wire(msg)
        except ValueError as exc:
            raise can.CanOperationError(f"rig_loopback: {exc}") from None

    def _sendto(self, wire: bytes) -> None:
        try:
            if self._connected:
                self._tx.send(wire)
            else:
                self._tx.sendto(wire, self._dest)
        except OSError as exc:
            raise can.CanOperationError(f"rig_loopback send failed: {exc}") from exc

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._sendto(self._encode(msg))

    def send_many(self, msgs: Sequence[can.Message]) -> None:
        """Several frames at once, in one datagram (at most MAX_BATCH)."""
        for i in range(0, len(msgs), MAX_BATCH):
            self._sendto(b"".join(self._encode(m) for m in msgs[i : i + MAX_BATCH]))

    def send_wire(self, wire: bytes) -> None:
        """A datagram already in the wire's format (classical_datagram, frame_wire_packer), as it is."""
        self._sendto(wire)

    def send_frames(self, frames: Sequence[Frame], fmt: FrameFormat = CLASSICAL) -> None:
        """The protocol code's frames in the bus's frame format, in order: the datagrams
        send_many sends for their can.Messages (to_message), without making those."""
        if fmt.fd and not self._fd:
            raise can.CanOperationError(
                "rig_loopback: a CAN FD frame on a bus opened for classical CAN (open it with fd=True)"
            )
        try:
            if not frames:
                return
            if not fmt.fd and len(frames) <= MAX_BATCH:  # the rig's own bursts
                self._sendto(classical_datagram(frames))
                return
            for i in range(0, len(frames), MAX_BATCH):
                self._sendto(b"".join([encode_frame(f, fmt) for f in frames[i : i + MAX_BATCH]]))
        except ValueError as exc:
            raise can.CanOperationError(f"rig_loopback: {exc}") from None

    # --- receiving ----------------------------------------------------------------------------

    def _fill(self, deadline: float | None) -> bool:
        """The frames this bus takes of the next datagram that has any, into _pending, waiting
        until the deadline (time.monotonic(); None: for as long as it takes); False: none came."""
        spin_until = time.monotonic() + self._busy_poll
        if deadline is not None:
            spin_until = min(spin_until, deadline)
        rx, pending = self._rx, self._pending
        while True:
            try:
                data, anc, _, sender = rx.recvmsg(_WIRE_FD.size * MAX_BATCH, self._ancillary)
            except BlockingIOError:
                now = time.monotonic()
                if now < spin_until:
                    continue
                left = None if deadline is None else deadline - now
                if left is not None and left <= 0:
                    return False
                ready, _, _ = select.select([rx], [], [], left)
                if not ready:
                    return False
                continue
            if sender == self._own and not self._receive_own:
                continue
            self._ancillary_data = anc
            base = base_frames(data)
            if base is None:
                pending.extend(f for f in unpack_datagram(data) if self._takes(f))
            elif (ids := self._base_ids) is None:
                pending.extend(base)
            else:  # _takes, for these frames
                for f in base:
                    if ids[f.can_id]:
                        pending.append(f)
                    else:
                        self.filtered += 1
            if pending:
                return True

    def received_at(self) -> float | None:
        """When the kernel received the datagram of the frame received last (wall clock, s), as
        SocketCAN stamps a frame; None where the kernel gives no timestamp."""
        for level, kind, value in self._ancillary_data:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(value) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(value)
                return float(sec + nsec * 1e-9)
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self._pending and not self._fill(None if timeout is None else time.monotonic() + timeout):
            return None, False
        f = self._pending.popleft()
        if len(f) == 2:  # a Frame (base_frames): the wire's frame it was made of
            can_id, data = f
            f = (can_id, len(data), 0, data)
        return wire_message(f, self.channel_info, self.received_at()), True

    def recv_frame(self, timeout: float | None = None) -> Frame | None:
        """The next data frame in the base format, as the protocol code takes it (to_frame of what
        recv would return), waiting up to timeout s (None: until one comes); None if none came.
        The frames recv_frame passes over (remote, error, extended) are counted in other_frames."""
        pending = self._pending
        deadline = None
        while True:
            if not pending:
                if deadline is None and timeout is not None:
                    deadline = time.monotonic() + timeout
                if not self._fill(deadline):
                    return None
            f = pending.popleft()
            if len(f) == 2:  # made a Frame where the datagram was read (base_frames)
                return f
            can_id, _, _, data = f
            if not can_id & NOT_BASE_DATA:
                return make_frame((can_id & 0x7FF, data))
            self.other_frames += 1

    def next_in_hand(self) -> Frame | None:
        """The next frame of the datagram read last, if any is left (FrameSource.next_in_hand)."""
        pending = self._pending
        if not pending:
            return None
        f = pending[0]
        if len(f) == 2:  # a Frame already (base_frames)
            pending.popleft()
            return f
        return self.recv_frame(0.0)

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


class FrameSource(Protocol):
    """A bus's received frames as the protocol code takes them (rig.drive.frame.Frame)."""

    #: frames received that are not data frames in the base format, passed over
    other_frames: int

    def recv_frame(self, timeout: float | None = None) -> Frame | None:
        """The next data frame in the base format within timeout s (None: until one comes)."""
        ...

    def received_at(self) -> float | None:
        """The wall-clock receive time of the frame returned last (None: not known)."""
        ...

    def next_in_hand(self) -> Frame | None:
        """The next data frame of those already read from the bus (the rest of a datagram), with
        no system call for it; None if none is left. (One that is not a data frame in the base
        format is passed over as recv_frame passes it, and may read on.)"""
        ...


class MessageFrames:
    """Any python-can bus as a FrameSource: its messages, each made a Frame by to_frame."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.other_frames = 0
        self._stamp: float | None = None

    def recv_frame(self, timeout: float | None = None) -> Frame | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            msg = self.bus.recv(timeout)
            if msg is None:
                return None
            if (f := to_frame(msg)) is not None:
                self._stamp = msg.timestamp
                return f
            self.other_frames += 1
            if deadline is not None:
                timeout = max(0.0, deadline - time.monotonic())

    def received_at(self) -> float | None:
        return self._stamp

    def next_in_hand(self) -> Frame | None:
        return None  # python-can's buses hold no frames for the caller


def frame_source(bus: can.BusABC) -> FrameSource:
    """The bus's received frames as Frames: the loopback bus makes them straight from its
    datagrams; any other bus through python-can's messages (MessageFrames)."""
    return bus if isinstance(bus, LoopbackBus) else MessageFrames(bus)


def wire_sender(bus: can.BusABC, fmt: FrameFormat = CLASSICAL) -> Callable[[bytes], None] | None:
    """What sends datagrams of the loopback wire's classical frames as they are (a sender of
    the same frames each cycle packs them itself: frame_wire_packer); None for any other bus or
    format, which takes frames (frame_sender)."""
    return bus.send_wire if isinstance(bus, LoopbackBus) and not fmt.fd else None


def frame_sender(bus: can.BusABC, fmt: FrameFormat = CLASSICAL) -> Callable[[Sequence[Frame]], None]:
    """What sends the protocol code's frames onto the bus, in order and in the bus's frame
    format: the loopback bus puts them straight on its wire (send_frames); any other bus gets
    them as python-can messages (to_message), in one go where it can (send_all)."""
    if isinstance(bus, LoopbackBus):
        return functools.partial(bus.send_frames, fmt=fmt)

    def send(frames: Sequence[Frame]) -> None:
        send_all(bus, [to_message(f, fmt) for f in frames])

    return send


def loopback_spec(rig_id: str) -> str:
    """The loopback bus of a rig id: rigs with different ids on one machine keep apart by default
    (a port per id; two ids may share one, 1 in 1000: then the rig's bus supervision tells)."""
    return f"loopback:{DEFAULT_GROUP}:{DEFAULT_PORT + zlib.crc32(rig_id.encode()) % 1000}"


class FdUnsupportedError(can.CanInitializationError):
    """A transport asked for CAN FD that cannot carry it."""


#: python-can reports these for a bus that carries FD frames (BusABC.protocol)
FD_PROTOCOLS = frozenset({can.CanProtocol.CAN_FD, can.CanProtocol.CAN_FD_NON_ISO, can.CanProtocol.CAN_XL})
#: what a refusal of FD proposes
FD_WAYS_OUT = (
    "use a transport with CAN FD (socketcan on an FD interface, loopback, virtual) "
    "or classical CAN (no [bus] fd_data_rate)"
)


def interface_mtu(interface: str) -> int | None:
    """A kernel network interface's MTU (None: no such interface, or not Linux)."""
    try:
        return int(Path("/sys/class/net", interface, "mtu").read_text())
    except (OSError, ValueError):
        return None


def socketcan_fd_refusal(interface: str, mtu: int | None) -> str | None:
    """Why a kernel CAN interface with this MTU cannot carry CAN FD frames (None: it can, or its
    MTU is unknown and the kernel will say)."""
    if mtu is None or mtu >= CANFD_MTU:
        return None
    vcan = f"`ip link set {interface} mtu {CANFD_MTU}` for a vcan, " if interface.startswith("vcan") else ""
    return (
        f"{interface} has MTU {mtu}: it carries classical CAN only, not CAN FD "
        f"(CAN FD needs MTU {CANFD_MTU}); {vcan}{FD_WAYS_OUT}"
    )


def open_bus(spec: str, fd: bool = False, **kwargs: Any) -> can.BusABC:
    """Open a bus from a spec such as 'socketcan:vcan0', 'virtual:test' or 'loopback'; fd: for
    CAN FD frames, refused (FdUnsupportedError, in one line) where the transport has none."""
    kind, _, channel = spec.partition(":")
    if kind == "socketcan":
        if not channel:
            raise ValueError("socketcan needs an interface name, e.g. socketcan:vcan0")
        if fd and (why := socketcan_fd_refusal(channel, interface_mtu(channel))) is not None:
            raise FdUnsupportedError(why)
        bus = can.Bus(interface="socketcan", channel=channel, fd=fd, **kwargs)
    elif kind == "virtual":
        protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        bus = can.Bus(interface="virtual", channel=channel or "rig", protocol=protocol, **kwargs)
    elif kind == "loopback":
        bus = can.Bus(interface="rig_loopback", channel=channel or None, fd=fd, **kwargs)
    elif kind == "python-can":
        interface, _, channel = channel.partition(":")
        if not interface:
            raise ValueError("python-can needs an interface, e.g. python-can:pcan:PCAN_USBBUS1")
        if interface == "udp_multicast":  # it joins on every interface and sends onto the network
            raise ValueError("python-can's udp_multicast leaves the machine: use loopback")
        if fd:
            kwargs = {**kwargs, "fd": True}
        bus = can.Bus(interface=interface, channel=channel or None, **kwargs)
    else:
        raise ValueError(
            f"unknown CAN transport {kind!r} in {spec!r}: use socketcan:IFACE, virtual[:NAME], "
            "loopback or python-can:INTERFACE[:CHANNEL]"
        )
    if fd and bus.protocol not in FD_PROTOCOLS:
        bus.shutdown()
        raise FdUnsupportedError(
            f"the transport carries classical CAN only, not CAN FD (python-can opened it as "
            f"{bus.protocol.name}); {FD_WAYS_OUT}"
        )
    return bus


def socketcan_available(interface: str = "vcan0") -> bool:
    """Whether the kernel has this CAN interface (so `rig up` can prefer it)."""
    try:
        with socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((interface,))
        return True
    except (OSError, AttributeError):
        return False
