"""The offline simulator's compiled inner loop: iterations x samples of arm + law.

Everything it computes comes from the shared kernels (rig.arm.model,
rig.control.law, rig.units); this module only sequences them on the control
grid t_k = k T, k = 0..N, with a zero-order hold of the torque and an
actuation delay of `delay` periods (0: the paper's ideal sampled loop, 1: a
CiA 402 drive, where the torque sent after SYNC k acts from SYNC k+1).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from rig.arm.model import L1, L2, step
from rig.control.law import learn
from rig.control.trace import E1, E2, ED1, ED2, F1, F2, NCH, TA1, TA2, control_step, trial_metrics
from rig.units import actuate, sense

# Trial status: -1 completed, >= 0 diverged at that sample, NOT_RUN after a divergence.
COMPLETED = -1
NOT_RUN = -2


class Trajectory(NamedTuple):
    """The trial on its control grid: the desired task path at t_k = k period, k = 0..N."""

    xd: np.ndarray  # (N + 1, 2) position, m
    vd: np.ndarray  # (N + 1, 2) velocity, m/s
    period: float  # T, s


class Drives(NamedTuple):
    """The drives between the law and the arm, per joint as the joints see them (through the
    gear), and which of their effects the simulation reproduces."""

    rated: np.ndarray  # (2,) rated torque, N m
    max_permille: np.ndarray  # (2,) torque limit, per mille of rated
    increments: np.ndarray  # (2,) encoder increments per joint revolution
    delay: int  # control periods from a command to its torque acting
    quantise: bool
    saturate: bool


class Sim(NamedTuple):
    """The simulator's own settings: how the arm is integrated over a period, and when a
    trial counts as diverged."""

    substeps: int
    rk4: bool  # classic RK4, else forward Euler
    max_joint_speed: float  # rad/s
    max_task_error: float  # m


class ControlSchedule(NamedTuple):
    """The controller, one row per iteration j: the feedback gains of trial j and the
    learning update after it, H += alpha[j] (lp[j] e + ld[j] e') read lead[j] samples ahead."""

    kp: np.ndarray  # (n_iter, 2)
    kd: np.ndarray  # (n_iter, 2)
    alpha: np.ndarray  # (n_iter,)
    lp: np.ndarray  # (n_iter, 2)
    ld: np.ndarray  # (n_iter, 2)
    lead: np.ndarray  # (n_iter,) int64: a row per iteration like every field, so a batch stacks them alike


@njit(cache=True)
def run_trial(
    plant: np.ndarray,
    state0: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    H: np.ndarray,
    trajectory: Trajectory,
    drives: Drives,
    sim: Sim,
    trace: np.ndarray,
) -> int:
    """One trial with gains kp, kd and feedforward H; fills trace[k] for each sample; returns
    COMPLETED or the sample it diverged at."""
    xd, vd, period = trajectory.xd, trajectory.vd, trajectory.period
    rated, max_permille, increments = drives.rated, drives.max_permille, drives.increments
    delay, quantise, saturate = drives.delay, drives.quantise, drives.saturate
    n = xd.shape[0]
    l1, l2 = plant[L1], plant[L2]
    state = state0.copy()
    pending = np.zeros((delay + 1, 2))  # commands in flight to the drives
    for k in range(n):
        q1, qd1 = sense(state[0], state[2], increments[0], quantise)
        q2, qd2 = sense(state[1], state[3], increments[1], quantise)
        r = trace[k]
        t1, t2 = control_step(l1, l2, q1, q2, qd1, qd2, xd[k], vd[k], kp, kd, H[k], r)
        slot = k % (delay + 1)
        pending[slot, 0] = actuate(t1, rated[0], max_permille[0], quantise, saturate)
        pending[slot, 1] = actuate(t2, rated[1], max_permille[1], quantise, saturate)
        # The command of sample k - delay acts now; before any has arrived, none does.
        if k >= delay:
            a1, a2 = pending[(k - delay) % (delay + 1), 0], pending[(k - delay) % (delay + 1), 1]
        else:
            a1 = a2 = 0.0
        r[TA1], r[TA2] = pending[slot, 0], pending[slot, 1]
        f1, f2, e1, e2 = r[F1], r[F2], r[E1], r[E2]
        if not (
            math.isfinite(state[0] + state[1] + state[2] + state[3] + f1 + f2)
            and abs(state[2]) <= sim.max_joint_speed
            and abs(state[3]) <= sim.max_joint_speed
            and abs(e1) <= sim.max_task_error
            and abs(e2) <= sim.max_task_error
        ):
            return k
        if k + 1 < n:
            step(plant, k * period, state, a1, a2, period, sim.substeps, sim.rk4)
    return COMPLETED


@njit(cache=True)
def run_iterations(
    plants: np.ndarray,
    schedule: ControlSchedule,
    state0: np.ndarray,
    trajectory: Trajectory,
    drives: Drives,
    sim: Sim,
    traces: np.ndarray,
    metrics: np.ndarray,
    status: np.ndarray,
) -> None:
    """All iterations of one controller on one scenario, learning between them.

    Iteration j runs plants[j] (its payload and disturbance) under schedule row j.
    traces holds either one trace per iteration or a single scratch trace
    (traces.shape[0] == 1). A diverged trial ends the run: later iterations are NOT_RUN.
    """
    n_iter = plants.shape[0]
    n = trajectory.xd.shape[0]
    lp, ld = schedule.lp, schedule.ld
    H = np.zeros((n, 2))
    for j in range(n_iter):
        status[j] = NOT_RUN
    for j in range(n_iter):
        trace = traces[j if traces.shape[0] == n_iter else 0]
        s = run_trial(plants[j], state0, schedule.kp[j], schedule.kd[j], H, trajectory, drives, sim, trace)
        status[j] = s
        n_valid = n if s == COMPLETED else s + 1
        trial_metrics(trace, n_valid, metrics[j])
        if s != COMPLETED:
            return
        learn(H, trace[:, E1:E2 + 1], trace[:, ED1:ED2 + 1], schedule.alpha[j],
              lp[j, 0], lp[j, 1], ld[j, 0], ld[j, 1], schedule.lead[j], n_valid)  # fmt: skip


@njit(cache=True, parallel=True)
def run_batch(
    plants: np.ndarray,
    schedules: ControlSchedule,
    state0: np.ndarray,
    trajectory: Trajectory,
    drives: Drives,
    sim: Sim,
    metrics: np.ndarray,
    status: np.ndarray,
) -> None:
    """run_iterations for S scenarios at once, in parallel over the cores.

    plants, state0, metrics, status and every field of schedules have a leading
    axis S. The scenarios share the trajectory, the drives and the sim settings;
    each has its own plants, controller and initial state. Only metrics are kept.
    """
    S = plants.shape[0]
    n = trajectory.xd.shape[0]
    sc = schedules
    for s in prange(S):
        scratch = np.empty((1, n, NCH))
        schedule = ControlSchedule(sc.kp[s], sc.kd[s], sc.alpha[s], sc.lp[s], sc.ld[s], sc.lead[s])
        run_iterations(
            plants[s], schedule, state0[s], trajectory, drives, sim, scratch, metrics[s], status[s]
        )
