"""Scenarios as TOML, decoded into validated msgspec Structs.

Every reading the paper leaves open is a named field here, with the paper's preset
(scenarios/paper.toml) as one value. Loading fails with a ScenarioError that names the file,
the field and the value that was wrong.

The arm is a description (`[arm]`: the paper's closed form, `planar2`, or a `urdf` file), its
joints are records (`[[joints]]`: name, node id, bus, drive mapping, limits, friction, hold
gains), and the task space is the scenario's choice (`[task]`: the end-effector frame and the
axes). The per-joint arrays of the paper's sections (`[drives] rated_torque = [..]`,
`[friction] viscous = [..]`, `[limits] position = [..]`, ...) still load: each array sets
that field of every joint record, as `--set` does with them.
"""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, NoReturn

import msgspec

from rig import bounds
from rig.control.schedule import Schedule
from rig.control.trajectory import Circle
from rig.drive.layout import BusLayout
from rig.drive.mapping import JointSettings
from rig.errors import ScenarioError

__all__ = ["ScenarioError"]  # raised by load(); defined with the rig's other expected failures

Positive = Annotated[float, msgspec.Meta(gt=0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0)]
Iteration = Annotated[int, msgspec.Meta(ge=0)]
Pair = tuple[float, float]
PositivePair = tuple[Positive, Positive]
Vector = tuple[float, ...]
Vector3 = tuple[float, float, float]

PAPER_P = (1.66, 0.42, 0.63, 3.75, 1.25)
GearRatio = Annotated[float, msgspec.Meta(gt=0, le=1e6)] | Literal["drive"]
Direction = Literal[1, -1]
Int32 = Annotated[int, msgspec.Meta(ge=-(2**31), le=2**31 - 1)]
Efficiency = Annotated[float, msgspec.Meta(gt=0, le=1)]
NodeId = Annotated[int, msgspec.Meta(ge=1, le=127)]
AxisName = Literal["x", "y", "z", "rx", "ry", "rz"]
#: the most joints a scenario may have (a CANopen bus addresses 127 nodes)
MAX_JOINTS = 32


