"""What the kernels take of an arm, as arrays: its kinematic chain and task frame
(`Kinematics`, all the controller knows of the arm), the null-space posture term (`Posture`)
and the scratch arrays every kernel writes into (`Workspace`, allocated once, sized by the
arm: Pinocchio's model and data apart). Plain numpy: building these imports no numba.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

#: kinds of arm: the paper's closed form, or a serial chain (from a URDF)
PLANAR2, CHAIN = 0, 1
#: joint types in a chain
REVOLUTE, PRISMATIC = 0, 1
#: task axes, by index: positions of the task frame's origin, then its rotation (world frame)
AXES = ("x", "y", "z", "rx", "ry", "rz")
ROTATION_AXES = frozenset(("rx", "ry", "rz"))


class Kinematics(NamedTuple):
    """A serial arm's geometry and its task space (n joints, m task axes)."""

    kind: int
    #: planar2's link lengths (l1, l2); unused by chains
    link_lengths: np.ndarray
    joint_type: np.ndarray  # (n,) int64: REVOLUTE or PRISMATIC
    joint_axis: np.ndarray  # (n, 3) unit axis in the joint's own frame
    #: each joint's frame at q = 0 in the previous body's frame (the base's for joint 0)
    joint_R: np.ndarray  # (n, 3, 3)
    joint_p: np.ndarray  # (n, 3)
    #: the task frame: fixed to body task_body (-1: the base), at (task_R, task_p) in its frame
    task_body: int
    task_R: np.ndarray  # (3, 3)
    task_p: np.ndarray  # (3,)
    axes: np.ndarray  # (m,) int64: indices into AXES

    @property
    def n(self) -> int:
        return int(self.joint_type.shape[0])

    @property
    def m(self) -> int:
        return int(self.axes.shape[0])


class Posture(NamedTuple):
    """The null-space term of a redundant arm (n > m): tau += N^T (kp (q0 - q) - kd q'), N the
    projector onto J's null space, so that self-motion does not drift from iteration to
    iteration. Beyond the paper; all kp zero: none."""

    q: np.ndarray  # (n,) rad (m for a prismatic joint)
    kp: np.ndarray  # (n,)
    kd: np.ndarray  # (n,)
    #: damping of (J J^T + damping^2 I)^-1 near singular configurations
    damping: float

    @property
    def active(self) -> bool:
        return bool(np.any(self.kp) or np.any(self.kd))


def no_posture(n: int) -> Posture:
    return Posture(np.zeros(n), np.zeros(n), np.zeros(n), 1e-3)


class Frames(NamedTuple):
    """Kinematics scratch: every body's pose, the task frame and its Jacobian."""

    R: np.ndarray  # (n, 3, 3) each body's orientation in the base frame
    p: np.ndarray  # (n, 3) each body's origin in the base frame
    R_rel: np.ndarray  # (n, 3, 3) each body in the previous body's frame
    p_rel: np.ndarray  # (n, 3)
    task_R: np.ndarray  # (3, 3) the task frame in the base frame
    task_p: np.ndarray  # (3,)
    J6: np.ndarray  # (6, n) the task frame's geometric Jacobian (base frame), rows (v, w)
    r33: np.ndarray  # (3, 3) scratch


class Dynamics(NamedTuple):
    """RNEA and CRBA scratch: spatial velocities, accelerations and forces (angular, linear;
    body frames), composite inertias, the mass matrix and its Cholesky factor."""

    vel: np.ndarray  # (n, 6)
    acc: np.ndarray  # (n, 6)
    force: np.ndarray  # (n, 6)
    inertia: np.ndarray  # (n, 10) composite inertias (rig.arm.plant's body layout)
    M: np.ndarray  # (n, n)
    L: np.ndarray  # (n, n)
    bias: np.ndarray  # (n,)
    rhs: np.ndarray  # (n,)
    zero: np.ndarray  # (n,) zeros, for a call without acceleration
    a33: np.ndarray  # (3, 3)
    b33: np.ndarray  # (3, 3)


class Stages(NamedTuple):
    """The integrator's stages, and the state split into contiguous q, q' and q''."""

    ys: np.ndarray  # (2n,)
    k1: np.ndarray  # (2n,)
    k2: np.ndarray  # (2n,)
    k3: np.ndarray  # (2n,)
    k4: np.ndarray  # (2n,)
    qs: np.ndarray  # (n,)
    qds: np.ndarray  # (n,)
    qdds: np.ndarray  # (n,)


