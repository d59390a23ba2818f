"""The plant emulator's pure core: n emulated CiA 402 drives and the arm behind them.

Frames in, frames out, with the time passed in; the process (`rig emulator`)
only wires this to a CAN bus, Zenoh and a clock.

Clock modes
- lockstep: each SYNC advances the physics by exactly one control period
  (deterministic, as fast as the master sends SYNC);
- realtime: the physics follows the wall clock passed in as `now`, in one integration step (of
  the scenario's substeps) over each stretch in which the drives' torques stay the same: from SYNC
  to SYNC, unless a drive's torque changes between (a fault, a disable). Frames and timers in
  between do not split it: with the paper's Euler step, a period integrated in pieces is another
  discretisation than lockstep's, and realtime would learn a different plant.

Actuation timing at SYNC k+1 (the physics step over [t_k, t_k+1)):
- cia402: step with the torque latched at SYNC k, then latch what arrived
  since; a torque sent after SYNC k acts from SYNC k+1 (one period of delay);
- ideal (lockstep only): latch what arrived since SYNC k, then step with it;
  the torque computed from the sample at t_k acts over [t_k, t_k+1) (delay 0).

A reset places the arm when commanded, or (armed) at the SYNC carrying a given counter,
before the drives sample it: in realtime SYNCs run between trials, and only a reset at the
trial's first SYNC gives that sample the start state, as lockstep's reset alone does.
"""

from __future__ import annotations

import random
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from rig.arm.kernels import physics_step
from rig.arm.kinematics import Kinematics, arm_buffers, no_posture, planar2_kinematics, workspace
from rig.drive import sync
from rig.drive.device import EmulatedDrive, JointSample, make_sample
from rig.drive.frame import (
    EMCY,
    HEARTBEAT,
    NMT,
    RPDO1,
    SDO_RX,
    SDO_TX,
    SYNC,
    TPDO1,
    TPDO2,
    Frame,
    function_code,
)
from rig.drive.od import DriveSettings
from rig.errors import RefusedError
from rig.vocabulary import Clock, Timing

#: realtime: beyond this many periods without a SYNC the drives' timers bring the plant up to the
#: clock (a stopped master), rather than the next SYNC in one long step
SYNCLESS_PERIODS = 2


@dataclass(frozen=True)
class EmulatorConfig:
    #: one drive per joint, in the arm's order
    node_ids: tuple[int, ...] = (1, 2)
    period: float = 0.001
    substeps: int = 1
    rk4: bool = True
    clock: Clock = Clock.LOCKSTEP
    timing: Timing = Timing.CIA402
    drives: tuple[DriveSettings, ...] = (DriveSettings(), DriveSettings())
    #: the arm behind the drives (default: the paper's)
    kinematics: Kinematics = field(default_factory=lambda: planar2_kinematics((1.0, 1.0)))
    #: each drive's bus, numbered from 0 (empty: all on one bus)
    buses: tuple[int, ...] = ()
    #: the buses' names, for what the emulator counts (empty: numbers)
    bus_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.timing == Timing.IDEAL and self.clock != Clock.LOCKSTEP:
            raise ValueError("actuation timing 'ideal' exists only with the lockstep clock")
        if self.buses and (
            len(self.buses) != len(self.node_ids) or set(self.buses) != set(range(self.bus_count))
        ):
            raise ValueError(f"each drive's bus, numbered 0.. without a gap, got {self.buses}")
        pairs = list(zip(self.drive_buses, self.node_ids, strict=True))
        if len(set(pairs)) != len(pairs):
            raise ValueError(f"the drives on one bus need distinct node ids, got {self.node_ids}")
        if not len(self.node_ids) == len(self.drives) == self.kinematics.n:
            raise ValueError(
                f"{len(self.node_ids)} node ids and {len(self.drives)} drive settings for an arm "
                f"of {self.kinematics.n} joints"
            )
        if self.period <= 0 or self.substeps < 1:
            raise ValueError(f"period must be > 0 and substeps >= 1, got {self.period}, {self.substeps}")

    @property
    def drive_buses(self) -> tuple[int, ...]:
        """Each drive's bus."""
        return self.buses or (0,) * len(self.node_ids)

    @property
    def bus_count(self) -> int:
        return max(self.buses, default=0) + 1


