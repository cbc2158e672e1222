"""The drive's PDOs, compiled from the object dictionary.

Each PDO's communication (0x1400+ / 0x1800+) and mapping (0x1600+ / 0x1A00+)
parameters are turned into a channel object once, when they change, so that
the cyclic work per SYNC is a tuple of getters (or setters) and one
``struct`` call -- no generic OD byte encoding on the hot path.

Transmission types (CiA 301)
----------------------------
TPDO:

- 0: synchronous, acyclic: sent at a SYNC when its data changed;
- 1-240: synchronous, cyclic: sent at every n-th SYNC with the values sampled
  at that SYNC;
- 254 / 255: event-driven: sent when its data changed (checked after every
  frame the node handles and at every SYNC) or when the event timer (sub5, ms)
  expires, never twice within the inhibit time (sub3, 100 us); a change inside
  the inhibit time is sent when it ends;
- 252 / 253 (RTR only): refused by the node, which does not answer remote
  frames.

RPDO: 0-240 synchronous (latched, applied at the next SYNC), 254 / 255
asynchronous (applied on reception). The event timer (sub5, ms) of an RPDO
is its deadline monitoring: no RPDO for that long after the last one raises
EMCY 0x8250.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from protocols import pdo
from protocols.errors import FrameDecodeError
from protocols.od import AbortCode, ObjectDictionary, sdo_abort

Getter = Callable[[], int]
Setter = Callable[[int], None] | None

COB_INVALID = 1 << 31
COB_NO_RTR = 1 << 30
COB_ID_MASK = 0x7FF
#: Timer comparisons allow for float rounding: in lockstep a time that is a
#: whole number of cycles must not slip to the next SYNC.
_EPS_S = 1e-9

RPDO_COMM, RPDO_MAP, TPDO_COMM, TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00

#: CAN-IDs CiA 301 restricts (NMT, SYNC/EMCY/TIME, SDO, heartbeat, LSS...):
#: no PDO may use them.
RESTRICTED_IDS = (
    frozenset({0x000})
    | frozenset(range(0x001, 0x080))
    | frozenset(range(0x101, 0x181))
    | frozenset(range(0x581, 0x600))
    | frozenset(range(0x601, 0x680))
    | frozenset(range(0x6E0, 0x700))
    | frozenset(range(0x701, 0x780))
    | frozenset(range(0x780, 0x800))
)


def synchronous(transmission_type: int) -> bool:
    """Types 0-240 act on SYNC."""
    return transmission_type <= 240


def event_driven(transmission_type: int) -> bool:
    """Types 254 and 255."""
    return transmission_type >= 254


@dataclass(slots=True, eq=False)
class Tpdo:
    """One compiled transmit PDO."""

    number: int
    cob_id: int
    valid: bool
    transmission_type: int
    inhibit_s: float
    event_s: float
    layout: pdo.PdoMap
    sample: Callable[[], bytes]
    sync_count: int = 0
    last_data: bytes | None = None
    #: Not before this time (inhibit time); a change meanwhile is pending.
    next_allowed_s: float = -math.inf
    next_event_s: float = math.inf
    pending: bool = False

    def restart(self, now_s: float) -> None:
        """Entering OPERATIONAL (or re-enabled): count SYNCs and timers afresh."""
        self.sync_count = 0
        self.last_data = None
        self.next_allowed_s = -math.inf
        self.pending = event_driven(self.transmission_type)
        self.next_event_s = now_s + self.event_s if self.event_s > 0 else math.inf

    def on_sync(self) -> bytes | None:
        """The payload to send at this SYNC, if any (types 0-240)."""
        tt = self.transmission_type
        if tt == 0:
            data = self.sample()
            if data == self.last_data:
                return None
            self.last_data = data
            return data
        self.sync_count += 1
        if self.sync_count < tt:
            return None
        self.sync_count = 0
        return self.sample()

    def on_event(self, now_s: float) -> bytes | None:
        """The payload to send now if an event is due (types 254 / 255)."""
        data = self.sample()
        changed = data != self.last_data
        if changed:
            self.pending = True
        if now_s + _EPS_S >= self.next_event_s:
            self.pending = True
        if not self.pending or now_s + _EPS_S < self.next_allowed_s:
            return None
        self.pending = False
        self.last_data = data
        if self.inhibit_s > 0:
            self.next_allowed_s = now_s + self.inhibit_s
        if self.event_s > 0:
            self.next_event_s = now_s + self.event_s
        return data

    def deadline_s(self) -> float:
        """When :meth:`on_event` next needs a call with no change in the data."""
        if self.pending:
            return self.next_allowed_s
        return self.next_event_s


@dataclass(slots=True, eq=False)
class Rpdo:
    """One compiled receive PDO."""

    number: int
    cob_id: int
    valid: bool
    transmission_type: int
    deadline_s: float
    layout: pdo.PdoMap
    setters: tuple[Setter, ...]
    #: Store the values of one RPDO in their objects, in map order.
    apply: Callable[[Sequence[int]], None]
    #: Latched until the next SYNC (types 0-240).
    synchronous: bool
    #: Values received since the last SYNC (synchronous RPDOs).
    pending: tuple[int, ...] | None = None
    #: Deadline monitoring: time of the last reception, and whether the
    #: timeout has been signalled since.
    last_rx_s: float = math.inf
    timed_out: bool = False

    def decode(self, data: bytes) -> tuple[int, ...]:
        """Unpack a payload.

        Raises
        ------
        FrameDecodeError
            The length does not match the mapping.
        """
        return self.layout.unpack(data)



def _applier(setters: Sequence[Setter]) -> Callable[[Sequence[int]], None]:
    # Unrolled for the usual two-object map: this runs every SYNC.
    s0, s1 = (setters[0], setters[1]) if len(setters) == 2 else (None, None)
    if s0 is not None and s1 is not None:

        def apply2(values: Sequence[int]) -> None:
            s0(values[0])
            s1(values[1])

        return apply2

    def apply(values: Sequence[int]) -> None:
        for setter, value in zip(setters, values, strict=True):
            if setter is not None:
                setter(value)

    return apply


def _sampler(layout: pdo.PdoMap, getters: Sequence[Getter],
             names: Sequence[str | None] = (), source: object = None) -> Callable[[], bytes]:
    # Unrolled for the usual one- and two-object maps: this runs every SYNC.
    pack = layout.codec.pack
    if names and source is not None and all(names):
        # Every mapped object is an attribute of the source: one attrgetter call reads
        # them all (the same values the getters read).
        read = operator.attrgetter(*names)  # type: ignore[arg-type]
        if len(names) == 1:
            return lambda: pack(read(source))
        return lambda: pack(*read(source))
    if len(getters) == 1:
        (g0,) = getters
        return lambda: pack(g0())
    if len(getters) == 2:
        g0, g1 = getters
        return lambda: pack(g0(), g1())
    return lambda: pack(*[g() for g in getters])


def _layout(od: ObjectDictionary, map_index: int) -> pdo.PdoMap:
    try:
        return pdo.from_od(od, map_index)
    except ValueError as err:
        # The dictionary accepted the entries, but this device cannot pack them.
        raise sdo_abort(AbortCode.PARAMETER_INCOMPATIBILITY) from err


def compile_tpdo(
    od: ObjectDictionary, number: int, getter: Callable[[int, int], Getter],
    field: Callable[[int, int], str | None] | None = None, source: object = None,
) -> Tpdo:
    """Build TPDO ``number`` (1-based) from the dictionary.

    Parameters
    ----------
    getter : callable
        ``getter(index, sub)`` gives the function that reads the live value
        of a mapped object.
    field, source : optional
        ``field(index, sub)`` names the attribute of ``source`` that holds the
        value ``getter`` reads, or None; when every mapped object has one, the
        TPDO reads them in one call (a plan, rebuilt with the TPDO whenever its
        mapping or the dictionary is reset).

    Raises
    ------
    SdoAbortedError
        0x06040043 if the mapping cannot be packed.
    """
    comm, mapping = TPDO_COMM + number - 1, TPDO_MAP + number - 1
    cob = _int(od.get(comm, 1))
    layout = _layout(od, mapping)
    getters = [getter(e.index, e.subindex) for e in layout.entries]
    names = [field(e.index, e.subindex) for e in layout.entries] if field is not None else []
    return Tpdo(
        number=number,
        cob_id=cob & COB_ID_MASK,
        valid=not cob & COB_INVALID,
        transmission_type=_int(od.get(comm, 2)),
        inhibit_s=_int(od.get(comm, 3)) * 100e-6 if 3 in od[comm] else 0.0,
        event_s=_int(od.get(comm, 5)) * 1e-3 if 5 in od[comm] else 0.0,
        layout=layout,
        sample=_sampler(layout, getters, names, source),
    )


def compile_rpdo(
    od: ObjectDictionary, number: int, setter: Callable[[int, int], Setter]
) -> Rpdo:
    """Build RPDO ``number`` (1-based) from the dictionary.

    Parameters
    ----------
    setter : callable
        ``setter(index, sub)`` gives the function that stores a received
        value (``None`` for a dummy entry, whose bits are skipped).
    """
    comm, mapping = RPDO_COMM + number - 1, RPDO_MAP + number - 1
    cob = _int(od.get(comm, 1))
    layout = _layout(od, mapping)
    # A mapped index that is no object is a dummy: its bits are skipped.
    setters = tuple(
        setter(e.index, e.subindex) if e.index in od else None for e in layout.entries
    )
    transmission_type = _int(od.get(comm, 2))
    return Rpdo(
        number=number,
        cob_id=cob & COB_ID_MASK,
        valid=not cob & COB_INVALID,
        transmission_type=transmission_type,
        deadline_s=_int(od.get(comm, 5)) * 1e-3 if 5 in od[comm] else 0.0,
        layout=layout,
        setters=setters,
        apply=_applier(setters),
        synchronous=synchronous(transmission_type),
    )


def pdo_numbers(od: ObjectDictionary, comm_base: int) -> list[int]:
    """The PDO numbers (1-based) whose communication object exists."""
    return [i + 1 for i in range(512) if comm_base + i in od]


def check_cob_id(value: int, own: set[int]) -> None:
    """Refuse a PDO COB-ID that CiA 301 restricts or another PDO uses.

    Raises
    ------
    SdoAbortedError
        0x06090030 when the PDO is to be valid with such an identifier.
    """
    if value & COB_INVALID:
        return
    cid = value & 0x1FFFFFFF
    if cid in RESTRICTED_IDS or cid in own:
        raise sdo_abort(AbortCode.INVALID_VALUE)


def _int(value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise FrameDecodeError(f"PDO parameter {value!r} is not an integer")
    return value
