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
  the supervisor put the arm.
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import threading
import time
from collections import deque

import can
import msgspec
import numpy as np
import zenoh
from can.typechecking import CanFilter

from rig import messages as m
from rig.control.trace import (
    E1,
    E2,
    ED1,
    ED2,
    F1,
    F2,
    Q1,
    Q2,
    QD1,
    QD2,
    T1,
    T2,
    X1,
    X2,
    metric_pairs,
    warm_up,
)
from rig.control.trajectory import Circle
from rig.controller import bringup
from rig.controller.core import (
    ControllerCore,
    CycleOutput,
    DriveInfo,
    Feedback,
    HoldGains,
    Mode,
    Supervision,
    TrialPlan,
    TrialResult,
)
from rig.drive import emcy, pdo
from rig.drive.frame import EMCY, HEARTBEAT, SDO_TX, TPDO1, TPDO2
from rig.drive.mapping import JointSettings
from rig.drive.master import Master, to_frame
from rig.runtime import canary as canaries
from rig.runtime.incidents import INCIDENT_NS, labelled
from rig.runtime.realtime import Deadlines, Realtime, boot_id, quantile_us
from rig.runtime.service import Service
from rig.zenoh_session import Keys

log = logging.getLogger("rig.controller")
NS = 1_000_000_000
LATE_NS = 500_000
RECENT_LATE = 16
#: a missed TPDO is the machine's when its canary woke late within this of the SYNC
MISS_NEAR_NS = 1_000_000


class TrialTiming:
    """One trial's cycle times, in arrays allocated before it starts (nothing allocates on the
    cycle path but the rare incident)."""

    def __init__(self, capacity: int = 1) -> None:
        self.n = 0
        self.period_error = np.zeros(capacity, dtype=np.int64)
        self.compute = np.zeros(capacity, dtype=np.int64)
        self.tpdo_to_rpdo = np.zeros(capacity, dtype=np.int64)
        self.missed = 0
        self.skipped = 0  # whole periods overrun (each a late cycle)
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
        self.compute[i] = compute
        self.tpdo_to_rpdo[i] = tpdo_to_rpdo
        if missed:
            self.missed += missed
            self.misses.append((sync_ns, missed))
        self.n = i + 1

    def stats(
        self, scheduling: str, canary: canaries.Canary | None, since: tuple[list[int], int]
    ) -> m.TimingStats:
        n = self.n

        def pct(v: np.ndarray, p: float) -> float:
            return quantile_us(v[:n], p)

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
        late_cycles = int(np.count_nonzero(self.period_error[:n] > LATE_NS)) + self.skipped
        return m.TimingStats(
            cycles=n,
            period_error_p50=pct(self.period_error, 50),
            period_error_p99=pct(self.period_error, 99),
            period_error_max=float(self.period_error[:n].max()) / 1000.0 if n else 0.0,
            late_cycles=late_cycles,
            compute_p50=pct(self.compute, 50),
            compute_p99=pct(self.compute, 99),
            tpdo_to_rpdo_p50=pct(self.tpdo_to_rpdo, 50),
            tpdo_to_rpdo_p99=pct(self.tpdo_to_rpdo, 99),
            missed_tpdo=self.missed,
            missed_tpdo_in_stalls=in_stalls,
            scheduling=scheduling,
            canary_p99=p99,
            canary_max=worst,
            incidents=labelled("controller", self.late, stalls),
            boot_id=boot_id(),
        )  # fmt: skip


def controller_filters(nodes: tuple[int, ...]) -> list[CanFilter]:
    """What the master consumes: each drive's TPDOs, EMCY, SDO answers and heartbeat.
    On SocketCAN these become kernel filters; elsewhere python-can filters in software."""
    ids = [base + n for n in nodes for base in (TPDO1, TPDO2, EMCY, SDO_TX, HEARTBEAT)]
    return [CanFilter(can_id=i, can_mask=0x7FF, extended=False) for i in ids]


