"""The one seam behind which every arm sits: kernels of (kinematics, plant, state, workspace)
that dispatch on the arm's kind, the paper's closed form (rig.arm.planar2) or a serial chain
(rig.arm.chain). The law, the simulator, the emulator and the controller call only these.

- task_state: the task coordinates x, their velocity J q' and the task Jacobian J (m x n);
- forward_dynamics: q'' from tau, with friction and the disturbance;
- step: one control period of the arm under a held torque (RK4 or forward Euler substeps).

Sums start from their first term and run in index order, with no fastmath: for the paper's
arm these are the very operations its closed forms always did, bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from rig.arm import chain, planar2
from rig.arm.kinematics import (
    PLANAR2,
    Dynamics,
    Frames,
    Kinematics,
    LawScratch,
    Stages,
    arm_from,
    dynamics_of,
    frames_of,
    law_of,
    stages_of,
    workspace_size,
)


@njit(cache=True)
def rotation_log(R: np.ndarray, out: np.ndarray) -> None:
    """out = log(R) as a rotation vector (axis times angle, angle in [0, pi])."""
    w0 = R[2, 1] - R[1, 2]
    w1 = R[0, 2] - R[2, 0]
    w2 = R[1, 0] - R[0, 1]
    c = (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) * 0.5
    c = min(1.0, max(-1.0, c))
    angle = math.acos(c)
    if angle < 1e-9:
        out[0], out[1], out[2] = 0.5 * w0, 0.5 * w1, 0.5 * w2
        return
    if math.pi - angle < 1e-6:
        # near pi the skew part vanishes: the axis from the symmetric part's largest column
        k = 0
        if R[1, 1] > R[k, k]:
            k = 1
        if R[2, 2] > R[k, k]:
            k = 2
        a0, a1, a2 = R[0, k], R[1, k], R[2, k]
        if k == 0:
            a0 += 1.0
        elif k == 1:
            a1 += 1.0
        else:
            a2 += 1.0
        norm = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        # the sign that agrees with the (small) skew part, where it has one
        if a0 * w0 + a1 * w1 + a2 * w2 < 0.0:
            norm = -norm
        out[0], out[1], out[2] = angle * a0 / norm, angle * a1 / norm, angle * a2 / norm
        return
    f = angle / (2.0 * math.sin(angle))
    out[0], out[1], out[2] = f * w0, f * w1, f * w2


@njit(cache=True)
def orientation_error(target: np.ndarray, R: np.ndarray, out: np.ndarray, E: np.ndarray) -> None:
    """out = log(R_d R^T): the rotation (base frame) that takes R to the target R_d (E: 3 x 3
    scratch)."""
    for r in range(3):
        for c in range(3):
            E[r, c] = target[r, 0] * R[c, 0] + target[r, 1] * R[c, 1] + target[r, 2] * R[c, 2]
    rotation_log(E, out)


@njit(cache=True)
def task_state(kin: Kinematics, q: np.ndarray, qd: np.ndarray, fr: Frames, law: LawScratch) -> None:
    """law.x (position axes: the task frame's origin; rotation axes: log of its orientation),
    law.J (the task axes' rows of the geometric Jacobian), law.v = J q', and fr.task_R."""
    n = kin.joint_type.shape[0]
    m = kin.axes.shape[0]
    if kin.kind == PLANAR2:
        l1, l2 = kin.link_lengths[0], kin.link_lengths[1]
        x1, x2 = planar2.forward_kinematics(l1, l2, q[0], q[1])
        j11, j12, j21, j22 = planar2.jacobian(l1, l2, q[0], q[1])
        law.x[0], law.x[1] = x1, x2
        law.J[0, 0], law.J[0, 1], law.J[1, 0], law.J[1, 1] = j11, j12, j21, j22
    else:
        chain.body_poses(kin, q, fr)
        chain.task_frame(kin, fr)
        chain.jacobian6(kin, fr)
        rotation = False
        for i in range(m):
            a = kin.axes[i]
            for j in range(n):
                law.J[i, j] = fr.J6[a, j]
            if a < 3:
                law.x[i] = fr.task_p[a]
            else:
                rotation = True
        if rotation:
            rotation_log(fr.task_R, law.v3)
            for i in range(m):
                if kin.axes[i] >= 3:
                    law.x[i] = law.v3[kin.axes[i] - 3]
    for i in range(m):
        s = law.J[i, 0] * qd[0]
        for j in range(1, n):
            s += law.J[i, j] * qd[j]
        law.v[i] = s


@njit(cache=True)
def transpose_map(J: np.ndarray, F: np.ndarray, tau: np.ndarray) -> None:
    """tau = J^T F: the joint torques that exert task force F at the task frame."""
    m, n = J.shape
    for j in range(n):
        s = J[0, j] * F[0]
        for i in range(1, m):
            s += J[i, j] * F[i]
        tau[j] = s


@njit(cache=True, inline="always")
def forward_dynamics(
    kin: Kinematics,
    plant: np.ndarray,
    t: float,
    q: np.ndarray,
    qd: np.ndarray,
    tau: np.ndarray,
    qdd: np.ndarray,
    fr: Frames,
    dyn: Dynamics,
) -> None:
    if kin.kind == PLANAR2:
        a1, a2 = planar2.forward_dynamics(plant, t, q[0], q[1], qd[0], qd[1], tau[0], tau[1])
        qdd[0], qdd[1] = a1, a2
    else:
        chain.forward_dynamics(kin, plant, t, q, qd, tau, qdd, fr, dyn)


@njit(cache=True)
def step(
    kin: Kinematics,
    plant: np.ndarray,
    t: float,
    state: np.ndarray,
    tau: np.ndarray,
    period: float,
    substeps: int,
    rk4: bool,
    fr: Frames,
    dyn: Dynamics,
    st: Stages,
) -> None:
    """Advance state = [q, q'] in place by one control period.

    The torque is held (zero-order hold) over the period; the period is cut into `substeps`
    steps of classic RK4 (rk4=True) or forward Euler.
    """
    if kin.kind == PLANAR2:
        planar2.step(plant, t, state, tau[0], tau[1], period, substeps, rk4)
        return
    n = kin.joint_type.shape[0]
    h = period / substeps
    hh = 0.5 * h
    y = state
    slopes = (st.k1, st.k2, st.k3, st.k4)
    q, qd, qdd = st.qs, st.qds, st.qdds  # the stage's state, apart: no array views on the hot path
    for s in range(substeps):
        tn = t + s * h
        # The stages through one call of the dynamics: numba inlines it at each call, and a
        # copy per stage took that much longer to compile.
        for stage in range(4 if rk4 else 1):
            if stage == 0:
                ts = tn
                for i in range(n):
                    q[i], qd[i] = y[i], y[n + i]
            else:
                # at tn + h/2 from the slope before (twice), then at tn + h
                c = h if stage == 3 else hh
                ts = tn + c
                before = slopes[stage - 1]
                for i in range(n):
                    q[i] = y[i] + c * before[i]
                    qd[i] = y[n + i] + c * before[n + i]
            forward_dynamics(kin, plant, ts, q, qd, tau, qdd, fr, dyn)
            k = slopes[stage]
            for i in range(n):
                k[i] = qd[i]
                k[n + i] = qdd[i]
        k1, k2, k3, k4 = slopes
        if rk4:
            s6 = h / 6.0
            for i in range(2 * n):
                y[i] += s6 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        else:
            for i in range(n):
                y[i] = y[i] + h * y[n + i]
            for i in range(n):
                y[n + i] = y[n + i] + h * k1[n + i]


#: rig.arm.kinematics' buffers taken apart inside compiled code (the processes' cycle path, and
#: each parallel task of a batch)
arm_of = njit(cache=True)(arm_from)
frames_in = njit(cache=True)(frames_of)
dynamics_in = njit(cache=True)(dynamics_of)
stages_in = njit(cache=True)(stages_of)
law_in = njit(cache=True)(law_of)
workspace_size_in = njit(cache=True)(workspace_size)


@njit(cache=True)
def physics_step(
    arm_f: np.ndarray,
    arm_i: np.ndarray,
    ws_buf: np.ndarray,
    plant: np.ndarray,
    t: float,
    state: np.ndarray,
    tau: np.ndarray,
    period: float,
    substeps: int,
    rk4: bool,
) -> None:
    """step() for the emulator's cycle: the arm and the workspace as rig.arm.kinematics'
    buffers (arm_buffers, Workspace.buf), the few arrays numba takes from Python quickly."""
    if arm_i[0] == PLANAR2:  # its kind (arm_buffers): no views needed
        planar2.step(plant, t, state, tau[0], tau[1], period, substeps, rk4)
        return
    kin, _ = arm_of(arm_f, arm_i)
    n, m = kin.joint_type.shape[0], kin.axes.shape[0]
    fr, dyn, st = frames_in(ws_buf, n, m), dynamics_in(ws_buf, n, m), stages_in(ws_buf, n, m)
    step(kin, plant, t, state, tau, period, substeps, rk4, fr, dyn, st)