class _Section(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    pass


class ArmConfig(_Section, frozen=True):
    """Which arm: the paper's planar two-link arm in closed form (planar2: M = P + p_l L with
    L = (l1^2, l2^2, l1 l2, l1, l2)), or a serial chain read from a URDF file."""

    model: Literal["planar2", "urdf"] = "planar2"
    #: planar2: its link lengths and lumped parameters
    link_lengths: PositivePair = (1.0, 1.0)
    P: tuple[Positive, Positive, Positive, Positive, Positive] = PAPER_P
    #: planar2: g along -y (a number); urdf: a number along -z, or the vector in the base frame
    gravity: float | Vector3 = 9.8
    #: planar2: the paper does not say which inverse-kinematics branch its arm starts in
    elbow: Literal["up", "down"] = "down"
    #: urdf: the file, relative to the scenario's (resolved when the scenario is loaded)
    urdf: str = ""

    def __post_init__(self) -> None:
        # a number here is checked by hand: msgspec 0.23 crashes on a constrained float in a union
        if not isinstance(self.gravity, tuple) and not self.gravity >= 0:
            raise ValueError(f"gravity must be >= 0 (it acts along -y, or -z), got {self.gravity}")

    def gravity_vector(self) -> Vector3:
        g = self.gravity
        if isinstance(g, tuple):
            return g
        return (0.0, -g, 0.0) if self.model == "planar2" else (0.0, 0.0, -g)


class PostureConfig(_Section, frozen=True):
    """A redundant arm's null-space posture term, beyond the paper (rig.arm.kinematics.Posture):
    tau += N^T (kp (q0 - q) - kd q'), so that its self-motion does not drift over iterations."""

    q: Literal["seed"] | Vector = "seed"
    kp: tuple[NonNegative, ...] = ()
    kd: tuple[NonNegative, ...] = ()
    damping: Positive = 1e-3


class TaskConfig(_Section, frozen=True):
    """The task space: the frame the law controls and which of its axes.

    The axes are x, y, z (the frame's origin in the base frame) and rx, ry, rz (its orientation:
    the error is log(R_d R^T), never a difference of Euler angles). planar2 has x and y only.
    """

    #: the end-effector frame: a link of the URDF (default: the last moving link; planar2:
    #: "end_effector"), and a point in it
    frame: str = ""
    offset: Vector3 = (0.0, 0.0, 0.0)
    #: default: planar2 ["x", "y"]; urdf ["x", "y", "z"] (the first n of them for an arm of n < 3 joints)
    axes: tuple[AxisName, ...] = ()
    #: the joint angles numerical inverse kinematics starts from (default: mid-range, or zero)
    seed: Vector = ()
    #: rotation axes: the orientation to hold, [roll, pitch, yaw] in rad (URDF's convention), or
    #: "seed": the frame's orientation at the seed
    orientation: Literal["seed"] | Vector3 = "seed"
    posture: PostureConfig | None = None


class HoldConfig(_Section, frozen=True):
    """Joint-space PID for holding and moving (rig.controller.core.HoldGains), per joint."""

    kp: Positive  # N m / rad
    kd: NonNegative  # N m s / rad
    ki: NonNegative  # N m / (rad s)
    #: N m: anti-windup
    integral_limit: Positive = 150.0


#: a bus's name: what `--can BUS=SPEC` and the messages that name a bus can carry
BUS_NAME = r"^[A-Za-z0-9_.-]{1,32}$"

#: 0x6076 holds the rated torque in mN m as an UNSIGNED32
MAX_RATED_TORQUE = (2**32 - 1) / 1000.0


class JointConfig(_Section, frozen=True):
    """One joint: its drive and the mapping to it (rig/drive/mapping.py), its limits, friction
    and hold gains. Unset fields take the URDF's values where it has them."""

    name: str = ""
    #: CANopen node id of its drive (default: its place in the chain, from 1)
    node: NodeId | None = None
    #: which CAN bus its drive is on (None: the default bus, rig.drive.layout.DEFAULT_BUS)
    bus: Annotated[str, msgspec.Meta(pattern=BUS_NAME)] | None = None
    #: 0x6076, N m (the drive's unit is mN m, an UNSIGNED32)
    rated_torque: Annotated[float, msgspec.Meta(gt=0, le=MAX_RATED_TORQUE)] = 100.0
    #: 0x6072, per mille of rated torque
    max_torque_permille: Annotated[int, msgspec.Meta(ge=1, le=32767)] = 32767
    #: 0x608F, increments per revolution
    encoder_increments: Annotated[int, msgspec.Meta(ge=1, le=2**31 - 1)] = 1048576
    #: motor revolutions per joint revolution, or "drive" to take the drive's 0x6091; where the
    #: drive has 0x6091 the two must agree at bring-up
    gear_ratio: GearRatio = 1.0
    #: +1: the joint turns the way its drive counts; -1: the motor is mounted the other way round
    direction: Direction = 1
    #: the drive's position (0x6064, increments) at the joint's zero
    zero_offset: Int32 = 0
    #: joint torque = per mille x rated torque (0x6076) x gear ratio x efficiency
    efficiency: Efficiency = 1.0
    #: the joint's range, rad (m for a prismatic joint), checked by the controller every cycle
    position: Pair = (-2 * math.pi, 2 * math.pi)
    #: its speed limit, rad/s
    velocity: Positive = 50.0
    #: the torque the law may command, N m (unset: the drive's own maximum, 0x6072)
    torque: Positive | None = None
    #: friction: viscous (N m s/rad) and Coulomb (N m)
    viscous: NonNegative = 0.0
    coulomb: NonNegative = 0.0
    #: the rotor's inertia seen at the joint (kg m^2), on the mass matrix's diagonal
    armature: NonNegative = 0.0
    #: a holding brake, applied while its drive applies no torque (before enabling, after a
    #: quick stop), as on an industrial arm; false: the joint moves freely then
    brake: bool = True
    hold: HoldConfig | None = None

    def __post_init__(self) -> None:
        lo, hi = self.position
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"position must be [min, max] with min < max, got {[lo, hi]}")

    @property
    def emulated_gear_ratio(self) -> float:
        """The gear ratio in the emulator and the simulator: the configured one, or 1 where the
        configuration defers to the drive's 0x6091 (the emulated drive then has 1:1)."""
        return 1.0 if self.gear_ratio == "drive" else float(self.gear_ratio)

    def settings(self) -> JointSettings:
        """The configured part of the joint's mapping."""
        return JointSettings(
            gear_ratio=None if self.gear_ratio == "drive" else float(self.gear_ratio),
            direction=self.direction,
            zero_offset=self.zero_offset,
            efficiency=self.efficiency,
        )


class FrictionConfig(_Section, frozen=True):
    """f(q') = viscous q' + coulomb sgn(q'), eq. (29), with each joint's coefficients."""

    enabled: bool = True
    #: 0 keeps the paper's exact sgn; > 0 uses tanh(q'/smoothing) (rad/s)
    smoothing: NonNegative = 0.0


