"""How the emulator's bus loop kept time since the last reset (a trial's): SYNC-to-TPDO latency
(from the SYNC's arrival at the socket, by its receive timestamp, to the TPDOs sent), phase by
phase (wake-up: at the socket to in hand; the physics brought up to the SYNC; the drives'
answer; its send), and incidents: stretches of more than
INCIDENT_NS in which the loop did not run, labelled by the canary on its CPU (under
--rt-priority) as the machine's or the emulator's own. Times are passed in: no clock is read
here."""

from __future__ import annotations

import numpy as np

from rig import messages as m
from rig.runtime.canary import Canary
from rig.runtime.incidents import INCIDENT_NS, ended_within_lookback, labelled
from rig.runtime.realtime import boot_id, partitioned, quantiles_us

#: SYNCs whose latencies are kept (a ring: the newest)
LATENCY_RING = 1 << 16
#: incidents kept for the status (the supervisor asks after each trial)
INCIDENTS_KEPT = 64
#: the phases of a SYNC's answer after its wake-up, as LoopTiming.sync takes them
PHASES = ("physics", "answer", "send")
#: the slowest SYNCs whose phases are shown, of those kept (the worst cycles, phase by phase)
SLOWEST = 0.01
#: the newest SYNCs the periodic status summarises: it is built on the bus loop, twice a second,
#: and a summary of the whole ring there would hold a SYNC's answer up by milliseconds in a long
#: trial (the supervisor's GetStatus after a trial takes every SYNC kept)
STATUS_WINDOW = 2048
#: how long before it was in hand a frame's receive timestamp may say it arrived, s: beyond it
#: (or after it was in hand) the stamp is not this machine's wall clock at the socket, as a
#: device's own epoch, a clock step or a sender's stamp is not
MAX_AGE = 0.05


def arrival(stamp: float | None, wall: float, now: float, floor: float) -> float:
    """When a frame reached the socket, on the monotonic clock: `now` less its age by its receive
    timestamp (`stamp`, wall clock: the kernel's where the bus has one), `wall` and `now` read
    together when it was in hand. A drive acts on a SYNC when it arrives, not when a loop gets
    to it: the emulator's own wake-up is no time the arm moves. Never before `floor` (the last
    frame's), so the plant's time only runs on; no stamp, or an implausible one (MAX_AGE), gives
    `now`."""
    age = -1.0 if stamp is None else wall - stamp
    at = now - age if 0.0 <= age <= MAX_AGE else now
    return at if at > floor else floor


class LoopTiming:
    def __init__(self) -> None:
        self._latency = np.zeros(LATENCY_RING, dtype=np.int64)  # SYNC-to-TPDO, ns
        self._wake = np.zeros(LATENCY_RING, dtype=np.int64)  # SYNC at the socket to in hand, ns
        self._phases = np.zeros((len(PHASES), LATENCY_RING), dtype=np.int64)  # ns
        self._latencies = 0
        self._syncs_at_reset = 0
        self._canary_events = 0
        #: (at_ns, gap_ns) of bus-loop stretches that did not run, since the last reset
        self.gaps: list[tuple[int, int]] = []

    def reset(self, syncs: int, canary: Canary | None, now_ns: int) -> None:
        """A trial begins (now_ns, CLOCK_MONOTONIC): what came before is not its timing, but the
        stretches that ended within LOOKBACK_NS are its incidents too, should it stop at once
        (the attribution looks back from the fault: rig.runtime.incidents)."""
        self._latencies = 0
        self._syncs_at_reset = syncs
        self.gaps = ended_within_lookback(self.gaps, now_ns)
        if canary is not None:
            self._canary_events = canary.events()

    def sync(
        self, received: float, in_hand: float, answered: float, phases_ns: tuple[int, int, int] = (0, 0, 0)
    ) -> None:
        """One SYNC: its receive timestamp, when the loop had it, when its TPDOs were sent
        (wall clock, s: python-can's timestamps are, and the kernel's where it has one), and the
        time in each of PHASES (ns, a monotonic clock's)."""
        slot = self._latencies % LATENCY_RING
        self._latency[slot] = round((answered - received) * 1e9)
        self._wake[slot] = round((in_hand - received) * 1e9)
        ph = self._phases
        ph[0, slot], ph[1, slot], ph[2, slot] = phases_ns
        self._latencies += 1

    def stretch(self, at_ns: int, length_ns: int) -> None:
        """The loop did not run for length_ns from at_ns (CLOCK_MONOTONIC): an incident if long."""
        if length_ns > INCIDENT_NS:
            self.gaps.append((at_ns, length_ns))

    def summary(
        self, syncs: int, late_rpdo: int, scheduling: str, canary: Canary | None, newest: int | None = None
    ) -> m.EmulatorTiming:
        """newest: the percentiles over at most this many of the newest SYNCs (None: all kept)."""
        n = min(self._latencies, LATENCY_RING)
        if newest is not None and newest < n:
            ring = np.arange(self._latencies - newest, self._latencies) % LATENCY_RING
            lat, wake, phases, n = self._latency[ring], self._wake[ring], self._phases[:, ring], newest
        else:
            lat, wake, phases = self._latency[:n], self._wake[:n], self._phases[:, :n]
        stalls = canary.stretches(self._canary_events) if canary is not None else []
        # the slowest SYNCs (those at least as slow as the k-th slowest) by a partial sort: this
        # runs on the bus loop's thread (a status)
        k = max(1, round(n * SLOWEST))
        slowest = np.flatnonzero(lat >= partitioned(lat, [n - k])[n - k]) if n else lat[:0]

        def phase(name: str, ns: np.ndarray) -> m.SyncPhase:
            p50, p99 = quantiles_us(ns, 50, 99)
            return m.SyncPhase(name, p50, p99, quantiles_us(ns[slowest], 50)[0])

        lat50, lat99 = quantiles_us(lat, 50, 99)
        wake50, wake99 = quantiles_us(wake, 50, 99)
        return m.EmulatorTiming(
            syncs=syncs - self._syncs_at_reset,
            late_rpdo=late_rpdo,
            sync_to_tpdo_p50=lat50,
            sync_to_tpdo_p99=lat99,
            sync_wake_p50=wake50,
            sync_wake_p99=wake99,
            incidents=labelled("emulator", self.gaps[-INCIDENTS_KEPT:], stalls),
            scheduling=scheduling,
            boot_id=boot_id(),
            phases=[phase("wake", wake)] + [phase(name, phases[i]) for i, name in enumerate(PHASES)],
            over=n,
        )
