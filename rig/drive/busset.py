"""Several CAN buses received on one thread: the next frame of whichever has one.

python-can's own answer, `can.Notifier`, watches a bus's file descriptor where it has one
(`fileno()`: SocketCAN, the rig's loopback) and otherwise runs a reader thread per bus. The
rig's loops cannot take frames from threads: the emulator's drives and the controller's cycle
each run on one thread, and a master's SDO wait reads its own bus directly, which a reader
thread would race. So here: every bus is asked first without waiting (in turn, so that none
starves), then `select` waits on all their descriptors where that is safe: SocketCAN and the
rig's loopback, which filter before a frame reaches python-can's recv, so that recv(0)
returning None means no frame of theirs waits in user space (the loopback bus keeps the rest
of a datagram of several frames there, which select cannot see). Any other bus (python-can's
virtual bus: tests, one-process rigs; other python-can interfaces, which may buffer frames)
is waited on in turn, a short while each. One bus is received from as it always was, by its
own recv, with nothing in between.

`recv_frame` is the same over the buses' frames as the protocol code takes them
(rig.drive.transport.frame_source: straight from the loopback bus's datagrams, through
python-can's messages elsewhere): what the emulator's and the controller's loops receive.
"""

from __future__ import annotations

import select
import time
from collections.abc import Callable, Mapping, Sequence
from typing import TypeVar

import can
from can.interfaces.socketcan import SocketcanBus

from rig.drive.frame import Frame
from rig.drive.transport import LoopbackBus, frame_source

#: buses without a descriptor select can wait on: how long the wait on each lasts before the
#: next one's turn, s (a frame on another bus waits at most this long)
POLL_EACH = 0.0001

_T = TypeVar("_T")


def descriptor(bus: can.BusABC) -> int:
    """The descriptor select may wait on for the bus, or -1: none, or one that can be quiet
    while frames wait in user space (only SocketCAN's and the loopback bus's are trusted)."""
    if not isinstance(bus, LoopbackBus | SocketcanBus):
        return -1
    try:
        return int(bus.fileno())
    except (NotImplementedError, AttributeError, OSError, ValueError):
        return -1


class BusSet:
    def __init__(self, buses: Sequence[can.BusABC]) -> None:
        if not buses:
            raise ValueError("a bus set needs at least one bus")
        self.buses = tuple(buses)
        fds = [descriptor(b) for b in self.buses]
        #: every bus's descriptor, or None where one has none to wait on
        self.fds = fds if all(fd >= 0 for fd in fds) else None
        self._next = 0
        #: the bus (its index) of the frame recv returned last
        self.index = 0
        #: the next frame of any bus, waiting up to timeout s (None: until one comes); None if
        #: none came. Its bus is self.index. One bus: that bus's own recv, with no call between.
        self.recv: Callable[[float | None], can.Message | None] = (
            self.buses[0].recv if len(self.buses) == 1 else self._recv_any
        )
        #: each bus's frames as the protocol code takes them (rig.drive.transport.frame_source)
        self.sources = tuple(frame_source(b) for b in self.buses)
        self._recvs = tuple(b.recv for b in self.buses)
        self._frame_recvs = tuple(s.recv_frame for s in self.sources)
        #: the next data frame (rig.drive.frame.Frame) of any bus, as recv but without python-can's
        #: message where the bus is the rig's loopback; its bus is self.index. One bus: that
        #: bus's own recv_frame, with no call between.
        self.recv_frame: Callable[[float | None], Frame | None] = (
            self.sources[0].recv_frame if len(self.buses) == 1 else self._recv_frame_any
        )
        #: the next frame of the last frame's bus if it is already read (the rest of its
        #: datagram on the loopback bus), without a system call; None if none is
        self.next_in_hand: Callable[[], Frame | None] = (
            self.sources[0].next_in_hand if len(self.buses) == 1 else self._next_in_hand_any
        )

    def __len__(self) -> int:
        return len(self.buses)

    def _recv_any(self, timeout: float | None) -> can.Message | None:
        return self._next_of(self._recvs, timeout)

    def _recv_frame_any(self, timeout: float | None) -> Frame | None:
        return self._next_of(self._frame_recvs, timeout)

    def _next_of(
        self, recvs: Sequence[Callable[[float | None], _T | None]], timeout: float | None
    ) -> _T | None:
        """The next of whichever bus has one (recvs: each bus's receive), as recv describes."""
        deadline = None if timeout is None else time.monotonic() + timeout
        n = len(recvs)
        while True:
            for i in range(n):
                k = (self._next + i) % n
                got = recvs[k](0.0)
                if got is not None:
                    self._next = (k + 1) % n
                    self.index = k
                    return got
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return None
            if self.fds is not None:
                select.select(self.fds, [], [], left)
                continue
            k = self._next
            self._next = (k + 1) % n
            got = recvs[k](POLL_EACH if left is None else min(left, POLL_EACH))
            if got is not None:
                self.index = k
                return got

    def _next_in_hand_any(self) -> Frame | None:
        return self.sources[self.index].next_in_hand()

    def received_at(self) -> float | None:
        """When the frame recv_frame returned last was received (wall clock, s; None: not known)."""
        return self.sources[self.index].received_at()

    @property
    def other_frames(self) -> int:
        """Frames recv_frame passed over on every bus: not data frames in the base format."""
        return sum(s.other_frames for s in self.sources)


def heard(buses: BusSet, seconds: float) -> list[tuple[int, Frame]]:
    """Every data frame received on any of the buses for this long, with its bus (listening
    before taking part)."""
    frames = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        f = buses.recv_frame(left)
        if f is not None:
            frames.append((buses.index, f))
    return frames


def ordered_buses(bus: can.BusABC | Mapping[str, can.BusABC], names: Sequence[str]) -> tuple[can.BusABC, ...]:
    """The buses in the order of names (the joints'): one bus for a layout of one, else each by
    its name (ValueError naming a bus missing or extra)."""
    if not isinstance(bus, Mapping):
        if len(names) != 1:
            raise ValueError(
                f"the joints are on {len(names)} buses ({', '.join(names)}): give a bus for each"
            )
        return (bus,)
    missing = [n for n in names if n not in bus]
    extra = [n for n in bus if n not in names]
    if missing or extra:
        raise ValueError(
            f"the joints are on buses {', '.join(names)}; "
            + (f"no bus given for {', '.join(missing)}" if missing else f"no joint is on {', '.join(extra)}")
        )
    return tuple(bus[n] for n in names)
