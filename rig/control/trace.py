"""One sample of the law on the control grid, and the per-trial record both the simulator
and the controller keep: the same kernels, so their traces and summaries agree by construction.

A trial's trace is one row per sample k, its columns laid out by `Layout(n, m)` for an arm of
n joints and m task axes: q, q', x, e, e', F, tau (commanded) and the torque the drives apply.
For the paper's (2, 2) the columns are q1 q2 qd1 qd2 x1 x2 e1 e2 ed1 ed2 F1 F2 tau1 tau2
tau_applied1 tau_applied2, in that order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit

from rig.arm import planar2
from rig.arm.kernels import arm_of, frames_in, law_in
from rig.arm.kinematics import PLANAR2, Frames, Kinematics, LawScratch, Posture
from rig.control.law import control_law
from rig.units import increments_to_rad, permille_to_torque, torque_to_permille

#: the trace's blocks in column order, each n (joint) or m (task axis) wide
BLOCKS = (
    ("q", "n"),
    ("qd", "n"),
    ("x", "m"),
    ("e", "m"),
    ("ed", "m"),
    ("F", "m"),
    ("tau", "n"),
    ("tau_applied", "n"),
)
#: per-trial metrics, in order: max |e| and rms e per task axis, max |F| per task axis, max
#: |tau| per joint (the field names IterationSummary and IterationResult give them)
METRIC_BLOCKS = (("max_e", "m"), ("rms_e", "m"), ("max_F", "m"), ("max_tau", "n"))


@dataclass(frozen=True)
class Layout:
    """Where each block of a trace row and of a metrics vector starts, for n joints and m axes."""

    n: int
    m: int

    def width(self, size: str) -> int:
        return self.n if size == "n" else self.m

    def offset(self, block: str) -> int:
        at = 0
        for name, size in BLOCKS:
            if name == block:
                return at
            at += self.width(size)
        raise KeyError(block)

    def columns(self, block: str) -> slice:
        size = dict(BLOCKS)[block]
        start = self.offset(block)
        return slice(start, start + self.width(size))

    @cached_property
    def block_columns(self) -> dict[str, slice]:
        """columns() of every block, worked out once: a sample is published every cycle."""
        return {name: self.columns(name) for name, _ in BLOCKS}

    @property
    def channels(self) -> int:
        return 4 * self.n + 4 * self.m

    def channel_names(self) -> tuple[str, ...]:
        """q1, q2, ..., tau_applied<n>: each block's columns numbered from 1."""
        return tuple(f"{name}{i + 1}" for name, size in BLOCKS for i in range(self.width(size)))

    @property
    def metrics(self) -> int:
        return 3 * self.m + self.n

    def metric_slice(self, block: str) -> slice:
        at = 0
        for name, size in METRIC_BLOCKS:
            w = self.width(size)
            if name == block:
                return slice(at, at + w)
            at += w
        raise KeyError(block)


def metric_fields(layout: Layout, met: np.ndarray) -> dict[str, tuple[float, ...]]:
    """A metrics vector as IterationSummary's and IterationResult's keyword arguments."""
    return {name: tuple(float(v) for v in met[layout.metric_slice(name)]) for name, _ in METRIC_BLOCKS}


@njit(cache=True)
def control_step(
    kin: Kinematics,
    q: np.ndarray,
    qd: np.ndarray,
    xd: np.ndarray,
    vd: np.ndarray,
    target_R: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    h: np.ndarray,
    posture: Posture,
    row: np.ndarray,
    fr: Frames,
    law: LawScratch,
) -> None:
    """The law at one sample from the measured joint state; records the row; the torque is
    law.tau."""
    n = kin.joint_type.shape[0]
    m = kin.axes.shape[0]
    control_law(kin, q, qd, xd, vd, target_R, kp, kd, h, posture, fr, law)
    for j in range(n):
        row[j] = q[j]
        row[n + j] = qd[j]
        row[2 * n + 4 * m + j] = law.tau[j]
    for i in range(m):
        row[2 * n + i] = law.x[i]
        row[2 * n + m + i] = law.e[i]
        row[2 * n + 2 * m + i] = law.ed[i]
        row[2 * n + 3 * m + i] = law.F[i]


