"""Comparing two frame streams: bit for bit, or per signal within tolerances.

The one ``compare`` of the replays (after openpilot's process replay): a
stream of expected frames (recorded) and one of frames got (re-simulated, or
a second recording) are matched per COB-ID in their order -- a node's frames
of one identifier leave it in order, while arbitration and the recording
process may interleave different identifiers differently. A pair is
identical when the payloads are equal; a PDO pair whose payloads differ is
decoded through the EDS mapping (:class:`PdoDecoder`) and is within
tolerance when every mapped object differs by no more than its tolerance.
Anything else that differs (SDO, EMCY, heartbeat, a length) is a divergence.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from bench.replay.trace import TraceFrame
from protocols import cob, pdo
from protocols.errors import ConfigError, SdoAbortedError
from protocols.od import ObjectDictionary

_TPDO_COMM, _TPDO_MAP, _RPDO_COMM, _RPDO_MAP = 0x1800, 0x1A00, 0x1400, 0x1600
_COB_INVALID = 1 << 31


@dataclass(frozen=True)
class SignalKey:
    """One mapped object, ``0x6064`` or ``0x60E4:01``, with its EDS name."""

    index: int
    sub: int
    name: str

    @property
    def key(self) -> str:
        """How ``--tol`` names it."""
        return f"0x{self.index:04X}" + (f":{self.sub:02X}" if self.sub else "")

    def __str__(self) -> str:
        return f"{self.key} {self.name}"


@dataclass(frozen=True)
class _Layout:
    what: str
    keys: tuple[SignalKey, ...]
    layout: pdo.PdoMap


class PdoDecoder:
    """Decodes the PDOs of one node through its dictionary's mapping in force.

    Built from a snapshot; the replay builds a new one after every SDO or NMT
    frame, since only those can change a mapping.
    """

    def __init__(self, od: ObjectDictionary) -> None:
        self.layouts: dict[int, _Layout] = {}
        for comm, mapping, kind in ((_TPDO_COMM, _TPDO_MAP, "TPDO"), (_RPDO_COMM, _RPDO_MAP,
                                                                      "RPDO")):
            for n in range(512):
                if comm + n not in od:
                    continue
                cob_id = od.get(comm + n, 1)
                if not isinstance(cob_id, int) or cob_id & _COB_INVALID:
                    continue
                try:
                    layout = pdo.from_od(od, mapping + n)
                except (ValueError, KeyError):
                    continue
                keys = tuple(SignalKey(e.index, e.subindex, _name(od, e.index, e.subindex))
                             for e in layout.entries)
                self.layouts[cob_id & 0x7FF] = _Layout(f"{kind}{n + 1}", keys, layout)

    def decode(self, cob_id: int, data: bytes) -> tuple[tuple[SignalKey, int], ...] | None:
        """The mapped values of a PDO, or None (not a PDO, or not this mapping's length)."""
        lay = self.layouts.get(cob_id)
        if lay is None or len(data) != lay.layout.size:
            return None
        return tuple(zip(lay.keys, lay.layout.unpack(data), strict=True))

    def describe(self, cob_id: int) -> str:
        """``TPDO1 (0x6064, 0x60E4:01)``, or the service of a non-PDO COB-ID."""
        lay = self.layouts.get(cob_id)
        if lay is not None:
            return f"{lay.what} ({', '.join(k.key for k in lay.keys)})"
        return service_name(cob_id)


def _name(od: ObjectDictionary, index: int, sub: int) -> str:
    try:
        return od.entry(index, sub).name
    except SdoAbortedError:
        return "dummy"


def service_name(cob_id: int) -> str:
    """The CiA 301 predefined-connection-set service of a COB-ID."""
    if cob_id == cob.NMT_ID:
        return "NMT"
    if cob_id == cob.SYNC_ID:
        return "SYNC"
    fn, node = cob_id >> 7, cob_id & 0x7F
    names = {1: "EMCY", 2: "TIME", 3: "TPDO1", 4: "RPDO1", 5: "TPDO2", 6: "RPDO2", 7: "TPDO3",
             8: "RPDO3", 9: "TPDO4", 10: "RPDO4", 11: "SDO response", 12: "SDO request",
             14: "heartbeat"}
    name = names.get(fn)
    return f"{name} of node {node}" if name else f"COB-ID 0x{cob_id:03X}"


def _payload_detail(cob_id: int, data: bytes) -> str:
    fn = cob_id >> 7
    if fn in (11, 12) and len(data) == 8:
        return f" (0x{int.from_bytes(data[1:3], 'little'):04X}:{data[3]:02X})"
    if fn == 1 and len(data) >= 2:
        return f" (error code 0x{int.from_bytes(data[:2], 'little'):04X})"
    return ""


@dataclass(frozen=True)
class OutFrame:
    """A frame to compare: the frame, its cycle (SYNCs before it) and its decoded PDO values."""

    frame: TraceFrame
    cycle: int
    values: tuple[tuple[SignalKey, int], ...] | None = None


@dataclass(frozen=True)
class Divergence:
    """The first frame where the streams part."""

    cycle: int
    t_s: float
    cob_id: int
    what: str
    expected: str
    got: str

    def __str__(self) -> str:
        return (f"cycle {self.cycle}, t = {self.t_s:.6f} s, COB-ID 0x{self.cob_id:03X} "
                f"{self.what}: expected {self.expected}, got {self.got}")


@dataclass
class SignalStats:
    """Differences of one mapped object over every compared PDO (got - expected).

    Attributes
    ----------
    count : pairs compared
    differing : pairs whose values differ at all
    max_abs, rms : largest absolute and RMS difference (the object's unit: counts,
        per-mille of rated torque, bits)
    """

    key: SignalKey
    count: int = 0
    differing: int = 0
    max_abs: float = 0.0
    _sq: float = 0.0
    t_s: list[float] = field(default_factory=list, repr=False)
    expected: list[int] = field(default_factory=list, repr=False)
    got: list[int] = field(default_factory=list, repr=False)

    def add(self, t_s: float, expected: int, got: int) -> None:
        d = float(got - expected)
        self.count += 1
        self.differing += d != 0
        self.max_abs = max(self.max_abs, abs(d))
        self._sq += d * d
        self.t_s.append(t_s)
        self.expected.append(expected)
        self.got.append(got)

    @property
    def rms(self) -> float:
        """RMS difference."""
        return math.sqrt(self._sq / self.count) if self.count else 0.0


@dataclass
class Comparison:
    """What :func:`compare` found.

    Attributes
    ----------
    compared : frame pairs matched
    identical : pairs with equal payloads
    within_tolerance : pairs that differ only within the tolerances
    differing : pairs that diverge (beyond tolerance, or not comparable per signal)
    missing : expected frames with nothing got
    extra : frames got beyond the expected ones
    first : the first divergence in recorded order (None: there is none)
    signals : per mapped object, in the order first met
    """

    compared: int = 0
    identical: int = 0
    within_tolerance: int = 0
    differing: int = 0
    missing: int = 0
    extra: int = 0
    first: Divergence | None = None
    signals: dict[str, SignalStats] = field(default_factory=dict)
    tolerances: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Identical, or within tolerance everywhere."""
        return self.differing == 0 and self.missing == 0 and self.extra == 0

    @property
    def verdict(self) -> str:
        """``identical``, ``within tolerance`` or ``divergent``."""
        if not self.ok:
            return "divergent"
        return "identical" if self.within_tolerance == 0 else "within tolerance"

    def report(self) -> str:
        """The readable report: verdict, first divergence, counts, per-signal table."""
        lines = [f"{self.verdict}: {self.compared} frames compared, {self.identical} identical, "
                 f"{self.within_tolerance} within tolerance, {self.differing} differing, "
                 f"{self.missing} missing, {self.extra} extra"]
        if self.first is not None:
            lines.append(f"first divergence: {self.first}")
        if self.signals:
            lines.append(f"  {'object':<44} {'frames':>7} {'differ':>7} {'max |d|':>9} "
                         f"{'rms':>10} {'tol':>7}")
            for key, s in self.signals.items():
                tol = self.tolerances.get(key, 0.0)
                lines.append(f"  {str(s.key)[:44]:<44} {s.count:>7} {s.differing:>7} "
                             f"{s.max_abs:>9.6g} {s.rms:>10.4g} {tol:>7.6g}")
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        """The JSON summary."""
        return {
            "verdict": self.verdict, "compared": self.compared, "identical": self.identical,
            "within_tolerance": self.within_tolerance, "differing": self.differing,
            "missing": self.missing, "extra": self.extra,
            "first_divergence": None if self.first is None else {
                "cycle": self.first.cycle, "t_s": self.first.t_s,
                "cob_id": self.first.cob_id, "object": self.first.what,
                "expected": self.first.expected, "got": self.first.got},
            "signals": {k: {"name": s.key.name, "count": s.count, "differing": s.differing,
                            "max_abs": s.max_abs, "rms": s.rms,
                            "tolerance": self.tolerances.get(k, 0.0)}
                        for k, s in self.signals.items()},
        }


def parse_tolerances(items: Sequence[str],
                     example: str = "OBJECT=VALUE, e.g. 0x6064=2 or 0x60E4:01=4"
                     ) -> dict[str, float]:
    """``["0x6064=2", "0x60e4:1=4"]`` -> ``{"0x6064": 2.0, "0x60E4:01": 4.0}``.

    Raises
    ------
    ConfigError
        An item is not ``KEY=VALUE`` with a non-negative number.
    """
    out: dict[str, float] = {}
    for item in items:
        key, sep, value = item.partition("=")
        try:
            tol = float(value)
        except ValueError:
            tol = -1.0
        if not sep or not key or not tol >= 0:
            raise ConfigError(f"--tol {item!r}: expected {example} (VALUE >= 0)")
        out[normalize_key(key)] = tol
    return out


def normalize_key(key: str) -> str:
    """``0x60e4:1`` -> ``0x60E4:01``; ``6064`` -> ``0x6064``; other keys unchanged."""
    head, _, sub = key.partition(":")
    try:
        index = int(head, 16)
        subindex = int(sub, 16) if sub else 0
    except ValueError:
        return key
    return f"0x{index:04X}" + (f":{subindex:02X}" if subindex else "")


def compare(expected: Sequence[OutFrame], got: Sequence[OutFrame],
            tolerances: Mapping[str, float] | None = None) -> Comparison:
    """Match ``got`` against ``expected`` per COB-ID in order; see the module docstring.

    Parameters
    ----------
    expected, got : frames in recorded (replayed) order, with decoded PDO values
    tolerances : per mapped object (``0x6064``, ``0x60E4:01``), in the object's unit;
        absent objects must be equal
    """
    tol = dict(tolerances or {})
    result = Comparison(tolerances=tol)
    by_id: dict[int, list[OutFrame]] = defaultdict(list)
    for fr in got:
        by_id[fr.frame.cob_id].append(fr)
    taken: dict[int, int] = defaultdict(int)
    first: tuple[int, Divergence] | None = None

    def diverge(order: int, d: Divergence) -> None:
        nonlocal first
        if first is None or order < first[0]:
            first = (order, d)

    for exp in expected:
        cid = exp.frame.cob_id
        i = taken[cid]
        taken[cid] = i + 1
        queue = by_id.get(cid, [])
        if i >= len(queue):
            result.missing += 1
            diverge(exp.frame.seq, Divergence(exp.cycle, exp.frame.t_s, cid, service_name(cid),
                                              exp.frame.data.hex() or "(empty)", "nothing"))
            continue
        result.compared += 1
        new = queue[i]
        if exp.values is not None and new.values is not None and len(exp.values) == len(
                new.values):
            worst: tuple[SignalKey, int, int] | None = None
            for (key, a), (_, b) in zip(exp.values, new.values, strict=True):
                stats = result.signals.get(key.key)
                if stats is None:
                    stats = result.signals[key.key] = SignalStats(key)
                stats.add(exp.frame.t_s, a, b)
                if abs(b - a) > tol.get(key.key, 0.0) and worst is None:
                    worst = (key, a, b)
            if exp.frame.data == new.frame.data:
                result.identical += 1
            elif worst is None:
                result.within_tolerance += 1
            else:
                result.differing += 1
                key, a, b = worst
                diverge(exp.frame.seq, Divergence(exp.cycle, exp.frame.t_s, cid, str(key),
                                                  str(a), str(b)))
            continue
        if exp.frame.data == new.frame.data:
            result.identical += 1
            continue
        result.differing += 1
        what = service_name(cid) + _payload_detail(cid, exp.frame.data)
        diverge(exp.frame.seq, Divergence(exp.cycle, exp.frame.t_s, cid, what,
                                          exp.frame.data.hex() or "(empty)",
                                          new.frame.data.hex() or "(empty)"))
    for cid, queue in by_id.items():
        for new in queue[taken.get(cid, 0):]:
            result.extra += 1
            diverge(new.frame.seq, Divergence(new.cycle, new.frame.t_s, cid, service_name(cid),
                                              "nothing", new.frame.data.hex() or "(empty)"))
    result.first = first[1] if first is not None else None
    return result