class ControllerProcess:
    def __init__(
        self,
        bus: can.BusABC,
        nodes: tuple[int, int] = (1, 2),
        link_lengths: tuple[float, float] = (1.0, 1.0),
        period: float = 0.001,
        clock: str = "lockstep",
        session: zenoh.Session | None = None,
        keys: Keys | None = None,
        heartbeat_ms: int = 100,
        consumer_heartbeat_ms: int = 500,
        supervision: Supervision | None = None,
        hold: HoldGains | None = None,
        reset_faults: bool = False,
        require_supervisor: bool = True,
        publish_samples: bool = True,
        rt_priority: int = 80,
        lockstep_tpdo_timeout: float = 0.05,
        wait_for_drives: float = 0.0,
        enable_timeout: float = 2.0,
        spin_us: float = 0.0,
        canary: bool = True,
        cpu: int = -1,
        telemetry_connect: list[str] | None = None,
        lockstep_exact: bool = True,
        joints: tuple[JointSettings, JointSettings] | None = None,
    ) -> None:
        """lockstep_exact: in lockstep a missing TPDO stops a trial at once (an inexact trial is
        worse than one tried again); elsewhere, and between trials, max_missing applies.
        telemetry_connect: Zenoh endpoints for the process that publishes the telemetry
        (rig.runtime.telemetry); None publishes from a thread on `session` (one-process use)."""
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be 'lockstep' or 'realtime', got {clock!r}")
        bus.set_filters(controller_filters(nodes))
        self.master = Master(bus)
        self.nodes = nodes
        self.link_lengths = link_lengths
        self.period = period
        self.period_ns = round(period * NS)
        self.clock = clock
        self.keys = keys or Keys()
        self.heartbeat_ms = heartbeat_ms
        self.consumer_heartbeat_ms = consumer_heartbeat_ms
        self.supervision = supervision or Supervision()
        if clock == "lockstep" and lockstep_exact:
            # a TPDO held at its last value makes a lockstep trial inexact without a word (seen on
            # a loaded machine: 2 of 2001 late past the wait): stop it instead, to be tried again
            self.supervision = dataclasses.replace(self.supervision, max_missing_in_trial=0)
        self.hold = hold or HoldGains()
        self.reset_faults = reset_faults
        self.require_supervisor = require_supervisor
        self.publish_samples = publish_samples
        self.rt_priority = rt_priority
        self.lockstep_tpdo_timeout_ns = round(lockstep_tpdo_timeout * NS)
        self.wait_for_drives = wait_for_drives
        self.enable_timeout = enable_timeout
        #: each joint's configured mapping (gear, direction, offset), checked against the drives
        self.joints = joints
        self.spin_ns = round(spin_us * 1000)
        self.use_canary = canary
        self.telemetry_connect = telemetry_connect
        self.cpu = cpu
        self.realtime: Realtime | None = None
        self._canary_mark: tuple[list[int], int] = ([0] * canaries.HIST_BINS, 0)
        self._attempt = 0
        self._in_trial = False
        self._fault_ns = 0  # CLOCK_MONOTONIC of the last abort, until enabled again
        #: late wake-ups in any mode, the last few: what a stop outside a trial is judged by
        self._recent_late: deque[tuple[int, int]] = deque(maxlen=RECENT_LATE)
        self._session = session
        self.core: ControllerCore | None = None
        self.drives: tuple[DriveInfo, DriveInfo] | None = None
        self.cycles = 0
        self.configured = False
        self.scheduling = "lockstep (no deadlines)" if clock == "lockstep" else "not started"
        self._moving = False
        self._timing = TrialTiming()
        self._service: Service | None = None
        self._seq = 0
        self._next_heartbeat = 0.0
        self._supervisor_watch: zenoh.Subscriber | None = None
        self.summaries: list[m.IterationSummary] = []
        self.events: list[m.ControllerEvent] = []
        warm_up()

    # --- bring-up and shutdown ------------------------------------------------------

    def bring_up(self) -> tuple[DriveInfo, DriveInfo]:
        """Identify, configure, start and enable the drives (raises DriveError); lockstep cycles."""
        self.configure_drives()
        deadline = time.monotonic() + self.enable_timeout
        while not self._enabled(deadline):
            self.cycle_once()
        assert self.drives is not None
        return self.drives

    def configure_drives(self) -> None:
        """Identify and configure the drives over SDO and start them; cycles then enable them."""
        self.drives = bringup.bring_up(
            self.master, self.nodes, self.period, self.consumer_heartbeat_ms, self.reset_faults,
            self.wait_for_drives, self.joints,
        )  # fmt: skip
        placeholder = np.zeros((2, 2))
        self.core = ControllerCore(
            self.link_lengths, self.drives, placeholder, placeholder, self.supervision, self.hold, self.period
        )
        self.core.enable()

    def _enabled(self, deadline: float) -> bool:
        """While bringing up: True once the drives hold; raises DriveError if they will not."""
        c = self.core
        assert c is not None and self.drives is not None
        if c.mode == Mode.HOLD:
            self._event("info", f"drives {self.nodes} enabled: " + ", ".join(
                f"node {d.node_id} {d.increments_per_rev} inc/rev, rated {d.rated_torque:g} N m, "
                f"max {d.max_permille} per mille" for d in self.drives))  # fmt: skip
            return True
        if c.mode != Mode.ENABLING:
            raise bringup.DriveError(self.nodes[0], f"enabling failed: {c.abort_reason}")
        if time.monotonic() > deadline:
            raise bringup.DriveError(
                self.nodes[0], f"drives did not reach operation enabled within {self.enable_timeout:g} s"
            )
        return False

    def shut_down(self) -> None:
        bringup.shut_down(self.master, self.nodes)

    # --- Zenoh ----------------------------------------------------------------------

    def _open_zenoh(self) -> None:
        if self._session is None:
            return
        s, k = self._session, self.keys
        self._supervisor_watch = s.liveliness().declare_subscriber(
            k.alive("supervisor"), zenoh.handlers.FifoChannel(16), history=True
        )
        publishes = [k.controller_sample, k.controller_iteration, k.controller_event, k.controller_status]
        self._service = Service(s, k, "controller", k.controller_cmd, publishes, self.telemetry_connect)

    def _close_zenoh(self) -> None:
        if self._service is not None:
            if self._service.dropped:
                log.warning("telemetry: %d messages dropped (publisher behind)", self._service.dropped)
            self._service.close()
            self._service = None
        if self._supervisor_watch is not None:
            self._supervisor_watch.undeclare()
            self._supervisor_watch = None

    def _publish(self, key: str, msg: msgspec.Struct) -> None:
        if self._service is not None:
            self._service.put(key, msgspec.json.encode(msg))

    def _sample(self, seq: int, cycles: int, iteration: int, attempt: int, k: int, row: np.ndarray,
                h: np.ndarray, xd: np.ndarray) -> m.ControllerSample:  # fmt: skip
        def pair(a: int, b: int) -> tuple[float, float]:
            return float(row[a]), float(row[b])

        return m.ControllerSample(
            seq=seq, rig_time=cycles * self.period, iteration=iteration, attempt=attempt, k=k,
            t=k * self.period,
            q=pair(Q1, Q2), qd=pair(QD1, QD2), x=pair(X1, X2), xd=(float(xd[0]), float(xd[1])),
            e=pair(E1, E2), ed=pair(ED1, ED2), F=pair(F1, F2), tau=pair(T1, T2),
            H=(float(h[0]), float(h[1])),
        )  # fmt: skip

    def _event(self, level: str, text: str) -> None:
        ev = m.ControllerEvent(rig_time=self.cycles * self.period, level=level, text=text)
        self.events.append(ev)
        (log.warning if level != "info" else log.info)(text)
        self._publish(self.keys.controller_event, ev)

    # --- commands ---------------------------------------------------------------------

    def status(self) -> m.ControllerStatus:
        c = self.core
        plan = c.plan if c is not None else None
        return m.ControllerStatus(
            rig_time=self.cycles * self.period,
            mode=c.mode.value if c else "not brought up",
            iteration=plan.iteration if plan else None,
            k=c.k if c else 0,
            samples=c.samples if c and self.configured else 0,
            settled=bool(c.settled) if c else False,
            q=(float(c.q[0]), float(c.q[1])) if c else (0.0, 0.0),
            qd=(float(c.qd[0]), float(c.qd[1])) if c else (0.0, 0.0),
            abort_reason=c.abort_reason if c else None,
            cycles=self.cycles,
            clock=self.clock,
            nodes=self.nodes,
            memory_max=float(np.abs(c.H).max()) if c and self.configured else 0.0,
            fault=c.fault.value if c and c.fault else "",
            fault_ns=self._fault_ns,
            incidents=self._incidents(self._recent_late) if c and c.mode == Mode.STOPPED else [],
            boot_id=boot_id(),
        )

    def _incidents(self, late: deque[tuple[int, int]]) -> list[m.TimingIncident]:
        """Late wake-ups as incidents, each the machine's if the canary was late then too."""
        canary = self.realtime.canary if self.realtime is not None else None
        return labelled("controller", late, canary.stretches() if canary is not None and late else [])

    def command(self, cmd: object) -> m.ControllerReply:
        """Apply one command; never raises (an error reply names the problem)."""
        c = self.core
        try:
            if isinstance(cmd, bytes):
                cmd = m.decode_command(cmd, m.ControllerCommand)
            if c is None:
                raise ValueError("the controller has not brought the drives up")
            if isinstance(cmd, m.Configure):
                n = round(cmd.duration / self.period)
                if abs(n * self.period - cmd.duration) > 1e-9 * max(1.0, cmd.duration):
                    raise ValueError(
                        f"duration {cmd.duration} s is not a whole number of {self.period} s periods"
                    )
                circle = Circle(cmd.center, cmd.radius, cmd.angular_frequency, cmd.phase)
                xd, vd = circle.sample(np.arange(n + 1) * self.period)
                c.set_trajectory(xd, vd)
                self.configured = True
            elif isinstance(cmd, m.StartIteration):
                if not self.configured:
                    raise ValueError(
                        "configure the trial (trajectory, duration) before starting an iteration"
                    )
                c.start_trial(TrialPlan(cmd.iteration, cmd.kp, cmd.kd, cmd.alpha, cmd.lp, cmd.ld, cmd.lead))
                self._start_timing(cmd.attempt)
                again = f", attempt {cmd.attempt + 1}" if cmd.attempt else ""
                self._event("info", f"iteration {cmd.iteration} started (K_p {cmd.kp}, K_d {cmd.kd}{again})")
            elif isinstance(cmd, m.Abort):
                self._finish(c.abort(cmd.reason))
                self._event("warning", f"abort: {cmd.reason}")
            elif isinstance(cmd, m.ResetMemory):
                if c.mode == Mode.TRIAL:
                    raise ValueError("cannot reset the learning memory during a trial")
                c.reset_memory()
            elif isinstance(cmd, m.Enable):
                if c.mode == Mode.TRIAL:
                    raise ValueError("cannot enable during a trial")
                c.enable()
                self._fault_ns = 0
                self._moving = True
            elif isinstance(cmd, m.MoveTo):
                c.hold_at(cmd.q)
                self._moving = True
            return m.ControllerReply(ok=True, status=self.status())
        except ValueError as exc:
            return m.ControllerReply(ok=False, error=str(exc), status=self.status() if c else None)

    def _between_cycles(self) -> None:
        """Between cycles: commands, supervisor liveliness, heartbeat, status."""
        now = time.monotonic()
        if now >= self._next_heartbeat:
            self.master.send_heartbeat()
            self._next_heartbeat = now + self.heartbeat_ms / 1000.0
        if self._service is not None:
            self._service.serve(self.command)
        if self._supervisor_watch is not None:
            while (s := self._supervisor_watch.try_recv()) is not None:
                lost = s.kind == zenoh.SampleKind.DELETE and self.require_supervisor
                c = self.core
                if lost and c is not None and c.mode in (Mode.TRIAL, Mode.HOLD, Mode.ENABLING):
                    self._finish(c.abort("supervisor lost: stopping the drives"))
                    self._event("error", "supervisor lost: quick stop")
        if self._service is not None and self._service.status_due(now):
            self._publish(self.keys.controller_status, self.status())

    # --- the cycle ----------------------------------------------------------------------

    def _collect(self, deadline_ns: int) -> tuple[tuple[Feedback, Feedback], list[tuple[int, int]], int]:
        """This cycle's TPDOs (until all four arrived or the deadline), EMCYs, last TPDO time."""
        fb = (Feedback(), Feedback())
        index = {n: j for j, n in enumerate(self.nodes)}
        emcys: list[tuple[int, int]] = []
        need = 4
        last_ns = 0
        while need:
            left = (deadline_ns - time.perf_counter_ns()) / NS
            if left <= 0:
                break
            msg = self.master.bus.recv(left)
            if msg is None:
                break
            f = to_frame(msg)
            if f is None:
                continue
            code, node = f.can_id & 0x780, f.can_id & 0x7F
            j = index.get(node)
            if j is None or code == HEARTBEAT:
                continue
            if code == TPDO1 and len(f.data) == 8:
                if fb[j].statusword is None:
                    need -= 1
                fb[j].statusword, fb[j].position, fb[j].torque = pdo.decode_tpdo1(f.data)
                last_ns = time.perf_counter_ns()
            elif code == TPDO2 and len(f.data) == 4:
                if fb[j].velocity is None:
                    need -= 1
                (fb[j].velocity,) = pdo.decode_tpdo2(f.data)
                last_ns = time.perf_counter_ns()
            elif code == EMCY and len(f.data) == 8:
                emcys.append((node, emcy.decode(f.data).code))
        return fb, emcys, last_ns

    def _drain(self) -> list[tuple[int, int]]:
        """Frames left from earlier cycles: EMCYs kept, stale TPDOs counted."""
        emcys = []
        while (msg := self.master.bus.recv(0.0)) is not None:
            f = to_frame(msg)
            if (
                f is not None
                and f.can_id & 0x780 == EMCY
                and f.can_id & 0x7F in self.nodes
                and len(f.data) == 8
            ):
                emcys.append((f.can_id & 0x7F, emcy.decode(f.data).code))
        return emcys

    def _start_timing(self, attempt: int) -> None:
        assert self.core is not None
        self._attempt = attempt
        self._timing = TrialTiming(self.core.samples)
        self._in_trial = True
        if self.realtime is not None and self.realtime.canary is not None:
            cn = self.realtime.canary
            self._canary_mark = (cn.histogram(), cn.events())
        gc.disable()  # re-enabled when the trial ends: no collection in a trial

    def cycle_once(self, deadline_ns: int | None = None) -> CycleOutput:
        assert self.core is not None
        emcys = self._drain()
        t_sync = time.perf_counter_ns()
        self.master.send_sync()
        self.cycles += 1
        wait = self.period_ns * 8 // 10 if self.clock == "realtime" else self.lockstep_tpdo_timeout_ns
        fb, more, t_tpdo = self._collect(t_sync + wait)
        t0 = time.perf_counter_ns()
        out = self.core.cycle(fb, emcys + more)
        t1 = time.perf_counter_ns()
        commands = zip(self.nodes, out.controlwords, out.permille, strict=True)
        self.master.send_all([pdo.encode_rpdo1(n, cw, pm) for n, cw, pm in commands])
        t2 = time.perf_counter_ns()
        error = None if deadline_ns is None else t_sync - deadline_ns
        if deadline_ns is not None and error is not None and error > INCIDENT_NS:
            # perf_counter is CLOCK_MONOTONIC on Linux: the canary's and the emulator's clock
            self._recent_late.append((deadline_ns, error))
            if self._in_trial:  # also the cycle that ends it: a stall is often what stops a trial
                self._timing.late.append((deadline_ns, error))
        if self.core.mode == Mode.STOPPED and not self._fault_ns:
            self._fault_ns = time.monotonic_ns()
        if out.k is not None:
            tm = self._timing
            missed = (fb[0].statusword is None or fb[0].velocity is None) + (
                fb[1].statusword is None or fb[1].velocity is None
            )
            tm.record(error, t1 - t0, t2 - t_tpdo if t_tpdo else 0, missed, t_sync)
            if self._service is not None and self.publish_samples:
                c = self.core
                self._seq += 1
                iteration = c.plan.iteration if c.plan else -1
                sample = self._sample(self._seq, self.cycles, iteration, self._attempt, out.k,
                                      c.trace[out.k], c.H[out.k], c.xd[out.k])  # fmt: skip
                self._publish(self.keys.controller_sample, sample)
        for text in out.events:
            level = "error" if text.startswith("abort") else "warning" if "EMCY" in text else "info"
            self._event(level, text)
        if out.finished is not None:
            self._finish(out.finished)
        if self._moving and self.core.mode == Mode.HOLD and self.core.settled:
            self._moving = False
        return out

    def _finish(self, r: TrialResult | None) -> None:
        if r is None or self.core is None or self.core.plan is None:
            return
        plan = self.core.plan
        self._in_trial = False
        gc.enable()
        canary = self.realtime.canary if self.realtime is not None else None
        if r.aborted and not self._fault_ns:
            self._fault_ns = time.monotonic_ns()
        summary = m.IterationSummary(
            iteration=r.iteration, attempt=self._attempt, samples=r.samples, aborted=r.aborted,
            reason=r.reason, fault=r.fault.value if r.fault else "",
            fault_ns=self._fault_ns if r.aborted else 0,
            kp=plan.kp, kd=plan.kd, **metric_pairs(r.metrics),
            rig_time=self.cycles * self.period, clock=self.clock,
            timing=self._timing.stats(self.scheduling, canary, self._canary_mark),
        )  # fmt: skip
        self.summaries.append(summary)
        self._publish(self.keys.controller_iteration, summary)

    def _active(self) -> bool:
        c = self.core
        return c is not None and (
            c.mode in (Mode.TRIAL, Mode.ENABLING) or (self._moving and c.mode == Mode.HOLD)
        )

    def run(self, stop: threading.Event) -> None:
        """Bring up, cycle until stopped, shut down in order (also on errors)."""
        self._open_zenoh()
        try:
            if self.clock == "realtime":
                # first: locking memory and collecting take longer than the drives' heartbeat window
                self.realtime = Realtime.enter(self.rt_priority, cpu=self.cpu, canary=self.use_canary)
                self.scheduling = f"{self.realtime.scheduling}, {self.realtime.memory}"
                self.configure_drives()
                self._run_realtime(stop)
            else:
                self.bring_up()
                gc.collect()
                gc.freeze()
                self._run_lockstep(stop)
        finally:
            try:
                if self.core is not None:
                    self._finish(self.core.abort("controller stopping"))
                self.shut_down()
            finally:
                if self.realtime is not None:
                    self.realtime.close()
                self._close_zenoh()

    def step_lockstep(self) -> bool:
        """One lockstep step: a cycle if there is work, then the services. True if a cycle ran."""
        ran = self._active()
        if ran:
            self.cycle_once()
        self._between_cycles()
        return ran

    def _run_lockstep(self, stop: threading.Event) -> None:
        while not stop.is_set():
            if not self.step_lockstep():
                time.sleep(0.0005)

    def _run_realtime(self, stop: threading.Event) -> None:
        """Cycles on the wall clock; the drives are enabled in the first ones (bring-up)."""
        clock = Deadlines(self.period_ns, self.spin_ns)
        enable_by = time.monotonic() + self.enable_timeout
        bringing_up = True
        while not stop.is_set():
            deadline = clock.wait()
            self.cycle_once(deadline_ns=deadline)
            if bringing_up:
                bringing_up = not self._enabled(enable_by)
            self._between_cycles()
            skipped = clock.advance()
            if skipped and self.core is not None and self.core.mode == Mode.TRIAL:
                self._timing.skipped += skipped  # overran whole periods: skipped, visibly

    def start(self) -> tuple[threading.Thread, threading.Event]:
        stop = threading.Event()
        th = threading.Thread(target=self.run, args=(stop,), name="controller", daemon=True)
        th.start()
        return th, stop
