"""What a scenario means concretely, in plain Python: the arm (rig.arm.model), the desired
trajectory on the control grid, the start state, each iteration's plant vector, the resolved
controllers and the emulated drives' settings. The one place these are derived, shared by the
simulator and the rig's processes. The paper's arm loads no numba here; a URDF arm's inverse
kinematics runs on its compiled kernels."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rig.arm.kinematics import PLANAR2
from rig.arm.model import ArmModel, arm_model
from rig.arm.planar2_kinematics import inverse_kinematics, joint_velocity
from rig.config import ResolvedController, Scenario, resolve
from rig.control.trajectory import on_axes
from rig.drive.budget import BusKind, BusSetup, bus_load, percent, refusal
from rig.drive.layout import DEFAULT_BUS
from rig.drive.mapping import gear_fraction
from rig.drive.od import DriveSettings, velocity_increments
from rig.errors import ScenarioError

__all__ = ["DEFAULT_BUS", "ArmModel", "arm_model"]


def plant(scenario: Scenario, payload: float, disturbance: bool, friction: bool) -> np.ndarray:
    """The arm's plant vector with this payload and the disturbance and friction on or off."""
    return arm_model(scenario).plant(payload, disturbance, friction)


def conditions(scenario: Scenario, i: int) -> tuple[float, bool, bool]:
    """(payload, disturbance on, friction on) in iteration i."""
    return (
        scenario.payload.mass if i >= scenario.payload.from_iteration else 0.0,
        scenario.disturbance.enabled and i >= scenario.disturbance.from_iteration,
        scenario.friction.enabled,
    )


def plant_for_iteration(scenario: Scenario, i: int) -> np.ndarray:
    """The plant vector of iteration i: payload and disturbance switched on as the scenario says."""
    return plant(scenario, *conditions(scenario, i))


def target_rotation(scenario: Scenario) -> np.ndarray:
    """The orientation the task's rotation axes hold, as a rotation matrix (identity if none)."""
    return arm_model(scenario).target_rotation()


