"""Encoders: quantization of an angle to counts, with INTEGER32 wrap-around."""

from __future__ import annotations

import math

MOTOR_COUNTS_PER_REV = 2**17
ARM_COUNTS_PER_REV = 2**20


def wrap_int32(value: int) -> int:
    """Wrap an integer into INTEGER32 range as a 32-bit counter does."""
    return (value + 2**31) % 2**32 - 2**31


class Encoder:
    """An incremental encoder read as an absolute count (floor quantization).

    Parameters
    ----------
    counts_per_rev : int
        Resolution (counts per revolution of the shaft it is mounted on).
    """

    def __init__(self, counts_per_rev: int) -> None:
        if counts_per_rev <= 0:
            raise ValueError(f"encoder resolution {counts_per_rev} must be positive")
        self.counts_per_rev = counts_per_rev
        self._scale = counts_per_rev / (2.0 * math.pi)

    def counts(self, angle_rad: float) -> int:
        """Counts for ``angle_rad`` (rad): floor, then wrapped to INTEGER32."""
        value = math.floor(angle_rad * self._scale)
        if -2147483648 <= value <= 2147483647:
            return value  # what wrap_int32 leaves as it is, without the call
        return wrap_int32(value)

    def angle(self, counts: int) -> float:
        """Angle (rad) of the lower edge of a count."""
        return counts / self._scale
