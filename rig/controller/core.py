"""The controller's pure core: what the 1 kHz loop computes each cycle, without I/O.

Inputs per cycle: the drives' TPDO contents (or their absence) and any EMCY.
Outputs: a controlword and a target torque (per mille) per drive, and the
trial's record. It knows the arm's kinematics (rig.arm.kinematics: joint axes and
origins, the task frame and axes) and nothing of its dynamics: the law is the
core's (rig.control.trace.control_step), the learning update is the core's
(rig.control.law.learn), so a trial here and a trial in `rig sim` compute the same
numbers from the same measurements. Its sizes come from the arm: n drives, m task axes.

Modes
- idle:     torque off (controlword keeps the drives enabled once they are);
- enabling: walks each drive's CiA 402 state machine to operation enabled,
            looking at its statusword (fault reset on a bit-7 edge if needed);
- hold:     joint-space PD to a target, with a rate-limited set-point (used
            between trials and to return to the start state, with a settle check);
- trial:    the learning law over samples k = 0..N, then the learning update;
- stopped:  quick stop after an abort, until enabled again.

An abort says what kind of fault stopped it (FaultKind): a supervisor retries a trial
stopped by timing or a drive's fault, not one that diverged.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from rig.arm.kinematics import Kinematics, Posture, arm_buffers, no_posture, workspace
from rig.config import Scenario
from rig.control.law import learn
from rig.control.trace import (
    GOES_ON,
    JOINT_SPEED,
    NON_FINITE,
    POSITION_LIMIT,
    ROTATION_ERROR,
    SPEED_LIMIT,
    TASK_ERROR,
    Layout,
    drive_row,
    hold_limits,
    trial_cycle,
    trial_metrics,
)
from rig.drive.cia402 import Command, PowerState, state_from_statusword
from rig.drive.emcy import ErrorCode, describe
from rig.drive.mapping import JointMapping
from rig.drive.sync import periods_in
from rig.errors import RefusedError
from rig.vocabulary import FaultKind, Mode

#: EMCY codes that say the bus's timing failed, not the drive
TIMING_EMCY = (ErrorCode.SYNC_LOST, ErrorCode.HEARTBEAT_LOST)
#: how long the drives may take to reach operation enabled unless told, s (Supervision.enable_cycles)
ENABLE_WITHIN = 2.0
# What a cycle asks of the mode and the drives' states, as plain names: an enum member's read
# costs about 90 ns a time (Python 3.11), several a cycle; members are singletons, so `is`
# compares them.
_IDLE, _ENABLING, _HOLD, _TRIAL, _STOPPED = Mode.IDLE, Mode.ENABLING, Mode.HOLD, Mode.TRIAL, Mode.STOPPED
_OPERATION_ENABLED = PowerState.OPERATION_ENABLED
_ENABLE_OPERATION = Command.ENABLE_OPERATION


@dataclass(frozen=True)
class DriveInfo:
    """What bring-up read from a drive over SDO: never assumed."""

    node_id: int
    increments_per_rev: int
    rated_torque: float  # N m (0x6076 / 1000)
    max_permille: int  # 0x6072
    #: drive units <-> joint units; None: the drive's own units are the joint's (gear 1, ...)
    mapping: JointMapping | None = None
    #: the name of the bus it is on, where the rig has several (node ids repeat across buses)
    bus: str = ""

    @property
    def who(self) -> str:
        """The drive in a message: its node id, and its bus where there are several."""
        return f"bus {self.bus}: node {self.node_id}" if self.bus else f"node {self.node_id}"

    @property
    def joint(self) -> JointMapping:
        if self.mapping is not None:
            return self.mapping
        return JointMapping(self.increments_per_rev, self.rated_torque, self.max_permille)


@dataclass(frozen=True)
class Supervision:
    max_missing: int = 5  # consecutive cycles without a drive's TPDOs before aborting
    #: the same during a trial, where it differs (lockstep: 0, exact or nothing)
    max_missing_in_trial: int | None = None
    max_task_error: float = 2.0  # m: beyond it a trial is diverging
    max_joint_speed: float = 100.0  # rad/s
    #: EMCY codes that are warnings, not reasons to stop (error reset, torque limit active)
    warnings: tuple[int, ...] = (ErrorCode.NO_ERROR, ErrorCode.EXCESS_TORQUE)
    #: cycles the drives may take to reach operation enabled (a fault reset, a late boot; None:
    #: ENABLE_WITHIN at the period)
    enable_cycles: int | None = None
    max_rotation_error: float = 3.0  # rad
    #: the arm's limits in joint units, one per joint (rig.config.JointConfig): position range
    #: (rad), speed (rad/s), commanded torque (N m; None: the drives' own maximum), and how far
    #: ahead a position limit is seen at the current speed (s). Empty: none.
    position_limits: tuple[tuple[float, float], ...] = ()
    velocity_limits: tuple[float, ...] = ()
    torque_limits: tuple[float | None, ...] = ()
    stop_time: float = 0.0
    #: the joints' names, for the messages (default: joint 1, joint 2, ...)
    names: tuple[str, ...] = ()

    @classmethod
    def for_scenario(cls, scenario: Scenario, **kw: object) -> Supervision:
        """The scenario's divergence bounds and the arm's limits; kw: the other fields."""
        js = scenario.joints
        return cls(
            max_task_error=scenario.sim.max_task_error,
            max_joint_speed=scenario.sim.max_joint_speed,
            max_rotation_error=scenario.sim.max_rotation_error,
            position_limits=tuple(j.position for j in js),
            velocity_limits=tuple(j.velocity for j in js),
            torque_limits=tuple(j.torque for j in js),
            stop_time=scenario.limits.stop_time,
            names=scenario.joint_names,
            **kw,  # type: ignore[arg-type]
        )

    def joint(self, j: int) -> str:
        """How a message names joint j: its name, else its number."""
        return self.names[j] if j < len(self.names) else f"joint {j + 1}"

    def position_limit(self, j: int) -> tuple[float, float]:
        return self.position_limits[j] if j < len(self.position_limits) else (-math.inf, math.inf)

    def outside(self, q: tuple[float, ...]) -> str | None:
        """Which joint a target q puts outside its position range, if any."""
        for j, x in enumerate(q):
            lo, hi = self.position_limit(j)
            if not lo <= x <= hi:
                return f"{self.joint(j)} at {x:.4f} rad is outside its limits [{lo:g}, {hi:g}] rad"
        return None


@dataclass(frozen=True)
class HoldGains:
    """Joint-space PID for holding and moving, one gain per joint: the controller knows no
    gravity, so the integral term is what holds the arm up."""

    # Tuned on the paper's arm at 1 kHz with one period of delay (payload 0-3 kg): the earlier
    # (400, 200) / (40, 20) / (1000, 800) rang for > 10 s at 2 kg, never reaching the start.
    kp: tuple[float, ...] = (900.0, 400.0)  # N m / rad
    kd: tuple[float, ...] = (90.0, 40.0)  # N m s / rad
    ki: tuple[float, ...] = (1000.0, 500.0)  # N m / (rad s)
    integral_limit: tuple[float, ...] = (150.0, 150.0)  # N m: anti-windup
    max_speed: float = 0.5  # rad/s of the moving set-point
    settle_position: float = 1e-3  # rad
    settle_velocity: float = 1e-2  # rad/s
    #: s: how long the arm stays within both before it counts as settled
    settle_time: float = 0.05

    def __post_init__(self) -> None:
        for name in ("settle_position", "settle_velocity", "max_speed", "settle_time"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"hold {name} must be a finite number > 0, got {v}")
        sizes = {len(self.kp), len(self.kd), len(self.ki), len(self.integral_limit)}
        if len(sizes) != 1:
            raise ValueError("hold kp, kd, ki and integral_limit need one value per joint each")
        if not all(math.isfinite(v) and v > 0 for v in self.integral_limit):
            got = list(self.integral_limit)
            raise ValueError(f"hold integral_limit must be finite numbers > 0, got {got}")

    @classmethod
    def for_scenario(cls, scenario: Scenario, **kw: object) -> HoldGains:
        """Each joint's hold gains from its record; a joint without takes the default's
        (joint 1 the first, every other the second)."""
        d = cls()
        given = [j.hold for j in scenario.joints]

        def pick(field: str, record_field: str) -> tuple[float, ...]:
            defaults = getattr(d, field)
            return tuple(
                float(getattr(h, record_field)) if h is not None else defaults[min(j, len(defaults) - 1)]
                for j, h in enumerate(given)
            )

        return cls(
            kp=pick("kp", "kp"),
            kd=pick("kd", "kd"),
            ki=pick("ki", "ki"),
            integral_limit=pick("integral_limit", "integral_limit"),
            **kw,  # type: ignore[arg-type]
        )


@dataclass(frozen=True)
class TrialPlan:
    """One iteration as the supervisor decides it."""

    iteration: int
    kp: tuple[float, ...]
    kd: tuple[float, ...]
    #: the learning update after the trial: H += alpha (lp e[k+lead] + ld e'[k+lead])
    alpha: float
    lp: tuple[float, ...]
    ld: tuple[float, ...]
    lead: int = 0


@dataclass
class TrialResult:
    iteration: int
    samples: int  # samples recorded (N+1 when completed)
    aborted: bool
    reason: str | None
    metrics: np.ndarray  # rig.control.trace.METRIC_BLOCKS' order
    fault: FaultKind | None = None


@dataclass
class Feedback:
    """One drive's TPDOs of this cycle (None where a TPDO did not arrive)."""

    statusword: int | None = None
    position: int | None = None
    torque: int | None = None
    velocity: int | None = None


