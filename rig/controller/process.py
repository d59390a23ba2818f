"""`rig controller`: the 1 kHz CANopen master running the learning law.

The cycle thread owns the bus: SYNC -> the drives' TPDOs -> ControllerCore ->
RPDOs. It is the process's only Python thread that runs during trials: messages
leave it encoded, through rig.runtime's publisher process; commands are polled from
a Zenoh FIFO channel between cycles, never answered on Zenoh's threads.

Clocks
- realtime: SYNC on the wall clock every period (sleep to an absolute deadline,
  optionally spin the last stretch; deadlines never drift; late cycles counted),
  the loop under SCHED_FIFO on the last CPU with a canary beside it
  (rig.runtime.realtime), so that each late cycle is labelled as the machine's or
  the controller's own;
- lockstep: the next SYNC as soon as a cycle is done, and only while there is
  something to do (a trial, a move, enabling): the physics of a lockstep
  emulator does not move between trials, so every trial starts exactly where
  the supervisor put the arm. Within a trial the next SYNC goes with the RPDOs,
  in one datagram on the loopback bus, and the cycle's bookkeeping (its record,
  its sample, commands) is done while the drives answer it.
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

import can
import msgspec
import numpy as np
import zenoh
from can.typechecking import CanFilter

from rig import channels as ch
from rig import messages as m
from rig.arm.kinematics import AXES, Kinematics, Posture, planar2_kinematics, rotation_matrix
from rig.control.trace import metric_fields, warm_up
from rig.control.trajectory import Circle, on_axes
from rig.controller import bringup
from rig.controller.core import (
    ControllerCore,
    CycleOutput,
    DriveInfo,
    HoldGains,
    Supervision,
    TrialPlan,
    TrialResult,
)
from rig.controller.guard import BusGuard
from rig.controller.inbox import Inbox
from rig.controller.limits import CommandLimits, check_configure, check_move, check_start
from rig.controller.options import ControllerOptions
from rig.controller.settings import WATCHED
from rig.controller.timing import LATE_NS, RecentCount, TrialTiming
from rig.drive import sync
from rig.drive.budget import TPDO_WAIT_OF_PERIOD
from rig.drive.busset import BusSet, ordered_buses
from rig.drive.busset import heard as frames_heard
from rig.drive.buswatch import RPDOS, BusRules, ForeignMaster
from rig.drive.frame import (
    CLASSICAL,
    EMCY,
    HEARTBEAT,
    NMT,
    SDO_RX,
    SDO_TX,
    SYNC,
    TPDO1,
    TPDO2,
    Frame,
    FrameFormat,
)
from rig.drive.layout import BusLayout
from rig.drive.mapping import JointSettings
from rig.drive.master import DriveError, Master
from rig.errors import BusError, RefusedError
from rig.runtime import canary as canaries
from rig.runtime.incidents import INCIDENT_NS, ended_within_lookback, labelled
from rig.runtime.ownership import Client, owner_of
from rig.runtime.process import ProcessRuntime, start_thread
from rig.runtime.realtime import Deadlines, boot_id
from rig.vocabulary import Clock, FaultKind, Mode
from rig.zenoh_session import Keys

log = logging.getLogger("rig.controller")
NS = 1_000_000_000
RECENT_LATE = 16
#: lockstep: the pause between polls for work when there is none (a trial, a move, enabling)
IDLE_POLL = 0.0005


@dataclasses.dataclass(frozen=True)
class PendingStart:
    """Realtime: a trial asked for, not yet begun."""

    plan: TrialPlan
    attempt: int
    #: the cycle whose SYNC is the trial's first sample (StartIteration.at_sync); 0: the trial
    #: begins once the drives' settings are read again
    first_cycle: int = 0


def controller_filters(nodes: tuple[int, ...]) -> list[CanFilter]:
    """What the master consumes: each drive's TPDOs, EMCY and SDO answers, and what it
    supervises (rig.drive.buswatch): NMT, SYNC, every heartbeat, and the RPDOs and SDO
    requests others might send its drives. On SocketCAN these become kernel filters;
    elsewhere python-can filters in software."""
    per_drive = (TPDO1, TPDO2, EMCY, SDO_TX, SDO_RX, *RPDOS)
    ids = [NMT, SYNC, *[base + n for n in nodes for base in per_drive]]
    exact = [CanFilter(can_id=i, can_mask=0x7FF, extended=False) for i in ids]
    return [*exact, CanFilter(can_id=HEARTBEAT, can_mask=0x780, extended=False)]


class ControllerProcess:
    def __init__(
        self,
        bus: can.BusABC | Mapping[str, can.BusABC],
        options: ControllerOptions | None = None,
        *,
        kinematics: Kinematics | None = None,
        posture: Posture | None = None,
        joint_names: tuple[str, ...] = (),
        period: float = 0.001,
        session: zenoh.Session | None = None,
        keys: Keys | None = None,
        supervision: Supervision | None = None,
        hold: HoldGains | None = None,
        limits: CommandLimits | None = None,
        telemetry_connect: list[str] | None = None,
        joints: tuple[JointSettings, ...] | None = None,
        frame_format: FrameFormat = CLASSICAL,
    ) -> None:
        """Every field of the loop's state is set here, once (long for that reason: nothing is
        created on the cycle path). kinematics: the arm's (default: the paper's); posture: a
        redundant arm's null-space term; supervision, hold, limits: the core's (defaults: none
        beyond the divergence bounds);
        joints: each joint's configured mapping (None: direct, or as the drives say);
        frame_format: how the master's frames go on the wire (the scenario's bus, classical or FD);
        telemetry_connect: Zenoh endpoints for the process that publishes the telemetry
        (rig.runtime.telemetry); None publishes from a thread on `session` (one-process use).
        bus: the drives' bus, or each bus options.buses names, by its name: a master on each,
        the SYNC on every one from the one clock of this loop."""
        o = self.options = options or ControllerOptions()
        nodes, clock = o.nodes, o.clock
        self.kinematics = kinematics if kinematics is not None else planar2_kinematics((1.0, 1.0))
        if len(nodes) != self.kinematics.n:
            raise ValueError(f"the arm has {self.kinematics.n} joints but {len(nodes)} node ids were given")
        self.posture = posture
        self.joint_names = joint_names or tuple(f"joint{j + 1}" for j in range(self.kinematics.n))
        self.layout = lay = BusLayout.of(nodes, o.buses or None, self.joint_names)
        buses = ordered_buses(bus, lay.names)
        for b, on in enumerate(buses):
            on.set_filters(controller_filters(lay.nodes_on(b)))
        #: a master on each bus, in the layout's order, each sending in the scenario's frame
        #: format (every bus has the one [bus] section's rates)
        self.masters = tuple(Master(on, frames=frame_format) for on in buses)
        if clock == Clock.LOCKSTEP:  # a drive's answer waits as long as its TPDOs (a loaded host)
            for master in self.masters:
                master.sdo_timeout = max(master.sdo_timeout, o.tpdo_timeout)
        #: the first bus's (a rig of one bus: its master)
        self.master = self.masters[0]
        self.busset = BusSet(buses)
        #: each bus's SYNC of the cycle, sent at (perf_counter ns)
        self._sync_at = [0] * len(buses)
        self.nodes = nodes
        #: the joints of each bus, and the bus's name where messages must say it
        self._joints_on = tuple(lay.joints_on(b) for b in range(lay.count))
        self._labels = tuple(lay.names[b] if lay.describe(b) else "" for b in range(lay.count))
        self.guards = tuple(
            BusGuard(lay.nodes_on(b), BusRules(m_.node_id, o.expected_nodes), period, self._labels[b])
            for b, m_ in enumerate(self.masters)
        )
        #: the first bus's guard (a rig of one bus: its guard)
        self.guard = self.guards[0]
        self.limits = limits or CommandLimits(joints=self.kinematics.n, axes=self.kinematics.m)
        self.runtime = ProcessRuntime("controller", session, keys or Keys(), telemetry_connect)
        self.runtime.scheduling = "lockstep (no deadlines)" if clock == Clock.LOCKSTEP else "not started"
        self.inbox = Inbox(nodes, lay.joint_bus if lay.count > 1 else ())
        self._took_bus = False
        self.period = period
        self.period_ns = round(period * NS)
        self.clock = Clock(clock)
        #: read every cycle: a plain bool, not an enum member's lookup
        self.realtime = self.clock == Clock.REALTIME
        self.supervision = supervision or Supervision(max_missing=o.max_missing)
        if clock == Clock.LOCKSTEP and o.lockstep_exact:
            # a TPDO held at its last value makes a lockstep trial inexact without a word (seen on
            # a loaded machine: 2 of 2001 late past the wait): stop it instead, to be tried again
            self.supervision = dataclasses.replace(self.supervision, max_missing_in_trial=0)
        self.hold = hold or HoldGains()
        self._no_motion = (0.0,) * self.kinematics.n
        self.lockstep_tpdo_timeout_ns = round(o.tpdo_timeout * NS)
        #: each joint's configured mapping (gear, direction, offset), checked against the drives
        self.joints = joints
        self._canary_mark: tuple[list[int], int] = ([0] * canaries.HIST_BINS, 0)
        self._attempt = 0
        self._in_trial = False
        self._fault_ns = 0  # CLOCK_MONOTONIC of the last abort, until enabled again
        #: the foreign frames over the cycles before it (RecentCount.over)
        self._fault_foreign = (0, 0)
        #: late wake-ups in any mode, the last few: what a stop outside a trial is judged by
        self._recent_late: deque[tuple[int, int]] = deque(maxlen=RECENT_LATE)
        self.core: ControllerCore | None = None
        self.drives: tuple[DriveInfo, ...] | None = None
        self.cycles = 0
        self.configured = False
        self._moving = False
        self._late_limit = 1  # _start_timing sets them for each trial
        self._foreign_mark = 0
        #: frames of COB-IDs the rig does not use, at the end of each recent cycle
        self._foreign = RecentCount()
        self._timing = TrialTiming()
        self._seq = 0
        #: the trial's sample made last and not yet published (_publish)
        self._unsent_sample: m.ControllerSample | None = None
        self._next_heartbeat = 0.0
        self._trial_spec: m.Configure | None = None
        #: realtime: the trial asked for, until the drives' settings are read again
        self._pending_start: PendingStart | None = None
        #: the next cycle is the first of a trial started at a SYNC named ahead (StartIteration.
        #: at_sync), for which the emulator's reset was armed
        self._exact_first = False
        #: every drive's TPDOs of the last SYNC arrived within its cycle (cycle_once)
        self._collected_all = False
        #: lockstep: when the next cycle's SYNC went, with this cycle's RPDOs (0: it did not)
        self._sync_ahead_ns = 0
        self.summaries: list[m.IterationSummary] = []
        self.events: list[m.ControllerEvent] = []
        #: events not yet logged and published (_event's later: that takes 0.1-0.2 ms)
        self._told_later: list[m.ControllerEvent] = []
        #: what each command does to the core (a status asks nothing of it)
        self._commands: dict[type, Callable[[ControllerCore, Any], None]] = {
            m.Configure: self._configure,
            m.StartIteration: self._start,
            m.Abort: self._abort,
            m.ResetMemory: self._reset_memory,
            m.Enable: self._enable,
            m.MoveTo: self._move,
        }
        warm_up(self.kinematics)

    # --- bring-up and shutdown ------------------------------------------------------

    def bring_up(self) -> tuple[DriveInfo, ...]:
        """Identify, configure, start and enable the drives (raises DriveError); lockstep cycles."""
        self.configure_drives()
        deadline = time.monotonic() + self.options.enable_timeout
        while not self._enabled(deadline):
            self.cycle_once()
        assert self.drives is not None
        return self.drives

    def configure_drives(self) -> None:
        """Identify and configure the drives over SDO and start them; cycles then enable them.
        Refuses (BusError) a bus on which another master is active, before sending anything."""
        heard = self._listen(self.options.listen_first)
        self._took_bus = True
        o = self.options
        found: list[DriveInfo | None] = [None] * len(self.nodes)
        limits = self.supervision.position_limits
        # every bus configured first, then every one started: a drive's watchdog of the master's
        # heartbeat starts with the first heartbeat, and must not run while another bus is set up
        for b, master in enumerate(self.masters):
            on = self._joints_on[b]
            try:
                infos = bringup.configure(
                    master,
                    self.layout.nodes_on(b),
                    self.period,
                    o.heartbeat_window_ms,
                    o.reset_faults,
                    o.wait_for_drives,
                    None if self.joints is None else tuple(self.joints[j] for j in on),
                    None if not limits else tuple(limits[j] for j in on),
                    tuple(f"joints[{j}].gear_ratio" for j in on),
                )
            except DriveError as exc:
                if self._labels[b]:  # node ids repeat across buses
                    exc.args = (f"bus {self._labels[b]}: {exc}",)
                raise
            for j, info in zip(on, infos, strict=True):
                found[j] = dataclasses.replace(info, bus=self._labels[b])
        for master in self.masters:
            bringup.start(master)
        drives = tuple(d for d in found if d is not None)
        if self.options.max_torque_percent is not None:  # the cap, as each drive's max torque to the core
            cap = round(self.options.max_torque_percent * 10)
            drives = tuple(dataclasses.replace(d, max_permille=min(d.max_permille, cap)) for d in drives)
        self.drives = drives
        for b, master in enumerate(self.masters):
            for n in self.layout.nodes_on(
                b
            ):  # what every later trial's numbers depend on, as bring-up left it
                for w in WATCHED:
                    self.guards[b].settings.expect(n, w, master.read(n, w.index, w.sub, w.dtype))
        for b, master in enumerate(self.masters):
            for f in master.backlog:  # what came while bring-up waited for SDO answers
                heard[b].frame(f)
                self._receive(b, f)
            master.backlog.clear()
        for b, h in enumerate(heard):
            if h.heard():
                raise BusError(
                    f"another CANopen master became active on {self._channel(b)} during bring-up: "
                    + " and ".join(h.heard())
                )
        placeholder = np.zeros((2, self.kinematics.m))
        self.core = ControllerCore(
            self.kinematics,
            drives,
            placeholder,
            placeholder,
            self.supervision,
            self.hold,
            self.period,
            self.posture,
        )
        self.core.enable()

    def _channel(self, b: int = 0) -> str:
        where = str(getattr(self.masters[b].bus, "channel_info", "the bus"))
        return f"bus {self._labels[b]} ({where})" if self._labels[b] else where

    def _listen(self, seconds: float) -> list[ForeignMaster]:
        """Listen on every bus at once before taking them; BusError naming the bus and what
        another master sends on it, if one does."""
        heard = [ForeignMaster(self.layout.nodes_on(b), m_.node_id) for b, m_ in enumerate(self.masters)]
        for b, f in frames_heard(self.busset, seconds):
            heard[b].frame(f)
        for b, h in enumerate(heard):
            if h.heard():
                raise BusError(
                    f"another CANopen master is active on {self._channel(b)}: "
                    f"{' and '.join(h.heard())}; the rig will not start beside it"
                )
        return heard

    def _receive(self, b: int, f: Frame) -> bool:
        """One frame received on bus b, supervised (a violation stops the drives at the next
        cycle; an event for the first of each COB-ID: a sender at 1 kHz is one line) and sorted
        into the inbox; True if it is a drive's TPDO."""
        if (event := self.guards[b].frame(f)) is not None:
            self._event("error", event)
        return self.inbox.frame(f, b)

    def _found(self) -> list[str]:
        """What the guards found since the last look, every bus's, oldest bus first."""
        if len(self.guards) == 1:
            return self.guard.take()
        return [x for g in self.guards for x in g.take()]

    def _enabled(self, deadline: float) -> bool:
        """While bringing up: True once the drives hold; raises DriveError if they will not."""
        c = self.core
        assert c is not None and self.drives is not None
        if c.mode == Mode.HOLD:
            self._event(
                "info",
                "drives enabled: "
                + "; ".join(
                    f"{d.who} {d.increments_per_rev} inc/rev, rated {d.rated_torque:g} N m, "
                    f"max {d.max_permille} per mille"
                    for d in self.drives
                ),
            )
            return True
        if c.mode != Mode.ENABLING:
            raise bringup.DriveError(self.nodes[0], f"enabling failed: {c.abort_reason}")
        if time.monotonic() > deadline:
            within = f"within {self.options.enable_timeout:g} s"
            raise bringup.DriveError(self.nodes[0], f"drives did not reach operation enabled {within}")
        return False

    def shut_down(self) -> None:
        """Quick stop, disable and NMT stop; nothing if the bus was never taken (another master
        has it: stopping its drives is not ours to do)."""
        if self._took_bus:
            for b, master in enumerate(self.masters):
                bringup.shut_down(master, self.layout.nodes_on(b))

    # --- telemetry ----------------------------------------------------------------------

    def _publish_sample(self, k: int) -> None:
        """Sample k of the trial, from the core's trace row: the one place a row becomes a
        ControllerSample (the log and `rig report` read the Struct)."""
        c = self.core
        assert c is not None
        row, h, xd = c.trace[k].tolist(), c.H[k], c.xd[k]
        columns = c.layout.block_columns

        def block(name: str) -> tuple[float, ...]:
            return tuple(row[columns[name]])

        self._seq += 1
        sample = m.ControllerSample(
            seq=self._seq,
            rig_time=self.cycles * self.period,
            iteration=c.plan.iteration if c.plan else -1,
            attempt=self._attempt,
            k=k,
            t=k * self.period,
            q=block("q"),
            qd=block("qd"),
            x=block("x"),
            xd=tuple(xd.tolist()),
            e=block("e"),
            ed=block("ed"),
            F=block("F"),
            tau=block("tau"),
            H=tuple(h.tolist()),
        )
        self._publish(None, None)  # an earlier one first (the order of the samples is the stream's)
        self._unsent_sample = sample

    def _publish(self, channel: ch.Channel | None, msg: msgspec.Struct | None) -> None:
        """Every message the controller publishes goes here: the trial's sample made last
        (_publish_sample) first, then this one (None: only that sample). A sample is made at
        once, from the cycle's row, and sent later: after the next cycle's SYNC, while the
        drives answer it (cycle_once), since its encoding and hand-over were a part of each
        lockstep cycle between the RPDOs and the next SYNC; or before whatever else is published
        first, so that every subscriber still sees the messages in the order they were made."""
        if (sample := self._unsent_sample) is not None:
            self._unsent_sample = None
            self.runtime.publish(ch.CONTROLLER_SAMPLE, sample)
        if channel is not None and msg is not None:
            self.runtime.publish(channel, msg)

    def _event(self, level: str, text: str, later: bool = False) -> None:
        """later: told after the next cycle (one that must not wait for the telling)."""
        ev = m.ControllerEvent(rig_time=self.cycles * self.period, level=level, text=text)
        self.events.append(ev)
        self._told_later.append(ev)
        if not later:
            self._tell_waiting()

    def _tell_waiting(self) -> None:
        """Log and publish the events not yet told, in order."""
        for ev in self._told_later:
            (log.warning if ev.level != "info" else log.info)(ev.text)
            self._publish(ch.CONTROLLER_EVENT, ev)
        self._told_later.clear()

    # --- commands ---------------------------------------------------------------------

    def status(self) -> m.ControllerStatus:
        c = self.core
        plan = c.plan if c is not None else None
        foreign = self._fault_foreign if self._fault_ns else (0, 0)
        return m.ControllerStatus(
            rig_time=self.cycles * self.period,
            mode=c.mode.value if c else "not brought up",
            iteration=plan.iteration if plan else None,
            k=c.k if c else 0,
            samples=c.samples if c and self.configured else 0,
            settled=bool(c.settled) if c else False,
            q=tuple(c.q.tolist()) if c else self._no_motion,
            qd=tuple(c.qd.tolist()) if c else self._no_motion,
            abort_reason=c.abort_reason if c else None,
            cycles=self.cycles,
            clock=self.clock,
            joints=list(self.joint_names),
            nodes=list(self.nodes),
            axes=[AXES[int(a)] for a in self.kinematics.axes],
            memory_max=float(np.abs(c.H).max()) if c and self.configured else 0.0,
            fault=c.fault.value if c and c.fault else "",
            fault_ns=self._fault_ns,
            incidents=self._incidents(self._recent_late) if c and c.mode == Mode.STOPPED else [],
            foreign_recent=foreign[0],
            foreign_recent_cycles=foreign[1],
            boot_id=boot_id(),
            settings_read=self.realtime and all(g.read_again for g in self.guards),
            sync_counter=self.master.sync_counter,
        )

    def _incidents(self, late: deque[tuple[int, int]]) -> list[m.TimingIncident]:
        """Late wake-ups as incidents, each the machine's if the canary was late then too."""
        canary = self.runtime.canary
        return labelled("controller", late, canary.stretches() if canary is not None and late else [])

    def command(self, cmd: object, client: Client | None = None) -> m.ControllerReply:
        """Apply one command from `client` (None: no attachment); never raises (an error reply
        names the problem: a field out of bounds, a busy controller, a wrong mode)."""
        c = self.core
        try:
            if isinstance(cmd, bytes):
                cmd = m.decode_command(cmd, m.ControllerCommand)
            self.runtime.admit(client, cmd)
            if isinstance(cmd, m.Claim):
                assert client is not None
                self._event("info", f"owned by {client.who}")
            elif c is None:
                raise RefusedError("the controller has not brought the drives up")
            elif (apply := self._commands.get(type(cmd))) is not None:
                apply(c, cmd)
            return m.ControllerReply(ok=True, status=self.status())
        except RefusedError as exc:
            return m.ControllerReply(
                ok=False, error=str(exc), owner=owner_of(exc), status=self.status() if c else None
            )

    def _start(self, c: ControllerCore, cmd: m.StartIteration) -> None:
        if not self.configured:
            raise RefusedError("configure the trial (trajectory, duration) before starting an iteration")
        check_start(cmd, self.limits)
        if c.mode == Mode.STOPPED:
            raise RefusedError(f"the drives are stopped: {c.abort_reason}")
        plan = TrialPlan(cmd.iteration, cmd.kp, cmd.kd, cmd.alpha, cmd.lp, cmd.ld, cmd.lead)
        if not self.realtime:
            if cmd.at_sync:
                raise RefusedError(
                    f"at_sync {cmd.at_sync} refused: in lockstep no SYNC runs between trials, and a "
                    "trial starts at once"
                )
            self._settings_unchanged(c)
            self._begin(c, plan, cmd.attempt)
        elif cmd.at_sync:  # at that SYNC, for which the emulator's reset was armed first
            if c.mode != Mode.HOLD:
                raise RefusedError(f"a trial starts from hold; the controller is {c.mode.value}")
            if not all(g.read_again for g in self.guards):
                raise RefusedError(
                    "the drives' settings are not yet all read again since the last trial (status "
                    "settings_read): a start SYNCs ahead needs them read"
                )
            # Judged by the count of SYNCs sent, which never laps: a start named after a whole
            # counter cycle (a starved supervisor) is refused, not taken for the next one.
            if cmd.at_sync <= self.cycles:
                raise RefusedError(
                    f"a start at SYNC {cmd.at_sync} refused: that SYNC has passed (the controller "
                    f"has sent {self.cycles})"
                )
            if cmd.at_sync - self.cycles > sync.HORIZON:
                raise RefusedError(
                    f"a start at SYNC {cmd.at_sync} refused: more than {sync.HORIZON} SYNCs ahead of "
                    f"the last one sent ({self.cycles})"
                )
            self._pending_start = PendingStart(plan, cmd.attempt, cmd.at_sync)
        else:  # once the settings are read again, between cycles (_start_pending)
            self._pending_start = PendingStart(plan, cmd.attempt)

    def _abort(self, c: ControllerCore, cmd: m.Abort) -> None:
        reason = cmd.reason[:200]
        self._drop_pending(reason)
        self._finish(c.abort(reason))
        self._event("warning", f"abort: {reason}")

    def _reset_memory(self, c: ControllerCore, cmd: m.ResetMemory) -> None:
        if c.mode == Mode.TRIAL:
            raise RefusedError("cannot reset the learning memory during a trial")
        c.reset_memory()
        self._event("info", "learning memory reset by command")

    def _enable(self, c: ControllerCore, cmd: m.Enable) -> None:
        if c.mode == Mode.TRIAL:
            raise RefusedError("cannot enable during a trial")
        self._drop_pending("enabled again")
        c.enable()
        self._fault_ns = 0
        self._moving = True

    def _move(self, c: ControllerCore, cmd: m.MoveTo) -> None:
        check_move(cmd, self.limits)
        if (outside := c.supervision.outside(cmd.q)) is not None:
            raise RefusedError(f"move refused: {outside}")
        c.hold_at(cmd.q)
        self._moving = True

    def _begin(self, c: ControllerCore, plan: TrialPlan, attempt: int) -> None:
        c.start_trial(plan)
        self._start_timing(attempt)
        again = f", attempt {attempt + 1}" if attempt else ""
        # told after the trial's first cycle, not before its SYNC, which it would make late
        text = f"iteration {plan.iteration} started (K_p {plan.kp}, K_d {plan.kd}{again})"
        self._event("info", text, later=True)

    def _start_pending(self) -> None:
        """Realtime: a trial asked for starts at the cycle it was scheduled for (StartIteration.
        at_sync), or else once every drive setting was read again since the last trial (a read
        every few cycles while holding); if the drives stopped meanwhile, it ends at once as
        aborted, with their reason, so that its supervisor hears of it."""
        p = self._pending_start
        if p is None or self.core is None:
            return
        if p.first_cycle:
            if self.cycles + 1 < p.first_cycle:
                return
        elif not all(g.read_again for g in self.guards):
            return
        self._pending_start = None
        if p.first_cycle and self.cycles + 1 > p.first_cycle:
            self._end_unstarted(p.plan, p.attempt, f"its first SYNC ({p.first_cycle}) passed before it began")
        elif self.core.mode == Mode.HOLD:
            self._begin(self.core, p.plan, p.attempt)
            self._exact_first = bool(p.first_cycle)
        else:
            why = self.core.abort_reason or f"the drives are {self.core.mode.value}"
            self._end_unstarted(p.plan, p.attempt, why)

    def _drop_pending(self, why: str) -> None:
        if (p := self._pending_start) is not None:
            self._pending_start = None
            self._end_unstarted(p.plan, p.attempt, why)

    def _end_unstarted(self, plan: TrialPlan, attempt: int, why: str) -> None:
        assert self.core is not None
        self.core.plan = plan
        self._start_timing(attempt)
        fault = self.core.fault or FaultKind.COMMAND
        self._finish(TrialResult(plan.iteration, 0, True, why, np.zeros(self.core.layout.metrics), fault))

    def _settings_unchanged(self, c: ControllerCore) -> None:
        """Lockstep, before a trial: the drives' settings as bring-up read them
        (rig.controller.settings), read now (no SYNC is waiting), else the drives stop and the
        start is refused naming what changed. Realtime reads them between trials (_start_pending)."""
        if not self.realtime:
            checks = [(b, n, w) for b, g in enumerate(self.guards) for n, w in g.settings.items]
            for b, n, w in checks:
                master = self.masters[b]
                guard = self.guards[b]
                try:
                    changed = guard.settings.compare(n, w, master.read(n, w.index, w.sub, w.dtype))
                except DriveError as exc:
                    changed = f"{exc} (reading its settings again)"
                if changed is not None and guard.bus:
                    changed = f"bus {guard.bus}: {changed}"
                for f in master.backlog:
                    self._receive(b, f)
                master.backlog.clear()
                found = self._found()
                changed = changed or (found[0] if found else None)
                if changed is not None:
                    self._finish(c.abort(changed, FaultKind.BUS))
                    self._event("error", f"abort: {changed}")
                    raise RefusedError(changed)

    def _configure(self, c: ControllerCore, cmd: m.Configure) -> None:
        """The trial's trajectory; the same one again changes nothing (the memory is kept),
        another resets the memory, and says so."""
        check_configure(cmd, self.limits)
        if cmd == self._trial_spec:
            return
        n = round(cmd.duration / self.period)
        if abs(n * self.period - cmd.duration) > 1e-9 * max(1.0, cmd.duration):
            raise RefusedError(f"duration {cmd.duration} s is not a whole number of {self.period} s periods")
        circle = Circle(cmd.center, cmd.radius, cmd.angular_frequency, cmd.phase, cmd.normal)
        xd, vd = on_axes(circle, list(self.kinematics.axes), cmd.orientation, np.arange(n + 1) * self.period)
        if not (np.all(np.isfinite(xd)) and np.all(np.isfinite(vd))):
            raise RefusedError("the trajectory is not finite everywhere")
        had_memory = self.configured and bool(np.any(c.H))
        c.set_trajectory(xd, vd, rotation_matrix(np.array(cmd.orientation)))
        self._trial_spec = cmd
        self.configured = True
        if had_memory:
            self._event("warning", "a new trajectory: the learning memory starts from zero")

    def _heartbeat(self) -> None:
        for master in self.masters:
            master.send_heartbeat()
        self._next_heartbeat = time.monotonic() + self.options.heartbeat_ms / 1000.0

    def _between_cycles(self) -> None:
        """Between cycles: commands, supervisor liveliness, heartbeat, status."""
        if self._told_later:
            self._tell_waiting()
        now = time.monotonic()
        if now >= self._next_heartbeat:
            self._heartbeat()
        supervisor_gone = self.runtime.serve(self.command)
        self._start_pending()
        c = self.core
        driving = c is not None and c.mode in (Mode.TRIAL, Mode.HOLD, Mode.ENABLING)
        if supervisor_gone and self.options.require_supervisor and c is not None and driving:
            self._finish(c.abort("supervisor lost: stopping the drives"))
            self._event("error", "supervisor lost: quick stop")
        if self.runtime.status_due(now):
            self._publish(ch.CONTROLLER_STATUS, self.status())

    # --- the cycle ----------------------------------------------------------------------

    def _collect(self, deadline_ns: int) -> int:
        """This cycle's TPDOs into the inbox, until all arrived or the deadline; the time the
        last one came (0: none). A long wait (lockstep, a slow machine) keeps the master's
        heartbeat going meanwhile."""
        last_ns = 0
        busset = self.busset
        recv = busset.recv_frame
        while not self.inbox.complete:
            # past the deadline, what already waits in the socket still counts: a stall of this
            # process is not a drive's TPDO missing
            left = max((deadline_ns - time.perf_counter_ns()) / NS, 0.0)
            beat = self._next_heartbeat - time.monotonic()
            f = recv(min(left, max(beat, 0.0)))
            if f is None:
                if beat < left:
                    self._heartbeat()
                    continue
                break
            tpdo = self._receive(busset.index, f)
            # the rest of its datagram (the drives' answers come together), with no clock read
            while not self.inbox.complete and (f := busset.next_in_hand()) is not None:
                tpdo = self._receive(busset.index, f) or tpdo
            if tpdo:
                last_ns = time.perf_counter_ns()
        return last_ns

    def _drain(self) -> None:
        """Frames received since the last look, supervised and sorted (late TPDOs are of no use:
        the next cycle's start drops them)."""
        busset = self.busset
        while (f := busset.recv_frame(0.0)) is not None:
            self._receive(busset.index, f)

    def _settings_answers(self) -> None:
        if not self.inbox.sdo_waiting:
            return
        for b, guard in enumerate(self.guards):
            for node, data in self.inbox.take_sdo_answers(b):
                if (event := guard.settings_answer(node, data)) is not None:
                    self._event("error", event)

    def _ask_settings(self) -> None:
        """Realtime, between trials: the next read of the drives' settings on each bus, with
        the RPDOs."""
        for guard, master in zip(self.guards, self.masters, strict=True):
            if (req := guard.settings_request(self.cycles)) is not None:
                master.send(req)

    def _watch_idle(self) -> None:
        """Lockstep between cycles: the bus supervised all the same; a violation stops the drives
        now, and EMCYs wait in the inbox for the next cycle."""
        self._drain()
        self._settings_answers()
        c = self.core
        found = self._found()
        if found and c is not None:
            reason = found[0]
            if c.mode in (Mode.HOLD, Mode.TRIAL, Mode.ENABLING):
                self._finish(c.abort(reason, FaultKind.BUS))
                self._event("error", f"abort: {reason}")

    def _start_timing(self, attempt: int) -> None:
        assert self.core is not None
        self._attempt = attempt
        self._timing = TrialTiming(self.core.samples, self.layout.names)
        self._late_limit = max(1, math.floor(self.core.samples * self.options.max_late))
        self._foreign_mark = self._foreign_total()
        # a fault at a trial's start may have its cause in the hold just before: those late
        # stretches are the trial's incidents too, should it stop (_finish)
        self._timing.late.extend(ended_within_lookback(self._recent_late, time.perf_counter_ns()))
        self._in_trial = True
        if (cn := self.runtime.canary) is not None:
            self._canary_mark = (cn.histogram(), cn.events())
        gc.disable()  # re-enabled when the trial ends: no collection in a trial

    def cycle_once(self, deadline_ns: int | None = None) -> CycleOutput:
        assert self.core is not None
        if self._sync_ahead_ns:  # this cycle's SYNC went with the last cycle's RPDOs
            t_sync, self._sync_ahead_ns = self._sync_ahead_ns, 0
        else:
            if self.realtime or not self._collected_all:
                # Late TPDOs are dropped before the SYNC (Inbox.new_cycle): a lockstep cycle whose
                # drives all answered owes none, and what else came since (EMCYs, heartbeats) is
                # read with this cycle's TPDOs, sorted the same, before the law runs.
                self._drain()
            t_sync = self._send_syncs()
        self._publish(None, None)  # the last cycle's sample, while the drives answer this SYNC
        self.inbox.new_cycle()
        self.cycles += 1
        realtime = self.realtime
        wait = round(self.period_ns * TPDO_WAIT_OF_PERIOD) if realtime else self.lockstep_tpdo_timeout_ns
        t_tpdo = self._collect(t_sync + wait)
        self._collected_all = self.inbox.complete
        self._settings_answers()
        if self._exact_first:
            self._exact_first = False
            if self.inbox.missed and self.core.mode == Mode.TRIAL:
                # A drive that did not answer its first SYNC leaves the sample its last value, not
                # the reset armed there, which may not even have taken effect (its SYNC lost):
                # ended before its first step, so nothing is learned from it.
                why = (
                    f"{m.NOT_EXACT}: {self.inbox.missed} drive(s) did not answer the trial's first SYNC "
                    f"({self.cycles})"
                )
                self._finish(self.core.abort(why, FaultKind.TIMING))
                self._event("error", f"abort: {why}")
        t0 = time.perf_counter_ns()
        out = self.core.cycle(self.inbox.feedback, self.inbox.take_emcys(), self._found())
        t1 = time.perf_counter_ns()
        # Lockstep, within a trial: the next cycle's SYNC goes with these RPDOs, and this cycle's
        # record and sample are made while the drives answer it. The drives see what they
        # would (the RPDOs, then the SYNC); a command between cycles acts a cycle later, as if
        # it had come a moment later.
        ahead = not realtime and out.finished is None and self.core.mode is Mode.TRIAL
        nodes, cws, pms = self.nodes, out.controlwords, out.permille
        if len(self.masters) == 1:
            self.master.send_rpdo1s(nodes, cws, pms, ahead)
            if ahead:
                self.guard.watch.sync_sent()
        else:
            for master, guard, on in zip(self.masters, self.guards, self._joints_on, strict=True):
                master.send_rpdo1s([nodes[j] for j in on], [cws[j] for j in on], [pms[j] for j in on], ahead)
                if ahead:
                    guard.watch.sync_sent()
        t2 = time.perf_counter_ns()
        if ahead:
            self._sync_ahead_ns = t2
        if realtime and self.core.mode == Mode.HOLD:
            self._ask_settings()
        error = None if deadline_ns is None else t_sync - deadline_ns
        if deadline_ns is not None and error is not None and error > INCIDENT_NS:
            # perf_counter is CLOCK_MONOTONIC on Linux: the canary's and the emulator's clock
            self._recent_late.append((deadline_ns, error))
            if self._in_trial:  # also the cycle that ends it: a stall is often what stops a trial
                self._timing.late.append((deadline_ns, error))
        if self.core.mode == Mode.STOPPED and not self._fault_ns:
            self._fault_ns = time.monotonic_ns()
            self._fault_foreign = self._foreign.over(self._foreign_total())
        if out.k is not None:
            self._timing.record(error, t1 - t0, t2 - t_tpdo if t_tpdo else 0, self.inbox.missed, t_sync)
            if len(self.masters) > 1:
                missed = [self.inbox.missed_on(b) for b in range(len(self.masters))]
                self._timing.record_buses(self._sync_at, deadline_ns, missed)
            if self.runtime.serving and self.options.publish_samples:
                self._publish_sample(out.k)
            if realtime and self.core.mode == Mode.TRIAL and self._timing.late_cycles > self._late_limit:
                self._late_stop()  # after its sample: the summary counts it
        for text in out.events:
            level = "error" if text.startswith("abort") else "warning" if "EMCY" in text else "info"
            self._event(level, text)
        if out.finished is not None:
            self._finish(out.finished)
        if self._moving and self.core.mode == Mode.HOLD and self.core.settled:
            self._moving = False
        self._foreign.cycle(self._foreign_total())
        return out

    def _send_syncs(self) -> int:
        """This cycle's SYNC on every bus; when it went (perf_counter ns)."""
        t_sync = time.perf_counter_ns()
        if len(self.masters) == 1:
            self.master.send_sync()
            self.guard.watch.sync_sent()
        else:
            sync_at = self._sync_at
            for b, (master, guard) in enumerate(zip(self.masters, self.guards, strict=True)):
                master.send_sync()  # one clock: every bus's SYNC now, back to back
                guard.watch.sync_sent()
                sync_at[b] = time.perf_counter_ns()
        return t_sync

    def _finish(self, r: TrialResult | None) -> None:
        if r is None or self.core is None or self.core.plan is None:
            return
        plan = self.core.plan
        self._in_trial = False
        gc.enable()
        for g in self.guards:
            g.trial_ended()
        foreign = self._foreign_total()
        if r.aborted and not self._fault_ns:
            self._fault_ns = time.monotonic_ns()
            self._fault_foreign = self._foreign.over(foreign)
        summary = m.IterationSummary(
            iteration=r.iteration,
            attempt=self._attempt,
            samples=r.samples,
            aborted=r.aborted,
            reason=r.reason,
            fault=r.fault.value if r.fault else "",
            fault_ns=self._fault_ns if r.aborted else 0,
            kp=plan.kp,
            kd=plan.kd,
            **metric_fields(self.core.layout, r.metrics),
            rig_time=self.cycles * self.period,
            clock=self.clock,
            timing=self._timing.stats(
                self.runtime.scheduling,
                self.runtime.canary,
                self._canary_mark,
                foreign - self._foreign_mark,
                self._foreign.over(foreign),
            ),
        )
        self.summaries.append(summary)
        self._tell_waiting()  # a trial's events before its summary
        self._publish(ch.CONTROLLER_ITERATION, summary)

    def _active(self) -> bool:
        c = self.core
        return c is not None and (
            c.mode in (Mode.TRIAL, Mode.ENABLING) or (self._moving and c.mode == Mode.HOLD)
        )

    def run(self, stop: threading.Event) -> None:
        """Bring up, cycle until stopped, shut down in order (also on errors)."""
        with self.runtime.running():
            try:
                if self.realtime:
                    # first: locking memory and collecting take longer than the drives' heartbeat window
                    o = self.options
                    self.runtime.enter_realtime(o.rt_priority, o.cpu, o.canary)
                    self.configure_drives()
                    self._run_realtime(stop)
                else:
                    self.bring_up()
                    gc.collect()
                    gc.freeze()
                    self._run_lockstep(stop)
            finally:
                if self.core is not None:
                    self._finish(self.core.abort("controller stopping"))
                self._publish(None, None)  # a sample not yet sent
                self.shut_down()

    def _overran(self, deadline_ns: int, skipped: int) -> None:
        """The cycle of deadline_ns and what followed it overran whole periods (the process
        stopped, or starved, after its SYNC): skipped, visibly, and a late stretch from the next
        deadline, as a late wake-up is. The schedule starts again after it, so no later SYNC shows
        it late."""
        missed = deadline_ns + self.period_ns
        late = time.perf_counter_ns() - missed
        if late > INCIDENT_NS:
            self._recent_late.append((missed, late))
        if self.core is not None and self.core.mode == Mode.TRIAL:
            self._timing.skipped += skipped
            if late > INCIDENT_NS:
                self._timing.late.append((missed, late))

    def _late_stop(self) -> None:
        """A realtime trial whose cycles came late too often ends as a timing fault, retried
        like a lost TPDO: nothing is learned from samples taken at other times than the law's."""
        assert self.core is not None
        t = self._timing
        why = (
            f"{m.LATE_CYCLES}: {t.late_cycles} of the trial's first {t.n + t.skipped} periods late "
            f"by over {LATE_NS / 1e6:.1f} ms or overrun (at most {self._late_limit} may be: "
            f"{self.options.max_late:.1%} of its {self.core.samples} samples)"
        )
        self._finish(self.core.abort(why, FaultKind.TIMING))
        self._event("error", f"abort: {why}")

    def _filtered(self) -> int:
        """Frames the buses' own filters dropped (rig.drive.transport.LoopbackBus.filtered):
        COB-IDs the rig does not use, which reach the bus watch only where nothing filters."""
        return sum(getattr(b, "filtered", 0) for b in self.busset.buses)

    def _foreign_total(self) -> int:
        """Frames of COB-IDs the rig does not use since the start, on every bus."""
        return sum(g.watch.foreign for g in self.guards) + self._filtered()

    def step_lockstep(self) -> bool:
        """One lockstep step: a cycle if there is work, then the services. True if a cycle ran."""
        ran = self._active()
        if ran:
            self.cycle_once()
        else:
            # a SYNC sent ahead whose cycle does not come (a command stopped the trial): its
            # TPDOs are read and supervised as any frame between cycles
            self._sync_ahead_ns = 0
            if self.core is not None:
                self._watch_idle()
        self._between_cycles()
        return ran

    def _run_lockstep(self, stop: threading.Event) -> None:
        while not stop.is_set():
            if not self.step_lockstep():
                time.sleep(IDLE_POLL)

    def _run_realtime(self, stop: threading.Event) -> None:
        """Cycles on the wall clock; the drives are enabled in the first ones (bring-up)."""
        clock = Deadlines(self.period_ns, round(self.options.spin_us * 1000))
        enable_by = time.monotonic() + self.options.enable_timeout
        bringing_up = True
        while not stop.is_set():
            # frames that came since the last cycle (heartbeats, late answers) handled in the
            # spin before the deadline, not between it and the SYNC
            deadline = clock.wait(self._drain)
            self.cycle_once(deadline_ns=deadline)
            if bringing_up:
                bringing_up = not self._enabled(enable_by)
            self._between_cycles()
            skipped = clock.advance()
            if skipped:
                self._overran(deadline, skipped)

    def start(self) -> tuple[threading.Thread, threading.Event]:
        return start_thread(self.run, "controller")
