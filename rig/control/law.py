"""The one control law behind AILC, ASL-PD and ILC, and its learning update.

    F^i(t) = K_p^i e^i + K_d^i e'^i + H^i(t),   e = x_d - x (task space)   eq. (4)
    tau    = J(q)^T F
    H^{i+1}[k] = H^i[k] + alpha (L_p e^i[k+s] + L_d e'^i[k+s])             eq. (6)

With L = K^i (and lead s = 0) the update is the paper's alpha F_e^i; ILC uses
fixed learning gains Gamma instead. The gains are diagonal, as in the paper.
These kernels are what both the offline simulator and the controller process
run, cycle by cycle.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from rig.arm.model import task_state, transpose_map


@njit(cache=True, inline="always")
def control_law(
    l1: float,
    l2: float,
    q1: float,
    q2: float,
    qd1: float,
    qd2: float,
    xd1: float,
    xd2: float,
    vd1: float,
    vd2: float,
    kp1: float,
    kp2: float,
    kd1: float,
    kd2: float,
    h1: float,
    h2: float,
) -> tuple[float, float, float, float, float, float, float, float, float, float, float, float]:
    """One cycle of the law from a measured joint state.

    Returns (x1, x2, e1, e2, ed1, ed2, Fe1, Fe2, F1, F2, tau1, tau2).
    """
    x1, x2, v1, v2 = task_state(l1, l2, q1, q2, qd1, qd2)
    e1, e2 = xd1 - x1, xd2 - x2
    ed1, ed2 = vd1 - v1, vd2 - v2
    fe1 = kp1 * e1 + kd1 * ed1
    fe2 = kp2 * e2 + kd2 * ed2
    F1, F2 = fe1 + h1, fe2 + h2
    tau1, tau2 = transpose_map(l1, l2, q1, q2, F1, F2)
    return x1, x2, e1, e2, ed1, ed2, fe1, fe2, F1, F2, tau1, tau2


@njit(cache=True)
def learn(
    H: np.ndarray,
    e: np.ndarray,
    ed: np.ndarray,
    alpha: float,
    lp1: float,
    lp2: float,
    ld1: float,
    ld2: float,
    lead: int,
    n_valid: int,
) -> None:
    """H[k] += alpha (L_p e[k+lead] + L_d e'[k+lead]) in place, over the samples recorded.

    Samples past n_valid (an aborted trial) or past the end teach nothing.
    """
    n = H.shape[0]
    for k in range(n):
        j = k + lead
        if j >= n_valid or j >= n:
            break
        H[k, 0] += alpha * (lp1 * e[j, 0] + ld1 * ed[j, 0])
        H[k, 1] += alpha * (lp2 * e[j, 1] + ld2 * ed[j, 1])