@dataclass
class CycleOutput:
    controlwords: tuple[int, ...]
    permille: tuple[int, ...]
    #: trace row index recorded this cycle (trial mode), else None
    k: int | None = None
    events: list[str] = field(default_factory=list)
    finished: TrialResult | None = None


def _next_controlword(state: PowerState, last_cw: int) -> int:
    """A CiA 402 master's next step towards operation enabled, given the drive's state."""
    if state == PowerState.FAULT:
        # fault reset acts on a rising edge of its bit
        return Command.DISABLE_VOLTAGE if last_cw & Command.FAULT_RESET else Command.FAULT_RESET
    if state == PowerState.SWITCH_ON_DISABLED:
        return Command.SHUTDOWN
    if state == PowerState.READY_TO_SWITCH_ON:
        return Command.SWITCH_ON
    if state == PowerState.QUICK_STOP_ACTIVE:
        return Command.DISABLE_VOLTAGE
    return Command.ENABLE_OPERATION  # switched on, operation enabled


class ControllerCore:
    def __init__(
        self,
        kinematics: Kinematics,
        drives: tuple[DriveInfo, ...],
        xd: np.ndarray,
        vd: np.ndarray,
        supervision: Supervision | None = None,
        hold: HoldGains | None = None,
        period: float = 0.001,
        posture: Posture | None = None,
    ) -> None:
        n = kinematics.n
        if len(drives) != n:
            raise ValueError(f"the arm has {n} joints but {len(drives)} drives were given")
        self.kinematics = kinematics
        self.n, self.m = n, kinematics.m
        #: the task axes that are rotations (rad; the others are positions, m), by index
        self._rotation_axes = tuple(i for i, a in enumerate(kinematics.axes.tolist()) if a >= 3)
        self.layout = Layout(n, self.m)
        self._tau_applied = self.layout.offset("tau_applied")
        self.posture = posture or no_posture(n)
        #: what the law's kernel takes each cycle (rig.control.trace.trial_cycle)
        self._arm_f, self._arm_i = arm_buffers(kinematics, self.posture)
        self._ws = workspace(n, self.m)
        self._gains = np.zeros(2 * self.m + 9)
        self.drives = drives
        #: the one conversion between drive and joint units, per joint
        self._joints = tuple(d.joint for d in drives)
        self.supervision = supervision or Supervision()
        self.hold_gains = hold or HoldGains()
        if len(self.hold_gains.kp) != n:
            raise ValueError(f"hold gains for {len(self.hold_gains.kp)} joints, the arm has {n}")
        self.period = period
        self.mode = Mode.IDLE
        self.target_R = np.eye(3)
        self.set_trajectory(xd, vd)
        self._cw = [0] * n
        self._last = [Feedback() for _ in range(n)]
        self._missing = [0] * n
        self._enabling = 0
        #: every EMCY received, by (joint, code), warnings included
        self.emcy_counts: dict[tuple[int, int], int] = {}
        #: the measured joint state (q, q'); q and qd are views of it
        self._state = np.zeros(2 * n)
        #: trial_cycle's TPDO values (positions, velocities, sensed) and per mille, and its verdict
        self._io = np.zeros(4 * n, dtype=np.int64)
        self._verdict = np.zeros(2)
        self._row_for: Supervision | None = None
        self._row = np.zeros(0)
        self.q = self._state[:n]
        self.qd = self._state[n:]
        self._hold_target = np.zeros(n)
        self._hold_setpoint = np.zeros(n)
        self._integral = np.zeros(n)
        self._settled = 0
        self.settled = False
        self.plan: TrialPlan | None = None
        self.k = 0
        self.abort_reason: str | None = None
        self.fault: FaultKind | None = None

    # --- configuration --------------------------------------------------------

    def set_trajectory(self, xd: np.ndarray, vd: np.ndarray, target_R: np.ndarray | None = None) -> None:
        m = self.m
        if xd.shape != vd.shape or xd.ndim != 2 or xd.shape[1] != m or len(xd) < 2:
            raise RefusedError(f"trajectory must be two (N+1, {m}) arrays, got {xd.shape} and {vd.shape}")
        if self.mode == Mode.TRIAL:
            raise RefusedError("cannot change the trajectory during a trial")
        self.xd = np.ascontiguousarray(xd, dtype=float)
        self.vd = np.ascontiguousarray(vd, dtype=float)
        if target_R is not None:
            self.target_R = np.ascontiguousarray(target_R, dtype=float)
        self.H = np.zeros_like(self.xd)
        self.trace = np.zeros((len(xd), self.layout.channels))

    @property
    def samples(self) -> int:
        return len(self.xd)

    def reset_memory(self) -> None:
        self.H[:] = 0.0

    # --- commands ---------------------------------------------------------------

    def enable(self) -> None:
        """Walk the drives to operation enabled (resetting faults), then hold where the arm is."""
        self.abort_reason = None
        self.fault = None
        self._enabling = 0
        self.mode = Mode.ENABLING

    def hold_at(self, q: tuple[float, ...] | None = None) -> None:
        """Hold here (None) or move to q with a rate-limited set-point, then hold."""
        if self.mode in (Mode.TRIAL, Mode.STOPPED, Mode.ENABLING, Mode.IDLE):
            raise RefusedError(f"cannot hold in mode {self.mode.value}")
        if q is not None and len(q) != self.n:
            raise RefusedError(f"a move needs {self.n} joint positions, got {len(q)}")
        self._enter_hold(q)

    def _enter_hold(self, target: tuple[float, ...] | None = None) -> None:
        """Hold at target (default: where the arm is). Coming from another mode the set-point
        starts at the arm and the integral from zero; already holding, a move goes on from the
        current set-point."""
        if self.mode != Mode.HOLD:
            self._hold_setpoint = self.q.copy()
            self._integral[:] = 0.0
        self._hold_target = self.q.copy() if target is None else np.array(target, dtype=float)
        self._settled = 0
        self.settled = False
        self.mode = Mode.HOLD

    def start_trial(self, plan: TrialPlan) -> None:
        if self.mode != Mode.HOLD:
            raise RefusedError(f"a trial starts from hold; the controller is {self.mode.value}")
        for name in ("kp", "kd", "lp", "ld"):
            v = getattr(plan, name)
            if len(v) != self.m or not all(math.isfinite(x) and x >= 0 for x in v):
                raise RefusedError(
                    f"{name} must be {self.m} finite numbers >= 0 (one per task axis), got {v}"
                )
        if not math.isfinite(plan.alpha) or plan.lead < 0:
            raise RefusedError(f"alpha must be finite and lead >= 0, got {plan.alpha}, {plan.lead}")
        self.plan = plan
        self._gains = np.concatenate([plan.kp, plan.kd, self.target_R.ravel()]).astype(float)
        self._lp, self._ld = np.array(plan.lp, dtype=float), np.array(plan.ld, dtype=float)
        self.k = 0
        self.trace[:] = 0.0
        self.mode = Mode.TRIAL

    def abort(self, reason: str, kind: FaultKind = FaultKind.COMMAND) -> TrialResult | None:
        """Quick stop; a trial in progress ends as aborted (its samples kept, nothing learned)."""
        result = None
        if self.mode == Mode.TRIAL and self.plan is not None:
            result = self._result(aborted=True, reason=reason)
            result.fault = kind
        self.abort_reason = reason
        self.fault = kind
        self.mode = Mode.STOPPED
        return result

    # --- the cycle --------------------------------------------------------------

    def _result(self, aborted: bool, reason: str | None) -> TrialResult:
        assert self.plan is not None
        metrics = np.zeros(self.layout.metrics)
        count = min(self.k, self.samples)
        trial_metrics(self.trace, count, self.n, self.m, metrics)
        return TrialResult(self.plan.iteration, count, aborted, reason, metrics)

    def _supervise(
        self, fb: tuple[Feedback, ...], emcy: list[tuple[int, int]], events: list[str], bus: list[str]
    ) -> tuple[str, FaultKind] | None:
        """Why the drives must stop now, if they must. While enabling, a fault is what the
        enabling walk resets and a missing TPDO a drive not ready yet: only its budget counts.
        Someone else on the bus stops them in every mode."""
        if bus:
            return bus[0], FaultKind.BUS
        sup = self.supervision
        mode = self.mode
        enabling = mode is _ENABLING
        max_missing = sup.max_missing
        if mode is _TRIAL and sup.max_missing_in_trial is not None:
            max_missing = sup.max_missing_in_trial
        fault = None
        for j, code in emcy:
            self.emcy_counts[j, code] = self.emcy_counts.get((j, code), 0) + 1
            text = f"{self.drives[j].who}: EMCY 0x{code:04X} ({describe(code)})"
            if code in sup.warnings or enabling:
                events.append(text)
            elif fault is None:
                fault = text, FaultKind.TIMING if code in TIMING_EMCY else FaultKind.DRIVE
        if fault is not None:
            return fault
        enabled = mode is _HOLD or mode is _TRIAL
        missing, last = self._missing, self._last
        for j, (d, f) in enumerate(zip(self.drives, fb, strict=True)):
            if f.position is None or f.velocity is None or f.statusword is None:
                missing[j] += 1
                if missing[j] > max_missing and not enabling:
                    return f"{d.who}: no TPDO for {missing[j]} cycles", FaultKind.TIMING
                continue
            missing[j] = 0
            last[j] = f
            if enabled:
                state = state_from_statusword(f.statusword)
                if state is not _OPERATION_ENABLED:
                    return f"{d.who}: drive left operation enabled ({state.value})", FaultKind.DRIVE
        if enabling:
            self._enabling += 1
            limit = (
                sup.enable_cycles if sup.enable_cycles is not None else periods_in(ENABLE_WITHIN, self.period)
            )
            if self._enabling > limit:
                reason = f"drives did not reach operation enabled in {limit} cycles"
                return reason, FaultKind.DRIVE
        return None

    def cycle(
        self,
        fb: tuple[Feedback, ...],
        emcy: list[tuple[int, int]] | None = None,
        bus: list[str] | None = None,
    ) -> CycleOutput:
        """One control period, from this cycle's TPDOs to the RPDOs' contents. emcy: (joint, code)
        of the EMCYs received; bus: what broke the bus's rules (rig.drive.buswatch), if anything."""
        events: list[str] = []
        fault = self._supervise(fb, emcy or [], events, bus or [])
        finished = None
        if fault is not None and self.mode in (_HOLD, _TRIAL, _ENABLING):
            finished = self.abort(*fault)
            events.append(f"abort: {fault[0]}")
        pm: tuple[int, ...] | None = None  # a trial's sample that goes on: the kernel's
        k = None
        if self.mode is _TRIAL:
            k = self.k
            pm, stopped = self._trial_step(k, events)
            finished = finished or stopped
        else:
            self._sense()
        mode = self.mode
        if mode is _TRIAL:  # goes on (the other modes' torques are the hold's, or none)
            if k is not None and self.k == self.samples:  # not one stopped at its last sample
                finished = self._finish_trial()
                events.append(f"iteration {finished.iteration} completed")
            assert pm is not None
            return CycleOutput(tuple(self._cw), pm, k, events, finished)
        tau: Sequence[float] = (0.0,) * self.n
        if mode is _ENABLING:
            self._enabling_step(fb, events)
            mode = self.mode
        if mode is _HOLD:
            tau = self._hold_step(events)
        elif mode is _STOPPED:
            self._cw = [Command.QUICK_STOP] * self.n
        elif mode is _IDLE:
            self._cw = [Command.DISABLE_VOLTAGE] * self.n
        if pm is None:
            pm = tuple(
                int(jm.permille(t)) if math.isfinite(t) else 0
                for t, jm in zip(tau, self._joints, strict=True)
            )
            if k is not None:  # the trial stopped at sample k: no torque
                row = self.trace[k]
                ta = self._tau_applied
                for j, jm in enumerate(self._joints):
                    row[ta + j] = jm.torque(pm[j])
        return CycleOutput(tuple(self._cw), pm, k, events, finished)

    def _sense(self) -> None:
        """The joint state from the latest TPDOs (held at the last value when one is missing)."""
        for j, jm in enumerate(self._joints):
            last = self._last[j]
            if last.position is not None and last.velocity is not None:
                self.q[j] = jm.position(last.position)
                self.qd[j] = jm.velocity(last.velocity)

    def _enabling_step(self, fb: tuple[Feedback, ...], events: list[str]) -> None:
        """The next controlword towards operation enabled, from this cycle's statuswords only: a
        drive that has gone quiet is not enabled because it was before, and one whose TPDO is
        missing keeps its last command. All enabled: hold where the arm is."""
        states = [state_from_statusword(f.statusword) if f.statusword is not None else None for f in fb]
        if all(s == PowerState.OPERATION_ENABLED for s in states):
            self._enter_hold()
            events.append("drives enabled")
            return
        self._cw = [
            _next_controlword(s, self._cw[j]) if s is not None else (self._cw[j] or Command.SHUTDOWN)
            for j, s in enumerate(states)
        ]

    def _hold_step(self, events: list[str]) -> tuple[float, ...]:
        """The hold's torque (clamped to the torque limits), or a quick stop at a limit."""
        tau = self._hold()
        caps = self.supervision.torque_limits
        if caps:
            tau = tuple(t if c is None else min(max(t, -c), c) for t, c in zip(tau, caps, strict=True))
        self._cw = [Command.ENABLE_OPERATION] * self.n
        if (limit := self._limits()) is not None:
            self.abort(limit, FaultKind.LIMIT)
            self._cw = [Command.QUICK_STOP] * self.n
            events.append(f"abort: {limit}")
            return (0.0,) * self.n
        return tau

    def _trial_step(self, k: int, events: list[str]) -> tuple[tuple[int, ...] | None, TrialResult | None]:
        """Sample k of the trial in one compiled call (rig.control.trace.trial_cycle): the joint
        state from the latest TPDOs, the law, its checks and the drives' targets. The targets in
        per mille if it goes on; None and the aborted trial if it diverges or would cross a limit."""
        assert self.plan is not None
        n, io = self.n, self._io
        for j, last in enumerate(self._last):  # the latest complete TPDOs (_supervise keeps them)
            if last.position is not None and last.velocity is not None:
                io[j], io[n + j], io[2 * n + j] = last.position, last.velocity, 1
        verdict = trial_cycle(
            self._arm_f,
            self._arm_i,
            self._ws.buf,
            self._gains,
            self.xd,
            self.vd,
            self.H,
            self.trace,
            self._state,
            k,
            self._drive_row(),
            io,
            self._verdict,
        )
        self.k = k + 1
        if verdict == GOES_ON:
            self._cw = [_ENABLE_OPERATION] * n
            return tuple(io[3 * n :].tolist()), None
        reason = self._why(verdict, k)
        finished = self.abort(reason, FaultKind.LIMIT if verdict >= POSITION_LIMIT else FaultKind.DIVERGENCE)
        self._cw = [Command.QUICK_STOP] * n
        events.append(f"abort: {reason}")
        return None, finished

    def _why(self, verdict: int, k: int) -> str:
        """A verdict of rig.control.trace (trial_cycle, hold_limits) as the reason it is."""
        value = float(self._verdict[1])
        if verdict == NON_FINITE:
            return f"non-finite command at sample {k}"
        if verdict == TASK_ERROR:
            return f"task error {value:.3f} m at sample {k}: diverging"
        if verdict == ROTATION_ERROR:
            return f"orientation error {value:.3f} rad at sample {k}: diverging"
        if verdict == JOINT_SPEED:
            return f"joint speed {value:.1f} rad/s at sample {k}: diverging"
        sup, j = self.supervision, int(self._verdict[0])
        q, qd = float(self.q[j]), float(self.qd[j])
        if verdict == POSITION_LIMIT:
            lo, hi = sup.position_limit(j)
            return (
                f"{sup.joint(j)} at {q:.4f} rad, {qd:.3f} rad/s: would leave its limits "
                f"[{lo:g}, {hi:g}] rad within {sup.stop_time:g} s"
            )
        if verdict == SPEED_LIMIT:
            limit = sup.velocity_limits[j]
            return f"{sup.joint(j)} at {qd:.3f} rad/s: beyond its speed limit {limit:g} rad/s"
        tau, cap = float(self._ws.law.tau[j]), sup.torque_limits[j]
        return f"{sup.joint(j)} asked {tau:.2f} N m: beyond its torque limit {cap:g} N m"

    def _drive_row(self) -> np.ndarray:
        """trial_cycle's drives vector for the supervision in force (made again when it is
        replaced, not per cycle)."""
        sup = self.supervision
        if self._row_for is not sup:
            n = self.n
            caps = [sup.torque_limits[j] if j < len(sup.torque_limits) else None for j in range(n)]
            speeds = [sup.velocity_limits[j] if j < len(sup.velocity_limits) else math.inf for j in range(n)]
            self._row = drive_row(
                [jm.units() for jm in self._joints],
                [
                    (*sup.position_limit(j), speeds[j], math.inf if (cap := caps[j]) is None else cap)
                    for j in range(n)
                ],
                (sup.max_task_error, sup.max_rotation_error, sup.max_joint_speed, sup.stop_time),
                [i in self._rotation_axes for i in range(self.m)],
            )
            self._row_for = sup
        return self._row

    def _finish_trial(self) -> TrialResult:
        assert self.plan is not None
        p = self.plan
        result = self._result(aborted=False, reason=None)
        e, ed = self.trace[:, self.layout.columns("e")], self.trace[:, self.layout.columns("ed")]
        learn(self.H, e, ed, p.alpha, self._lp, self._ld, p.lead, self.samples)
        self._enter_hold()
        return result

    def _limits(self) -> str | None:
        """Why the holding arm must stop before it crosses a limit, if it must (its torque is
        clamped instead of checked; a trial's checks are trial_cycle's)."""
        verdict = hold_limits(self._state, self._drive_row(), self._verdict)
        return None if verdict == GOES_ON else self._why(verdict, self.k)

    def _hold(self) -> tuple[float, ...]:
        g = self.hold_gains
        step = g.max_speed * self.period
        delta = np.clip(self._hold_target - self._hold_setpoint, -step, step)
        self._hold_setpoint = self._hold_setpoint + delta
        err = self._hold_setpoint - self.q
        lim = np.array(g.integral_limit)
        self._integral = np.clip(self._integral + np.array(g.ki) * err * self.period, -lim, lim)
        tau = tuple(g.kp[j] * err[j] - g.kd[j] * self.qd[j] + self._integral[j] for j in range(self.n))
        close = np.all(np.abs(self._hold_target - self.q) < g.settle_position)
        slow = np.all(np.abs(self.qd) < g.settle_velocity)
        self._settled = self._settled + 1 if close and slow else 0
        self.settled = self._settled >= periods_in(g.settle_time, self.period)
        return tau