def trajectory_on_grid(scenario: Scenario, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x_d, x_d') at times t on the task's axes."""
    arm = arm_model(scenario)
    rotation = arm.target_rotvec()
    return on_axes(scenario.trial.trajectory, [int(a) for a in arm.kinematics.axes], rotation, t)


def desired_trajectory(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(x_d, x_d') on the control grid, shape (N+1, m) each."""
    t = np.arange(scenario.samples) * scenario.sim.period
    try:
        return trajectory_on_grid(scenario, t)
    except ValueError as exc:
        raise ScenarioError(f"trial.trajectory: {exc}") from None


def initial_state(scenario: Scenario) -> np.ndarray:
    """[q, q'] at the start of every trial: the paper's arm by its closed form and elbow
    branch, any other by numerical inverse kinematics from the task's seed."""
    xd, vd = desired_trajectory(scenario)
    ini = scenario.initial
    m = scenario.m
    if ini.position == "desired":
        x0 = xd[0].copy()
    elif ini.position == "center":
        c = scenario.trial.trajectory.center
        x0 = xd[0].copy()
        positions = [i for i, a in enumerate(arm_model(scenario).kinematics.axes) if a < 3]
        for k, i in enumerate(positions):  # a 2-D center is on the first two position axes
            x0[i] = c[k] if len(c) == 2 else c[int(arm_model(scenario).kinematics.axes[i])]
    else:
        x0 = np.array(ini.position, dtype=float)
    if ini.velocity == "desired":
        v0 = vd[0].copy()
    elif ini.velocity == "rest":
        v0 = np.zeros(m)
    else:
        v0 = np.array(ini.velocity, dtype=float)
    arm = arm_model(scenario)
    kin = arm.kinematics
    if kin.kind == PLANAR2:
        l1, l2 = scenario.arm.link_lengths
        try:
            q1, q2 = inverse_kinematics(l1, l2, float(x0[0]), float(x0[1]), scenario.arm.elbow)
            w1, w2 = joint_velocity(l1, l2, q1, q2, float(v0[0]), float(v0[1]))
        except ValueError as exc:
            raise ScenarioError(f"the start state (initial.position): {exc}") from None
        return np.array([q1, q2, w1, w2])
    from rig.arm import ik

    q = ik.solve(kin, x0, arm.target_rotation(), arm.seed())
    for j, (name, joint) in enumerate(zip(scenario.joint_names, scenario.joints, strict=True)):
        lo, hi = joint.position
        if not lo <= q[j] <= hi:
            raise ScenarioError(
                f"the start pose puts joint {name} at {q[j]:.4f}, outside its limits [{lo:g}, {hi:g}]: "
                "give task.seed near a pose within them"
            )
    return np.concatenate([q, ik.joint_velocity(kin, q, v0)])


def check(scenario: Scenario, source: str = "the scenario") -> None:
    """What decoding a scenario cannot see, as a ScenarioError in one line: the whole trajectory
    is finite and stays within the arm's reach (the paper's arm: its annulus; any other: the
    bound ArmModel.reach gives) and the start state exists (its inverse kinematics), so that
    `rig sim` and each of `rig up`'s processes refuse it alike, before anything starts."""
    arm = arm_model(scenario)
    with np.errstate(all="ignore"):  # an overflowing trajectory is what this refuses, in one line
        xd, _ = desired_trajectory(scenario)
        positions = [i for i, a in enumerate(arm.kinematics.axes) if a < 3]
        r = np.sqrt(np.sum(xd[:, positions] ** 2, axis=1))
        finite = np.isfinite(xd).all(axis=1)
    if arm.kinematics.kind == PLANAR2:
        l1, l2 = scenario.arm.link_lengths
        inner, outer = abs(l1 - l2), l1 + l2
    else:
        inner, outer = 0.0, arm.reach()
    out = ~((r >= inner) & (r <= outer) & finite)  # NaN and inf included
    if out.any():
        k = int(np.argmax(out))
        shown = ", ".join(f"{v:g}" for v in xd[k, positions]) if finite[k] else "not finite"
        raise ScenarioError(
            f"{source}: trial.trajectory leaves the arm's reach ({inner:g}..{outer:g} m from the base) at "
            f"t = {k * scenario.sim.period:g} s: x_d = ({shown}) m"
        )
    try:
        initial_state(scenario)
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    except ValueError as exc:
        raise ScenarioError(f"{source}: the start state (initial.position): {exc}") from None


def controllers(scenario: Scenario, names: Sequence[str] | None = None) -> list[ResolvedController]:
    """The scenario's controllers (all, or those named), defaults resolved."""
    chosen = list(scenario.controllers) if names is None else list(names)
    missing = [n for n in chosen if n not in scenario.controllers]
    if missing:
        raise ScenarioError(
            f"no controller {missing[0]!r} in scenario {scenario.name!r}; "
            f"it has {', '.join(scenario.controllers)}"
        )
    return [resolve(n, scenario.controllers[n], scenario) for n in chosen]


def drive_settings(scenario: Scenario, period: float) -> tuple[DriveSettings, ...]:
    """The emulated drives' settings, one per joint."""
    d = scenario.drives
    settings = []
    for j in scenario.joints:
        motor, shaft = gear_fraction(j.emulated_gear_ratio)
        settings.append(
            DriveSettings(
                rated_torque_mNm=round(j.rated_torque * 1000),
                max_torque_permille=j.max_torque_permille,
                encoder_increments=j.encoder_increments,
                # the drive limits the motor's speed: the joint's times the gear ratio
                max_velocity_increments=velocity_increments(
                    d.max_joint_speed * (motor / shaft), j.encoder_increments
                ),
                sync_loss_periods=d.sync_loss_periods,
                cycle_period_us=round(period * 1e6),
                producer_heartbeat_ms=d.heartbeat_ms,
                gear_motor_revolutions=motor,
                gear_shaft_revolutions=shaft,
                direction=j.direction,
                zero_offset=j.zero_offset,
                efficiency=j.efficiency,
                fd_data_rate=scenario.bus.fd_data_rate,
                brake=j.brake,
            )
        )
    return tuple(settings)


def bus_kind(scenario: Scenario) -> BusKind:
    """The scenario's bus as a wire: classical CAN or CAN FD at the [bus] rates (every bus of the
    rig has them). What the budget counts and how the processes send their frames."""
    return BusKind(scenario.bus.bit_rate, scenario.bus.fd_data_rate)


def bus_setups(
    scenario: Scenario, heartbeat_ms: int | None = None, nodes: tuple[int, ...] | None = None
) -> tuple[BusSetup, ...]:
    """Each bus of the scenario's drives, as rig.drive.budget weighs it: the joints that name it
    (in the arm's order), the [bus] rates, the control period, the drives' heartbeat and the
    master's (heartbeat_ms; None: the controller's default); nodes: the drives' node ids
    (None: the scenario's)."""
    from rig.controller.options import ControllerOptions

    master_ms = ControllerOptions().heartbeat_ms if heartbeat_ms is None else heartbeat_ms
    kind = bus_kind(scenario)
    buses: dict[str, list[tuple[str, int]]] = {}
    for j, node in zip(scenario.joints, nodes or scenario.nodes, strict=True):
        buses.setdefault(j.bus or DEFAULT_BUS, []).append((j.name, node))
    return tuple(
        BusSetup(
            bus=name,
            joints=tuple(joints),
            kind=kind,
            period=scenario.sim.period,
            heartbeat_period=scenario.drives.heartbeat_ms / 1000 or None,
            master_heartbeat_period=master_ms / 1000 or None,
        )
        for name, joints in buses.items()
    )


def period_refusal(
    scenario: Scenario, heartbeat_ms: int | None = None, consumer_heartbeat_ms: int | None = None
) -> str | None:
    """Why the drives cannot be run at sim.period with this master heartbeat (heartbeat_ms) and
    watchdog on it (consumer_heartbeat_ms, the drives' 0x1016; None: the controller's defaults),
    or None. The master beats between cycles, so the drives may hear it up to one period late;
    a watchdog no longer than that would stop them at the first late beat. The SYNC-loss window
    (drives.sync_loss_periods x 0x1006) follows the period by itself, and 0x1006 holds any period
    a scenario may have (rig.config)."""
    from rig.controller.options import ControllerOptions

    o = ControllerOptions()
    beat = o.heartbeat_ms if heartbeat_ms is None else heartbeat_ms
    watchdog = o.consumer_heartbeat_ms if consumer_heartbeat_ms is None else consumer_heartbeat_ms
    period_ms = scenario.sim.period * 1000
    if watchdog and watchdog <= beat + period_ms:
        return (
            f"sim.period {period_ms:g} ms: the drives' watchdog on the master's heartbeat (0x1016, "
            f"{watchdog} ms) must outlast its period ({beat} ms) plus one control period, since the "
            "master beats between cycles; lengthen the watchdog or shorten the period"
        )
    return None


def bus_lines(
    scenario: Scenario, heartbeat_ms: int | None = None, nodes: tuple[int, ...] | None = None
) -> tuple[list[str], list[str]]:
    """What each bus carries, a line each, and the refusals of those over [bus].load_limit
    (the arguments as bus_setups')."""
    said, refused = [], []
    for setup in bus_setups(scenario, heartbeat_ms, nodes):
        load = bus_load(setup)
        joints = ", ".join(f"{name} ({node})" for name, node in setup.joints)
        said.append(
            f"bus {setup.bus}: {joints} on {setup.kind} at {1 / setup.period:g} Hz: "
            f"{percent(load.worst_load)} of each cycle with worst-case bit stuffing "
            f"({percent(load.load)} without; limit {percent(scenario.bus.load_limit)})"
        )
        if (line := refusal(setup, scenario.bus.load_limit)) is not None:
            refused.append(line)
    return said, refused
