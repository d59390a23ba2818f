"""The controller's pure core: what the 1 kHz loop computes each cycle, without I/O.

Inputs per cycle: the drives' TPDO contents (or their absence) and any EMCY.
Outputs: a controlword and a target torque (per mille) per drive, and the
trial's record. It knows the arm's kinematics (link lengths) and nothing of
its dynamics: the law is the core's (rig.control.trace.control_step), the
learning update is the core's (rig.control.law.learn), so a trial here and a
trial in `rig sim` compute the same numbers from the same measurements.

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
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from rig.config import Scenario
from rig.control.law import learn
from rig.control.trace import E1, E2, ED1, ED2, NCH, NMET, TA1, TA2, control_step, trial_metrics
from rig.drive.cia402 import Command, PowerState, state_from_statusword
from rig.drive.emcy import ErrorCode, describe
from rig.drive.mapping import JointMapping


class FaultKind(Enum):
    TIMING = "timing"  # TPDOs missing, SYNC or master heartbeat lost: the bus's timing
    DRIVE = "drive"  # another EMCY, a drive leaving operation enabled, enabling failed
    DIVERGENCE = "divergence"  # the law's own doing: task error, joint speed, non-finite command
    COMMAND = "command"  # aborted by command, by a lost supervisor, or on stopping
    BUS = "bus"  # another device drives the bus (rig.drive.buswatch) or changed a drive's settings
    LIMIT = "limit"  # a joint about to leave its position range, too fast, or asked too much torque


#: EMCY codes that say the bus's timing failed, not the drive
TIMING_EMCY = (ErrorCode.SYNC_LOST, ErrorCode.HEARTBEAT_LOST)


class Mode(Enum):
    IDLE = "idle"
    ENABLING = "enabling"
    HOLD = "hold"
    TRIAL = "trial"
    STOPPED = "stopped"


@dataclass(frozen=True)
class DriveInfo:
    """What bring-up read from a drive over SDO: never assumed."""

    node_id: int
    increments_per_rev: int
    rated_torque: float  # N m (0x6076 / 1000)
    max_permille: int  # 0x6072
    #: drive units <-> joint units; None: the drive's own units are the joint's (gear 1, ...)
    mapping: JointMapping | None = None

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
    #: cycles the drives may take to reach operation enabled (a fault reset, a late boot)
    enable_cycles: int = 2000
    #: the arm's limits in joint units (rig.config.LimitsConfig): position range (rad), speed
    #: (rad/s), commanded torque (N m; None: the drives' own maximum), and how far ahead a
    #: position limit is seen at the current speed (s)
    position_limits: tuple[tuple[float, float], tuple[float, float]] = ((-math.inf, math.inf),) * 2
    velocity_limits: tuple[float, float] = (math.inf, math.inf)
    torque_limits: tuple[float, float] | None = None
    stop_time: float = 0.0

    @classmethod
    def for_scenario(cls, scenario: Scenario, **kw: object) -> Supervision:
        """The scenario's divergence bounds and the arm's limits; kw: the other fields."""
        lim = scenario.limits
        return cls(
            max_task_error=scenario.sim.max_task_error, max_joint_speed=scenario.sim.max_joint_speed,
            position_limits=lim.position, velocity_limits=lim.velocity, torque_limits=lim.torque,
            stop_time=lim.stop_time, **kw,  # type: ignore[arg-type]
        )  # fmt: skip

    def outside(self, q: tuple[float, float]) -> str | None:
        """Which joint a target q puts outside its position range, if any."""
        for j, (lo, hi) in enumerate(self.position_limits):
            if not lo <= q[j] <= hi:
                return f"joint {j + 1} at {q[j]:.4f} rad is outside its limits [{lo:g}, {hi:g}] rad"
        return None


@dataclass(frozen=True)
class HoldGains:
    """Joint-space PID for holding and moving: the controller knows no gravity, so the
    integral term is what holds the arm up."""

    # Tuned on the paper's arm at 1 kHz with one period of delay (payload 0-3 kg): the earlier
    # (400, 200) / (40, 20) / (1000, 800) rang for > 10 s at 2 kg, never reaching the start.
    kp: tuple[float, float] = (900.0, 400.0)  # N m / rad
    kd: tuple[float, float] = (90.0, 40.0)  # N m s / rad
    ki: tuple[float, float] = (1000.0, 500.0)  # N m / (rad s)
    integral_limit: float = 150.0  # N m: anti-windup
    max_speed: float = 0.5  # rad/s of the moving set-point
    settle_position: float = 1e-3  # rad
    settle_velocity: float = 1e-2  # rad/s
    settle_cycles: int = 50

    def __post_init__(self) -> None:
        for name in ("settle_position", "settle_velocity", "max_speed", "integral_limit"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"hold {name} must be a finite number > 0, got {v}")


@dataclass(frozen=True)
class TrialPlan:
    """One iteration as the supervisor decides it."""

    iteration: int
    kp: tuple[float, float]
    kd: tuple[float, float]
    #: the learning update after the trial: H += alpha (lp e[k+lead] + ld e'[k+lead])
    alpha: float
    lp: tuple[float, float]
    ld: tuple[float, float]
    lead: int = 0


@dataclass
class TrialResult:
    iteration: int
    samples: int  # samples recorded (N+1 when completed)
    aborted: bool
    reason: str | None
    metrics: np.ndarray  # METRICS order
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
    controlwords: tuple[int, int]
    permille: tuple[int, int]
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
        link_lengths: tuple[float, float],
        drives: tuple[DriveInfo, DriveInfo],
        xd: np.ndarray,
        vd: np.ndarray,
        supervision: Supervision | None = None,
        hold: HoldGains | None = None,
        period: float = 0.001,
    ) -> None:
        self.l1, self.l2 = link_lengths
        self.drives = drives
        #: the one conversion between drive and joint units, per joint
        self._joints = (drives[0].joint, drives[1].joint)
        self.supervision = supervision or Supervision()
        self.hold_gains = hold or HoldGains()
        self.period = period
        self.mode = Mode.IDLE
        self.set_trajectory(xd, vd)
        self._cw = [0, 0]
        self._last = [Feedback(), Feedback()]
        self._missing = [0, 0]
        self._enabling = 0
        #: every EMCY received, by (node, code), warnings included
        self.emcy_counts: dict[tuple[int, int], int] = {}
        self.q = np.zeros(2)
        self.qd = np.zeros(2)
        self._hold_target = np.zeros(2)
        self._hold_setpoint = np.zeros(2)
        self._integral = np.zeros(2)
        self._settled = 0
        self.settled = False
        self.plan: TrialPlan | None = None
        self.k = 0
        self.abort_reason: str | None = None
        self.fault: FaultKind | None = None

    # --- configuration --------------------------------------------------------

    def set_trajectory(self, xd: np.ndarray, vd: np.ndarray) -> None:
        if xd.shape != vd.shape or xd.ndim != 2 or xd.shape[1] != 2 or len(xd) < 2:
            raise ValueError(f"trajectory must be two (N+1, 2) arrays, got {xd.shape} and {vd.shape}")
        if self.mode == Mode.TRIAL:
            raise ValueError("cannot change the trajectory during a trial")
        self.xd = np.ascontiguousarray(xd, dtype=float)
        self.vd = np.ascontiguousarray(vd, dtype=float)
        self.H = np.zeros_like(self.xd)
        self.trace = np.zeros((len(xd), NCH))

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

    def hold_at(self, q: tuple[float, float] | None = None) -> None:
        """Hold here (None) or move to q with a rate-limited set-point, then hold."""
        if self.mode in (Mode.TRIAL, Mode.STOPPED, Mode.ENABLING, Mode.IDLE):
            raise ValueError(f"cannot hold in mode {self.mode.value}")
        self._enter_hold(q)

    def _enter_hold(self, target: tuple[float, float] | None = None) -> None:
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
            raise ValueError(f"a trial starts from hold; the controller is {self.mode.value}")
        for name in ("kp", "kd", "lp", "ld"):
            v = getattr(plan, name)
            if len(v) != 2 or not all(math.isfinite(x) and x >= 0 for x in v):
                raise ValueError(f"{name} must be two finite numbers >= 0, got {v}")
        if not math.isfinite(plan.alpha) or plan.lead < 0:
            raise ValueError(f"alpha must be finite and lead >= 0, got {plan.alpha}, {plan.lead}")
        self.plan = plan
        self._kp, self._kd = np.array(plan.kp, dtype=float), np.array(plan.kd, dtype=float)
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
        metrics = np.zeros(NMET)
        n = min(self.k, self.samples)
        trial_metrics(self.trace, n, metrics)
        return TrialResult(self.plan.iteration, n, aborted, reason, metrics)

    def _supervise(
        self, fb: tuple[Feedback, Feedback], emcy: list[tuple[int, int]], events: list[str], bus: list[str]
    ) -> tuple[str, FaultKind] | None:
        """Why the drives must stop now, if they must. While enabling, a fault is what the
        enabling walk resets and a missing TPDO a drive not ready yet: only its budget counts.
        Someone else on the bus stops them in every mode."""
        if bus:
            return bus[0], FaultKind.BUS
        sup = self.supervision
        enabling = self.mode == Mode.ENABLING
        max_missing = sup.max_missing
        if self.mode == Mode.TRIAL and sup.max_missing_in_trial is not None:
            max_missing = sup.max_missing_in_trial
        fault = None
        for node, code in emcy:
            self.emcy_counts[node, code] = self.emcy_counts.get((node, code), 0) + 1
            text = f"node {node}: EMCY 0x{code:04X} ({describe(code)})"
            if code in sup.warnings or enabling:
                events.append(text)
            elif fault is None:
                fault = text, FaultKind.TIMING if code in TIMING_EMCY else FaultKind.DRIVE
        if fault is not None:
            return fault
        for j, (d, f) in enumerate(zip(self.drives, fb, strict=True)):
            if f.position is None or f.velocity is None or f.statusword is None:
                self._missing[j] += 1
                if self._missing[j] > max_missing and not enabling:
                    return f"node {d.node_id}: no TPDO for {self._missing[j]} cycles", FaultKind.TIMING
                continue
            self._missing[j] = 0
            self._last[j] = f
            if self.mode in (Mode.HOLD, Mode.TRIAL):
                state = state_from_statusword(f.statusword)
                if state != PowerState.OPERATION_ENABLED:
                    return f"node {d.node_id}: drive left operation enabled ({state.value})", FaultKind.DRIVE
        if enabling:
            self._enabling += 1
            if self._enabling > sup.enable_cycles:
                reason = f"drives did not reach operation enabled in {sup.enable_cycles} cycles"
                return reason, FaultKind.DRIVE
        return None

    def cycle(
        self, fb: tuple[Feedback, Feedback], emcy: list[tuple[int, int]] | None = None,
        bus: list[str] | None = None,
    ) -> CycleOutput:  # fmt: skip
        """One control period, from this cycle's TPDOs to the RPDOs' contents. emcy: (node, code)
        of the EMCYs received; bus: what broke the bus's rules (rig.drive.buswatch), if anything."""
        events: list[str] = []
        fault = self._supervise(fb, emcy or [], events, bus or [])
        finished = None
        if fault is not None and self.mode in (Mode.HOLD, Mode.TRIAL, Mode.ENABLING):
            finished = self.abort(*fault)
            events.append(f"abort: {fault[0]}")
        # Joint state from the latest TPDOs (held at the last value when one is missing).
        for j, jm in enumerate(self._joints):
            last = self._last[j]
            if last.position is not None and last.velocity is not None:
                self.q[j] = jm.position(last.position)
                self.qd[j] = jm.velocity(last.velocity)
        tau = (0.0, 0.0)
        k = None
        if self.mode == Mode.ENABLING:
            self._enabling_step(fb, events)
        if self.mode == Mode.HOLD:
            tau = self._hold_step(events)
        elif self.mode == Mode.TRIAL:
            k = self.k
            tau, stopped = self._trial_step(k, events)
            finished = finished or stopped
        elif self.mode == Mode.STOPPED:
            self._cw = [Command.QUICK_STOP, Command.QUICK_STOP]
        elif self.mode == Mode.IDLE:
            self._cw = [Command.DISABLE_VOLTAGE, Command.DISABLE_VOLTAGE]
        pm = tuple(
            jm.permille(t) if math.isfinite(t) else 0 for t, jm in zip(tau, self._joints, strict=True)
        )
        if k is not None:
            row = self.trace[k]
            row[TA1] = self._joints[0].torque(pm[0])
            row[TA2] = self._joints[1].torque(pm[1])
            if self.k == self.samples and self.mode == Mode.TRIAL:  # not one stopped at its last sample
                finished = self._finish_trial()
                events.append(f"iteration {finished.iteration} completed")
        return CycleOutput((self._cw[0], self._cw[1]), (int(pm[0]), int(pm[1])), k, events, finished)

    def _enabling_step(self, fb: tuple[Feedback, Feedback], events: list[str]) -> None:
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

    def _hold_step(self, events: list[str]) -> tuple[float, float]:
        """The hold's torque (clamped to the torque limits), or a quick stop at a limit."""
        tau = self._hold()
        if (cap := self.supervision.torque_limits) is not None:
            tau = (min(max(tau[0], -cap[0]), cap[0]), min(max(tau[1], -cap[1]), cap[1]))
        self._cw = [Command.ENABLE_OPERATION, Command.ENABLE_OPERATION]
        if (limit := self._limits(None)) is not None:
            self.abort(limit, FaultKind.LIMIT)
            self._cw = [Command.QUICK_STOP, Command.QUICK_STOP]
            events.append(f"abort: {limit}")
            return 0.0, 0.0
        return tau

    def _trial_step(self, k: int, events: list[str]) -> tuple[tuple[float, float], TrialResult | None]:
        """Sample k of the trial: the law's torque, or the aborted trial if it diverges or
        would cross a limit."""
        assert self.plan is not None
        row = self.trace[k]
        t1, t2 = control_step(
            self.l1, self.l2, self.q[0], self.q[1], self.qd[0], self.qd[1],
            self.xd[k], self.vd[k], self._kp, self._kd, self.H[k], row,
        )  # fmt: skip
        self.k = k + 1
        e = max(abs(row[E1]), abs(row[E2]))
        speed = max(abs(self.qd[0]), abs(self.qd[1]))
        reason, kind = None, FaultKind.DIVERGENCE
        if not (math.isfinite(t1) and math.isfinite(t2)):
            reason = f"non-finite command at sample {k}"
        elif e > self.supervision.max_task_error:
            reason = f"task error {e:.3f} m at sample {k}: diverging"
        elif speed > self.supervision.max_joint_speed:
            reason = f"joint speed {speed:.1f} rad/s at sample {k}: diverging"
        elif (reason := self._limits((t1, t2))) is not None:
            kind = FaultKind.LIMIT
        if reason is None:
            self._cw = [Command.ENABLE_OPERATION, Command.ENABLE_OPERATION]
            return (t1, t2), None
        finished = self.abort(reason, kind)
        self._cw = [Command.QUICK_STOP, Command.QUICK_STOP]
        events.append(f"abort: {reason}")
        return (0.0, 0.0), finished

    def _finish_trial(self) -> TrialResult:
        assert self.plan is not None
        p = self.plan
        result = self._result(aborted=False, reason=None)
        e, ed = self.trace[:, E1 : E2 + 1], self.trace[:, ED1 : ED2 + 1]
        learn(self.H, e, ed, p.alpha, p.lp[0], p.lp[1], p.ld[0], p.ld[1], p.lead, self.samples)
        self._enter_hold()
        return result

    def _limits(self, tau: tuple[float, float] | None) -> str | None:
        """Why the arm must stop before it crosses a limit, if it must (hold and trial; tau:
        the torque a trial's law asks for, None when holding, whose torque is clamped instead)."""
        sup = self.supervision
        for j in (0, 1):
            lo, hi = sup.position_limits[j]
            q, qd = self.q[j], self.qd[j]
            ahead = q + qd * sup.stop_time
            if not (lo <= q <= hi and lo <= ahead <= hi):
                return (f"joint {j + 1} at {q:.4f} rad, {qd:.3f} rad/s: would leave its limits "
                        f"[{lo:g}, {hi:g}] rad within {sup.stop_time:g} s")  # fmt: skip
            if abs(qd) > sup.velocity_limits[j]:
                limit = sup.velocity_limits[j]
                return f"joint {j + 1} at {qd:.3f} rad/s: beyond its speed limit {limit:g} rad/s"
            if tau is not None and sup.torque_limits is not None and abs(tau[j]) > sup.torque_limits[j]:
                limit = sup.torque_limits[j]
                return f"joint {j + 1} asked {tau[j]:.2f} N m: beyond its torque limit {limit:g} N m"
        return None

    def _hold(self) -> tuple[float, float]:
        g = self.hold_gains
        step = g.max_speed * self.period
        delta = np.clip(self._hold_target - self._hold_setpoint, -step, step)
        self._hold_setpoint = self._hold_setpoint + delta
        err = self._hold_setpoint - self.q
        lim = g.integral_limit
        self._integral = np.clip(self._integral + np.array(g.ki) * err * self.period, -lim, lim)
        tau = (
            g.kp[0] * err[0] - g.kd[0] * self.qd[0] + self._integral[0],
            g.kp[1] * err[1] - g.kd[1] * self.qd[1] + self._integral[1],
        )
        close = np.all(np.abs(self._hold_target - self.q) < g.settle_position)
        slow = np.all(np.abs(self.qd) < g.settle_velocity)
        self._settled = self._settled + 1 if close and slow else 0
        self.settled = self._settled >= g.settle_cycles
        return tau
