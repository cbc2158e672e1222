"""Reference profiles: the S-shaped point-to-point move of the paper's experiments.

The paper names an "S-shaped position reference with 2-deg amplitude" but not
its formula. We use the minimum-jerk (quintic) S-curve::

    s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5,   tau = (t - t0) / T in [0, 1]

whose velocity and acceleration start and end at zero, so that the
feedforward's torque (which contains up to the fourth derivative of the
filtered reference) stays bounded. Defaults: 2 deg at the arm, starting at
t0 = 10 ms, lasting T = 100 ms (peak arm speed 37.5 deg/s, peak motor-side
feedforward torque about 1 Nm at 15 kg).

Besides it, any run can follow another reference (``--reference SPEC``, a scenario's
``[reference]`` table, :func:`parse_reference`): a trapezoidal-velocity move, a step,
a sine, a sequence of segments or a CSV file. Each has ``arm_deg(t)``,
``motor_side_rad(t, N)``, ``start_s`` and ``end_s``.
"""

from __future__ import annotations

import bisect
import csv
import io
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol


@dataclass(frozen=True)
class SCurve:
    """A quintic point-to-point move of the arm.

    Attributes
    ----------
    amplitude_deg : arm move (deg, at the gear output)
    start_s : start of the move (s)
    duration_s : duration of the move (s)
    """

    amplitude_deg: float = 2.0
    start_s: float = 0.01
    duration_s: float = 0.1

    def __post_init__(self) -> None:
        if self.duration_s <= 0:
            raise ValueError(f"move duration {self.duration_s} s must be positive")

    def arm_deg(self, t_s: float) -> float:
        """Arm reference (deg) at time ``t_s``."""
        tau = (t_s - self.start_s) / self.duration_s
        if tau <= 0.0:
            return 0.0
        if tau >= 1.0:
            return self.amplitude_deg
        return self.amplitude_deg * tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)

    def motor_side_rad(self, t_s: float, gear_ratio: float) -> float:
        """Reference ``r`` of the cascade (rad at the motor shaft)."""
        return math.radians(self.arm_deg(t_s)) * gear_ratio

    @property
    def end_s(self) -> float:
        """End of the move (s)."""
        return self.start_s + self.duration_s


#: The kinds of ``--reference`` and of a scenario's ``[reference]`` table.
KINDS = ("scurve", "trapezoid", "step", "sine", "sequence", "csv")
#: The shapes of one segment of a ``sequence``.
SEGMENT_SHAPES = ("scurve", "trapezoid", "ramp", "step", "hold")


class Reference(Protocol):
    """An arm reference: what the controller follows and the run is scored against."""

    @property
    def start_s(self) -> float:
        """When the reference starts to move (s)."""

    @property
    def end_s(self) -> float | None:
        """When it stops changing (s); None if it never does (a sine without end)."""

    def arm_deg(self, t_s: float) -> float:
        """Arm reference (deg) at ``t_s``."""

    def motor_side_rad(self, t_s: float, gear_ratio: float) -> float:
        """Reference ``r`` of the cascade (rad at the motor shaft)."""


def _quintic(tau: float) -> float:
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)


def _trapezoid(tau: float, ramp: float) -> float:
    """Share of the move done at ``tau`` (0..1) with a trapezoidal velocity profile.

    ``ramp`` is the share of the time spent accelerating (and again decelerating).
    """
    v = 1.0 / (1.0 - ramp)  # peak velocity, in moves per move time
    if tau < ramp:
        return 0.5 * v / ramp * tau * tau
    if tau <= 1.0 - ramp:
        return 0.5 * v * ramp + v * (tau - ramp)
    rest = 1.0 - tau
    return 1.0 - 0.5 * v / ramp * rest * rest


def _shape(shape: str, tau: float, ramp: float = 0.25) -> float:
    if tau <= 0.0:
        return 1.0 if shape == "step" and tau == 0.0 else 0.0
    if tau >= 1.0 or shape == "step":
        return 1.0
    if shape == "scurve":
        return _quintic(tau)
    if shape == "trapezoid":
        return _trapezoid(tau, ramp)
    return tau  # ramp