@dataclass
class FaultInjection:
    """What an emulator can do to its own traffic that real drives do by accident."""

    #: drop each TPDO with this probability (seeded: deterministic)
    drop_fraction: float = 0.0
    #: hold every TPDO back by this many SYNCs
    delay_syncs: int = 0
    #: corrupt the next N TPDOs (sent one byte short)
    corrupt: int = 0
    #: stop answering anything (no TPDO, SDO, heartbeat or EMCY); physics goes on
    silent: bool = False
    seed: int = 0
    #: silent for silence_syncs SYNCs from sample k = silence_at after the last reset (-1: never)
    silence_at: int = -1
    silence_syncs: int = 0
    _rng: random.Random = field(default_factory=random.Random, repr=False)

    def __post_init__(self) -> None:
        if not 0.0 <= self.drop_fraction <= 1.0:
            raise ValueError(f"drop_fraction must be in [0, 1], got {self.drop_fraction}")
        if self.delay_syncs < 0 or self.corrupt < 0:
            raise ValueError("delay_syncs and corrupt must be >= 0")
        self._rng.seed(self.seed)


@dataclass(frozen=True)
class Truth:
    """Ground truth at the last SYNC, for logging (what real drives cannot tell)."""

    t: float
    k: int
    q: tuple[float, ...]
    qd: tuple[float, ...]
    tau: tuple[float, ...]


