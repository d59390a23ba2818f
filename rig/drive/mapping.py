"""A joint as its drive sees it: a motor behind a gearbox, with its own zero and direction.

The drive reports motor encoder increments (0x6064, 0x606C) and takes motor torque in per
mille of the motor's rated torque (0x6071, 0x6076). The controller thinks in joint radians
and joint newton metres. `JointMapping` is the one place that converts between the two, for
the controller (drive units in, joint units out, and back) and for the emulated drive (the
same mapping the other way round), so a geared, inverted, offset joint is tested end to end.

    q   = direction (position - zero_offset) 2 pi / (increments_per_rev gear_ratio)
    q'  = direction velocity 2 pi / (increments_per_rev gear_ratio)
    tau = direction permille / 1000 rated_torque gear_ratio efficiency

With gear 1, direction +1, offset 0 and efficiency 1 every conversion is the plain one of
rig.units, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction

from rig.units import (
    TWO_PI,
    increments_to_rad,
    permille_to_torque,
    rad_to_increments,
    round_half_away,
    torque_to_permille,
)

#: a configured gear ratio and the drive's 0x6091 agree when they differ by less than this (relative)
GEAR_TOLERANCE = 1e-6


class MappingError(ValueError):
    """A drive's settings that disagree with the configured mapping, or cannot be used."""


@dataclass(frozen=True)
class JointSettings:
    """The configured part of a joint's mapping (the scenario's [drives] table)."""

    #: motor revolutions per joint revolution; None: take the drive's 0x6091
    gear_ratio: float | None = 1.0
    #: +1: the joint turns the way the drive counts; -1: the other way
    direction: int = 1
    #: the drive's position (increments) at the joint's zero
    zero_offset: int = 0
    #: joint torque per motor torque beyond the gear ratio (gearbox losses), 0 < e <= 1
    efficiency: float = 1.0


@dataclass(frozen=True)
class JointMapping:
    """Drive units <-> joint units for one joint."""

    #: encoder increments per motor revolution (0x608F)
    increments_per_rev: int
    #: N m, the motor's rated torque (0x6076 / 1000)
    rated_torque: float
    #: 0x6072, per mille of the rated torque
    max_permille: int
    gear_ratio: float = 1.0
    direction: int = 1
    zero_offset: int = 0
    efficiency: float = 1.0
    #: derived once (the conversions run every cycle): increments per joint revolution, and the
    #: joint torque (N m) of 1000 per mille
    increments_per_joint_rev: float = field(init=False)
    joint_rated_torque: float = field(init=False)

    def __post_init__(self) -> None:
        if self.direction not in (1, -1):
            raise MappingError(f"direction must be +1 or -1, got {self.direction}")
        if not (math.isfinite(self.gear_ratio) and self.gear_ratio > 0):
            raise MappingError(f"gear ratio must be a finite number > 0, got {self.gear_ratio}")
        if not 0 < self.efficiency <= 1:
            raise MappingError(f"efficiency must be in (0, 1], got {self.efficiency}")
        # floats, whatever the settings' types: the conversions' kernels are compiled (and warmed
        # up) for floats only, and a new type would compile them again in a cycle
        object.__setattr__(self, "increments_per_joint_rev", float(self.increments_per_rev * self.gear_ratio))
        object.__setattr__(
            self, "joint_rated_torque", float(self.rated_torque * self.gear_ratio * self.efficiency)
        )

    def units(self) -> tuple[int, int, float, float, int]:
        """What the controller's compiled trial sample converts with (rig.control.trace
        drive_row): direction, zero offset, increments per joint revolution, the joint torque
        of 1000 per mille, max per mille; the arithmetic below, in the same order."""
        d = self
        return d.direction, d.zero_offset, d.increments_per_joint_rev, d.joint_rated_torque, d.max_permille

    # --- drive units -> joint units (the controller) ------------------------------

    def position(self, increments: int) -> float:
        """rad"""
        return self.direction * increments_to_rad(
            float(increments - self.zero_offset), self.increments_per_joint_rev
        )

    def velocity(self, increments_per_s: int) -> float:
        """rad/s"""
        return self.direction * increments_to_rad(float(increments_per_s), self.increments_per_joint_rev)

    def torque(self, permille: int) -> float:
        """N m at the joint for a motor torque in per mille."""
        return self.direction * permille_to_torque(float(permille), self.joint_rated_torque)

    def permille(self, tau: float) -> int:
        """A joint torque (N m) as the drive's target torque, clamped to +-max_permille."""
        return int(
            torque_to_permille(float(self.direction * tau), self.joint_rated_torque, float(self.max_permille))
        )

    # --- joint units -> drive units (the emulated drive) ------------------------

    def increments(self, q: float) -> int:
        return rad_to_increments(float(self.direction * q), self.increments_per_joint_rev) + self.zero_offset

    def velocity_increments(self, qd: float) -> int:
        return int(round_half_away(self.direction * qd * self.increments_per_joint_rev / TWO_PI))


def gear_fraction(ratio: float) -> tuple[int, int]:
    """A gear ratio as 0x6091 holds it: (motor revolutions, shaft revolutions)."""
    f = Fraction(ratio).limit_denominator(1 << 16)
    return f.numerator, f.denominator


def resolve(
    joint: JointSettings,
    increments: int,
    revolutions: int,
    rated_mNm: int,
    max_permille: int,
    drive_gear: tuple[int, int] | None,
    gear_field: str = "drives.gear_ratio",
) -> JointMapping:
    """The mapping from what a drive reports and what is configured; MappingError says what
    disagrees. drive_gear: 0x6091 (motor, shaft revolutions), None where the drive lacks it."""
    if increments == 0 or revolutions == 0 or rated_mNm == 0 or max_permille == 0:
        raise MappingError(
            f"unusable settings: encoder {increments} increments / {revolutions} rev, "
            f"rated torque {rated_mNm} mN m, max torque {max_permille} per mille"
        )
    gear = joint.gear_ratio
    if drive_gear is not None:
        motor, shaft = drive_gear
        if motor == 0 or shaft == 0:
            raise MappingError(f"gear ratio 0x6091 is {motor}:{shaft}, which is no ratio")
        drive_ratio = motor / shaft
        if gear is None:
            gear = drive_ratio
        elif abs(drive_ratio - gear) > GEAR_TOLERANCE * gear:
            raise MappingError(
                f"gear ratio 0x6091 is {motor}:{shaft} ({drive_ratio:g}) but {gear_field} is {gear:g}: "
                "correct the one that is wrong"
            )
    elif gear is None:
        raise MappingError(f'{gear_field} is "drive" but the drive has no gear ratio 0x6091')
    return JointMapping(
        increments // revolutions,
        rated_mNm / 1000.0,
        max_permille,
        gear,
        joint.direction,
        joint.zero_offset,
        joint.efficiency,
    )