@dataclass(frozen=True)
class Move:
    """A point-to-point move of ``amplitude_deg`` from ``start_s`` over ``duration_s``.

    ``shape``: ``scurve`` (quintic), ``trapezoid`` (trapezoidal velocity, ``ramp``
    the share of the time accelerating) or ``step`` (``duration_s`` unused).
    """

    shape: str = "scurve"
    amplitude_deg: float = 2.0
    start_s: float = 0.01
    duration_s: float = 0.1
    ramp: float = 0.25

    def __post_init__(self) -> None:
        if self.shape not in ("scurve", "trapezoid", "step"):
            raise ValueError(f"move shape {self.shape!r}: use scurve, trapezoid or step")
        _check(self.amplitude_deg, "amplitude", lo=-3600, hi=3600)
        _check(self.start_s, "start", lo=0)
        if self.shape != "step":
            _check(self.duration_s, "time", gt=0)
        if self.shape == "trapezoid" and not 0 < self.ramp <= 0.5:
            raise ValueError(f"ramp {self.ramp:g} must be in (0, 0.5] (share of the move "
                             "time spent accelerating)")

    @property
    def end_s(self) -> float:
        """End of the move (s)."""
        return self.start_s + (0.0 if self.shape == "step" else self.duration_s)

    def arm_deg(self, t_s: float) -> float:
        """Arm reference (deg)."""
        if self.shape == "step":
            return self.amplitude_deg if t_s >= self.start_s else 0.0
        return self.amplitude_deg * _shape(self.shape, (t_s - self.start_s) / self.duration_s,
                                           self.ramp)

    def motor_side_rad(self, t_s: float, gear_ratio: float) -> float:
        """Reference ``r`` (rad at the motor shaft)."""
        return math.radians(self.arm_deg(t_s)) * gear_ratio


@dataclass(frozen=True)
class Sine:
    """``amplitude_deg * sin(2 pi freq_hz (t - start_s))`` from ``start_s``, for ``cycles``
    periods (then 0) or for ever (``cycles`` None)."""

    amplitude_deg: float = 1.0
    freq_hz: float = 2.0
    start_s: float = 0.01
    cycles: float | None = None

    def __post_init__(self) -> None:
        _check(self.amplitude_deg, "amplitude", lo=-3600, hi=3600)
        _check(self.freq_hz, "freq", gt=0)
        _check(self.start_s, "start", lo=0)
        if self.cycles is not None:
            _check(self.cycles, "cycles", gt=0)

    @property
    def end_s(self) -> float | None:
        """End of the last period (s), None without ``cycles``."""
        return None if self.cycles is None else self.start_s + self.cycles / self.freq_hz

    def arm_deg(self, t_s: float) -> float:
        """Arm reference (deg)."""
        end = self.end_s
        if t_s < self.start_s or (end is not None and t_s >= end):
            return 0.0
        return self.amplitude_deg * math.sin(2 * math.pi * self.freq_hz * (t_s - self.start_s))

    def motor_side_rad(self, t_s: float, gear_ratio: float) -> float:
        """Reference ``r`` (rad at the motor shaft)."""
        return math.radians(self.arm_deg(t_s)) * gear_ratio


@dataclass(frozen=True)
class Segment:
    """One piece of a :class:`Sequence`: from where the last one ended to ``to_deg`` in
    ``time_s`` with ``shape`` (``hold`` stays where it is for ``time_s``)."""

    shape: str
    to_deg: float | None
    time_s: float

    def __post_init__(self) -> None:
        if self.shape not in SEGMENT_SHAPES:
            raise ValueError(f"segment shape {self.shape!r}: use {', '.join(SEGMENT_SHAPES)}")
        if self.shape != "hold":
            if self.to_deg is None:
                raise ValueError(f"a {self.shape} segment needs its target 'to' (deg)")
            _check(self.to_deg, "to", lo=-3600, hi=3600)
        _check(self.time_s, "time", ge=0 if self.shape == "step" else None,
               gt=None if self.shape == "step" else 0)


