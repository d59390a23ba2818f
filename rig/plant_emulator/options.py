"""What `rig emulator` can be asked to do, each default written once: the process takes these
options and the command's parser reads its defaults from them (nothing heavy imported)."""

from __future__ import annotations

from dataclasses import dataclass

from rig.drive.buswatch import LISTEN_FIRST
from rig.vocabulary import Clock, Timing, one_of


@dataclass(frozen=True)
class EmulatorOptions:
    #: CANopen node ids of the emulated drives, one per joint (None: the scenario's [[joints]]);
    #: distinct on each bus the joints name (the emulator's configuration checks it)
    nodes: tuple[int, ...] | None = None
    clock: str = Clock.LOCKSTEP
    timing: str = Timing.CIA402
    #: publish ground truth every N SYNCs
    truth_every: int = 1
    #: realtime: SCHED_FIFO priority of the bus loop (0: normal scheduling)
    rt_priority: int = 0
    #: realtime: the CPU of the bus loop, of those allowed (-1: the last)
    cpu: int = -1
    #: listen this long for drives with these node ids before booting, s (0: not)
    listen_first: float = LISTEN_FIRST

    def __post_init__(self) -> None:
        one_of(Clock, self.clock, "clock")
        one_of(Timing, self.timing, "timing")
        if self.timing == Timing.IDEAL and self.clock != Clock.LOCKSTEP:
            raise ValueError("--timing ideal exists only with --clock lockstep")
        if self.truth_every < 1:
            raise ValueError(f"truth_every must be >= 1, got {self.truth_every}")