class LawScratch(NamedTuple):
    """The law's record of one cycle (task Jacobian and coordinates, error, force, torque) and
    the posture term's scratch."""

    J: np.ndarray  # (m, n) the task axes' rows of the Jacobian
    x: np.ndarray  # (m,) the task coordinates
    v: np.ndarray  # (m,) the task velocity J q'
    e: np.ndarray  # (m,)
    ed: np.ndarray  # (m,)
    F: np.ndarray  # (m,)
    tau: np.ndarray  # (n,)
    v3: np.ndarray  # (3,) a rotation vector
    e33: np.ndarray  # (3, 3)
    nv: np.ndarray  # (n,)
    mm: np.ndarray  # (m, m) J J^T
    Lm: np.ndarray  # (m, m) its factor
    mv: np.ndarray  # (m,)
    mt: np.ndarray  # (m,)


def _sizes(n: int, m: int) -> tuple[int, int, int, int]:
    """Frames', Dynamics', Stages' and LawScratch's share of a workspace buffer."""
    return 30 * n + 21, 31 * n + 2 * n * n + 18, 13 * n, m * n + 7 * m + 2 * m * m + 2 * n + 12


def workspace_size(n: int, m: int) -> int:
    """_sizes' total, written out (numba compiles this too)."""
    return 76 * n + 2 * n * n + m * n + 7 * m + 2 * m * m + 51


def frames_of(buf: np.ndarray, n: int, m: int) -> Frames:
    """The Frames in a workspace buffer (views; plain Python that numba compiles too)."""
    o = 0
    R = buf[o : o + 9 * n].reshape((n, 3, 3))
    o += 9 * n
    p = buf[o : o + 3 * n].reshape((n, 3))
    o += 3 * n
    R_rel = buf[o : o + 9 * n].reshape((n, 3, 3))
    o += 9 * n
    p_rel = buf[o : o + 3 * n].reshape((n, 3))
    o += 3 * n
    task_R = buf[o : o + 9].reshape((3, 3))
    task_p = buf[o + 9 : o + 12]
    J6 = buf[o + 12 : o + 12 + 6 * n].reshape((6, n))
    o += 12 + 6 * n
    return Frames(R, p, R_rel, p_rel, task_R, task_p, J6, buf[o : o + 9].reshape((3, 3)))


# Where each group starts in the buffer: _sizes' running sums, written out (numba compiles
# these functions, and calls no plain Python; a test checks the groups tile the buffer).


def dynamics_of(buf: np.ndarray, n: int, m: int) -> Dynamics:
    o = 30 * n + 21
    vel = buf[o : o + 6 * n].reshape((n, 6))
    acc = buf[o + 6 * n : o + 12 * n].reshape((n, 6))
    force = buf[o + 12 * n : o + 18 * n].reshape((n, 6))
    inertia = buf[o + 18 * n : o + 28 * n].reshape((n, 10))
    o += 28 * n
    M = buf[o : o + n * n].reshape((n, n))
    L = buf[o + n * n : o + 2 * n * n].reshape((n, n))
    o += 2 * n * n
    bias, rhs, zero = buf[o : o + n], buf[o + n : o + 2 * n], buf[o + 2 * n : o + 3 * n]
    o += 3 * n
    return Dynamics(
        vel,
        acc,
        force,
        inertia,
        M,
        L,
        bias,
        rhs,
        zero,
        buf[o : o + 9].reshape((3, 3)),
        buf[o + 9 : o + 18].reshape((3, 3)),
    )


def stages_of(buf: np.ndarray, n: int, m: int) -> Stages:
    o = 61 * n + 2 * n * n + 39
    n2 = 2 * n
    return Stages(
        buf[o : o + n2],
        buf[o + n2 : o + 2 * n2],
        buf[o + 2 * n2 : o + 3 * n2],
        buf[o + 3 * n2 : o + 4 * n2],
        buf[o + 4 * n2 : o + 5 * n2],
        buf[o + 5 * n2 : o + 5 * n2 + n],
        buf[o + 5 * n2 + n : o + 5 * n2 + 2 * n],
        buf[o + 5 * n2 + 2 * n : o + 5 * n2 + 3 * n],
    )


def law_of(buf: np.ndarray, n: int, m: int) -> LawScratch:
    o = 74 * n + 2 * n * n + 39
    J = buf[o : o + m * n].reshape((m, n))
    o += m * n
    x, v, e, ed, F = (
        buf[o : o + m],
        buf[o + m : o + 2 * m],
        buf[o + 2 * m : o + 3 * m],
        buf[o + 3 * m : o + 4 * m],
        buf[o + 4 * m : o + 5 * m],
    )
    o += 5 * m
    tau, v3, e33 = buf[o : o + n], buf[o + n : o + n + 3], buf[o + n + 3 : o + n + 12].reshape((3, 3))
    o += n + 12
    nv = buf[o : o + n]
    o += n
    mm, Lm = buf[o : o + m * m].reshape((m, m)), buf[o + m * m : o + 2 * m * m].reshape((m, m))
    o += 2 * m * m
    return LawScratch(J, x, v, e, ed, F, tau, v3, e33, nv, mm, Lm, buf[o : o + m], buf[o + m : o + 2 * m])