class PayloadConfig(_Section, frozen=True):
    """p_l = 0 before `from_iteration`, `mass` from it on: a point mass at the task frame's
    origin, as the paper's is at the hand; a URDF arm may add an `inertia` about it (xx, yy,
    zz, xy, xz, yz, in the task frame) and carry it at `offset` from that origin."""

    mass: NonNegative = 3.0
    from_iteration: Iteration = 5
    inertia: tuple[float, float, float, float, float, float] | None = None
    offset: Vector3 = (0.0, 0.0, 0.0)


class DisturbanceConfig(_Section, frozen=True):
    """tau_a(t) = amplitude sin(frequency t), eq. (28), from `from_iteration` on."""

    enabled: bool = True
    from_iteration: Iteration = 5
    #: one per joint (space "joint") or per task axis (space "task"); default: planar2 the
    #: paper's (5, 5), urdf none
    amplitude: Vector = ()
    #: rad/s
    frequency: NonNegative = 5.0
    #: eq1: D q'' + C q' + G + tau_a = tau (a load); eq2: ... = tau_a + F (an added force)
    sign: Literal["eq1", "eq2"] = "eq1"
    #: joint: tau_a is a joint torque (eq. 1); task: a force on the task axes, applied as J^T tau_a (eq. 2)
    space: Literal["joint", "task"] = "joint"


class InitialConfig(_Section, frozen=True):
    """The state each trial starts from (the same for every iteration), on the task axes.

    The paper prints x(0) = x_d(0) = (1.2, 1.0) but x'(0) = (1.0, 1.2), which is
    not x_d'(0) = (0, 0.2 pi) as its Assumption 2 requires, and its text also
    says the arm starts at rest at the circle's centre. Each is a value here.
    Default velocity: planar2 the paper's printed (1.0, 1.2), urdf "desired".
    """

    position: Literal["desired", "center"] | Vector = "desired"
    velocity: Literal["desired", "rest"] | Vector = ()


#: the longest trial (s): the rig sizes each trial's memory from its duration
MAX_TRIAL_DURATION = 600.0


class TrialConfig(_Section, frozen=True):
    duration: Annotated[float, msgspec.Meta(gt=0, le=MAX_TRIAL_DURATION)] = 2.0
    trajectory: Circle = msgspec.field(default_factory=Circle)


class IterationsConfig(_Section, frozen=True):
    #: the last iteration number (the paper reports up to 15)
    last: Annotated[int, msgspec.Meta(ge=1)] = 15
    #: run a preliminary iteration 0 at the base gains before iteration 1
    iteration_zero: bool = True
    #: iterations that Table 1 and Table 2 report
    report: tuple[Iteration, ...] = (1, 5, 10, 15)


class GainsConfig(_Section, frozen=True):
    """Base PD gains K^0 (diagonal, one per task axis; default 30 each) and the gain-switching
    schedule shared by the schemes."""

    kp0: tuple[Positive, ...] = ()
    kd0: tuple[Positive, ...] = ()
    schedule: Schedule = msgspec.field(default_factory=Schedule)


class ControllerConfig(_Section, frozen=True):
    """One scheme. Unset fields take the scheme's defaults (see `resolved`).

    - ailc:   gains from the schedule, H += alpha F_e with alpha = 0.75 (the paper's "beta")
    - asl-pd: gains from the schedule, H += F_e (alpha = 1: the whole previous
      feedback becomes feed-forward; Ouyang et al. 2006)
    - ilc:    fixed gains K^0, H += Gamma_p e + Gamma_d e' with Gamma = K^0 (a
      PD-type ILC with current-iteration feedback; the paper does not say which it used)
    """

    scheme: Literal["ailc", "asl-pd", "ilc"]
    alpha: Positive | None = None
    learning: Literal["feedback", "error"] | None = None
    gamma_p: tuple[NonNegative, ...] | None = None
    gamma_d: tuple[NonNegative, ...] | None = None
    #: learn from e[k + lead] (a lead of the actuation delay often helps ILC)
    lead: Iteration = 0
    schedule: Schedule | None = None


class DrivesConfig(_Section, frozen=True):
    """What every emulated drive does (each joint's own drive settings are in its record)."""

    #: the emulated drives fault (EMCY 0x8400) above this joint speed, rad/s
    max_joint_speed: Positive = 50.0
    #: the emulated drives fault (EMCY 0x8250) after this many control periods without SYNC
    sync_loss_periods: Annotated[int, msgspec.Meta(ge=1, le=255)] = 10
    #: heartbeat the emulated drives produce (0x1017), ms
    heartbeat_ms: Annotated[int, msgspec.Meta(ge=0, le=65535)] = 100