@njit(cache=True)
def planar2_control_step(
    l1: float,
    l2: float,
    q: np.ndarray,
    qd: np.ndarray,
    xd: np.ndarray,
    vd: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    h: np.ndarray,
    row: np.ndarray,
    tau: np.ndarray,
    e: np.ndarray,
) -> None:
    """control_step for the paper's arm in scalars, the torque in tau and the error in e: the arithmetic of
    rig.control.law.control_law and rig.arm.kernels.task_state in their order (v = J q' row by
    row, F = (K_p e + K_d e') + H, tau = J^T F column by column), without the records of arrays
    that the generic step passes: a call that passes them costs about 20 ns an array here."""
    x1, x2 = planar2.forward_kinematics(l1, l2, q[0], q[1])
    j11, j12, j21, j22 = planar2.jacobian(l1, l2, q[0], q[1])
    v1 = j11 * qd[0] + j12 * qd[1]
    v2 = j21 * qd[0] + j22 * qd[1]
    e1, e2 = xd[0] - x1, xd[1] - x2
    ed1, ed2 = vd[0] - v1, vd[1] - v2
    f1 = kp[0] * e1 + kd[0] * ed1 + h[0]
    f2 = kp[1] * e2 + kd[1] * ed2 + h[1]
    tau[0] = j11 * f1 + j21 * f2
    tau[1] = j12 * f1 + j22 * f2
    e[0], e[1] = e1, e2
    row[0], row[1], row[2], row[3] = q[0], q[1], qd[0], qd[1]
    row[4], row[5], row[6], row[7], row[8], row[9] = x1, x2, e1, e2, ed1, ed2
    row[10], row[11], row[12], row[13] = f1, f2, tau[0], tau[1]


@njit(cache=True)
def control_cycle(
    arm_f: np.ndarray,
    arm_i: np.ndarray,
    ws_buf: np.ndarray,
    gains: np.ndarray,
    xd: np.ndarray,
    vd: np.ndarray,
    H: np.ndarray,
    trace: np.ndarray,
    state: np.ndarray,
    k: int,
) -> None:
    """control_step at sample k for the controller's cycle: the arm and the workspace as
    rig.arm.kinematics' buffers (arm_buffers, Workspace.buf), gains = (K_p, K_d, R_d row by
    row), state = (q, q'): the few arrays numba takes from Python quickly."""
    if arm_i[0] == PLANAR2:  # its kind (arm_buffers); the link lengths lead the floats
        law = law_in(ws_buf, 2, 2)
        planar2_control_step(
            arm_f[0],
            arm_f[1],
            state[:2],
            state[2:],
            xd[k],
            vd[k],
            gains[:2],
            gains[2:4],
            H[k],
            trace[k],
            law.tau,
            law.e,
        )
        return
    kin, posture = arm_of(arm_f, arm_i)
    n = kin.joint_type.shape[0]
    m = kin.axes.shape[0]
    fr, law = frames_in(ws_buf, n, m), law_in(ws_buf, n, m)
    target_R = gains[2 * m : 2 * m + 9].reshape((3, 3))
    control_step(
        kin,
        state[:n],
        state[n:],
        xd[k],
        vd[k],
        target_R,
        gains[:m],
        gains[m : 2 * m],
        H[k],
        posture,
        trace[k],
        fr,
        law,
    )


#: trial_cycle's verdicts: why a trial stops at this sample (GOES_ON: it does not), in the
#: order they are looked for
GOES_ON, NON_FINITE, TASK_ERROR, ROTATION_ERROR = 0, 1, 2, 3
JOINT_SPEED, POSITION_LIMIT, SPEED_LIMIT, TORQUE_LIMIT = 4, 5, 6, 7


