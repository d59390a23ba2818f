"""The offline simulator's compiled inner loop: iterations x samples of arm + law.

Everything it computes comes from the shared kernels (rig.arm.model,
rig.control.law, rig.units); this module only sequences them on the control
grid t_k = k T, k = 0..N, with a zero-order hold of the torque and an
actuation delay of `delay` periods (0: the paper's ideal sampled loop, 1: a
CiA 402 drive, where the torque sent after SYNC k acts from SYNC k+1).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from rig.arm.model import L1, L2, step
from rig.control.law import learn
from rig.control.trace import E1, E2, ED1, ED2, F1, F2, NCH, TA1, TA2, control_step, trial_metrics
from rig.units import actuate, sense

# Trial status: -1 completed, >= 0 diverged at that sample, NOT_RUN after a divergence.
COMPLETED = -1
NOT_RUN = -2


@njit(cache=True)
def run_trial(
    plant: np.ndarray,
    state0: np.ndarray,
    xd: np.ndarray,
    vd: np.ndarray,
    H: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    period: float,
    substeps: int,
    rk4: bool,
    delay: int,
    drive: np.ndarray,
    quantise: bool,
    saturate: bool,
    limits: np.ndarray,
    trace: np.ndarray,
) -> int:
    """One trial; fills trace[k] for each sample; returns COMPLETED or the sample it diverged at.

    drive = [rated1, rated2, max_permille1, max_permille2, increments1, increments2];
    limits = [max joint speed (rad/s), max task error (m)].
    """
    n = xd.shape[0]
    l1, l2 = plant[L1], plant[L2]
    state = state0.copy()
    pending = np.zeros((delay + 1, 2))  # commands in flight to the drives
    for k in range(n):
        q1, qd1 = sense(state[0], state[2], drive[4], quantise)
        q2, qd2 = sense(state[1], state[3], drive[5], quantise)
        r = trace[k]
        t1, t2 = control_step(l1, l2, q1, q2, qd1, qd2, xd[k], vd[k], kp, kd, H[k], r)
        slot = k % (delay + 1)
        pending[slot, 0] = actuate(t1, drive[0], drive[2], quantise, saturate)
        pending[slot, 1] = actuate(t2, drive[1], drive[3], quantise, saturate)
        # The command of sample k - delay acts now; before any has arrived, none does.
        if k >= delay:
            a1, a2 = pending[(k - delay) % (delay + 1), 0], pending[(k - delay) % (delay + 1), 1]
        else:
            a1 = a2 = 0.0
        r[TA1], r[TA2] = pending[slot, 0], pending[slot, 1]
        f1, f2, e1, e2 = r[F1], r[F2], r[E1], r[E2]
        if not (
            math.isfinite(state[0] + state[1] + state[2] + state[3] + f1 + f2)
            and abs(state[2]) <= limits[0]
            and abs(state[3]) <= limits[0]
            and abs(e1) <= limits[1]
            and abs(e2) <= limits[1]
        ):
            return k
        if k + 1 < n:
            step(plant, k * period, state, a1, a2, period, substeps, rk4)
    return COMPLETED


@njit(cache=True)
def run_iterations(
    plants: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    alpha: np.ndarray,
    lp: np.ndarray,
    ld: np.ndarray,
    lead: int,
    state0: np.ndarray,
    xd: np.ndarray,
    vd: np.ndarray,
    period: float,
    substeps: int,
    rk4: bool,
    delay: int,
    drive: np.ndarray,
    quantise: bool,
    saturate: bool,
    limits: np.ndarray,
    traces: np.ndarray,
    metrics: np.ndarray,
    status: np.ndarray,
) -> None:
    """All iterations of one controller on one scenario, learning between them.

    Iteration j uses plants[j] (its payload and disturbance), gains kp[j], kd[j]
    and, after the trial, H += alpha[j] (lp[j] e + ld[j] e'). traces holds
    either one trace per iteration or a single scratch trace (traces.shape[0] == 1).
    A diverged trial ends the run: later iterations are NOT_RUN.
    """
    n_iter = plants.shape[0]
    n = xd.shape[0]
    H = np.zeros((n, 2))
    for j in range(n_iter):
        status[j] = NOT_RUN
    for j in range(n_iter):
        trace = traces[j if traces.shape[0] == n_iter else 0]
        s = run_trial(
            plants[j], state0, xd, vd, H, kp[j], kd[j], period, substeps, rk4, delay,
            drive, quantise, saturate, limits, trace,
        )  # fmt: skip
        status[j] = s
        n_valid = n if s == COMPLETED else s + 1
        trial_metrics(trace, n_valid, metrics[j])
        if s != COMPLETED:
            return
        learn(H, trace[:, E1:E2 + 1], trace[:, ED1:ED2 + 1], alpha[j],
              lp[j, 0], lp[j, 1], ld[j, 0], ld[j, 1], lead, n_valid)  # fmt: skip


@njit(cache=True, parallel=True)
def run_batch(
    plants: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    alpha: np.ndarray,
    lp: np.ndarray,
    ld: np.ndarray,
    lead: np.ndarray,
    state0: np.ndarray,
    xd: np.ndarray,
    vd: np.ndarray,
    period: float,
    substeps: int,
    rk4: bool,
    delay: int,
    drive: np.ndarray,
    quantise: bool,
    saturate: bool,
    limits: np.ndarray,
    metrics: np.ndarray,
    status: np.ndarray,
) -> None:
    """run_iterations for S scenarios at once (leading axis S), in parallel over the cores.

    The scenarios share the control grid and the trajectory; each has its own
    plants, gains, learning and initial state. Only metrics are kept.
    """
    S = plants.shape[0]
    n = xd.shape[0]
    for s in prange(S):
        scratch = np.empty((1, n, NCH))
        run_iterations(
            plants[s], kp[s], kd[s], alpha[s], lp[s], ld[s], lead[s], state0[s], xd, vd,
            period, substeps, rk4, delay, drive, quantise, saturate, limits,
            scratch, metrics[s], status[s],
        )  # fmt: skip
