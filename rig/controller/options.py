"""What `rig controller` can be asked to do, each default written once: the process takes these
options and the command's parser reads its defaults from them (this module imports nothing
heavy, so building the parser stays quick)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from rig.drive.buswatch import LISTEN_FIRST
from rig.drive.layout import BusLayout
from rig.vocabulary import Clock, one_of


@dataclass(frozen=True)
class ControllerOptions:
    #: CANopen node ids of the drives, one per joint in the arm's order (the scenario's [[joints]])
    nodes: tuple[int, ...] = (1, 2)
    #: each joint's bus by name, in the arm's order (empty: all on one bus); a node id is
    #: distinct on its bus
    buses: tuple[str, ...] = ()
    clock: str = Clock.LOCKSTEP
    #: the master's heartbeat period, ms
    heartbeat_ms: int = 100
    #: the drives fault if the master's heartbeat is missing this long (their 0x1016), ms
    consumer_heartbeat_ms: int = 500
    #: lockstep: the drives' window is at least this long, ms. A lockstep run has no deadline, so
    #: only a master gone should trip it: a loaded 2-core CI machine stalled rig processes 450 ms
    lockstep_heartbeat_ms: int = 3000
    #: stop after this many consecutive cycles without a drive's TPDOs (realtime, and between trials)
    max_missing: int = 5
    #: realtime: a trial stops once more than this share of its periods came late by over 0.5 ms
    #: or were overrun (rig.controller.timing.LATE_NS): lateness that lasts (a flood of foreign
    #: frames, a starved CPU) makes samples that are not the periods' the law assumes, and a trial
    #: learned from them had 10x the errors. An undisturbed run on a quiet machine has 0.003 %, one
    #: with a machine stall of 10-25 ms in a trial about 1 %, which this lets through
    max_late: float = 0.05
    #: lockstep: how long a cycle waits for its TPDOs, s. Nothing but a lost frame or a stalled
    #: emulator makes a lockstep TPDO late, so long: on a loaded 2-core machine the emulator was
    #: seen 50-450 ms late
    tpdo_timeout: float = 3.0
    #: lockstep: a missing TPDO stops a trial at once (an inexact trial is worse than one tried
    #: again); realtime, and between trials, max_missing applies
    lockstep_exact: bool = True
    #: how long to wait for the drives to answer at start-up, s
    wait_for_drives: float = 10.0
    #: how long the drives may take to reach operation enabled at start-up, s
    enable_timeout: float = 2.0
    #: clear drive faults at bring-up
    reset_faults: bool = False
    #: quick stop when the supervisor disappears
    require_supervisor: bool = True
    #: publish a sample per cycle of a trial
    publish_samples: bool = True
    #: realtime: SCHED_FIFO priority of the loop
    rt_priority: int = 80
    #: realtime: spin this long before each deadline instead of sleeping, us (measured with
    #: bench_realtime.py, 3 full runs each: period error p50 45 -> 18 us, p99 131 -> 82 us, for
    #: about 10 % of a CPU)
    spin_us: float = 100.0
    #: realtime: a canary beside the loop, so that late cycles are told from machine stalls
    canary: bool = True
    #: realtime: the CPU of the loop, of those allowed (-1: the last; rig/runtime/realtime.py)
    cpu: int = -1
    #: other nodes whose heartbeat may be on the bus (an I/O module)
    expected_nodes: tuple[int, ...] = ()
    #: listen this long for another master before taking the bus, s (0: not)
    listen_first: float = LISTEN_FIRST
    #: cap every torque command at this % of each drive's rated torque (None: the drives' 0x6072)
    max_torque_percent: float | None = None

    def __post_init__(self) -> None:
        one_of(Clock, self.clock, "clock")
        BusLayout.of(self.nodes, self.buses or None)  # ValueError for one node id twice on a bus

    @property
    def heartbeat_window_ms(self) -> int:
        """The master-heartbeat window the drives are given (their 0x1016) on this clock."""
        if self.clock == Clock.REALTIME:
            return self.consumer_heartbeat_ms
        return max(self.consumer_heartbeat_ms, self.lockstep_heartbeat_ms)

    def stretched(self, factor: float) -> ControllerOptions:
        """Every wait and watchdog stretched by factor (very slow hosts, software-emulated VMs)."""
        return dataclasses.replace(
            self,
            consumer_heartbeat_ms=round(self.consumer_heartbeat_ms * factor),
            lockstep_heartbeat_ms=round(self.lockstep_heartbeat_ms * factor),
            tpdo_timeout=self.tpdo_timeout * factor,
            wait_for_drives=self.wait_for_drives * factor,
            enable_timeout=self.enable_timeout * factor,
        )