class BusConfig(_Section, frozen=True):
    """The CAN bus the drives are on, as a real wire would be: its bit rates and how much of each
    cycle the rig may fill (rig.drive.budget). Virtual buses have no bit rate; this says which
    real one the set-up is meant for. Every bus of the rig has these rates."""

    #: the nominal (arbitration) bit rate, bit/s
    bit_rate: Annotated[int, msgspec.Meta(ge=10_000, le=1_000_000)] = 1_000_000
    #: CAN FD's data-phase bit rate, bit/s (None: classical CAN)
    fd_data_rate: Annotated[int, msgspec.Meta(ge=10_000, le=20_000_000)] | None = None
    #: the share of each cycle the rig's frames may take with worst-case bit stuffing; realtime
    #: set-ups over it are refused before anything starts
    load_limit: Annotated[float, msgspec.Meta(gt=0, le=1)] = 0.8


class LimitsConfig(_Section, frozen=True):
    """What protects a real arm beyond each joint's own limits (its record): a joint is stopped
    when it would reach a position limit within `stop_time` at its speed."""

    stop_time: NonNegative = 0.05


class SimConfig(_Section, frozen=True):
    #: control period T, s
    period: Positive = 0.001
    integrator: Literal["rk4", "euler"] = "rk4"
    substeps: Annotated[int, msgspec.Meta(ge=1)] = 1
    #: actuation delay in control periods: 0 the paper's ideal loop, 1 a CiA 402 drive
    delay: Annotated[int, msgspec.Meta(ge=0, le=1000)] = 0
    #: limit joint torques to the drives' max torque (0x6072)
    saturate: bool = False
    #: quantise torque to per mille and joint state to encoder increments, as the drives do
    quantise: bool = False
    #: divergence: joint speed (rad/s), position error (m) or orientation error (rad) beyond
    #: these ends the run
    max_joint_speed: Positive = 100.0
    max_task_error: Positive = 2.0
    max_rotation_error: Positive = 3.0


#: the controller a run uses unless told: the paper's
DEFAULT_CONTROLLER = "AILC"


def _default_controllers() -> dict[str, ControllerConfig]:
    return {
        "ILC": ControllerConfig(scheme="ilc"),
        "ASL-PD": ControllerConfig(scheme="asl-pd"),
        DEFAULT_CONTROLLER: ControllerConfig(scheme="ailc"),
    }


class Scenario(_Section, frozen=True):
    name: str = "unnamed"
    description: str = ""
    arm: ArmConfig = msgspec.field(default_factory=ArmConfig)
    task: TaskConfig = msgspec.field(default_factory=TaskConfig)
    joints: tuple[JointConfig, ...] = ()
    friction: FrictionConfig = msgspec.field(default_factory=FrictionConfig)
    payload: PayloadConfig = msgspec.field(default_factory=PayloadConfig)
    disturbance: DisturbanceConfig = msgspec.field(default_factory=DisturbanceConfig)
    initial: InitialConfig = msgspec.field(default_factory=InitialConfig)
    trial: TrialConfig = msgspec.field(default_factory=TrialConfig)
    iterations: IterationsConfig = msgspec.field(default_factory=IterationsConfig)
    gains: GainsConfig = msgspec.field(default_factory=GainsConfig)
    controllers: dict[str, ControllerConfig] = msgspec.field(default_factory=_default_controllers)
    drives: DrivesConfig = msgspec.field(default_factory=DrivesConfig)
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    limits: LimitsConfig = msgspec.field(default_factory=LimitsConfig)
    sim: SimConfig = msgspec.field(default_factory=SimConfig)

    def __post_init__(self) -> None:
        steps = self.trial.duration / self.sim.period
        iterations = self.iterations.last + 1 - (0 if self.iterations.iteration_zero else 1)
        # bounded first: what a machine can hold (rig.bounds), and a float before it is rounded
        why = bounds.beyond(steps, self.sim.substeps, self.iterations.last, iterations, self.n, self.m)
        if why is not None:
            raise ValueError(why)
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise ValueError(
                f"trial.duration {self.trial.duration} s is not a whole number of "
                f"sim.period {self.sim.period} s"
            )
        # the drives hold the SYNC period in us (0x1006, UNSIGNED32): a period between two of them
        # would run the rig at another period than the simulator. The trial's bound (at most
        # MAX_TRIAL_DURATION, at least one period) keeps it far below 0x1006's 4295 s.
        us = self.sim.period * 1e6
        if abs(us - round(us)) > 1e-9 * us:
            raise ValueError(
                f"sim.period {self.sim.period} s is not a whole number of microseconds "
                "(the drives hold the SYNC period in us, 0x1006)"
            )
        if not self.controllers:
            raise ValueError("`controllers` is empty: name at least one")
        first = self.first_iteration
        for r in self.iterations.report:
            if not first <= r <= self.iterations.last:
                raise ValueError(
                    f"iterations.report lists {r}, outside the iterations run "
                    f"({first}..{self.iterations.last})"
                )
        _check_shapes(self)

    @property
    def first_iteration(self) -> int:
        return 0 if self.iterations.iteration_zero else 1

    @property
    def iteration_numbers(self) -> range:
        return range(self.first_iteration, self.iterations.last + 1)

    @property
    def samples(self) -> int:
        """Samples per trial: k = 0..N with N = duration / period."""
        return round(self.trial.duration / self.sim.period) + 1

    @property
    def n(self) -> int:
        """The arm's joints."""
        return len(self.joints)

    @property
    def m(self) -> int:
        """The task space's axes."""
        return len(self.task.axes)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def nodes(self) -> tuple[int, ...]:
        return tuple(j.node or i + 1 for i, j in enumerate(self.joints))

    def bus_layout(self, nodes: tuple[int, ...] | None = None) -> BusLayout:
        """Which drive is on which bus (nodes: the drives' node ids; None: the scenario's);
        ValueError for two drives with one node id on one bus."""
        return BusLayout.of(nodes or self.nodes, [j.bus for j in self.joints], self.joint_names)

    def joint_settings(self) -> tuple[JointSettings, ...]:
        """Each joint's configured mapping."""
        return tuple(j.settings() for j in self.joints)


