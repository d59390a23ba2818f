"""SYNC (COB-ID 0x080) with the optional counter of CiA 301 (1..240 here)."""

from __future__ import annotations

from rig.drive.frame import SYNC, Frame, make_frame

COUNTER_MAX = 240  # 0x1019 synchronous counter overflow value
#: how far ahead a counter names a SYNC to come: the counter repeats every COUNTER_MAX SYNCs,
#: so a counter is taken as the nearer of the SYNC to come and the one passed, half the cycle each
HORIZON = COUNTER_MAX // 2


def encode(counter: int | None = None) -> Frame:
    if counter is None:
        return Frame(SYNC, b"")
    if not 1 <= counter <= COUNTER_MAX:
        raise ValueError(f"SYNC counter must be 1..{COUNTER_MAX}, got {counter}")
    return make_frame((SYNC, bytes([counter])))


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


def step(counter: int | None, last: int | None) -> int:
    """How many SYNCs a SYNC carrying `counter` counts for after one carrying `last`: the SYNCs
    lost between them as well, by the counter's step; a whole counter cycle where it repeats, so
    that a count kept by it never falls behind the SYNCs sent (1 where either has no counter)."""
    if counter is None or last is None:
        return 1
    return ahead(counter, last) or COUNTER_MAX


def ahead(counter: int, last: int) -> int:
    """How many SYNCs after the one carrying `last` the next carrying `counter` comes (0: it is
    that one, or one a whole counter cycle away)."""
    return (counter - last) % COUNTER_MAX


def periods_in(seconds: float, period: float) -> int:
    """The SYNC periods in a span of time, at least one: a window kept in seconds (a machine's
    stall, a drive's answer, enabling) counted in cycles at this control period."""
    return max(1, round(seconds / period))
