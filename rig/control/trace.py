"""One sample of the law on the control grid, and the per-trial record both the simulator
and the controller keep: the same kernels, so their traces and summaries agree by construction.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from rig.control.law import control_law

# Channels of a trial trace, one row per sample k.
TRACE_CHANNELS = (
    "q1", "q2", "qd1", "qd2",  # measured joint state
    "x1", "x2", "e1", "e2", "ed1", "ed2",
    "F1", "F2",  # task force F = F_e + H
    "tau1", "tau2",  # commanded joint torque J^T F
    "tau_applied1", "tau_applied2",  # what the drives produce for it (limited, quantised)
)  # fmt: skip
NCH = len(TRACE_CHANNELS)
Q1, Q2, QD1, QD2, X1, X2, E1, E2, ED1, ED2, F1, F2, T1, T2, TA1, TA2 = range(NCH)

# Per-trial metrics.
METRICS = (
    "max_e1", "max_e2", "rms_e1", "rms_e2",
    "max_F1", "max_F2", "max_tau1", "max_tau2",
)  # fmt: skip
NMET = len(METRICS)

#: the field names IterationSummary and IterationResult give METRICS, two axes each
METRIC_PAIRS = ("max_e", "rms_e", "max_F", "max_tau")


def metric_pairs(met: np.ndarray) -> dict[str, tuple[float, float]]:
    """A metrics vector as those fields' keyword arguments: {"max_e": (e1, e2), ...}."""
    return {name: (float(met[2 * j]), float(met[2 * j + 1])) for j, name in enumerate(METRIC_PAIRS)}


@njit(cache=True)
def control_step(
    l1: float,
    l2: float,
    q1: float,
    q2: float,
    qd1: float,
    qd2: float,
    xd: np.ndarray,
    vd: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    h: np.ndarray,
    row: np.ndarray,
) -> tuple[float, float]:
    """The law at one sample from the measured joint state; records the row, returns tau."""
    x1, x2, e1, e2, ed1, ed2, _, _, f1, f2, t1, t2 = control_law(
        l1, l2, q1, q2, qd1, qd2, xd[0], xd[1], vd[0], vd[1], kp[0], kp[1], kd[0], kd[1], h[0], h[1]
    )
    row[Q1], row[Q2], row[QD1], row[QD2] = q1, q2, qd1, qd2
    row[X1], row[X2], row[E1], row[E2], row[ED1], row[ED2] = x1, x2, e1, e2, ed1, ed2
    row[F1], row[F2], row[T1], row[T2] = f1, f2, t1, t2
    return t1, t2


@njit(cache=True)
def trial_metrics(trace: np.ndarray, n: int, out: np.ndarray) -> None:
    """Max and RMS |e| per axis, max |F| and max |tau| over the first n samples."""
    for c in range(NMET):
        out[c] = 0.0
    if n == 0:
        return
    s1 = s2 = 0.0
    for k in range(n):
        r = trace[k]
        out[0] = max(out[0], abs(r[E1]))
        out[1] = max(out[1], abs(r[E2]))
        s1 += r[E1] * r[E1]
        s2 += r[E2] * r[E2]
        out[4] = max(out[4], abs(r[F1]))
        out[5] = max(out[5], abs(r[F2]))
        out[6] = max(out[6], abs(r[T1]))
        out[7] = max(out[7], abs(r[T2]))
    out[2] = math.sqrt(s1 / n)
    out[3] = math.sqrt(s2 / n)


def warm_up() -> None:
    """Call every kernel on the cycle path once: the first call of a numba kernel loads
    (or compiles) it, which takes far longer than a control period."""
    from rig.arm.model import forward_kinematics, jacobian, plant_vector, step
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

    row = np.zeros(NCH)
    two = np.zeros(2)
    control_step(1.0, 1.0, 0.1, 0.2, 0.0, 0.0, two, two, two, two, two, row)
    trial_metrics(np.zeros((2, NCH)), 2, np.zeros(NMET))
    learn(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)), 1.0, 1.0, 1.0, 1.0, 1.0, 0, 2)
    torque_to_permille(1.0, 100.0, 1000.0)
    permille_to_torque(1.0, 100.0)
    increments_to_rad(1.0, 4096.0)
    rad_to_increments(1.0, 4096.0)
    actuate(1.0, 100.0, 1000.0, True, True)
    sense(0.1, 0.1, 4096.0, True)
    round_half_away(1.5)
    jacobian(1.0, 1.0, 0.1, 0.2)
    forward_kinematics(1.0, 1.0, 0.1, 0.2)
    plant = plant_vector((1.0, 1.0), (1.66, 0.42, 0.63, 3.75, 1.25), 9.8)
    step(plant, 0.0, np.zeros(4), 0.0, 0.0, 0.001, 1, True)