def _check_shapes(s: Scenario) -> None:
    """Every per-axis and per-joint field has one value per task axis or joint."""
    n, m = s.n, s.m
    if n == 0:
        return  # a Scenario made in code without loading: checked when loaded
    if m > n:
        raise ValueError(f"task.axes has {m} axes but the arm has {n} joints: at most {n}")
    if s.arm.model == "planar2" and tuple(s.task.axes) != ("x", "y"):
        raise ValueError(f'task.axes of planar2 must be ["x", "y"], got {list(s.task.axes)}')
    if len(set(s.task.axes)) != m:
        raise ValueError(f"task.axes lists an axis twice: {list(s.task.axes)}")
    if s.arm.model == "planar2" and isinstance(s.arm.gravity, tuple):
        raise ValueError("planar2's arm.gravity is a number (g along -y), not a vector")
    sized = [("gains.kp0", s.gains.kp0, m), ("gains.kd0", s.gains.kd0, m)]
    for name, sch in [("gains.schedule", s.gains.schedule)] + [
        (f"controllers.{k}.schedule", c.schedule) for k, c in s.controllers.items() if c.schedule is not None
    ]:
        for cap in ("kp_max", "kd_max"):
            value = getattr(sch, cap)
            if value is not None:
                sized.append((f"{name}.{cap}", value, m))
    for k, c in s.controllers.items():
        for g in ("gamma_p", "gamma_d"):
            if getattr(c, g) is not None:
                sized.append((f"controllers.{k}.{g}", getattr(c, g), m))
    d = s.disturbance
    sized.append(("disturbance.amplitude", d.amplitude, n if d.space == "joint" else m))
    for field, value in (("position", s.initial.position), ("velocity", s.initial.velocity)):
        if isinstance(value, tuple):
            sized.append((f"initial.{field}", value, m))
    if s.task.seed:
        sized.append(("task.seed", s.task.seed, n))
    if s.task.posture is not None:
        pc = s.task.posture
        for field in ("kp", "kd"):
            sized.append((f"task.posture.{field}", getattr(pc, field), n))
        if isinstance(pc.q, tuple):
            sized.append(("task.posture.q", pc.q, n))
    for name, value, size in sized:
        if len(value) != size:
            what = (
                "task axes"
                if size == m
                and name != "disturbance.amplitude"
                or (name == "disturbance.amplitude" and d.space == "task")
                else "joints"
            )
            raise ValueError(f"{name} has {len(value)} values, the {what} {size}: {list(value)}")
    s.bus_layout()  # two drives with one node id on one bus: ValueError, naming them
    names = s.joint_names
    if len(set(names)) != len(names):
        raise ValueError(f"two joints have one name: {list(names)}")
    if s.arm.model == "planar2" and (s.payload.inertia is not None or any(s.payload.offset)):
        raise ValueError("planar2's payload is a point mass at the hand: no payload.inertia or offset")