def drive_row(
    joints: Sequence[tuple[int, int, float, float, int]],
    limits: Sequence[tuple[float, float, float, float]],
    bounds: tuple[float, float, float, float],
    rotation_axes: Sequence[bool],
) -> np.ndarray:
    """trial_cycle's `drives` vector: per joint its mapping (direction, zero offset, increments
    per joint revolution, joint torque of 1000 per mille, max per mille) and its limits
    (position min and max, speed, torque; inf: none), then the bounds (max task error, max
    rotation error, max joint speed, stop time) and 1 for each rotation axis, 0 for a position."""
    n = len(joints)
    row = np.zeros(9 * n + 4 + len(rotation_axes))
    for j, (mapping, limit) in enumerate(zip(joints, limits, strict=True)):
        row[j : 9 * n : n] = (*mapping, *limit)
    row[9 * n : 9 * n + 4] = bounds
    row[9 * n + 4 :] = [1.0 if r else 0.0 for r in rotation_axes]
    return row


@njit(cache=True, inline="always")
def limit_verdict(
    state: np.ndarray, drives: np.ndarray, tau: np.ndarray, torque: bool, verdict: np.ndarray
) -> int:
    """The first joint, in order, that would leave its position range within the stop time at
    its speed, is beyond its speed limit, or (torque) asks more than its torque limit: its
    verdict, with verdict[0] = the joint; GOES_ON if none. state = (q, q'); drives: drive_row."""
    n = state.shape[0] // 2
    stop_time = drives[9 * n + 3]
    for j in range(n):
        verdict[0] = j
        q, qd = state[j], state[n + j]
        lo, hi = drives[5 * n + j], drives[6 * n + j]
        ahead = q + qd * stop_time
        if not (lo <= q <= hi and lo <= ahead <= hi):
            return POSITION_LIMIT
        if abs(qd) > drives[7 * n + j]:
            return SPEED_LIMIT
        if torque and abs(tau[j]) > drives[8 * n + j]:
            return TORQUE_LIMIT
    return GOES_ON


@njit(cache=True)
def hold_limits(state: np.ndarray, drives: np.ndarray, verdict: np.ndarray) -> int:
    """limit_verdict for the hold, whose torque is clamped rather than checked."""
    return limit_verdict(state, drives, state, False, verdict)


@njit(cache=True)
def trial_cycle(
    arm_f: np.ndarray,
    arm_i: np.ndarray,
    ws_buf: np.ndarray,
    gains: np.ndarray,
    xd: np.ndarray,
    vd: np.ndarray,
    H: np.ndarray,
    trace: np.ndarray,
    state: np.ndarray,
    k: int,
    drives: np.ndarray,
    io: np.ndarray,
    verdict: np.ndarray,
) -> int:
    """The controller's trial sample k in one call: the joint state from the drives' latest
    TPDOs, control_cycle, the checks that stop a trial, and the drives' target torques.

    io = (position increments, velocity increments, sensed, per mille), n each: a joint not
    sensed yet keeps its state; the per mille are written. drives: drive_row. Returns the
    verdict (GOES_ON or why the trial stops) with verdict = (joint, value) for the message; the
    per mille and the applied torque of the trace are written only if the trial goes on. The
    arithmetic of rig.drive.mapping.JointMapping and of the checks in their order, bit for bit."""
    n = state.shape[0] // 2
    m = xd.shape[1]
    for j in range(n):
        if io[2 * n + j]:
            d, ipr = drives[j], drives[2 * n + j]
            state[j] = d * increments_to_rad(float(io[j]) - drives[n + j], ipr)
            state[n + j] = d * increments_to_rad(float(io[n + j]), ipr)
    control_cycle(arm_f, arm_i, ws_buf, gains, xd, vd, H, trace, state, k)
    law = law_in(ws_buf, n, m)
    tau, e = law.tau, law.e
    b = 9 * n
    e_pos = e_rot = 0.0
    for i in range(m):
        a = abs(e[i])
        if drives[b + 4 + i] != 0.0:
            if a > e_rot:
                e_rot = a
        elif a > e_pos:
            e_pos = a
    speed = abs(state[n])
    for j in range(1, n):
        if abs(state[n + j]) > speed:
            speed = abs(state[n + j])
    for j in range(n):
        if not math.isfinite(tau[j]):
            return NON_FINITE
    if e_pos > drives[b]:
        verdict[1] = e_pos
        return TASK_ERROR
    if e_rot > drives[b + 1]:
        verdict[1] = e_rot
        return ROTATION_ERROR
    if speed > drives[b + 2]:
        verdict[1] = speed
        return JOINT_SPEED
    why = limit_verdict(state, drives, tau, True, verdict)
    if why != GOES_ON:
        return why
    row = trace[k]
    applied = row.shape[0] - n
    for j in range(n):
        d, rated = drives[j], drives[3 * n + j]
        pm = torque_to_permille(d * tau[j], rated, drives[4 * n + j])
        io[3 * n + j] = pm
        row[applied + j] = d * permille_to_torque(float(pm), rated)
    return GOES_ON


