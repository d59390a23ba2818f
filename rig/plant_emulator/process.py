"""`rig emulator`: the plant emulator process (the core wired to CAN, Zenoh and a clock).

One thread runs the bus: it receives a frame, hands it to the core, sends what
the core answers, and between frames runs the drives' timers and the Zenoh
commands (polled from a channel, never answered on Zenoh's own threads).
Ground truth and status leave it encoded, through rig.runtime's publisher
process, off the path between SYNC and TPDO.

How the loop kept time since the last reset (a trial's) is rig.plant_emulator.timing's.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Mapping
from concurrent.futures import Future
from dataclasses import dataclass

import can
import numpy as np
import zenoh

from rig import channels as ch
from rig import messages as m
from rig.arm.model import ArmModel, arm_model
from rig.config import Scenario
from rig.control.trace import warm_up
from rig.drive.busset import BusSet, ordered_buses
from rig.drive.busset import heard as frames_heard
from rig.drive.buswatch import DrivesPresent
from rig.drive.frame import SYNC, Frame
from rig.drive.transport import frame_sender
from rig.errors import BusError, RefusedError
from rig.plant_emulator.core import EmulatorConfig, FaultInjection, PlantEmulator
from rig.plant_emulator.options import EmulatorOptions
from rig.plant_emulator.timing import STATUS_WINDOW, LoopTiming, arrival
from rig.runtime.ownership import Client, owner_of
from rig.runtime.process import ProcessRuntime, start_thread
from rig.scenario import bus_kind, conditions, drive_settings, initial_state
from rig.vocabulary import Clock, Timing
from rig.zenoh_session import Keys

log = logging.getLogger("rig.emulator")
#: the bus loop wakes at least this often (its receive timeout)
STEP_TIMEOUT = 0.0005
#: how often the drives' timers run (heartbeat, SYNC and master-heartbeat supervision), s
TICK_EVERY = 0.0005
#: how often commands are served between frames, s
SERVE_EVERY = 0.002
#: the heaviest payload a command may set, kg
MAX_PAYLOAD = 1000.0


def emulator_config(
    scenario: Scenario, arm: ArmModel, clock: Clock, timing: Timing, node_ids: tuple[int, ...] | None = None
) -> EmulatorConfig:
    """arm: the scenario's (rig.arm.model.arm_model); node_ids: the drives' (default: the
    scenario's joints'), on the buses the joints name."""
    s = scenario.sim
    layout = scenario.bus_layout(node_ids)
    return EmulatorConfig(
        node_ids=layout.nodes,
        buses=layout.joint_bus if layout.count > 1 else (),
        bus_names=layout.names,
        kinematics=arm.kinematics,
        period=s.period,
        substeps=s.substeps,
        rk4=s.integrator == "rk4",
        clock=clock,
        timing=timing,
        drives=drive_settings(scenario, s.period),
    )


@dataclass
class Conditions:
    payload: float
    disturbance: bool
    friction: bool


class EmulatorProcess:
    def __init__(
        self,
        scenario: Scenario,
        bus: can.BusABC | Mapping[str, can.BusABC],
        options: EmulatorOptions | None = None,
        *,
        session: zenoh.Session | None = None,
        keys: Keys | None = None,
        telemetry_connect: list[str] | None = None,
    ) -> None:
        """telemetry_connect: Zenoh endpoints for the process that publishes the telemetry
        (rig.runtime.telemetry); None publishes from a thread on `session` (one-process use).
        bus: the drives' bus, or each bus the joints name by its name."""
        o = self.options = options or EmulatorOptions()
        self.scenario = scenario
        self.layout = scenario.bus_layout(o.nodes)
        self.buses = ordered_buses(bus, self.layout.names)
        #: the first bus (one-bus rigs: the bus)
        self.bus = self.buses[0]
        self.busset = BusSet(self.buses)
        #: the drives' frames as the scenario's bus carries them (classical or CAN FD; every bus
        #: has the one [bus] section's rates)
        self.frame_format = bus_kind(scenario).frame_format
        #: what sends the drives' frames onto each bus, in that format
        self._senders = tuple(frame_sender(b, self.frame_format) for b in self.buses)
        self.conditions = Conditions(*conditions(scenario, scenario.first_iteration))
        # built once: a command between trials runs on the bus loop's thread, where building the
        # arm again (a URDF read, in milliseconds) would hold up the drives' answers
        self.arm = arm_model(scenario)
        self.core = PlantEmulator(
            emulator_config(scenario, self.arm, Clock(o.clock), Timing(o.timing), o.nodes),
            self.arm.plant(**vars(self.conditions)),
            initial_state(scenario),
        )
        self.frames_in = 0
        self.frames_out = 0
        self.truth_every = o.truth_every
        self.runtime = ProcessRuntime("emulator", session, keys or Keys(), telemetry_connect)
        self.timing = LoopTiming()
        self._last_step_ns = 0
        #: the last frame's arrival (timing.arrival): the plant's time never runs back
        self._arrived = 0.0
        #: the receive timestamp of the last frame's datagram (wall clock, s; None: not known)
        self._received: float | None = None
        self._seq = 0
        self._next_tick = self._next_query = 0.0
        #: commands from other threads of this process, run on the bus loop's thread
        self._local: queue.SimpleQueue[tuple[bytes, Future[m.EmulatorReply]]] = queue.SimpleQueue()
        self._running = False
        #: a reset is armed (Reset.at_sync): the loop's timing restarts at the SYNC it takes effect at
        self._arming = False
        warm_up(self.core.config.kinematics, self.core.plant)

    # --- commands and status -------------------------------------------------

    def status(self, newest: int | None = None) -> m.EmulatorStatus:
        """newest: the loop's percentiles over at most this many of the newest SYNCs."""
        c = self.core
        sent = sum((d.emcy_sent for d in c.drives), Counter())
        return m.EmulatorStatus(
            rig_time=c.rig_time,
            clock=c.config.clock.value,
            timing=c.config.timing.value,
            t=c.t,
            k=c.k,
            syncs=c.syncs,
            payload=self.conditions.payload,
            disturbance=self.conditions.disturbance,
            friction=self.conditions.friction,
            drives=[
                m.DriveStatus(
                    node_id=d.node_id,
                    nmt=d.nmt_state.name.lower(),
                    power=d.psm.state.value,
                    fault=d.fault_reason,
                    target_permille=d.target_permille,
                    active_permille=d.active_permille,
                )
                for d in c.drives
            ],
            rejected=[m.Tally(name=k, count=v) for k, v in sorted(self.counters().items())],
            emcy=[m.Tally(name=f"0x{code:04X}", count=n) for code, n in sorted(sent.items())],
            frames_in=self.frames_in,
            frames_out=self.frames_out,
            loop_timing=self.loop_timing(newest),
            reset_armed=c.reset_armed,
            reset_at=c.reset_at,
            reset_missed=c.reset_missed,
            sync_count=c.sync_count,
        )

    def counters(self) -> dict[str, int]:
        """Rejected frames by reason (the core's counters), with the frames the buses received
        that are not data frames in the base format (remote, error, extended), which never reach
        the core."""
        out = self.core.counters()
        if other := self.busset.other_frames:
            out["not_a_data_frame"] = out.get("not_a_data_frame", 0) + other
        return out

    def loop_timing(self, newest: int | None = None) -> m.EmulatorTiming:
        late_rpdo = sum(d.late_rpdo for d in self.core.drives)
        r = self.runtime
        return self.timing.summary(self.core.syncs, late_rpdo, r.scheduling, r.canary, newest)

    def request(self, payload: bytes, timeout: float = 10.0) -> m.EmulatorReply:
        """A command from another thread (one-process rigs, tests): it runs on the bus loop's
        thread between frames, as a Zenoh query would, or here if the loop is not running."""
        if not self._running:
            return self.command(payload)
        done: Future[m.EmulatorReply] = Future()
        self._local.put((payload, done))
        return done.result(timeout)

    def command(self, payload: bytes, client: Client | None = None) -> m.EmulatorReply:
        """Apply one command from `client` (on the bus loop's thread); never raises."""
        try:
            cmd = m.decode_command(payload, m.EmulatorCommand)
            self.runtime.admit(client, cmd)
            if isinstance(cmd, m.SetScenario):
                if cmd.payload is not None and not cmd.payload <= MAX_PAYLOAD:
                    raise RefusedError(f"payload {cmd.payload} kg is beyond the limit of {MAX_PAYLOAD:g} kg")
                c = self.conditions
                c.payload = c.payload if cmd.payload is None else cmd.payload
                c.disturbance = c.disturbance if cmd.disturbance is None else cmd.disturbance
                c.friction = c.friction if cmd.friction is None else cmd.friction
                self.core.set_plant(self.arm.plant(c.payload, c.disturbance, c.friction))
            elif isinstance(cmd, m.Reset):
                n = self.core.n
                qd = cmd.qd or (0.0,) * n
                if len(cmd.q) != n or len(qd) != n:
                    got = f"{len(cmd.q)} and {len(qd)}"
                    raise RefusedError(f"reset needs {n} joint positions and velocities, got {got}")
                state = np.array([*cmd.q, *qd])
                if cmd.at_sync:
                    # not drained first: a SYNC waiting in the socket is not answered yet, so it
                    # is one still to come, at which the reset can take effect
                    self.core.arm_reset(state, cmd.at_sync, cmd.arm_by)
                    self._arming = True
                else:
                    # Frames the controller sent before this reset was asked for may still wait
                    # in the socket (CAN and Zenoh are separate paths): handle them first, or a
                    # late RPDO would land after the reset and act in the new trial's first step.
                    self._drain()
                    self.core.reset(state, time.monotonic())
                    self._arming = False
                    self.timing.reset(self.core.syncs, self.runtime.canary, time.monotonic_ns())
            elif isinstance(cmd, m.CancelReset):
                self.core.cancel_reset()
                self._arming = False
            elif isinstance(cmd, m.InjectFaults):
                self.core.faults = FaultInjection(
                    cmd.drop_fraction,
                    cmd.delay_syncs,
                    cmd.corrupt,
                    cmd.silent,
                    cmd.seed,
                    cmd.silence_at,
                    cmd.silence_syncs,
                )
            return m.EmulatorReply(ok=True, status=self.status())
        except RefusedError as exc:
            return m.EmulatorReply(ok=False, error=str(exc), owner=owner_of(exc))

    def _serve_queries(self) -> None:
        while True:
            try:
                payload, done = self._local.get_nowait()
            except queue.Empty:
                break
            done.set_result(self.command(payload))
        self.runtime.serve(self.command)

    # --- the bus loop ---------------------------------------------------------

    def _send(self, frames: list[tuple[int, Frame]]) -> None:
        """Frames to send, each on its bus, in order (each bus's in one go where it can)."""
        if not frames:
            return
        if len(self.buses) == 1:
            self._send_on(0, [f for _, f in frames])
            return
        for b in range(len(self.buses)):
            if on := [f for k, f in frames if k == b]:
                self._send_on(b, on)

    def _send_on(self, b: int, frames: list[Frame]) -> None:
        try:
            self._senders[b](frames)
            self.frames_out += len(frames)
        except can.CanError as exc:
            self.core.rejected["send_failed"] += len(frames)
            where = f" on bus {self.layout.names[b]}" if self.layout.describe(b) else ""
            log.warning("CAN send failed%s: %s", where, exc)

    def _publish_truth(self) -> None:
        if not self.runtime.serving or self.core.syncs % self.truth_every:
            return
        t = self.core.truth()
        self._seq += 1
        c = self.conditions
        msg = m.EmulatorTruth(
            seq=self._seq,
            rig_time=self.core.rig_time,
            t=t.t,
            k=t.k,
            q=t.q,
            qd=t.qd,
            tau=t.tau,
            payload=c.payload,
            disturbance=c.disturbance,
            friction=c.friction,
        )
        self.runtime.publish(ch.EMULATOR_TRUTH, msg)

    def _handle(self, b: int, frame: Frame, now: float, wall: float) -> None:
        """One frame of bus b, the one the bus set received last, in hand at `now` (monotonic)
        and `wall` (wall clock, read together): the core takes it at its arrival (timing.arrival,
        by the bus set's receive timestamp)."""
        self._received = self.busset.received_at()
        self._arrived = arrival(self._received, wall, now, self._arrived)
        self._take(b, frame, wall)

    def _take(self, b: int, frame: Frame, wall: float) -> None:
        """A frame that arrived at self._arrived, of a datagram received at self._received (the
        rest of a datagram arrived with its first frame), in hand at `wall`."""
        self.frames_in += 1
        now = self._arrived
        if frame.can_id != SYNC:
            try:
                self._send(self.core.receive(b, frame, now))
            except Exception:  # a bug must not stop the drives' bus: count, log, go on
                self._internal_error(frame)
            return
        clock = time.perf_counter_ns
        t0 = clock()
        try:
            # first on its own, so that the SYNC's answer is timed apart from the physics
            if self.core.sync_due(b):
                self.core.follow_wall_clock(now)
            t1 = clock()
            answer = self.core.receive(b, frame, now)
            t2 = clock()
            self._send(answer)
        except Exception:  # a bug must not stop the drives' bus: count, log, go on
            self._internal_error(frame)
            t1 = t2 = t0
        answered, t3 = time.time(), clock()
        if self._arming and not self.core.reset_armed:  # it took effect (or missed) at this SYNC
            self._arming = False
            self.timing.reset(self.core.syncs - 1, self.runtime.canary, time.monotonic_ns())
        self.timing.sync(self._received or wall, wall, answered, (t1 - t0, t2 - t1, t3 - t2))
        self._publish_truth()
        try:
            self.core.step_ahead()  # the next SYNC's physics, while the master computes
        except Exception:
            self._internal_error(frame)

    def _internal_error(self, frame: Frame) -> None:
        self.core.rejected["internal_error"] += 1
        log.exception("emulator core failed on frame %03X %s", frame.can_id, frame.data.hex())

    def _drain(self) -> None:
        """Handle every frame already received."""
        busset = self.busset
        while (frame := busset.recv_frame(0.0)) is not None:
            self._handle(busset.index, frame, time.monotonic(), time.time())

    def step(self, timeout: float = STEP_TIMEOUT) -> bool:
        """Receive and handle at most one frame, then run timers; True if a frame came."""
        busset = self.busset
        frame = busset.recv_frame(timeout)
        wall = time.time()
        now_ns = time.monotonic_ns()
        if self._last_step_ns:
            self.timing.stretch(self._last_step_ns, now_ns - self._last_step_ns - round(timeout * 1e9))
        now = now_ns / 1e9
        if frame is not None:
            self._handle(busset.index, frame, now, wall)
            while (more := busset.next_in_hand()) is not None:  # the rest of its datagram
                self._take(busset.index, more, time.time())
        if now >= self._next_tick:
            # Frames queued first, then the timers: after a stall of this loop a SYNC may wait
            # behind an RPDO, and the SYNC-loss check must not run before it is seen. Only here:
            # a look at an empty socket after every frame costs each lockstep cycle 5-10 us.
            self._drain()
            self._send(self.core.tick_buses(now))
            self._next_tick = now + TICK_EVERY
        # a stall inside the step (the process stopped or starved while handling frames) is a
        # stretch the loop did not run too; counted before any status is served
        self.timing.stretch(now_ns, time.monotonic_ns() - now_ns)
        if now >= self._next_query:
            self._serve_queries()
            self._next_query = now + SERVE_EVERY
        if self.runtime.status_due(now):
            self.runtime.publish(ch.EMULATOR_STATUS, self.status(STATUS_WINDOW))
        self._last_step_ns = time.monotonic_ns()
        return frame is not None

    def run(self, stop: threading.Event) -> None:
        """Listen, boot the drives, run the bus until stopped."""
        with self.runtime.running():
            o = self.options
            if o.rt_priority > 0 and o.clock == Clock.REALTIME:
                self.runtime.enter_realtime(o.rt_priority, o.cpu)
            self._running = True
            try:
                self._listen(o.listen_first)
                self._send(self.core.boot_on_buses(time.monotonic()))
                while not stop.is_set():
                    self.step()
            finally:
                self._running = False
            self._serve_queries()  # answer what was asked while stopping

    def _listen(self, seconds: float) -> None:
        """Before booting: BusError if drives with these node ids already answer on a bus."""
        lay = self.layout
        present = [DrivesPresent(lay.nodes_on(b)) for b in range(lay.count)]
        for b, f in frames_heard(self.busset, seconds):
            present[b].frame(f)
        for b, p in enumerate(present):
            if p.heard():
                ids = ", ".join(f"0x{c:03X}" for c in p.heard())
                where = getattr(self.buses[b], "channel_info", "the bus")
                if lay.describe(b):
                    where = f"{lay.describe(b)} ({where})"
                nodes = ", ".join(map(str, lay.nodes_on(b)))
                raise BusError(
                    f"drives with node ids {nodes} already answer on {where} ({ids}): "
                    "another emulator or real drives are there"
                )

    def start(self) -> tuple[threading.Thread, threading.Event]:
        """Run in a background thread (tests, one-process rigs)."""
        self._running = True  # requests queue for the loop from now on
        return start_thread(self.run, "emulator")