class ResolvedController(msgspec.Struct, frozen=True):
    """A controller with every default filled in: what actually runs."""

    name: str
    scheme: str
    schedule: Schedule
    learning: str
    alpha: float
    gamma_p: Vector
    gamma_d: Vector
    lead: int

    def gains(self, i: int, gains: GainsConfig) -> tuple[Vector, Vector]:
        return self.schedule.gains(i, gains.kp0, gains.kd0)

    def learning_gains(self, i: int, gains: GainsConfig) -> tuple[float, Vector, Vector]:
        """(alpha, L_p, L_d) of the update H += alpha (L_p e + L_d e') after iteration i."""
        if self.learning == "feedback":
            kp, kd = self.gains(i, gains)
            return self.alpha, kp, kd
        return 1.0, self.gamma_p, self.gamma_d


def resolve(name: str, c: ControllerConfig, scenario: Scenario) -> ResolvedController:
    """Fill a controller's unset fields from its scheme's defaults."""
    g = scenario.gains
    default_alpha = {"ailc": 0.75, "asl-pd": 1.0, "ilc": 1.0}[c.scheme]
    if c.scheme == "ilc":
        schedule = c.schedule or Schedule(kind="constant")
        learning = c.learning or "error"
    else:
        schedule = c.schedule or g.schedule
        learning = c.learning or "feedback"
    return ResolvedController(
        name=name,
        scheme=c.scheme,
        schedule=schedule,
        learning=learning,
        alpha=c.alpha if c.alpha is not None else default_alpha,
        gamma_p=c.gamma_p or g.kp0,
        gamma_d=c.gamma_d or g.kd0,
        lead=c.lead,
    )


# --- from raw data to records --------------------------------------------------------------

#: per-joint arrays of the sections, each setting one field of every joint record
JOINT_ARRAYS = {
    ("drives", "rated_torque"): "rated_torque",
    ("drives", "max_torque_permille"): "max_torque_permille",
    ("drives", "encoder_increments"): "encoder_increments",
    ("drives", "gear_ratio"): "gear_ratio",
    ("drives", "direction"): "direction",
    ("drives", "zero_offset"): "zero_offset",
    ("drives", "efficiency"): "efficiency",
    ("friction", "viscous"): "viscous",
    ("friction", "coulomb"): "coulomb",
    ("limits", "position"): "position",
    ("limits", "velocity"): "velocity",
    ("limits", "torque"): "torque",
}
#: planar2: the paper's values where a scenario leaves them unset
PAPER_FRICTION = {"viscous": (2.0, 4.0), "coulomb": (0.8, 0.1)}
PAPER_DISTURBANCE = (5.0, 5.0)
PAPER_INITIAL_VELOCITY = (1.0, 1.2)
DEFAULT_GAIN = 30.0


def _section(data: dict[str, Any], name: str, source: str) -> dict[str, Any]:
    node = data.setdefault(name, {})
    if not isinstance(node, dict):
        raise ScenarioError(f"{source}: `{name}` must be a table, got {node!r}")
    return node


def _arm_joints(
    data: dict[str, Any], source: str, base: Path | None
) -> tuple[list[dict[str, Any]], list[str]]:
    """The arm's joints as the description gives them (names, and the URDF's limits and
    friction as record defaults), and the task axes' default; resolves arm.urdf's path."""
    arm = _section(data, "arm", source)
    model = arm.get("model", "planar2")
    if model == "planar2":
        names = [{"name": "joint1"}, {"name": "joint2"}]
        return names, ["x", "y"]
    if model != "urdf":
        return [], []  # msgspec names the bad value
    path = arm.get("urdf")
    if not isinstance(path, str) or not path:
        raise ScenarioError(f'{source}: arm.model is "urdf" but arm.urdf names no file')
    from rig.arm import urdf

    resolved = (base / path) if base is not None and not Path(path).is_absolute() else Path(path)
    arm["urdf"] = str(resolved)
    desc = urdf.read(resolved)
    frame = data.get("task", {}).get("frame", "") if isinstance(data.get("task"), dict) else ""
    if frame and frame not in desc.frames:
        raise ScenarioError(
            f"{source}: task.frame {frame!r} is not a link of {resolved} (it has {', '.join(desc.links)})"
        )
    records = []
    for j in desc.chain:
        r: dict[str, Any] = {"name": j.name}
        if j.lower is not None and j.upper is not None:
            r["position"] = [j.lower, j.upper]
        if j.velocity is not None and j.velocity > 0:
            r["velocity"] = j.velocity
        if j.damping:
            r["viscous"] = j.damping
        if j.friction:
            r["coulomb"] = j.friction
        records.append(r)
    return records, ["x", "y", "z"][: len(records)]


