"""Fault injection on the embedded bus.

A :class:`FaultConfig` is a list of :class:`FaultRule` and a seed. The broker
checks every frame it transmits against the rules for its COB-ID, in the
order given; the first rule whose draw from the seeded generator succeeds
decides the frame's fate (at most one fault per frame):

``drop``
    The frame never reaches the bus: no receiver sees it, it costs no bus
    time. Models a sender whose frame is lost (e.g. aborted transmission).
``delay``
    The frame is held back and transmitted after ``delay_frames`` further
    frames have been transmitted (a frame that lost arbitration repeatedly,
    or a late PDO). It is the only fault that changes the order of frames.
``corrupt``
    One bit of the data field is flipped (``bit``, counted from the first
    data byte's most significant bit, or drawn at random) and the frame is
    delivered so: a frame whose corruption the CRC did not catch, for testing
    a receiver's own plausibility checks. Frames without data are left alone.
``error``
    The transmission is destroyed: an error frame goes on the bus (delivered
    to buses opened with ``receive_error_frames=True``), then the sender's
    controller retransmits the frame automatically, as on a real bus.

Bus-off of a node and single error frames are not rules but requests (see
:func:`bench.embedded_bus.control.bus_off`, :func:`~bench.embedded_bus.control.inject_error_frame`).

The same seed, rules and frame sequence give the same faults, so a lockstep
run with faults stays deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, cast, get_args

from protocols.errors import ConfigError

FaultAction = Literal["drop", "delay", "corrupt", "error"]
FAULT_ACTIONS: tuple[str, ...] = get_args(FaultAction)


@dataclass(frozen=True)
class FaultRule:
    """One fault applied to the frames of one COB-ID.

    Attributes
    ----------
    cob_id : int
        Identifier the rule applies to.
    action : {"drop", "delay", "corrupt", "error"}
        What happens to a hit frame (see the module docstring).
    probability : float
        Chance that a frame with this COB-ID is hit, 0-1.
    extended : bool
        The rule matches 29-bit identifiers (else 11-bit).
    delay_frames : int
        For ``delay``: frames transmitted before the held-back one (>= 1).
    bit : int or None
        For ``corrupt``: data bit to flip, 0 = MSB of byte 0; ``None`` draws
        one uniformly from the frame's data bits.
    """

    cob_id: int
    action: FaultAction
    probability: float = 1.0
    extended: bool = False
    delay_frames: int = 1
    bit: int | None = None

    def __post_init__(self) -> None:
        if self.action not in FAULT_ACTIONS:
            raise ConfigError(f"fault action {self.action!r}: use one of {FAULT_ACTIONS}")
        if not 0.0 <= self.probability <= 1.0:
            raise ConfigError(f"fault probability {self.probability} outside 0-1")
        if not 0 <= self.cob_id < (1 << 29 if self.extended else 1 << 11):
            raise ConfigError(f"fault COB-ID 0x{self.cob_id:X} out of range")
        if self.delay_frames < 1:
            raise ConfigError("delay_frames must be >= 1")
        if self.bit is not None and not 0 <= self.bit < 512:
            raise ConfigError(f"corrupt bit {self.bit} outside 0-511")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {
            "cob_id": self.cob_id,
            "action": self.action,
            "probability": self.probability,
            "extended": self.extended,
            "delay_frames": self.delay_frames,
            "bit": self.bit,
        }

    @classmethod
    def from_dict(cls, obj: dict[str, Any]) -> FaultRule:
        """Inverse of :meth:`to_dict`; missing keys take their defaults.

        Raises
        ------
        ConfigError
            On unknown keys or bad values.
        """
        if not isinstance(obj, dict):
            raise ConfigError(f"a fault rule is an object, got {obj!r:.40}")
        known = {"cob_id", "action", "probability", "extended", "delay_frames", "bit"}
        extra = set(obj) - known
        if extra:
            raise ConfigError(f"unknown fault rule keys {sorted(extra)}")
        try:
            cob_id = obj["cob_id"]
            cob_id = int(cob_id, 0) if isinstance(cob_id, str) else int(cob_id)
            return cls(
                cob_id=cob_id,
                action=cast(FaultAction, obj["action"]),
                probability=float(obj.get("probability", 1.0)),
                extended=bool(obj.get("extended", False)),
                delay_frames=int(obj.get("delay_frames", 1)),
                bit=None if obj.get("bit") is None else int(obj["bit"]),
            )
        except (KeyError, TypeError, ValueError, OverflowError) as err:
            raise ConfigError(f"bad fault rule {obj!r:.200}: {err}") from err


@dataclass(frozen=True)
class FaultConfig:
    """All faults of a broker.

    Attributes
    ----------
    rules : tuple of FaultRule
        Checked in order, per frame.
    seed : int
        Seed of the generator that draws hits and random bits.
    """

    rules: tuple[FaultRule, ...] = field(default_factory=tuple)
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"seed": self.seed, "rules": [r.to_dict() for r in self.rules]}

    @classmethod
    def from_dict(cls, obj: Any) -> FaultConfig:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        ConfigError
            On a malformed config.
        """
        if not isinstance(obj, dict) or not isinstance(obj.get("rules", []), list):
            raise ConfigError("a fault config is an object with a list 'rules'")
        try:
            seed = int(obj.get("seed", 0))
        except (TypeError, ValueError, OverflowError) as err:
            raise ConfigError(f"bad fault seed {obj.get('seed')!r}") from err
        return cls(tuple(FaultRule.from_dict(r) for r in obj.get("rules", [])), seed)