@dataclass(frozen=True)
class Sequence:
    """Segments one after the other from ``start_s``, starting at 0 deg."""

    segments: tuple[Segment, ...]
    start_s: float = 0.01

    def __post_init__(self) -> None:
        if not self.segments:
            raise ValueError("a sequence needs at least one segment")
        _check(self.start_s, "start", lo=0)

    @property
    def end_s(self) -> float:
        """End of the last segment (s)."""
        return self.start_s + sum(s.time_s for s in self.segments)

    def arm_deg(self, t_s: float) -> float:
        """Arm reference (deg)."""
        t0, pos = self.start_s, 0.0
        if t_s < t0:
            return 0.0
        for seg in self.segments:
            target = pos if seg.to_deg is None else seg.to_deg
            if t_s < t0 + seg.time_s:
                if seg.shape == "step":
                    return target
                return pos + (target - pos) * _shape(seg.shape, (t_s - t0) / seg.time_s)
            t0, pos = t0 + seg.time_s, target
        return pos

    def motor_side_rad(self, t_s: float, gear_ratio: float) -> float:
        """Reference ``r`` (rad at the motor shaft)."""
        return math.radians(self.arm_deg(t_s)) * gear_ratio


@dataclass(frozen=True)
class CsvReference:
    """A reference read from a CSV file with the columns ``time_s,arm_deg`` (a header
    line first), linearly interpolated, held at its last value after its end."""

    path: str
    time_s: tuple[float, ...] = ()
    deg: tuple[float, ...] = ()

    @classmethod
    def load(cls, path: str | Path) -> CsvReference:
        """Read and check the file: two or more rows, increasing finite times."""
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as err:
            raise ValueError(f"reference file {p}: {err.strerror or err}") from None
        rows = [r for r in csv.reader(io.StringIO(text)) if r and not r[0].startswith("#")]
        if not rows or [c.strip() for c in rows[0][:2]] != ["time_s", "arm_deg"]:
            raise ValueError(f"reference file {p}: the first line must be 'time_s,arm_deg'")
        times: list[float] = []
        values: list[float] = []
        for line, row in enumerate(rows[1:], start=2):
            try:
                t, v = float(row[0]), float(row[1])
            except (ValueError, IndexError):
                raise ValueError(f"reference file {p}: row {line}: expected two numbers, "
                                 f"got {','.join(row)!r}") from None
            if not (math.isfinite(t) and math.isfinite(v)):
                raise ValueError(f"reference file {p}: row {line}: not finite")
            if times and t <= times[-1]:
                raise ValueError(f"reference file {p}: row {line}: time {t:g} s does not "
                                 f"increase")
            if t < 0 or abs(v) > 3600:
                raise ValueError(f"reference file {p}: row {line}: need time >= 0 and "
                                 f"|arm_deg| <= 3600")
            times.append(t)
            values.append(v)
        if len(times) < 2:
            raise ValueError(f"reference file {p}: needs at least two rows")
        return cls(str(p.resolve()), tuple(times), tuple(values))

    @property
    def start_s(self) -> float:
        """First time of the file (s)."""
        return self.time_s[0]

    @property
    def end_s(self) -> float:
        """Last time of the file (s)."""
        return self.time_s[-1]

    def arm_deg(self, t_s: float) -> float:
        """Arm reference (deg)."""
        i = bisect.bisect_right(self.time_s, t_s)
        if i == 0:
            return self.deg[0]
        if i == len(self.time_s):
            return self.deg[-1]
        t0, t1 = self.time_s[i - 1], self.time_s[i]
        return self.deg[i - 1] + (self.deg[i] - self.deg[i - 1]) * (t_s - t0) / (t1 - t0)

    def motor_side_rad(self, t_s: float, gear_ratio: float) -> float:
        """Reference ``r`` (rad at the motor shaft)."""
        return math.radians(self.arm_deg(t_s)) * gear_ratio


def _check(value: float, name: str, *, lo: float | None = None, hi: float | None = None,
           gt: float | None = None, ge: float | None = None) -> None:
    lo = ge if ge is not None else lo
    bad = (not math.isfinite(value) or (lo is not None and value < lo)
           or (hi is not None and value > hi) or (gt is not None and value <= gt))
    if bad:
        want = [f">= {lo:g}" if lo is not None else "", f"> {gt:g}" if gt is not None else "",
                f"<= {hi:g}" if hi is not None else ""]
        raise ValueError(f"{name} {value:g} is out of range: need a finite number "
                         + " and ".join(w for w in want if w))


