"""A CiA 402 drive's units, from its factor group (0x608F-0x6092).

The encoder sits on the motor: 0x608F gives its increments per motor revolution, 0x6091
the motor's revolutions per revolution of the wheel shaft, and 0x6092 the feed (the user
unit) per shaft revolution. So

    position internal (0x6063) [increments] = wheel angle / 2 pi * increments per wheel revolution
    position actual (0x6064) [feed]         = wheel angle / 2 pi * feed per shaft revolution

and velocities (0x606C, 0x60FF, 0x607F) are feed per second, accelerations (0x6083-0x6085)
feed per second squared. A master reads the same four objects (by SDO or from the EDS) to
turn them back into radians.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

FACTOR_OBJECTS = (0x608F, 0x6091, 0x6092)


@dataclass(frozen=True)
class WheelUnits:
    """How many increments and feed units one revolution of the wheel is."""

    increments_per_rev: float
    feed_per_rev: float

    @classmethod
    def from_objects(cls, read: Callable[[int, int], int]) -> WheelUnits:
        """The units from `read(index, subindex)`, the drive's own objects or a master's SDO.
        A zero divisor is a ValueError naming the object."""
        def ratio(index: int) -> float:
            numerator, denominator = read(index, 1), read(index, 2)
            if numerator <= 0 or denominator <= 0:
                raise ValueError(f"0x{index:04X} must hold two positive numbers, not {numerator}:{denominator}")
            return numerator / denominator
        encoder, gear, feed = (ratio(index) for index in FACTOR_OBJECTS)
        return cls(increments_per_rev=encoder * gear, feed_per_rev=feed)

    def feed(self, radians: float) -> float:
        """A wheel angle (or speed, or acceleration) in feed units."""
        return radians / (2 * math.pi) * self.feed_per_rev

    def radians(self, feed: float) -> float:
        """Feed units as a wheel angle (or speed, or acceleration) in radians."""
        return feed / self.feed_per_rev * 2 * math.pi

    def increments(self, radians: float) -> float:
        """A wheel angle in encoder increments."""
        return radians / (2 * math.pi) * self.increments_per_rev
