"""Every message the rig puts on Zenoh, as msgspec Structs: the wire format is the log format.

Payloads are JSON (msgspec.json); the supervisor writes the bytes it receives
into MCAP unchanged, with a JSON schema generated from the same Struct.
"""

from __future__ import annotations

from typing import Annotated, ClassVar

import msgspec

from rig.drive.sync import COUNTER_MAX
from rig.errors import RefusedError

NonNegative = Annotated[float, msgspec.Meta(ge=0)]
Fraction = Annotated[float, msgspec.Meta(ge=0, le=1)]
Count = Annotated[int, msgspec.Meta(ge=0)]
#: a count of SYNCs since a process started (2**53: exact in every JSON reader)
SyncCount = Annotated[int, msgspec.Meta(ge=0, le=2**53)]
#: one value per joint (n) or per task axis (m): the run's shape is in its metadata and in the
#: controller's status; a process refuses a command whose vectors are not its arm's size
Vector = tuple[float, ...]
Vector3 = tuple[float, float, float]


class _Message(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    pass


class _Optional(_Message, frozen=True, omit_defaults=True):
    """A message with fields that may have no value: those are left out (and are not required
    by its schema), never null, which Foxglove's schema rules do not allow."""


class Tally(_Message, frozen=True):
    """A count of one kind of thing (a JSON object with fixed properties, as Foxglove needs)."""

    name: str
    count: int


class _Command(_Message, frozen=True, tag_field="cmd"):
    """Commands are a tagged union: {"cmd": "<tag>", ...fields}."""


# --- plant emulator ----------------------------------------------------------


class EmulatorTruth(_Message, frozen=True):
    """Ground truth at each SYNC (what real drives cannot tell), published at the SYNC rate."""

    #: each vector field's size: "n" one per joint, "m" one per task axis (a run's file
    #: carries its schemas with these sizes filled in, rig.jsonschema)
    sizes: ClassVar[dict[str, str]] = {"q": "n", "qd": "n", "tau": "n"}

    seq: int
    rig_time: float  # SYNCs since the emulator started x period, s
    t: float  # trial time since the last reset, s
    k: int  # the sample index since the last reset: 0 at the first SYNC it answers
    q: Vector  # rad (m for a prismatic joint), per joint
    qd: Vector  # rad/s
    tau: Vector  # joint torque acting now, N m
    payload: float  # kg
    disturbance: bool
    friction: bool


class DriveStatus(_Optional, frozen=True, kw_only=True):
    node_id: int
    nmt: str
    power: str
    fault: str | None = None
    target_permille: int
    active_permille: int


class TimingIncident(_Message, frozen=True):
    """A loop that ran late by more than a millisecond (rig.runtime.incidents)."""

    who: str  # "controller", "emulator"
    at_ns: int  # CLOCK_MONOTONIC when it began (comparable between processes of one boot)
    late_ms: float
    cause: str  # "machine": the canary on its CPU was late too; "own": only this process


class SyncPhase(_Message, frozen=True):
    """One phase of the emulator's answer to a SYNC, over the SYNCs since its last reset (us)."""

    #: wake: at the socket to in hand; physics: the plant brought up to the SYNC's time
    #: (realtime); answer: the drives' latch, sample and frames; send: the frames onto the bus
    name: str
    p50: float
    p99: float
    #: its median over the slowest 1 % of SYNCs (by SYNC-to-TPDO): which phase makes them late
    slowest: float


class EmulatorTiming(_Message, frozen=True):
    """How the emulator kept time since its last reset."""

    syncs: int
    #: SYNC periods in which a drive in operation enabled received no RPDO (its torque acted late)
    late_rpdo: int
    sync_to_tpdo_p50: float  # us, from the SYNC's arrival at the socket to the TPDOs sent
    sync_to_tpdo_p99: float
    sync_wake_p50: float  # us, the part of it before the bus loop had the SYNC in hand
    sync_wake_p99: float
    incidents: list[TimingIncident]
    scheduling: str
    boot_id: str  # the machine's boot id: incidents compare with others' of the same boot only
    #: the SYNC-to-TPDO latency phase by phase (wake, physics, answer, send)
    phases: list[SyncPhase] = []
    #: the SYNCs the percentiles are over: the newest (the periodic status: a bounded window),
    #: or every one kept since the reset (a GetStatus)
    over: int = 0


class EmulatorStatus(_Message, frozen=True):
    rig_time: float
    clock: str
    timing: str
    t: float
    k: int
    syncs: int
    payload: float
    disturbance: bool
    friction: bool
    drives: list[DriveStatus]
    #: frames refused, by reason (emulator-level, and per drive as "nodeN.reason")
    rejected: list[Tally]
    #: EMCY messages sent, by error code (hex)
    emcy: list[Tally]
    frames_in: int
    frames_out: int
    loop_timing: EmulatorTiming
    #: the counter of the SYNC an armed reset waits for (Reset.at_sync); 0: none is armed
    reset_armed: int = 0
    #: the counter of the SYNC the last reset took effect at; 0: it took effect when commanded
    reset_at: int = 0
    #: why the last armed reset never took effect ("": it did, or none was armed)
    reset_missed: str = ""
    #: SYNCs since the emulator started, a lost one counted by the step of the counter the next
    #: carries (Reset.arm_by is judged by it); syncs counts the SYNC instants handled
    sync_count: int = 0


class SetScenario(_Command, frozen=True, tag="scenario"):
    """Change what the arm carries and suffers, from the next physics step on (unset: unchanged)."""

    payload: NonNegative | None = None
    disturbance: bool | None = None
    friction: bool | None = None


#: how the reason begins of an attempt whose start could not be made exact (the controller's,
#: where a drive did not answer the trial's first SYNC; the supervisor's, where it was not started)
NOT_EXACT = "not an exact start"
#: why a realtime trial stopped whose cycles came late too often (ControllerOptions.max_late)
LATE_CYCLES = "the controller's cycles late"


class Reset(_Command, frozen=True, tag="reset"):
    """Place the arm exactly at (q, qd), trial time 0, torques cleared (qd empty: at rest): now,
    or (armed) at the SYNC whose counter is at_sync, before the drives sample it, so that a trial
    whose first sample is that SYNC (StartIteration.at_sync) starts exactly there in realtime too.
    A reset armed replaces one armed before; CancelReset drops it."""

    q: Vector
    qd: Vector = ()
    #: the CiA 301 counter of the SYNC to take effect at, at most rig.drive.sync.HORIZON SYNCs
    #: ahead (a counter further ahead is taken as one that has passed, and refused); 0: now
    at_sync: Annotated[int, msgspec.Meta(ge=0, le=COUNTER_MAX)] = 0
    #: with at_sync: the emulator's SYNC count (EmulatorStatus.sync_count) before which the reset
    #: must be armed, else it is refused: the counter repeats every COUNTER_MAX SYNCs, and this
    #: deadline is what tells a SYNC to come from one a whole counter cycle gone (docs/realtime.md)
    arm_by: SyncCount = 0


class CancelReset(_Command, frozen=True, tag="cancel_reset"):
    """Drop the reset armed for a SYNC (Reset.at_sync) if it has not taken effect: the start it
    was armed for was refused."""


class InjectFaults(_Command, frozen=True, tag="faults"):
    """Misbehave on purpose (replaces the previous injection; all zero/false = behave)."""

    drop_fraction: Fraction = 0.0
    delay_syncs: Count = 0
    corrupt: Count = 0
    silent: bool = False
    seed: int = 0
    #: go silent for silence_syncs SYNCs from sample k = silence_at after the last reset (the
    #: trial's sample index, the reset being the trial's start): a drive that drops off the bus
    #: for a while; -1: not
    silence_at: Annotated[int, msgspec.Meta(ge=-1)] = -1
    silence_syncs: Count = 0


class GetStatus(_Command, frozen=True, tag="status"):
    pass


class Claim(_Command, frozen=True, tag="claim"):
    """Make the sender the process's owner (rig.runtime.ownership): who it is travels in the
    query's attachment; other senders are then answered "busy" until its liveliness goes."""


EmulatorCommand = SetScenario | Reset | CancelReset | InjectFaults | GetStatus | Claim


class EmulatorReply(_Optional, frozen=True):
    ok: bool
    error: str | None = None
    #: who owns the process, where that is why it refused the command (rig.runtime.ownership)
    owner: str | None = None
    status: EmulatorStatus | None = None


def decode_command(payload: bytes, kind: object) -> object:
    """Decode a command; raises RefusedError with msgspec's message naming the bad field."""
    try:
        return msgspec.json.decode(payload, type=kind)
    except msgspec.ValidationError as exc:
        raise RefusedError(str(exc)) from None
    except msgspec.DecodeError as exc:
        raise RefusedError(f"invalid JSON: {exc}") from None


# --- controller ----------------------------------------------------------------

#: one gain per task axis
Gains = tuple[NonNegative, ...]


class ControllerSample(_Message, frozen=True):
    """One control cycle of a trial (published at the cycle rate)."""

    sizes: ClassVar[dict[str, str]] = {
        "q": "n",
        "qd": "n",
        "x": "m",
        "xd": "m",
        "e": "m",
        "ed": "m",
        "F": "m",
        "tau": "n",
        "H": "m",
    }

    seq: int
    rig_time: float  # cycles since the controller started x period, s
    iteration: int
    attempt: int  # 0, or how many times this iteration was tried before (after a fault)
    k: int  # sample index in the trial
    t: float  # k x period, s
    q: Vector  # per joint
    qd: Vector
    x: Vector  # per task axis: position (m) or rotation vector (rad)
    xd: Vector
    e: Vector
    ed: Vector
    F: Vector  # task force (N) or moment (N m)
    tau: Vector  # commanded joint torque, N m, per joint
    H: Vector  # learned feed-forward at this sample, per task axis


class BusTiming(_Message, frozen=True):
    """One bus's share of a trial's timing, in a rig of several buses (microseconds)."""

    bus: str
    #: its SYNC sent past the cycle's deadline (realtime; the buses' SYNCs go out back to back,
    #: in the order of the joints' buses, so a later bus's is later by the sends before it)
    period_error_p50: float
    period_error_p99: float
    period_error_max: float
    #: its drives' cycles with a TPDO missing (the trial's missed_tpdo is every bus's)
    missed_tpdo: int


class TimingStats(_Message, frozen=True):
    """How the loop kept time over one trial (all in microseconds)."""

    cycles: int
    period_error_p50: float
    period_error_p99: float
    period_error_max: float
    late_cycles: int  # SYNC later than 0.5 ms past its deadline
    compute_p50: float
    compute_p99: float
    tpdo_to_rpdo_p50: float
    tpdo_to_rpdo_p99: float
    missed_tpdo: int
    scheduling: str  # e.g. "SCHED_FIFO 80 on CPU 1", or why not
    #: of missed_tpdo, the drives' at the trial's first sample: its start then holds their last
    #: values, not the start state the emulator's reset put there
    missed_first: int = 0
    #: of missed_tpdo, those in cycles around which the canary woke late (> 0.5 ms): the machine's
    missed_tpdo_in_stalls: int = 0
    #: the machine's own wake-up lateness on the loop's CPU over the trial (the canary), us
    canary_p99: float = 0.0
    canary_max: float = 0.0
    incidents: list[TimingIncident] = []
    boot_id: str = ""
    #: frames of COB-IDs the rig does not use, received over the trial (another device's traffic)
    foreign_frames: int = 0
    #: frames of COB-IDs the rig does not use over the last foreign_recent_cycles cycles before the
    #: trial ended (the hold before a short one's start among them): the traffic beside its end,
    #: where a burst that the whole trial's average hides stops a trial
    foreign_recent: int = 0
    foreign_recent_cycles: int = 0
    #: each bus's period error and missed TPDOs, in a rig of several buses (one bus: none)
    buses: list[BusTiming] = []


class IterationSummary(_Optional, frozen=True, kw_only=True):
    sizes: ClassVar[dict[str, str]] = {
        "kp": "m",
        "kd": "m",
        "max_e": "m",
        "rms_e": "m",
        "max_F": "m",
        "max_tau": "n",
    }

    iteration: int
    attempt: int  # 0 for the first try; a retry after a fault counts up
    samples: int
    aborted: bool
    reason: str | None = None
    #: what stopped an aborted trial: "timing" (missing TPDOs, SYNC or heartbeat lost), "drive"
    #: (another EMCY, a drive leaving operation enabled), "divergence", "command"; "" if none
    fault: str
    fault_ns: int  # CLOCK_MONOTONIC of the abort, to set beside the incidents; 0 if none
    kp: Vector  # per task axis
    kd: Vector
    max_e: Vector
    rms_e: Vector
    max_F: Vector
    max_tau: Vector  # per joint
    rig_time: float
    clock: str
    timing: TimingStats


class ControllerEvent(_Message, frozen=True):
    rig_time: float
    level: str  # "info", "warning", "error"
    text: str


class ControllerStatus(_Optional, frozen=True, kw_only=True):
    sizes: ClassVar[dict[str, str]] = {"q": "n", "qd": "n", "joints": "n", "nodes": "n", "axes": "m"}

    rig_time: float
    mode: str
    iteration: int | None = None
    k: int
    samples: int
    settled: bool
    q: Vector
    qd: Vector
    abort_reason: str | None = None
    cycles: int
    clock: str
    #: the arm's shape: its joints (names, drives' node ids) and its task axes
    joints: list[str] = []
    nodes: list[int]
    axes: list[str] = []
    memory_max: float  # max |H| over the trial, N
    #: when stopped by a fault: its kind (as IterationSummary.fault), when, and the controller's
    #: late cycles before it
    fault: str = ""
    fault_ns: int = 0
    incidents: list[TimingIncident] = []
    boot_id: str = ""
    #: frames of COB-IDs the rig does not use over the last foreign_recent_cycles cycles
    foreign_recent: int = 0
    foreign_recent_cycles: int = 0
    #: realtime: every drive's settings read again since the last trial, which a start SYNCs
    #: ahead needs (StartIteration.at_sync); lockstep reads them when a trial starts
    settings_read: bool = False
    #: the CiA 301 counter the last SYNC carried (the cycles-th; 0: none sent yet)
    sync_counter: Annotated[int, msgspec.Meta(ge=0, le=COUNTER_MAX)] = 0


class Configure(_Command, frozen=True, tag="configure"):
    """The trial every iteration repeats: trajectory and length (resets the learning memory).
    The circle as rig.control.trajectory.Circle has it; `orientation`: the rotation vector
    the task's rotation axes hold."""

    duration: Annotated[float, msgspec.Meta(gt=0)]
    center: Vector = (1.0, 1.0)
    radius: Annotated[float, msgspec.Meta(gt=0)] = 0.2
    angular_frequency: Annotated[float, msgspec.Meta(gt=0)] = 3.141592653589793
    phase: float = 0.0
    normal: Vector3 = (0.0, 0.0, 1.0)
    orientation: Vector3 = (0.0, 0.0, 0.0)


class StartIteration(_Command, frozen=True, tag="start"):
    """Run one trial with these gains, then learn H += alpha (lp e[k+lead] + ld e'[k+lead])."""

    iteration: Annotated[int, msgspec.Meta(ge=0)]
    kp: Gains
    kd: Gains
    alpha: NonNegative
    lp: Gains
    ld: Gains
    lead: Count = 0
    attempt: Count = 0
    #: realtime: the trial's first sample is the SYNC the controller sends as its at_sync-th
    #: since it started (ControllerStatus.cycles counts them), at least the next one and at most
    #: rig.drive.sync.HORIZON ahead, the arm held until then; refused, and nothing started, where
    #: that SYNC has been sent. 0: the trial starts as soon as the drives' settings are read again
    at_sync: SyncCount = 0


class Abort(_Command, frozen=True, tag="abort"):
    reason: str = "aborted by command"


class ResetMemory(_Command, frozen=True, tag="reset_memory"):
    pass


class Enable(_Command, frozen=True, tag="enable"):
    """Walk the drives to operation enabled (clearing faults) and hold where the arm is."""


class MoveTo(_Command, frozen=True, tag="move"):
    """Move in joint space to q under PD with a rate-limited set-point, then hold (see status.settled)."""

    q: Vector


ControllerCommand = Configure | StartIteration | Abort | ResetMemory | Enable | MoveTo | GetStatus | Claim


class ControllerReply(_Optional, frozen=True):
    ok: bool
    error: str | None = None
    #: who owns the process, where that is why it refused the command (rig.runtime.ownership)
    owner: str | None = None
    status: ControllerStatus | None = None


def encode(msg: msgspec.Struct) -> bytes:
    return msgspec.json.encode(msg)