def _records(data: dict[str, Any], source: str, base: Path | None) -> dict[str, str]:
    """[[joints]] from the arm's description, the records given and the per-joint arrays, and the
    defaults sized by the arm (n joints) and the task (m axes), in place. Returns where each
    field set from an array was spelled (`joints[1].velocity` -> `limits.velocity[1]`), so that
    an error names what the user wrote."""
    spelled: dict[str, str] = {}
    described, axes = _arm_joints(data, source, base)
    n = len(described)
    if n == 0:
        return spelled
    if n > MAX_JOINTS:
        raise ScenarioError(
            f"{source}: the arm has {n} moving joints, more than the {MAX_JOINTS} the rig takes"
        )
    given = data.get("joints", [])
    if not isinstance(given, list) or not all(isinstance(r, dict) for r in given):
        raise ScenarioError(f"{source}: `joints` must be a list of tables ([[joints]])")
    if len(given) > n:
        raise ScenarioError(
            f"{source}: [[joints]] lists {len(given)} joints, the arm has {n} "
            f"({', '.join(d['name'] for d in described)})"
        )
    records = [{**described[j], **(given[j] if j < len(given) else {})} for j in range(n)]
    planar2 = data["arm"].get("model", "planar2") == "planar2"
    if planar2:
        for field, values in PAPER_FRICTION.items():
            if field not in data.get("friction", {}):
                for j in range(n):
                    records[j].setdefault(field, values[j])
    for (section, field), joint_field in JOINT_ARRAYS.items():
        node = data.get(section)
        if not isinstance(node, dict) or field not in node:
            continue
        values = node.pop(field)
        if not isinstance(values, list) or len(values) != n:
            got = len(values) if isinstance(values, list) else values
            raise ScenarioError(f"{source}: `{section}.{field}` needs one value per joint ({n}), got {got!r}")
        for j in range(n):
            records[j][joint_field] = values[j]
            spelled[f"joints[{j}].{joint_field}"] = f"{section}.{field}[{j}]"
    data["joints"] = records
    task = _section(data, "task", source)
    task.setdefault("axes", axes)
    if not isinstance(task["axes"], list):
        return spelled
    m = len(task["axes"])
    gains = _section(data, "gains", source)
    for field in ("kp0", "kd0"):
        gains.setdefault(field, [DEFAULT_GAIN] * m)
    dist = _section(data, "disturbance", source)
    if "amplitude" not in dist:
        space_n = n if dist.get("space", "joint") == "joint" else m
        dist["amplitude"] = list(PAPER_DISTURBANCE) if planar2 and space_n == 2 else [0.0] * space_n
    initial = _section(data, "initial", source)
    initial.setdefault("velocity", list(PAPER_INITIAL_VELOCITY) if planar2 else "desired")
    return spelled


def _lookup(data: Any, path: str) -> Any:
    """The raw value at a msgspec error path such as `$.payload.mass` or `$.arm.P[2]`."""
    node = data
    for key, index in re.findall(r"\.([^.\[\]]+)|\[(\d+)\]", path.removeprefix("$")):
        try:
            node = node[key] if key else node[int(index)]
        except (KeyError, IndexError, TypeError):
            return None
    return node


def _non_finite(node: Any, path: str = "") -> str | None:
    """The path of the first inf or nan in the raw data (TOML can spell both)."""
    if isinstance(node, float) and not math.isfinite(node):
        return path
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for key, value in items:
        found = _non_finite(value, f"{path}.{key}" if isinstance(key, str) else f"{path}[{key}]")
        if found is not None:
            return found
    return None


def decode(data: dict[str, Any], source: str = "<scenario>", base: Path | None = None) -> Scenario:
    """A scenario from raw (TOML) data; base: the folder relative paths (arm.urdf) are in."""
    bad = _non_finite(data)
    if bad is not None:
        raise ScenarioError(
            f"{source}: field `{bad.lstrip('.')}` must be a finite number (got {_lookup(data, '$' + bad)!r})"
        )
    # msgspec reports an error inside a dict entry as `controllers[...]`; check the
    # entries one by one first so the message names the controller.
    entries = data.get("controllers")
    if isinstance(entries, dict):
        for name, entry in entries.items():
            try:
                msgspec.convert(entry, type=ControllerConfig)
            except msgspec.ValidationError as exc:
                _raise_named(exc, {"controllers": {name: entry}}, source, f"$.controllers.{name}")
    spelled = _records(data, source, base)
    try:
        return msgspec.convert(data, type=Scenario)
    except msgspec.ValidationError as exc:
        _raise_named(exc, data, source, spelled=spelled)