#: The keys of each kind in a ``--reference`` spec (all optional but a sequence's
#: ``segments`` and a CSV's ``path``).
SPEC_KEYS: dict[str, tuple[str, ...]] = {
    "scurve": ("amplitude", "start", "time"),
    "trapezoid": ("amplitude", "start", "time", "ramp"),
    "step": ("amplitude", "start"),
    "sine": ("amplitude", "freq", "start", "cycles"),
    "sequence": ("start", "segments"),
    "csv": ("path",),
}


def parse_reference(spec: str) -> Reference:
    """The reference of a spec ``KIND[:KEY=VALUE,...]``.

    Examples: ``scurve:amplitude=2,start=0.01,time=0.1``, ``trapezoid:amplitude=2,time=0.2,
    ramp=0.3``, ``step:amplitude=0.5``, ``sine:amplitude=0.5,freq=2,cycles=3``,
    ``sequence:start=0.01,segments=scurve/2/0.1;hold//0.3;trapezoid/0/0.1`` (each segment
    ``SHAPE/TO_DEG/TIME_S``), ``csv:path=ref.csv``. Raises ``ValueError`` naming the key.
    """
    kind, _, rest = spec.strip().partition(":")
    if kind not in KINDS:
        raise ValueError(f"reference {spec!r}: unknown kind {kind!r} (use {', '.join(KINDS)})")
    params: dict[str, str] = {}
    for item in filter(None, (x.strip() for x in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise ValueError(f"reference {spec!r}: {item!r} is not KEY=VALUE")
        if key not in SPEC_KEYS[kind]:
            raise ValueError(f"reference {spec!r}: {kind} has no key {key!r} "
                             f"(keys: {', '.join(SPEC_KEYS[kind])})")
        params[key] = value

    def num(key: str, default: float | None) -> float | None:
        if key not in params:
            return default
        try:
            return float(params[key])
        except ValueError:
            raise ValueError(f"reference {spec!r}: {key}={params[key]!r} is not a "
                             "number") from None

    def req(key: str, default: float) -> float:
        value = num(key, default)
        assert value is not None
        return value

    try:
        if kind in ("scurve", "trapezoid", "step"):
            return Move(kind, req("amplitude", 2.0), req("start", 0.01), req("time", 0.1),
                        req("ramp", 0.25))
        if kind == "sine":
            return Sine(req("amplitude", 1.0), req("freq", 2.0), req("start", 0.01),
                        num("cycles", None))
        if kind == "csv":
            if "path" not in params:
                raise ValueError("csv needs path=FILE")
            return CsvReference.load(params["path"])
        if "segments" not in params:
            raise ValueError("sequence needs segments=SHAPE/TO/TIME;...")
        segments = []
        for text in params["segments"].split(";"):
            parts = text.split("/")
            if len(parts) != 3:
                raise ValueError(f"segment {text!r} is not SHAPE/TO_DEG/TIME_S")
            shape, to, dur = parts
            try:
                to_deg = float(to) if to.strip() else None
                seconds = float(dur)
            except ValueError:
                raise ValueError(f"segment {text!r}: TO_DEG and TIME_S must be "
                                 "numbers") from None
            segments.append(Segment(shape.strip(), to_deg, seconds))
        return Sequence(tuple(segments), req("start", 0.01))
    except ValueError as err:
        if spec in str(err):
            raise
        raise ValueError(f"reference {spec!r}: {err}") from None


def describe(ref: Reference) -> dict[str, object]:
    """The reference as recorded in metadata: its kind and parameters."""
    if isinstance(ref, SCurve):
        return {"kind": "quintic S-curve", "amplitude_deg": ref.amplitude_deg,
                "start_s": ref.start_s, "duration_s": ref.duration_s}
    if isinstance(ref, CsvReference):
        return {"kind": "csv", "path": ref.path, "rows": len(ref.time_s)}
    if isinstance(ref, Sequence):
        return {"kind": "sequence", "start_s": ref.start_s,
                "segments": [asdict(s) for s in ref.segments]}
    return {"kind": type(ref).__name__.lower(), **asdict(ref)}  # type: ignore[call-overload]