class PlantEmulator:
    def __init__(self, config: EmulatorConfig, plant: np.ndarray, state: np.ndarray) -> None:
        self.config = config
        self.drives = [EmulatedDrive(n, s) for n, s in zip(config.node_ids, config.drives, strict=True)]
        #: each drive's bus, and each bus's drives by node id
        self.drive_bus = config.drive_buses
        self._by_bus: list[dict[int, EmulatedDrive]] = [{} for _ in range(config.bus_count)]
        for b, d in zip(self.drive_bus, self.drives, strict=True):
            self._by_bus[b][d.node_id] = d
        #: each bus's drives by the COB-ID of their RPDO1
        self._rpdo1_of = [{RPDO1 + n: d for n, d in on.items()} for on in self._by_bus]
        #: this cycle's SYNC on each bus (its data), until every bus has had one
        self._synced: list[bytes | None] = [None] * config.bus_count
        #: and each one's counter (_sync)
        self._sync_counters: list[int | None] = [None] * config.bus_count
        #: each drive with its joint and its bus, in the arm's order (a cycle's drives, where every
        #: bus had its SYNC)
        self._drives = tuple(
            (j, b, d) for j, (b, d) in enumerate(zip(self.drive_bus, self.drives, strict=True))
        )
        # read on every frame and SYNC: plain booleans, not enum members (about 90 ns a read)
        self._lockstep = config.clock == Clock.LOCKSTEP
        self._realtime = config.clock == Clock.REALTIME
        self._ideal_timing = config.timing == Timing.IDEAL
        self._cia402_timing = config.timing == Timing.CIA402
        if self._lockstep:
            # The master sets the pace and no plant time passes between SYNCs, so a pause is not
            # a loss (a supervisor may think for seconds between trials). A dead master is still
            # caught, on wall time, by the heartbeat consumer (0x1016).
            for d in self.drives:
                d.supervise_sync = False
        self.n = config.kinematics.n
        #: what the physics kernel takes each step (rig.arm.kernels.physics_step)
        self._arm_f, self._arm_i = arm_buffers(config.kinematics, no_posture(self.n))
        self._ws = workspace(self.n, config.kinematics.m)
        self._tau = np.zeros(self.n)
        self._braked: list[int] = []  # the joints their brakes hold (_torques)
        self._joint_of = {id(d): j for j, d in enumerate(self.drives)}
        self.plant = plant.astype(float).copy()
        self.state = state.astype(float).copy()
        self.rejected: Counter[str] = Counter()
        #: the next SYNC's physics step, computed ahead (step_ahead): what it is a function of,
        #: and the state it gives
        self._ahead: tuple[tuple[float, bytes, bytes, tuple[int, ...], bytes], np.ndarray] | None = None
        self.faults = FaultInjection()
        self._held: deque[tuple[int, list[tuple[int, Frame]]]] = deque()
        self.syncs = 0
        #: SYNCs since the start, those lost counted by the counter's step (sync.step): never
        #: fewer than the SYNCs sent meanwhile, the bound an armed reset's deadline needs. A lap of
        #: the counter lost whole would be missed, but the drives' SYNC-loss check stops them
        #: within a few periods, and the controller with them.
        self.sync_count = 0
        #: the counter the last cycle's SYNC carried (None: none yet, or one without)
        self._counter: int | None = None
        #: an armed reset: the state, the counter of its SYNC, and how many SYNCs ahead that
        #: was at the last SYNC (a SYNC passing it without stopping is seen by the count growing)
        self._armed: tuple[np.ndarray, int, int] | None = None
        #: the counter of the SYNC the last reset took effect at (0: when commanded), and why the
        #: last armed reset never did ("": it did)
        self.reset_at = 0
        self.reset_missed = ""
        self.reset(state)

    @property
    def rig_time(self) -> float:
        """SYNCs since boot x period: the rig's clock, as the controller counts it."""
        return self.syncs * self.config.period

    # --- set-up (the emulator's own interface) ----------------------------

    def reset(self, state: np.ndarray, now: float | None = None) -> None:
        """Place the arm exactly at state = [q, q'] with trial time 0 (an armed reset is dropped).

        Pending and active torques are cleared, so the trial starts as the
        offline simulator's does: no torque before the first command acts.
        """
        s = self._start_state(state)
        self._armed = None
        self.reset_at = 0
        self.reset_missed = ""
        self._synced = [None] * len(self._by_bus)
        self.faults.silence_at = -1  # a silence not yet reached belongs to the trial it was set for
        self._place(s, now)

    def arm_reset(self, state: np.ndarray, counter: int, arm_by: int) -> int:
        """Reset to state at the SYNC carrying `counter`, before its drives sample: that SYNC's
        TPDOs are the state, as the first SYNC after a lockstep reset's are. Returns how many SYNCs
        ahead it is. A reset armed before is replaced.

        RefusedError naming the cause where that SYNC cannot be told from one that has passed:
        the SYNC count has reached `arm_by` (its sender's bound on how many SYNCs may have come
        since it picked the SYNC, beyond which the counter may have lapped), the counter was the
        last SYNC's, or it is more than sync.HORIZON SYNCs ahead of it."""
        s = self._start_state(state)
        if not 1 <= counter <= sync.COUNTER_MAX:
            raise RefusedError(f"a reset at a SYNC needs its counter 1..{sync.COUNTER_MAX}, got {counter}")
        last = self.counter
        if last is None:
            raise RefusedError(
                f"a reset at SYNC {counter} refused: no SYNC with a counter has come yet to count from"
            )
        if self.sync_count >= arm_by:
            raise RefusedError(
                f"a reset at SYNC {counter} refused: armed too late to tell that SYNC from one a "
                f"counter cycle away (SYNC count {self.sync_count}, to be armed before {arm_by})"
            )
        n = sync.ahead(counter, last)
        if n == 0:
            raise RefusedError(
                f"a reset at SYNC {counter} refused: that SYNC has passed (it was the last one)"
            )
        if n > sync.HORIZON:
            raise RefusedError(
                f"a reset at SYNC {counter} refused: that SYNC has passed ({sync.COUNTER_MAX - n} "
                f"SYNCs before the last one, {last})"
            )
        self._armed = (s, counter, n)
        self.reset_at = 0
        self.reset_missed = ""
        self.faults.silence_at = -1  # a silence not yet reached belongs to the trial it was set for
        return n

    def cancel_reset(self) -> bool:
        """Drop the armed reset, if any (the start it was for was refused); whether one was."""
        armed, self._armed = self._armed is not None, None
        return armed

    @property
    def counter(self) -> int | None:
        """The counter the last SYNC carried (None: no SYNC yet, or one without a counter)."""
        return self._counter

    @property
    def reset_armed(self) -> int:
        """The counter of the SYNC an armed reset waits for (0: none armed)."""
        return self._armed[1] if self._armed is not None else 0

    def _start_state(self, state: np.ndarray) -> np.ndarray:
        s = np.asarray(state, dtype=float)
        if s.shape != (2 * self.n,) or not np.all(np.isfinite(s)):
            raise ValueError(f"reset needs {self.n} finite joint positions and velocities, got {state!r}")
        return s.copy()

    def _place(self, s: np.ndarray, now: float | None) -> None:
        self.state[:] = s
        self._ahead = None
        self.k = 0
        self.t = 0.0
        self._fresh = True
        self._wall: float | None = now
        for j, d in enumerate(self.drives):
            d.target_permille = d.active_permille = 0
            d.late_rpdo = 0
            d.observe(JointSample(float(s[j]), float(s[self.n + j])))  # 0x6064 reads true before any SYNC
        self._torques()  # what acts from here

    def set_plant(self, plant: np.ndarray) -> None:
        """New payload, friction or disturbance (a plant vector), from the next step on."""
        if plant.shape != self.plant.shape or not np.all(np.isfinite(plant)):
            raise ValueError("plant vector has the wrong shape or non-finite entries")
        self.plant[:] = plant
        self._ahead = None

    def boot(self, now: float) -> list[Frame]:
        """The drives' boot-up (one bus: boot_on_buses for several)."""
        return self._one_bus(self.boot_on_buses(now))

    def boot_on_buses(self, now: float) -> list[tuple[int, Frame]]:
        return [(b, f) for b, d in zip(self.drive_bus, self.drives, strict=True) for f in d.boot(now)]

    def _one_bus(self, tagged: list[tuple[int, Frame]]) -> list[Frame]:
        if len(self._by_bus) != 1:
            raise ValueError(f"the drives are on {len(self._by_bus)} buses: say which (receive, tick_buses)")
        return [f for _, f in tagged]

    # --- physics ----------------------------------------------------------

    def _torques(self) -> np.ndarray:
        """The torques the drives apply now; the joints their brakes hold into self._braked."""
        held = self._braked
        held.clear()
        for j, d in enumerate(self.drives):
            self._tau[j] = tau = d.applied_torque
            if tau == 0.0 and d.braked:
                held.append(j)
        return self._tau

    def _integrate(self, t: float, dt: float, substeps: int, state: np.ndarray | None = None) -> None:
        """The plant's state (default: self.state) over dt from t, in place, with the torques in
        self._tau and the joints in self._braked (_torques). A joint its brake holds stands
        still: with every joint held nothing moves; with some, the others move as computed and
        each held joint is put back where it stood (a projection, not the constrained dynamics:
        it lasts only while drives enable one after another, and never within a trial, which a
        drive leaving operation enabled stops)."""
        state = self.state if state is None else state
        held, n = self._braked, self.n
        if len(held) == n:
            state[n:] = 0.0
            return
        stood = [state[j] for j in held]
        arm, ws = (self._arm_f, self._arm_i), self._ws.buf
        physics_step(*arm, ws, self.plant, t, state, self._tau, dt, substeps, self.config.rk4)
        for j, q in zip(held, stood, strict=True):
            state[j], state[n + j] = q, 0.0

    def step_ahead(self) -> None:
        """Lockstep, CiA 402 timing, after a SYNC's answer: the next SYNC's physics step (with
        the torques latched at this one) computed now, while the master computes, so that the
        next answer does not wait for it. That SYNC takes it only if everything the step is a
        function of is bit for bit what it would have used (_advance_to): the time, the state,
        the torques, the brakes and the plant; a reset or a command between changes one."""
        if not (self._lockstep and self._cia402_timing) or self._fresh or self._ahead is not None:
            return  # (one step ahead: a bus's SYNC before the cycle's last finds it made)
        c = self.config
        t_k = self.k * c.period
        self._torques()
        key = self._step_key(t_k)
        state = self.state.copy()
        self._integrate(t_k, c.period, c.substeps, state)
        self._ahead = (key, state)

    def _step_key(self, t_k: float) -> tuple[float, bytes, bytes, tuple[int, ...], bytes]:
        """What the physics step from t_k is a function of, bit for bit: the time, the state, the
        torques and brakes in force (_torques) and the plant."""
        return (t_k, self.state.tobytes(), self._tau.tobytes(), tuple(self._braked), self.plant.tobytes())

    def follow_wall_clock(self, now: float) -> None:
        """Realtime: the plant integrated up to `now` in one step (of as many substeps as a
        period of that length has) with the torques that acted since it last was."""
        if not self._realtime:
            return
        if self._wall is None:
            self._wall = now
            return
        dt = now - self._wall
        if dt > 0:
            c = self.config
            self._integrate(self.t, dt, max(1, round(dt * c.substeps / c.period)))
            self.t += dt
            self._wall = now

    def _torques_changed(self, now: float, drives: list[EmulatedDrive] | None = None) -> None:
        """Realtime, after a frame or timer that may have changed these drives' torques (None:
        any drive's): a change acts from `now`, the stretch before integrated with the old ones."""
        tau, braked = self._tau, self._braked
        for d in self.drives if drives is None else drives:
            j = self._joint_of[id(d)]
            t = d.applied_torque
            if t != tau[j] or (t == 0.0 and d.braked) != (j in braked):
                self.follow_wall_clock(now)
                self._torques()
                return

    def truth(self) -> Truth:
        n = self.n
        return Truth(
            self.t,
            self.k,
            tuple(self.state[:n].tolist()),
            tuple(self.state[n:].tolist()),
            tuple(d.applied_torque for d in self.drives),
        )

    # --- frames -----------------------------------------------------------

    def handle(self, frame: Frame, now: float) -> list[Frame]:
        """One received frame of a rig of one bus; returns the frames to send."""
        return self._one_bus(self.receive(0, frame, now))

    def receive(self, bus: int, frame: Frame, now: float) -> list[tuple[int, Frame]]:
        """One frame received on this bus; returns the frames to send, each with its bus."""
        cid = frame.can_id
        if cid == SYNC:
            if self._realtime and self.sync_due(bus):
                self.follow_wall_clock(now)
            return self._filter(self._sync(bus, frame.data, now))
        drive = self._rpdo1_of[bus].get(cid)
        if drive is not None:  # every drive's, every cycle: found by its COB-ID at once
            got = drive.rpdo1(frame.data)
            if self._realtime:
                self._torques_changed(now, [drive])
            # (_filter of no frames does nothing the next frames' would not)
            return self._filter([(bus, f) for f in got]) if got else []
        on_bus = self._by_bus[bus]
        code, node = function_code(cid)
        if cid == NMT or (code == HEARTBEAT and node not in on_bus):
            out = [(bus, f) for d in on_bus.values() for f in d.receive(frame, now)]
            if self._realtime:
                self._torques_changed(now, list(on_bus.values()))
            return self._filter(out)
        drive = on_bus.get(node)
        if drive is not None and code in (RPDO1, SDO_RX):
            got = drive.rpdo1(frame.data) if code == RPDO1 else drive.receive(frame, now)
            if self._realtime:
                self._torques_changed(now, [drive])
            return self._filter([(bus, f) for f in got])
        if drive is None or code not in (TPDO1, TPDO2, SDO_TX, HEARTBEAT, EMCY):
            self.rejected["unknown_cob_id"] += 1
        return []

    def tick(self, now: float) -> list[Frame]:
        """Time-driven duties of the drives (heartbeat, supervision), of a rig of one bus."""
        return self._one_bus(self.tick_buses(now))

    def tick_buses(self, now: float) -> list[tuple[int, Frame]]:
        """Time-driven duties of the drives, each frame with its bus."""
        out = [(b, f) for b, d in zip(self.drive_bus, self.drives, strict=True) for f in d.tick(now)]
        if self._realtime:
            self._torques_changed(now)
            if self._wall is not None and now - self._wall > SYNCLESS_PERIODS * self.config.period:
                self.follow_wall_clock(now)  # no SYNC comes: the arm moves on all the same
        return self._filter(out)

    def sync_due(self, bus: int) -> bool:
        """Whether a SYNC on this bus runs the cycle: every other bus has had this cycle's, or
        this one had it already (_sync). Realtime integrates the period up to that SYNC alone."""
        synced = self._synced
        return synced[bus] is not None or all(d is not None for b, d in enumerate(synced) if b != bus)

    def _sync(self, bus: int, data: bytes, now: float) -> list[tuple[int, Frame]]:
        """A SYNC on one bus. The cycle (the physics step, then every drive's latch and sample)
        runs once this cycle's SYNC was seen on every bus: the master sends them back to back,
        each after that bus's RPDOs, so every drive's torque for the step has arrived by then,
        whichever bus the emulator happens to read first (docs/buses.md)."""
        try:
            counter = sync.decode(data)
        except ValueError:
            self.rejected["sync_malformed"] += 1  # and nothing moves: not a SYNC
            return []
        out: list[tuple[int, Frame]] = []
        if self._synced[bus] is not None:
            # a second SYNC here before another bus had the first: that bus lost it; the cycle
            # runs without it (its drives neither latch nor answer), then this SYNC starts the next
            self.rejected["sync_lost_on_another_bus"] += 1
            out += self._cycle(now)
        self._synced[bus] = data
        self._sync_counters[bus] = counter
        if None not in self._synced:
            out += self._cycle(now)
        return out

    def _cycle(self, now: float) -> list[tuple[int, Frame]]:
        c = self.config
        synced, self._synced = self._synced, [None] * len(self._by_bus)
        # each bus's SYNC decoded once for all its drives (_sync)
        counters = self._sync_counters
        drives = self._drives
        if None in synced:  # a bus lost this cycle's SYNC (_sync): its drives sit this one out
            drives = tuple(x for x in drives if synced[x[1]] is not None)
        out: list[tuple[int, Frame]] = []
        first = 0 if synced[0] is not None else next(b for b, x in enumerate(synced) if x is not None)
        counter = counters[first]
        self.sync_count += sync.step(counter, self._counter)
        if self._armed is not None:
            self._reach_armed(counter, now)
        self._counter = counter
        if self._lockstep:
            if not self._fresh:
                if self._ideal_timing:
                    for _, b, d in drives:
                        if got := d.latch():
                            out += [(b, f) for f in got]
                # t_k = k T exactly, as the offline simulator computes it
                self._advance_to(self.k * c.period)
                self.k += 1
                self.t = self.k * c.period
        elif not self._fresh:  # the first SYNC after a reset is sample 0, as in lockstep
            self.k += 1
        if self._cia402_timing:
            for _, b, d in drives:
                if got := d.latch():
                    out += [(b, f) for f in got]
        self._fresh = False
        self.syncs += 1
        state = self.state.tolist()  # Python floats: numpy's scalars are slower in per-drive code
        n = self.n
        for j, b, d in drives:
            out += [(b, f) for f in d.on_sync(counters[b], now, make_sample((state[j], state[n + j])))]
        if self._realtime:
            self._torques()  # the latched torques act from this SYNC (the plant is at it)
        return out

    def _reach_armed(self, counter: int | None, now: float) -> None:
        """A SYNC while a reset is armed: the reset takes effect if it is its SYNC; it is dropped,
        and why said, if the SYNCs went past its counter (its SYNC lost) or carry none."""
        assert self._armed is not None
        state, at, left = self._armed
        if counter == at:
            self._armed = None
            self.reset_at = at
            self._place(state, now)
            return
        n = sync.ahead(at, counter) if counter is not None else 0
        if counter is not None and 0 < n < left:
            self._armed = (state, at, n)
            return
        self._armed = None
        self.rejected["armed_reset_missed"] += 1
        came = f"went from {self.counter} to {counter}" if counter is not None else "came without a counter"
        self.reset_missed = (
            f"the reset armed for SYNC {at} did not take effect: its SYNC never came (the SYNCs {came})"
        )

    def _advance_to(self, t_k: float) -> None:
        c = self.config
        self._torques()
        ahead, self._ahead = self._ahead, None
        if ahead is not None:
            key, state = ahead
            if key == self._step_key(t_k):
                self.state[:] = state
                return
        self._integrate(t_k, c.period, c.substeps)

    # --- fault injection --------------------------------------------------

    def _filter(self, frames: list[tuple[int, Frame]]) -> list[tuple[int, Frame]]:
        f = self.faults
        if f.silence_at >= 0 and self.k >= f.silence_at:
            if self.k < f.silence_at + f.silence_syncs:
                self.rejected["injected_silence"] += len(frames)
                return []
            f.silence_at = -1
        if f.silent:
            return []
        if not (f.drop_fraction or f.delay_syncs or f.corrupt):
            return frames
        out, tpdos = [], []
        for b, fr in frames:
            code, node = function_code(fr.can_id)
            if code in (TPDO1, TPDO2) and node in self._by_bus[b]:
                if f.drop_fraction and f._rng.random() < f.drop_fraction:
                    self.rejected["injected_drop"] += 1
                    continue
                if f.corrupt:
                    f.corrupt -= 1
                    fr = Frame(fr.can_id, fr.data[:-1])
                tpdos.append((b, fr))
            else:
                out.append((b, fr))
        if f.delay_syncs:
            self._held.append((self.syncs + f.delay_syncs, tpdos))
            while self._held and self._held[0][0] <= self.syncs:
                out += self._held.popleft()[1]
            return out
        return out + tpdos

    def counters(self) -> dict[str, int]:
        """Rejected frames by reason: the emulator's own and each drive's (prefixed by node)."""
        out = dict(self.rejected)
        names = self.config.bus_names or tuple(map(str, range(len(self._by_bus))))
        for b, d in zip(self.drive_bus, self.drives, strict=True):
            where = "" if len(self._by_bus) == 1 else f"{names[b]}."
            for k, v in d.rejected.items():
                out[f"{where}node{d.node_id}.{k}"] = v
        return out