def _raise_named(
    exc: msgspec.ValidationError,
    data: Any,
    source: str,
    prefix: str = "$",
    spelled: dict[str, str] | None = None,
) -> NoReturn:
    """Re-raise a msgspec error as a ScenarioError naming the field (as the file spells it) and
    the value it got."""
    msg = str(exc)
    where = ""
    m = re.search(r" - at `(\$[^`]*)`$", msg)
    path = prefix + m.group(1)[1:] if m else prefix
    if m:
        msg = msg[: m.start()]
    if path != "$":
        name = path.removeprefix("$.")
        spelled = spelled or {}
        # a record's own check names its field first ("position must be ...")
        field = msg.split(" ", 1)[0]
        if f"{name}.{field}" in spelled:
            name, msg = spelled[f"{name}.{field}"], msg.removeprefix(field + " ")
            where = f" in field `{name}`"
            raise ScenarioError(f"{source}: {name} {msg}") from None
        where = f" in field `{spelled.get(name, name)}`"
        value = _lookup(data, path)
        if value is not None and "unknown field" not in msg and "missing required" not in msg:
            where += f" (got {value!r})"
    raise ScenarioError(f"{source}: {msg}{where}") from None


def load(path: str | Path, overrides: list[str] | None = None) -> Scenario:
    """Read and validate a scenario file, after applying `section.field=value` overrides."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario {p}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"scenario {p} is not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from None
    for o in overrides or ():
        override(data, o)
    _fit_report_to_a_shorter_run(data, overrides or [])
    source = f"{p} (with {' '.join(overrides)})" if overrides else str(p)
    scenario = decode(data, source, p.parent)
    from rig.scenario import check  # it builds on this module

    check(scenario, source)
    return scenario


def _fit_report_to_a_shorter_run(data: dict[str, Any], overrides: list[str]) -> None:
    """`--set iterations.last=3` on a scenario that reports up to 15: the tables report the
    scenario's iterations that are run (or the last one), as a quick shorter run means. A report
    the overrides set themselves is taken as it is, and checked."""
    keys = {o.partition("=")[0].strip() for o in overrides}
    iterations = data.get("iterations")
    if "iterations.last" not in keys or "iterations.report" in keys or not isinstance(iterations, dict):
        return
    last, report = iterations.get("last"), iterations.get("report")
    if type(last) is not int or not isinstance(report, list) or not all(type(r) is int for r in report):
        return  # what is wrong with them is decode's to say
    iterations["report"] = [r for r in report if r <= last] or [last]


def override(data: dict[str, Any], assignment: str) -> None:
    """Apply `dotted.key=TOML value` (e.g. `sim.delay=1`, `arm.elbow="up"`,
    `joints[2].rated_torque=40`) to raw scenario data. A list of tables given for a list of
    tables of the same length is merged table by table (`joints=[{bus="a"},{bus="b"}]` puts
    the joints on buses and keeps what else each record says); any other value replaces."""
    key, sep, raw = assignment.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError(f"override {assignment!r} is not of the form section.field=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word: take it as a string (arm.elbow=up)
    node: Any = data
    parts = key.split(".")
    for part in parts[:-1]:
        m = re.fullmatch(r"([^\[\]]+)\[(\d+)\]", part)
        if m:
            name, index = m.group(1), int(m.group(2))
            if index >= MAX_JOINTS:
                raise ScenarioError(f"override {assignment!r}: index {index} is beyond {MAX_JOINTS - 1}")
            items = node.setdefault(name, [])
            if not isinstance(items, list):
                raise ScenarioError(f"override {assignment!r}: `{name}` is not a list")
            while len(items) <= index:
                items.append({})
            node = items[index]
        else:
            node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ScenarioError(f"override {assignment!r}: `{part}` is not a section")
    old = node.get(parts[-1])
    if (
        isinstance(value, list)
        and isinstance(old, list)
        and len(value) == len(old)
        and all(isinstance(x, dict) for x in [*value, *old])
    ):
        for record, given in zip(old, value, strict=True):
            record.update(given)
        return
    node[parts[-1]] = value
