"""The plant vector: the arm's parameters as one float array, the form every numba kernel
takes (`rig.arm.model`). Its layout is written here once, apart from the kernels, so that
building one (configuration, `rig up`) does not import numba."""

from __future__ import annotations

import numpy as np

# Layout of the plant vector.
L1, L2, GRAV = 0, 1, 2
M1, M2, M3, M4, M5 = 3, 4, 5, 6, 7
FV1, FV2, FC1, FC2, FEPS = 8, 9, 10, 11, 12
DIST_A1, DIST_A2, DIST_W, DIST_SIGN, DIST_TASK = 13, 14, 15, 16, 17
PLANT_SIZE = 18


def plant_vector(
    link_lengths: tuple[float, float],
    P: tuple[float, float, float, float, float],
    gravity: float,
    payload: float = 0.0,
    viscous: tuple[float, float] = (0.0, 0.0),
    coulomb: tuple[float, float] = (0.0, 0.0),
    coulomb_smoothing: float = 0.0,
    disturbance_amplitude: tuple[float, float] = (0.0, 0.0),
    disturbance_frequency: float = 0.0,
    disturbance_sign: float = 1.0,
    disturbance_in_task_space: bool = False,
) -> np.ndarray:
    """Pack the arm's parameters, payload applied (M = P + p_l L), into a plant vector."""
    l1, l2 = link_lengths
    L = (l1 * l1, l2 * l2, l1 * l2, l1, l2)
    v = np.zeros(PLANT_SIZE)
    v[L1], v[L2], v[GRAV] = l1, l2, gravity
    for j in range(5):
        v[M1 + j] = P[j] + payload * L[j]
    v[FV1], v[FV2] = viscous
    v[FC1], v[FC2] = coulomb
    v[FEPS] = coulomb_smoothing
    v[DIST_A1], v[DIST_A2] = disturbance_amplitude
    v[DIST_W] = disturbance_frequency
    v[DIST_SIGN] = disturbance_sign
    v[DIST_TASK] = 1.0 if disturbance_in_task_space else 0.0
    return v
