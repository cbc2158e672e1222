"""Fault specs: ``KIND[:KEY=VALUE[,KEY=VALUE...]]``, parsed and checked.

One grammar for ``hilbench run --fault SPEC`` and for a scenario's ``[[fault]]``
tables (the scenario loader joins a table into the same string). Times are
simulated seconds on the drive's clock: SYNC ``k`` is at ``k * Ts`` counted
from the master's first SYNC (the move's ``t = 0`` is the SYNC at which the
drive was enabled, ``enable_cycle`` in metrics.json, SYNC 12 by default).

Every fault has a window:

``at``
    Start (s, default 0).
``for``
    Length (s). Without it a window is one cycle (a one-shot fault); faults
    that are states (bus-off, encoder stuck, derating) last to the end of
    the run.
``every``
    Period (s): the window repeats from ``at`` on (periodic fault).
``p``
    Probability, 0-1, that a frame (bus faults) or a cycle (drive faults)
    inside the window is hit, drawn from a generator seeded with ``seed``
    (default: the run's ``--seed``), so a lockstep run stays deterministic.

Keys that tune the expected reactions (``hold_deg``, ``within``) are
described in :mod:`bench.faults.reactions`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from protocols.errors import ConfigError

#: Where a kind of fault is injected.
BUS, MASTER, DRIVE = "bus", "master", "drive"

_WINDOW = ("at", "for", "every", "p", "seed")
_REACTION = ("hold_deg", "within")

#: kind -> (side, {key: type}, required keys, what it does)
KINDS: dict[str, tuple[str, dict[str, str], tuple[str, ...], str]] = {
    "drop": (BUS, {"cob": "cob"}, ("cob",), "frames of COB-ID cob never reach the bus"),
    "delay": (BUS, {"cob": "cob", "frames": "int"}, ("cob",),
              "frames of cob go out after `frames` (default 1) later frames"),
    "corrupt": (BUS, {"cob": "cob", "bit": "int"}, ("cob",),
                "one data bit of cob's frames flipped (bit, default random), CRC not caught"),
    "error": (BUS, {"cob": "cob"}, ("cob",),
              "an error frame destroys cob's frame, which is retransmitted"),
    "burst": (BUS, {}, (), "every frame in the window is destroyed once by an error frame"),
    "busoff": (BUS, {"node": "node"}, (),
               "node (drive or master, default drive) bus-off, recovering after `for`"),
    "babble": (BUS, {"cob": "cob", "rate": "int"}, (),
               "a babbling node floods cob (default 0x001) with `rate` frames per cycle"),
    "stall": (MASTER, {"ms": "float"}, ("ms",), "the master stops for ms of wall time"),
    "master-die": (MASTER, {}, (), "the master process is killed (SIGKILL)"),
    "power-cycle": (DRIVE, {}, (), "the drive reboots: boot-up, parameters back to defaults"),
    "boot-delay": (DRIVE, {"ms": "float"}, ("ms",), "the drive boots ms (wall time) late"),
    "encoder-jump": (DRIVE, {"counts": "int", "enc": "enc"}, ("counts",),
                     "the encoder (enc = arm or motor, default arm) jumps by counts"),
    "encoder-stuck": (DRIVE, {"enc": "enc"}, (), "the encoder reads the same count"),
    "encoder-noise": (DRIVE, {"counts": "int", "enc": "enc"}, ("counts",),
                      "uniform noise of +-counts on the encoder"),
    "derate": (DRIVE, {"nm": "float"}, ("nm",), "the drive's torque limit drops to nm"),
    "dead-time": (DRIVE, {"us": "float"}, ("us",), "the drive's dead time becomes us"),
    "emcy-storm": (DRIVE, {"code": "int", "per": "int"}, (),
                   "the drive sends EMCY code (default 0xFF00) `per` times a cycle"),
}

#: Faults that are a state: without ``for`` they last to the end of the run.
STATES = frozenset({"busoff", "encoder-stuck", "derate", "dead-time", "babble", "encoder-noise"})


@dataclass(frozen=True)
class Window:
    """When a fault acts, in SYNC cycles counted from the master's first SYNC.

    Attributes
    ----------
    start : first cycle
    length : cycles per window (None: to the end of the run)
    every : period in cycles (None: once)
    p : chance per frame or cycle in the window, 0-1
    seed : generator seed
    """

    start: int
    length: int | None
    every: int | None
    p: float
    seed: int

    def active(self, cycle: int) -> bool:
        """Whether ``cycle`` lies inside the window (before any ``p`` draw)."""
        if cycle < self.start:
            return False
        offset = cycle - self.start
        if self.every is not None:
            offset %= self.every
        return self.length is None or offset < self.length

    def end(self) -> int | None:
        """The first cycle after the first window (None: never ends)."""
        return None if self.length is None else self.start + self.length


@dataclass(frozen=True)
class FaultSpec:
    """One parsed ``--fault`` value.

    Attributes
    ----------
    text : the spec as given
    kind : the fault's kind (a key of :data:`KINDS`)
    params : its own keys, converted (``cob`` an int, ``ms`` a float, ...)
    at_s, for_s, every_s : the window (s); ``for_s``/``every_s`` None if not given
    p : probability, 0-1
    seed : None: the run's seed
    reaction : reaction keys (``hold_deg``, ``within``)
    """

    text: str
    kind: str
    params: dict[str, Any] = field(default_factory=dict)
    at_s: float = 0.0
    for_s: float | None = None
    every_s: float | None = None
    p: float = 1.0
    seed: int | None = None
    reaction: dict[str, float] = field(default_factory=dict)

    @property
    def side(self) -> str:
        """``bus``, ``master`` or ``drive``."""
        return KINDS[self.kind][0]

    def window(self, ts_s: float, run_seed: int = 0) -> Window:
        """The window in cycles of ``ts_s`` (s)."""
        def cycles(t: float) -> int:
            return max(1, round(t / ts_s))
        start = round(self.at_s / ts_s)
        if self.for_s is not None:
            length: int | None = cycles(self.for_s)
        else:
            length = None if self.kind in STATES else 1
        every = cycles(self.every_s) if self.every_s is not None else None
        if every is not None and length is not None and length > every:
            length = every
        seed = self.seed if self.seed is not None else run_seed
        return Window(start, length, every, self.p, seed)


def _cob(text: str) -> int:
    value = int(text, 0)
    if not 0 <= value < 0x800:
        raise ValueError("an 11-bit COB-ID is 0x000-0x7FF")
    return value


def _node(text: str) -> str:
    if text not in ("drive", "master"):
        raise ValueError("use drive or master")
    return text


def _enc(text: str) -> str:
    if text not in ("arm", "motor"):
        raise ValueError("use arm or motor")
    return text


def _float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError("not a finite number")
    return value


_CONVERT = {"cob": _cob, "int": lambda t: int(t, 0), "float": _float, "node": _node,
            "enc": _enc}


def parse(text: str) -> FaultSpec:
    """Parse one spec.

    Raises
    ------
    ConfigError
        With a one-line reason naming the spec and the key at fault.
    """
    raw = text.strip()
    kind, _, rest = raw.partition(":")
    kind = kind.strip()
    if kind not in KINDS:
        raise ConfigError(f"fault {text!r}: unknown kind {kind!r}; known: "
                          f"{', '.join(KINDS)}")
    _, own, required, _ = KINDS[kind]
    values: dict[str, str] = {}
    for item in filter(None, (part.strip() for part in rest.split(","))) if rest else ():
        key, eq, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not eq or not key or not value:
            raise ConfigError(f"fault {text!r}: {item!r} is not KEY=VALUE")
        if key in values:
            raise ConfigError(f"fault {text!r}: key {key!r} given twice")
        values[key] = value
    allowed = set(own) | set(_WINDOW) | set(_REACTION)
    for key in values:
        if key not in allowed:
            raise ConfigError(f"fault {text!r}: unknown key {key!r} for {kind}; allowed: "
                              f"{', '.join(sorted(allowed))}")
    for key in required:
        if key not in values:
            raise ConfigError(f"fault {text!r}: {kind} needs {key}=")
    def conv(key: str, fn: Any, default: str | None = None) -> Any:
        if key not in values and default is None:
            return None
        try:
            return fn(values.get(key, default))
        except ValueError as err:
            raise ConfigError(f"fault {text!r}: bad value of {key} "
                              f"{values.get(key, default)!r}: {err}") from None
    params: dict[str, Any] = {key: conv(key, _CONVERT[typ]) for key, typ in own.items()
                              if key in values}
    at = conv("at", _float, "0")
    length = conv("for", _float)
    every = conv("every", _float)
    p = conv("p", _float, "1")
    seed = conv("seed", lambda t: int(t, 0))
    reaction = {k: conv(k, _float) for k in _REACTION if k in values}
    if at < 0:
        raise ConfigError(f"fault {text!r}: at={at:g} s must not be negative")
    if length is not None and length <= 0:
        raise ConfigError(f"fault {text!r}: for={length:g} s must be positive")
    if every is not None and every <= 0:
        raise ConfigError(f"fault {text!r}: every={every:g} s must be positive")
    if not 0.0 <= p <= 1.0:
        raise ConfigError(f"fault {text!r}: p={p:g} outside 0-1")
    if seed is not None and seed < 0:
        raise ConfigError(f"fault {text!r}: seed must be >= 0")
    _check_params(text, kind, params)
    return FaultSpec(raw, kind, params, at, length, every, p, seed, reaction)


def _check_params(text: str, kind: str, params: dict[str, Any]) -> None:
    def need(ok: bool, why: str) -> None:
        if not ok:
            raise ConfigError(f"fault {text!r}: {why}")
    if kind == "delay":
        need(params.get("frames", 1) >= 1, "frames must be >= 1")
    if kind == "corrupt" and "bit" in params:
        need(0 <= params["bit"] < 512, "bit must be 0-511")
    if kind == "babble":
        need(1 <= params.get("rate", 8) <= 64, "rate must be 1-64 frames per cycle")
    if kind in ("stall", "boot-delay"):
        need(0 < params["ms"] <= 60_000, "ms must be in (0, 60000]")
    if kind == "encoder-jump":
        need(params["counts"] != 0 and abs(params["counts"]) < 2**31,
             "counts must be a non-zero INTEGER32")
    if kind == "encoder-noise":
        need(0 < params["counts"] < 2**20, "counts must be 1..2^20-1")
    if kind == "derate":
        need(0 <= params["nm"] <= 3.8, "nm must be 0..3.8 (the peak torque)")
    if kind == "dead-time":
        need(0 <= params["us"] <= 1e5, "us must be 0..100000")
    if kind == "emcy-storm":
        need(0 < params.get("code", 0xFF00) <= 0xFFFF, "code must be 0x0001-0xFFFF")
        need(1 <= params.get("per", 1) <= 16, "per must be 1-16 EMCY per cycle")


def parse_all(texts: list[str] | tuple[str, ...]) -> tuple[FaultSpec, ...]:
    """Parse every spec; the first bad one raises :class:`ConfigError`."""
    specs = tuple(parse(t) for t in texts)
    if sum(s.kind == "master-die" for s in specs) > 1:
        raise ConfigError("at most one master-die fault per run")
    return specs


def describe() -> str:
    """One line per kind, for ``--help``."""
    return "; ".join(f"{kind} ({side}): {what}" for kind, (side, _, _, what) in KINDS.items())
