"""How the controller's loop kept time over one trial: arrays allocated before it starts, the
statistics (TimingStats) after it, with each late cycle and missed TPDO labelled as the
machine's or the controller's own by the canary on its CPU."""

from __future__ import annotations

import numpy as np

from rig import messages as m
from rig.runtime import canary as canaries
from rig.runtime.incidents import labelled
from rig.runtime.realtime import boot_id, quantiles_us

#: a cycle later than this past its deadline is a late cycle, ns
LATE_NS = 500_000
#: a missed TPDO is the machine's when its canary woke late within this of the SYNC, ns
MISS_NEAR_NS = 1_000_000
#: the cycles before a trial's end whose foreign frames are counted apart (TimingStats.foreign_recent)
FOREIGN_WINDOW = 100


class RecentCount:
    """How much a running count (frames of COB-IDs the rig does not use) grew over the last
    cycles: a burst beside a fault, which an average over a whole trial hides."""

    def __init__(self, window: int = FOREIGN_WINDOW) -> None:
        self._at = np.zeros(window + 1, dtype=np.int64)  # the count at the end of each cycle
        self.cycles = 0

    def cycle(self, count: int) -> None:
        """The count at the end of a cycle."""
        self._at[self.cycles % len(self._at)] = count
        self.cycles += 1

    def over(self, count: int) -> tuple[int, int]:
        """The growth to `count` over the last cycles (the window's at most), and how many cycles
        that was."""
        n = min(self.cycles - 1, len(self._at) - 1)
        if n <= 0:
            return 0, 0
        return count - int(self._at[(self.cycles - 1 - n) % len(self._at)]), n


class TrialTiming:
    """One trial's cycle times, in arrays allocated before it starts (nothing allocates on the
    cycle path but the rare incident)."""

    def __init__(self, capacity: int = 1, buses: tuple[str, ...] = ()) -> None:
        """buses: the rig's buses by name, where it has several (each timed on its own)."""
        self.n = 0
        self.buses = buses if len(buses) > 1 else ()
        #: per bus: its SYNC past the deadline, ns, and its drives' missed TPDOs
        self.bus_error = np.zeros((len(self.buses), capacity), dtype=np.int64)
        self.bus_missed = np.zeros(len(self.buses), dtype=np.int64)
        self.period_error = np.zeros(capacity, dtype=np.int64)
        self.compute = np.zeros(capacity, dtype=np.int64)
        self.tpdo_to_rpdo = np.zeros(capacity, dtype=np.int64)
        self.missed = 0
        #: drives with a TPDO missing at the trial's first sample
        self.missed_first = 0
        self.skipped = 0  # whole periods overrun (each a late cycle)
        #: cycles recorded late by over LATE_NS
        self.late_recorded = 0
        #: late wake-ups: (deadline as CLOCK_MONOTONIC ns, lateness ns)
        self.late: list[tuple[int, int]] = []
        #: cycles with TPDOs missing: (SYNC sent, CLOCK_MONOTONIC ns; how many)
        self.misses: list[tuple[int, int]] = []

    def record(
        self, period_error: int | None, compute: int, tpdo_to_rpdo: int, missed: int, sync_ns: int
    ) -> None:
        if self.n >= len(self.compute):
            return
        i = self.n
        if period_error is not None:
            self.period_error[i] = period_error
            if period_error > LATE_NS:
                self.late_recorded += 1
        self.compute[i] = compute
        self.tpdo_to_rpdo[i] = tpdo_to_rpdo
        if missed:
            self.missed += missed
            self.misses.append((sync_ns, missed))
            if i == 0:
                self.missed_first = missed
        self.n = i + 1

    @property
    def late_cycles(self) -> int:
        """Cycles late by over LATE_NS so far, the periods overrun whole among them."""
        return self.late_recorded + self.skipped

    def record_buses(self, sync_ns: list[int], deadline_ns: int | None, missed: list[int]) -> None:
        """The cycle record() took last, each bus's share: its SYNC's send time (CLOCK_MONOTONIC
        ns) and its drives with a TPDO missing."""
        i = self.n - 1
        if not self.buses or i < 0:
            return
        for b, (at, lost) in enumerate(zip(sync_ns, missed, strict=True)):
            if deadline_ns is not None:
                self.bus_error[b, i] = at - deadline_ns
            self.bus_missed[b] += lost

    def stats(
        self,
        scheduling: str,
        canary: canaries.Canary | None,
        since: tuple[list[int], int],
        foreign_frames: int = 0,
        foreign_recent: tuple[int, int] = (0, 0),
    ) -> m.TimingStats:
        """foreign_frames: the trial's frames of COB-IDs the rig does not use; foreign_recent: those
        of the last cycles before its end, and how many cycles (RecentCount.over)."""
        n = self.n

        def pct(v: np.ndarray) -> tuple[float, ...]:
            return quantiles_us(v[:n], 50, 99)

        stalls: list[tuple[int, int]] = []
        p99 = worst = 0.0
        if canary is not None:
            hist = canaries.diff(canary.histogram(), since[0])
            p99 = canaries.percentile_us(hist, 99)
            seen = [i for i, c in enumerate(hist) if c]
            worst = (seen[-1] + 1) * canaries.HIST_BIN_NS / 1000.0 if seen else 0.0
            stalls = canary.stretches(since[1])
        # a TPDO missed while the canary woke late around its SYNC: the machine's doing
        near = MISS_NEAR_NS

        def stalled(at: int) -> bool:
            return any(s_at <= at + near and s_at + s_late >= at - near for s_at, s_late in stalls)

        in_stalls = sum(count for at, count in self.misses if stalled(at))
        error, compute, answer = pct(self.period_error), pct(self.compute), pct(self.tpdo_to_rpdo)
        return m.TimingStats(
            cycles=n,
            period_error_p50=error[0],
            period_error_p99=error[1],
            period_error_max=float(self.period_error[:n].max()) / 1000.0 if n else 0.0,
            late_cycles=self.late_cycles,
            compute_p50=compute[0],
            compute_p99=compute[1],
            tpdo_to_rpdo_p50=answer[0],
            tpdo_to_rpdo_p99=answer[1],
            missed_tpdo=self.missed,
            missed_first=self.missed_first,
            missed_tpdo_in_stalls=in_stalls,
            scheduling=scheduling,
            canary_p99=p99,
            canary_max=worst,
            incidents=labelled("controller", self.late, stalls),
            boot_id=boot_id(),
            foreign_frames=foreign_frames,
            foreign_recent=foreign_recent[0],
            foreign_recent_cycles=foreign_recent[1],
            buses=[
                m.BusTiming(
                    bus=name,
                    period_error_p50=p50,
                    period_error_p99=p99,
                    period_error_max=float(self.bus_error[b, :n].max()) / 1000.0 if n else 0.0,
                    missed_tpdo=int(self.bus_missed[b]),
                )
                for b, name in enumerate(self.buses)
                for p50, p99 in [pct(self.bus_error[b])]
            ],
        )
