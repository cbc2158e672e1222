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

Bus-off of a node and single error frames are also requests (see
:func:`bench.embedded_bus.control.bus_off`, :func:`~bench.embedded_bus.control.inject_error_frame`).

Windows in SYNC cycles: a rule may act only from the ``start_sync``-th SYNC on
(counted as the broker transmits SYNC frames, the SYNC itself included), for
``length_syncs`` cycles, repeating every ``every_syncs``; ``any_id`` makes it
match every 11-bit frame (a burst of errors). :class:`FaultEvent` entries do
what a rule cannot, on the same SYNC count: a node bus-off and its recovery
(``bus_off``, by client name or pid), a babbling node (``babble``: ``count``
frames of ``cob_id`` before each SYNC of the window, highest priority first,
from no client).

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
    start_sync: int = 0
    length_syncs: int | None = None
    every_syncs: int | None = None
    any_id: bool = False

    def active(self, sync: int) -> bool:
        """Whether the rule acts in the cycle opened by the ``sync``-th SYNC."""
        return _in_window(sync, self.start_sync, self.length_syncs, self.every_syncs)

    def __post_init__(self) -> None:
        _check_window(self.start_sync, self.length_syncs, self.every_syncs)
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
            "start_sync": self.start_sync,
            "length_syncs": self.length_syncs,
            "every_syncs": self.every_syncs,
            "any_id": self.any_id,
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
        known = {"cob_id", "action", "probability", "extended", "delay_frames", "bit",
                 "start_sync", "length_syncs", "every_syncs", "any_id"}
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
                start_sync=int(obj.get("start_sync", 0)),
                length_syncs=_opt_int(obj.get("length_syncs")),
                every_syncs=_opt_int(obj.get("every_syncs")),
                any_id=bool(obj.get("any_id", False)),
            )
        except (KeyError, TypeError, ValueError, OverflowError) as err:
            raise ConfigError(f"bad fault rule {obj!r:.200}: {err}") from err


def _opt_int(value: Any) -> int | None:
    return None if value is None else int(value)


def _in_window(sync: int, start: int, length: int | None, every: int | None) -> bool:
    if sync < start:
        return False
    offset = sync - start
    if every is not None:
        offset %= every
    return length is None or offset < length


def _check_window(start: int, length: int | None, every: int | None) -> None:
    if start < 0 or (length is not None and length < 1) or (every is not None and every < 1):
        raise ConfigError(f"fault window start {start}, length {length}, every {every}: "
                          "need start >= 0, length and period >= 1")


FaultOp = Literal["bus_off", "babble"]


@dataclass(frozen=True)
class FaultEvent:
    """A fault timed by the SYNC count that is not a per-frame rule.

    Attributes
    ----------
    op : ``bus_off`` (the client ``node`` is bus-off in the window, bus-on
        after it) or ``babble`` (``count`` frames of ``cob_id`` with payload
        ``data`` before each SYNC in the window)
    node : client name or pid, for ``bus_off``
    start_sync, length_syncs, every_syncs : the window (as for rules)
    """

    op: FaultOp
    node: int | str | None = None
    cob_id: int = 0x001
    count: int = 1
    data: bytes = b"\xff" * 8
    start_sync: int = 0
    length_syncs: int | None = None
    every_syncs: int | None = None

    def __post_init__(self) -> None:
        _check_window(self.start_sync, self.length_syncs, self.every_syncs)
        if self.op not in ("bus_off", "babble"):
            raise ConfigError(f"fault event {self.op!r}: use bus_off or babble")
        if self.op == "bus_off" and type(self.node) not in (int, str):
            raise ConfigError("a bus_off event needs the node's client name or pid")
        if not 0 <= self.cob_id < 0x800 or not 1 <= self.count <= 64 or len(self.data) > 8:
            raise ConfigError("babble: 11-bit COB-ID, 1-64 frames per cycle, <= 8 data bytes")

    def active(self, sync: int) -> bool:
        """Whether the event acts in the cycle opened by the ``sync``-th SYNC."""
        return _in_window(sync, self.start_sync, self.length_syncs, self.every_syncs)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"op": self.op, "node": self.node, "cob_id": self.cob_id, "count": self.count,
                "data": self.data.hex(), "start_sync": self.start_sync,
                "length_syncs": self.length_syncs, "every_syncs": self.every_syncs}

    @classmethod
    def from_dict(cls, obj: Any) -> FaultEvent:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        ConfigError
            On unknown keys or bad values.
        """
        known = {"op", "node", "cob_id", "count", "data", "start_sync", "length_syncs",
                 "every_syncs"}
        if not isinstance(obj, dict) or set(obj) - known:
            raise ConfigError(f"bad fault event {obj!r:.200}")
        try:
            return cls(op=cast(FaultOp, obj["op"]), node=obj.get("node"),
                       cob_id=int(obj.get("cob_id", 1)), count=int(obj.get("count", 1)),
                       data=bytes.fromhex(obj.get("data", "ff" * 8)),
                       start_sync=int(obj.get("start_sync", 0)),
                       length_syncs=_opt_int(obj.get("length_syncs")),
                       every_syncs=_opt_int(obj.get("every_syncs")))
        except (KeyError, TypeError, ValueError, OverflowError) as err:
            raise ConfigError(f"bad fault event {obj!r:.200}: {err}") from err


@dataclass(frozen=True)
class FaultConfig:
    """All faults of a broker.

    Attributes
    ----------
    rules : tuple of FaultRule
        Checked in order, per frame.
    seed : int
        Seed of the generator that draws hits and random bits.
    events : tuple of FaultEvent
        Bus-off and babbling nodes, timed by SYNC.
    """

    rules: tuple[FaultRule, ...] = field(default_factory=tuple)
    seed: int = 0
    events: tuple[FaultEvent, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (``events`` only when there are some)."""
        out: dict[str, Any] = {"seed": self.seed, "rules": [r.to_dict() for r in self.rules]}
        if self.events:
            out["events"] = [e.to_dict() for e in self.events]
        return out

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
        events = obj.get("events", [])
        if not isinstance(events, list):
            raise ConfigError("fault config 'events' must be a list")
        return cls(tuple(FaultRule.from_dict(r) for r in obj.get("rules", [])), seed,
                   tuple(FaultEvent.from_dict(e) for e in events))