@njit(cache=True)
def trial_metrics(trace: np.ndarray, count: int, n: int, m: int, out: np.ndarray) -> None:
    """Max and RMS |e| per axis, max |F| per axis and max |tau| per joint over the first
    `count` samples (METRIC_BLOCKS' order)."""
    for c in range(out.shape[0]):
        out[c] = 0.0
    if count == 0:
        return
    E, F, T = 2 * n + m, 2 * n + 3 * m, 2 * n + 4 * m
    sums = np.zeros(m)
    for k in range(count):
        r = trace[k]
        for i in range(m):
            out[i] = max(out[i], abs(r[E + i]))
            sums[i] += r[E + i] * r[E + i]
            out[2 * m + i] = max(out[2 * m + i], abs(r[F + i]))
        for j in range(n):
            out[3 * m + j] = max(out[3 * m + j], abs(r[T + j]))
    for i in range(m):
        out[m + i] = math.sqrt(sums[i] / count)


def warm_up(kin: Kinematics, plant: np.ndarray | None = None) -> None:
    """Call every kernel on the cycle path once for this arm (the dynamics too, given a plant
    vector): the first call of a numba kernel loads (or compiles) it, which takes far longer
    than a control period."""
    from rig.arm.kernels import physics_step, step
    from rig.arm.kinematics import arm_buffers, no_posture, workspace
    from rig.control.law import learn
    from rig.units import (
        actuate,
        increments_to_rad,
        permille_to_torque,
        rad_to_increments,
        round_half_away,
        sense,
        torque_to_permille,
    )

    n, m = kin.n, kin.m
    lay = Layout(n, m)
    ws = workspace(n, m)
    row = np.zeros(lay.channels)
    q = np.full(n, 0.1)
    zn, zm = np.zeros(n), np.zeros(m)
    control_step(kin, q, zn, zm, zm, np.eye(3), zm, zm, zm, no_posture(n), row, ws.frames, ws.law)
    arm_f, arm_i = arm_buffers(kin, no_posture(n))
    traj = np.zeros((2, m))
    drives = drive_row(
        [(1, 0, 4096.0, 100.0, 1000)] * n, [(-1.0, 1.0, 1.0, 1.0)] * n, (1.0, 1.0, 1.0, 0.0), [False] * m
    )
    io, verdict = np.zeros(4 * n, dtype=np.int64), np.zeros(2)
    trial_cycle(
        arm_f,
        arm_i,
        ws.buf,
        np.zeros(2 * m + 9),
        traj,
        traj,
        traj,
        np.zeros((2, lay.channels)),
        np.concatenate([q, zn]),
        0,
        drives,
        io,
        verdict,
    )
    hold_limits(np.concatenate([q, zn]), drives, verdict)
    trial_metrics(np.zeros((2, lay.channels)), 2, n, m, np.zeros(lay.metrics))
    trace = np.zeros((2, lay.channels))  # e and e' as the controller passes them: views of its trace
    learn(np.zeros((2, m)), trace[:, lay.columns("e")], trace[:, lay.columns("ed")], 1.0, zm, zm, 0, 2)
    torque_to_permille(1.0, 100.0, 1000.0)
    permille_to_torque(1.0, 100.0)
    increments_to_rad(1.0, 4096.0)
    rad_to_increments(1.0, 4096.0)
    actuate(1.0, 100.0, 1000.0, True, True)
    sense(0.1, 0.1, 4096.0, True)
    round_half_away(1.5)
    if plant is not None:
        step(kin, plant, 0.0, np.concatenate([q, zn]), zn, 0.001, 1, True, ws.frames, ws.dyn, ws.stages)
        physics_step(arm_f, arm_i, ws.buf, plant, 0.0, np.concatenate([q, zn]), zn, 0.001, 1, True)
