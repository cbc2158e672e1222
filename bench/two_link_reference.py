"""Joint references of the two-link arm (the H2 paper, section 5), and the wire units.

Angles in rad, time in s since the drives were enabled.

- ``step``: ``q* = 30 deg`` on both joints from the start (the arm rises from
  hanging down and settles), then at ``step_at_s`` the paper's step to 60 deg.
- ``sine``: ``q1* = 30 deg sin(t)``, ``q2* = 30 deg sin(2 t)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

REFERENCES = ("step", "sine")
#: Simulated time at which the 30 -> 60 deg step comes (s).
STEP_AT_S = 0.5
#: 0x6071 of a two-link joint in the voltage mode: command voltage in 10 mV.
VOLT_PER_COUNT = 0.01
#: The joint encoder (0x60E4:01), counts per joint revolution.
JOINT_COUNTS_PER_REV = 2**20

JointReference = Callable[[float], tuple[float, float]]


def joint_reference(kind: str, step_at_s: float = STEP_AT_S) -> JointReference:
    """The reference ``t_s -> (q1*, q2*)`` in rad.

    Raises
    ------
    ValueError
        Unknown kind.
    """
    d30 = math.radians(30.0)
    if kind == "step":
        def step(t: float) -> tuple[float, float]:
            q = 2 * d30 if t >= step_at_s else d30
            return q, q
        return step
    if kind == "sine":
        return lambda t: (d30 * math.sin(t), d30 * math.sin(2.0 * t))
    raise ValueError(f"unknown two-link reference {kind!r}; choose one of {', '.join(REFERENCES)}")


def volts_to_command(volts: float) -> int:
    """Command voltage (V) to 0x6071 counts (10 mV), rounded, saturated to INTEGER16."""
    return max(-32768, min(32767, round(volts / VOLT_PER_COUNT)))


def counts_to_rad(counts: int) -> float:
    """Joint encoder counts to rad."""
    return counts * 2.0 * math.pi / JOINT_COUNTS_PER_REV
