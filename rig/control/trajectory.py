"""Desired task-space trajectories x_d(t) with their velocities."""

from __future__ import annotations

import math
from typing import Annotated

import msgspec
import numpy as np

Positive = Annotated[float, msgspec.Meta(gt=0)]


class Circle(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """x_d1 = c1 + r cos(w t + phase), x_d2 = c2 + r sin(w t + phase); the paper's circle."""

    center: tuple[float, float] = (1.0, 1.0)
    radius: Positive = 0.2
    angular_frequency: Positive = math.pi
    phase: float = 0.0

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x_d, x_d') at times t, each of shape (len(t), 2)."""
        w, r = self.angular_frequency, self.radius
        a = w * np.asarray(t, dtype=float) + self.phase
        xd = np.stack([self.center[0] + r * np.cos(a), self.center[1] + r * np.sin(a)], axis=1)
        vd = np.stack([-r * w * np.sin(a), r * w * np.cos(a)], axis=1)
        return xd, vd
