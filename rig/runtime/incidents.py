"""Timing incidents and who caused them: pure code.

A loop records when it ran late (an incident: when, how late); its canary says whether
the machine was late over the same stretch. A fault (missing TPDOs, SYNC lost) is then
attributed from the incidents of every process around it: a machine stall, one process
late on its own, or nobody late that anyone saw. The longest stretch near the fault explains
it, unless a process that counted late cycles in the aborted trial itself stood still about as
long (a controller stopped for 300 ms also leaves the emulator's loop a long stretch, which is the
consequence, not the cause). Foreign traffic on the bus beside the fault is named as its cause.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

from rig import messages as m

#: a loop woken later than this has an incident (a 1 kHz loop survives less with no harm)
INCIDENT_NS = 1_000_000
#: how far back from a fault to look for its cause: a TPDO window of 6 periods or a SYNC-loss
#: window of 10, plus the time the news takes to arrive
LOOKBACK_NS = 100_000_000

MACHINE = "machine"
OWN = "own"
UNATTRIBUTED = "unattributed"
FOREIGN = "foreign"
#: foreign frames a control period (COB-IDs the rig does not use) beyond which they are named as
#: the cause of a fault beside them: one a period is as many as a seventh of the rig's own (SYNC,
#: two RPDOs, four TPDOs), each a receive and a supervision check in the controller's loop
FOREIGN_NOTABLE = 1.0


@dataclass(frozen=True)
class Incident:
    who: str  # "controller", "emulator"
    at_ns: int  # CLOCK_MONOTONIC when the late stretch began
    late_ns: int
    cause: str  # MACHINE (its CPU's canary was late too) or OWN

    @property
    def end_ns(self) -> int:
        return self.at_ns + self.late_ns


def classify(who: str, at_ns: int, late_ns: int, stalls: Iterable[tuple[int, int]]) -> Incident:
    """An incident of `who`, a machine stall if the canary on its CPU was late by at least half
    as much over an overlapping stretch (stalls: (at_ns, late_ns) from the canary)."""
    end = at_ns + late_ns
    for s_at, s_late in stalls:
        if s_at <= end and s_at + s_late >= at_ns and 2 * s_late >= late_ns:
            return Incident(who, at_ns, late_ns, MACHINE)
    return Incident(who, at_ns, late_ns, OWN)


def labelled(
    who: str, late: Iterable[tuple[int, int]], stalls: list[tuple[int, int]]
) -> list[m.TimingIncident]:
    """A loop's late stretches (at_ns, late_ns) as the messages that carry them, each labelled
    by the canary's stalls."""
    return [
        m.TimingIncident(who=i.who, at_ns=i.at_ns, late_ms=i.late_ns / 1e6, cause=i.cause)
        for i in (classify(who, at, n, stalls) for at, n in late)
    ]


def ended_within_lookback(stretches: Iterable[tuple[int, int]], now_ns: int) -> list[tuple[int, int]]:
    """The late stretches (at_ns, late_ns) that ended within LOOKBACK_NS before now_ns: those a
    fault now may be attributed to (attribute looks back from a fault by their end, the same
    way). A 300 ms stop that ended just now began long before."""
    since = now_ns - LOOKBACK_NS
    return [(at, n) for at, n in stretches if at + n >= since]


def from_messages(incidents: Iterable[m.TimingIncident]) -> list[Incident]:
    return [Incident(x.who, x.at_ns, round(x.late_ms * 1e6), x.cause) for x in incidents]


@dataclass(frozen=True)
class Attribution:
    cause: str  # MACHINE, OWN or UNATTRIBUTED
    text: str


def attribute(
    fault_ns: int,
    incidents: Sequence[Incident],
    reporting: Sequence[str] = ("controller",),
    to_rig_time: float | None = None,
    counted: Mapping[str, int] | None = None,
    foreign_per_period: float = 0.0,
) -> Attribution:
    """Why a timing fault at fault_ns happened, from the incidents around it.

    reporting: the processes whose incidents are in the list (being absent means on time);
    to_rig_time: the fault's rig time, to say when a stall began in the rig's clock; counted: the
    late cycles each process counted in the aborted trial itself (its own measure); foreign_per_
    period: frames of COB-IDs the rig does not use, a period on average over the trial."""
    timing = _timing(fault_ns, incidents, reporting, to_rig_time, counted or {})
    if foreign_per_period >= FOREIGN_NOTABLE:
        return Attribution(
            FOREIGN,
            f"foreign traffic on the bus: {foreign_per_period:.1f} frames a period "
            f"of COB-IDs the rig does not use beside it ({timing.text})",
        )
    return timing


def _timing(
    fault_ns: int,
    incidents: Sequence[Incident],
    reporting: Sequence[str],
    to_rig_time: float | None,
    counted: Mapping[str, int],
) -> Attribution:
    near = [i for i in incidents if i.at_ns <= fault_ns and i.end_ns >= fault_ns - LOOKBACK_NS]
    late = {who: n for who, n in counted.items() if n > 0}
    if not near:
        if late:
            who, n = max(late.items(), key=lambda kv: kv[1])
            return Attribution(
                OWN, f"{who} late in {n} cycles of the trial (its own count; no incident beside it)"
            )
        return Attribution(UNATTRIBUTED, "no process and no CPU was late before it")
    # the longest stretch explains the fault: a 3 ms hiccup of the machine does not explain six
    # missed cycles beside a process that stood still for 50 ms
    worst = max(near, key=lambda i: i.late_ns)
    # ... unless a process that counted late cycles in the trial itself stood still about as
    # long: a controller stopped for 300 ms also leaves the emulator's loop a long stretch, the
    # consequence, not the cause. A process late by a millisecond at a time, however often,
    # does not explain a 50 ms stretch beside it.
    counters = [i for i in near if i.who in late and 2 * i.late_ns >= worst.late_ns]
    if counters:
        worst = max(counters, key=lambda i: i.late_ns)
    when = ""
    if to_rig_time is not None:
        when = f" at t = {to_rig_time - (fault_ns - worst.at_ns) / 1e9:.3f} s"
    ms = worst.late_ns / 1e6
    if worst.cause == MACHINE:
        stalled = sorted({i.who for i in near})
        who = "both processes late" if len(stalled) > 1 else f"{stalled[0]} late"
        return Attribution(MACHINE, f"machine stall of {ms:.1f} ms{when} ({who})")
    others = []
    for who in sorted(set(reporting) - {worst.who}):
        theirs = [i.late_ns for i in near if i.who == who]
        others.append(f"{who} late by {max(theirs) / 1e6:.1f} ms" if theirs else f"{who} on time")
    beside = f" ({', '.join(others)})" if others else ""
    own = f", {late[worst.who]} late cycles in the trial" if worst.who in late else ""
    return Attribution(OWN, f"{worst.who} late by {ms:.1f} ms{when}{own}{beside}")
