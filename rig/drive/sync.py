"""SYNC (COB-ID 0x080) with the optional counter of CiA 301 (1..240 here)."""

from __future__ import annotations

import math

from rig.drive.frame import SYNC, Frame

COUNTER_MAX = 240  # 0x1019 synchronous counter overflow value
#: how far ahead a counter names a SYNC to come: the counter repeats every COUNTER_MAX SYNCs,
#: so a counter is taken as the nearer of the SYNC to come and the one passed, half the cycle each
HORIZON = COUNTER_MAX // 2


def encode(counter: int | None = None) -> Frame:
    if counter is None:
        return Frame(SYNC, b"")
    if not 1 <= counter <= COUNTER_MAX:
        raise ValueError(f"SYNC counter must be 1..{COUNTER_MAX}, got {counter}")
    return Frame(SYNC, bytes([counter]))


def decode(data: bytes) -> int | None:
    """The counter, or None for a SYNC without one; ValueError for a malformed SYNC."""
    if len(data) == 0:
        return None
    if len(data) != 1 or not 1 <= data[0] <= COUNTER_MAX:
        raise ValueError(f"SYNC must carry no data or one counter byte 1..{COUNTER_MAX}, got {data.hex()}")
    return data[0]


def next_counter(counter: int) -> int:
    return counter % COUNTER_MAX + 1


def after(counter: int, syncs: int) -> int:
    """The counter of the SYNC `syncs` SYNCs after the one carrying `counter`."""
    return (counter - 1 + syncs) % COUNTER_MAX + 1


def ahead(counter: int, last: int) -> int:
    """How many SYNCs after the one carrying `last` the next carrying `counter` comes (0: it is
    that one, or one a whole counter cycle away)."""
    return (counter - last) % COUNTER_MAX


def periods_in(seconds: float, period: float) -> int:
    """The SYNC periods in a span of time, at least one: a window kept in seconds (a machine's
    stall, a drive's answer, enabling) counted in cycles at this control period."""
    return max(1, round(seconds / period))


def most_sent(seconds: float, period: float) -> int:
    """The most SYNCs the controller sends in a span of this many seconds: it sends each at or
    after a deadline of its own, the deadlines a period apart, and the next deadline after a cycle
    is never more than a period before that cycle's end (rig.runtime.realtime.Deadlines), so the
    deadlines of all but the first of them lie within the span and one period before it."""
    return math.floor(seconds / period) + 3
