"""Drive units and quantisation, written once for the drives, the controller and the simulator.

Real CiA 402 drives speak integers: torque in per mille of the rated torque
(0x6076), position in encoder increments (0x608F), velocity in increments per
second. The offline simulator mirrors the rig by passing its floats through
these same functions.
"""

from __future__ import annotations

import math

from numba import njit

TWO_PI = 2.0 * math.pi
INT16_MAX = 32767
INT32_MAX = 2**31 - 1
INT32_MIN = -(2**31)


@njit(cache=True, inline="always")
def round_half_away(x: float) -> float:
    """Round to nearest, halves away from zero (as drives' fixed-point conversions do)."""
    return math.floor(x + 0.5) if x >= 0.0 else -math.floor(-x + 0.5)


@njit(cache=True, inline="always")
def clamp(x: float, limit: float) -> float:
    return limit if x > limit else (-limit if x < -limit else x)


@njit(cache=True, inline="always")
def torque_to_permille(tau: float, rated: float, max_permille: float) -> int:
    """Joint torque (N m) to the drive's target torque in per mille, clamped to +-max_permille.

    Clamped before it is rounded: the same number as rounding first (the limit is a whole
    number), and a huge torque cannot overflow the integer the rounding makes."""
    return int(round_half_away(clamp(tau / rated * 1000.0, min(max_permille, INT16_MAX))))


@njit(cache=True, inline="always")
def permille_to_torque(permille: float, rated: float) -> float:
    return permille * rated / 1000.0


@njit(cache=True, inline="always")
def rad_to_increments(q: float, increments_per_rev: float) -> int:
    return int(round_half_away(q * increments_per_rev / TWO_PI))


@njit(cache=True, inline="always")
def increments_to_rad(n: float, increments_per_rev: float) -> float:
    return n * TWO_PI / increments_per_rev


@njit(cache=True, inline="always")
def actuate(tau: float, rated: float, max_permille: float, quantise: bool, saturate: bool) -> float:
    """The torque a drive really applies for a command tau: limited, then quantised to per mille."""
    limit = max_permille * rated / 1000.0 if saturate else math.inf
    if quantise:
        return permille_to_torque(
            torque_to_permille(tau, rated, max_permille if saturate else INT16_MAX), rated
        )
    return clamp(tau, limit)


@njit(cache=True, inline="always")
def sense(q: float, qd: float, increments_per_rev: float, quantise: bool) -> tuple[float, float]:
    """The joint state a controller reads back: position and velocity in whole increments."""
    if not quantise:
        return q, qd
    return (
        increments_to_rad(rad_to_increments(q, increments_per_rev), increments_per_rev),
        increments_to_rad(round_half_away(qd * increments_per_rev / TWO_PI), increments_per_rev),
    )