class Workspace(NamedTuple):
    """Scratch arrays for the kernels, allocated once per arm (none on the cycle path): views
    into one buffer, `buf`, which is what a process passes to compiled code each cycle
    (rig.arm.kernels.physics_step, rig.control.trace.trial_cycle), and the kernels take
    only the groups they use (a tuple of dozens of arrays costs numba seconds to compile and
    microseconds to pass)."""

    buf: np.ndarray
    frames: Frames
    dyn: Dynamics
    stages: Stages
    law: LawScratch


def workspace(n: int, m: int) -> Workspace:
    buf = np.zeros(workspace_size(n, m))
    return Workspace(
        buf, frames_of(buf, n, m), dynamics_of(buf, n, m), stages_of(buf, n, m), law_of(buf, n, m)
    )


def arm_buffers(kin: Kinematics, posture: Posture) -> tuple[np.ndarray, np.ndarray]:
    """The arm's kinematics and posture term as one float and one int array (arm_from takes
    them apart): what a process passes to compiled code each cycle."""
    ints = np.array([kin.kind, kin.n, kin.m, kin.task_body, *kin.joint_type, *kin.axes], dtype=np.int64)
    floats = np.concatenate(
        [
            kin.link_lengths,
            kin.joint_axis.ravel(),
            kin.joint_R.ravel(),
            kin.joint_p.ravel(),
            kin.task_R.ravel(),
            kin.task_p,
            [posture.damping],
            posture.q,
            posture.kp,
            posture.kd,
        ]
    ).astype(float)
    return floats, ints


def arm_from(floats: np.ndarray, ints: np.ndarray) -> tuple[Kinematics, Posture]:
    """arm_buffers' arrays as (Kinematics, Posture) of views (numba compiles this too)."""
    n, m = ints[1], ints[2]
    j = 2
    axis = floats[j : j + 3 * n].reshape((n, 3))
    j += 3 * n
    R = floats[j : j + 9 * n].reshape((n, 3, 3))
    j += 9 * n
    p = floats[j : j + 3 * n].reshape((n, 3))
    j += 3 * n
    task_R = floats[j : j + 9].reshape((3, 3))
    task_p = floats[j + 9 : j + 12]
    j += 12
    kin = Kinematics(
        ints[0], floats[0:2], ints[4 : 4 + n], axis, R, p, ints[3], task_R, task_p, ints[4 + n : 4 + n + m]
    )
    posture = Posture(
        floats[j + 1 : j + 1 + n],
        floats[j + 1 + n : j + 1 + 2 * n],
        floats[j + 1 + 2 * n : j + 1 + 3 * n],
        floats[j],
    )
    return kin, posture


def planar2_kinematics(link_lengths: tuple[float, float]) -> Kinematics:
    """The paper's arm: joints about z at the base and at (l1, 0, 0), the hand at (l2, 0, 0)
    on link 2, task axes x and y (the kernels use its closed forms)."""
    l1, l2 = link_lengths
    eye = np.eye(3)
    return Kinematics(
        kind=PLANAR2,
        link_lengths=np.array([l1, l2], dtype=float),
        joint_type=np.array([REVOLUTE, REVOLUTE], dtype=np.int64),
        joint_axis=np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]),
        joint_R=np.stack([eye, eye]),
        joint_p=np.array([[0.0, 0.0, 0.0], [l1, 0.0, 0.0]]),
        task_body=1,
        task_R=eye.copy(),
        task_p=np.array([l2, 0.0, 0.0]),
        axes=np.array([0, 1], dtype=np.int64),
    )


def rotation_rpy(rpy: tuple[float, float, float]) -> np.ndarray:
    """URDF's fixed-axis roll, pitch, yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """log(R) as a rotation vector (axis times angle, |angle| <= pi), in plain numpy."""
    c = (np.trace(R) - 1.0) / 2.0
    angle = float(np.arccos(np.clip(c, -1.0, 1.0)))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    if np.pi - angle < 1e-6:
        # near pi the skew part vanishes: the axis from the symmetric part
        k = int(np.argmax(np.diag(R)))
        axis = (R[:, k] + np.eye(3)[k]) / np.sqrt(2.0 * (1.0 + R[k, k]))
        return angle * axis / np.linalg.norm(axis)
    return angle / (2.0 * np.sin(angle)) * w


def rotation_matrix(rotvec: np.ndarray) -> np.ndarray:
    """exp of a rotation vector (Rodrigues)."""
    w = np.asarray(rotvec, dtype=float)
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)
