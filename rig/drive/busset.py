"""Several CAN buses received on one thread: the next frame of whichever has one.

python-can's own answer, `can.Notifier`, watches a bus's file descriptor where it has one
(`fileno()`: SocketCAN, the rig's loopback) and otherwise runs a reader thread per bus. The
rig's loops cannot take frames from threads: the emulator's drives and the controller's cycle
each run on one thread, and a master's SDO wait reads its own bus directly, which a reader
thread would race. So here: every bus is asked first without waiting (in turn, so that none
starves), then, where every bus has a descriptor, `select` waits on all of them; buses
without one (python-can's virtual bus: tests, one-process rigs) are waited on in turn, a
short while each. One bus is received from as it always was, with nothing in between.
"""

from __future__ import annotations

import select
import time
from collections.abc import Mapping, Sequence

import can

from rig.drive.frame import Frame
from rig.drive.master import to_frame

#: buses without a descriptor: how long the wait on each lasts before the next one's turn, s
POLL_EACH = 0.0001


def descriptor(bus: can.BusABC) -> int:
    """The bus's file descriptor, or -1 where it has none (python-can raises NotImplementedError)."""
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
        #: every bus's descriptor, or None where one has none
        self.fds = fds if all(fd >= 0 for fd in fds) else None
        self._next = 0

    def __len__(self) -> int:
        return len(self.buses)

    def recv(self, timeout: float | None) -> tuple[int, can.Message] | None:
        """The next frame of any bus, as (bus index, message), waiting up to timeout s (None:
        until one comes); None if none came."""
        if len(self.buses) == 1:
            msg = self.buses[0].recv(timeout)
            return None if msg is None else (0, msg)
        deadline = None if timeout is None else time.monotonic() + timeout
        n = len(self.buses)
        while True:
            for i in range(n):
                k = (self._next + i) % n
                msg = self.buses[k].recv(0.0)
                if msg is not None:
                    self._next = (k + 1) % n
                    return k, msg
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return None
            if self.fds is not None:
                select.select(self.fds, [], [], left)
                continue
            k = self._next
            self._next = (k + 1) % n
            msg = self.buses[k].recv(POLL_EACH if left is None else min(left, POLL_EACH))
            if msg is not None:
                return k, msg


def heard(buses: BusSet, seconds: float) -> list[tuple[int, Frame]]:
    """Every classic data frame received on any of the buses for this long, with its bus
    (listening before taking part)."""
    frames = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        got = buses.recv(left)
        if got is not None and (f := to_frame(got[1])) is not None:
            frames.append((got[0], f))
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
