"""Playing a trace onto a bus with its timing, and measuring how well that went.

Every frame has an absolute deadline, ``start + (t - t_first - skipped) / speed``,
computed from the trace, never from the previous send: a late frame makes
the next ones go out at once until the player is back on schedule, so
lateness never adds up into drift. The player sleeps until shortly before a
deadline and spins the rest, since an OS sleep ends late by the kernel's
timer slack and the scheduler's latency -- on a 250 us cycle that is most of
the budget. python-can's ``MessageSync`` (4.x) also schedules on absolute
times but only sleeps (:func:`play_message_sync` measures it the same way,
as the baseline). Frames that share a deadline (a cycle's frames in a bench
recording) go out back to back.

The error of a frame is ``sent - scheduled``, ``sent`` being when
``bus.send`` returned: the frame was handed to the bus.
"""

from __future__ import annotations

import contextlib
import ctypes
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from bench.replay.trace import TraceFrame
from protocols.errors import BusError, ConfigError

#: Spin (rather than sleep) for the last this much before a deadline (s). With the
#: timer slack at 1 us a sleep ends a few us late, which the spin absorbs; a
#: longer spin costs dearly on a loaded machine, where the scheduler then takes
#: the process off the CPU for milliseconds (benchmarks/README.md).
SPIN_S = 30e-6
#: Timer slack while playing (ns): Linux lets a sleep end up to 50 us late by default.
TIMER_SLACK_NS = 1000
_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30


@contextlib.contextmanager
def fine_timer_slack(ns: int = TIMER_SLACK_NS) -> Iterator[None]:
    """Lower the calling thread's timer slack for the block (Linux; elsewhere nothing)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        old = int(libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))
    except (OSError, AttributeError):
        old = -1
    if old < 0:
        yield
        return
    libc.prctl(_PR_SET_TIMERSLACK, ns, 0, 0, 0)
    try:
        yield
    finally:
        libc.prctl(_PR_SET_TIMERSLACK, old, 0, 0, 0)


@dataclass(frozen=True)
class FrameFilter:
    """Which frames to play: include / exclude by COB-ID (ranges) and by node.

    An empty include list takes everything; exclude wins over include.
    Node filters match the node-id bits of the predefined connection set
    (EMCY, PDOs, SDO, heartbeat); NMT and SYNC belong to no node.
    """

    include_ids: tuple[tuple[int, int], ...] = ()
    exclude_ids: tuple[tuple[int, int], ...] = ()
    include_nodes: frozenset[int] = frozenset()
    exclude_nodes: frozenset[int] = frozenset()

    def __call__(self, fr: TraceFrame) -> bool:
        node = _node_of(fr)
        if any(lo <= fr.cob_id <= hi for lo, hi in self.exclude_ids):
            return False
        if node is not None and node in self.exclude_nodes:
            return False
        if not self.include_ids and not self.include_nodes:
            return True
        return any(lo <= fr.cob_id <= hi for lo, hi in self.include_ids) or (
            node is not None and node in self.include_nodes)


def _node_of(fr: TraceFrame) -> int | None:
    if fr.is_extended_id or fr.cob_id > 0x7FF or fr.cob_id >> 7 == 0 or fr.cob_id == 0x080:
        return None
    return fr.cob_id & 0x7F or None


def parse_ids(text: str) -> tuple[tuple[int, int], ...]:
    """``"0x181,0x200-0x27F"`` -> ((0x181, 0x181), (0x200, 0x27F)).

    Raises
    ------
    ConfigError
        Not a list of COB-IDs or ranges.
    """
    out = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo, 0)
            b = int(hi, 0) if sep else a
        except ValueError as err:
            raise ConfigError(f"{part!r} is no COB-ID or range (e.g. 0x181 or 0x180-0x1FF)") \
                from err
        if not 0 <= a <= b <= 0x1FFFFFFF:
            raise ConfigError(f"{part!r}: COB-ID range out of order or out of range")
        out.append((a, b))
    return tuple(out)


def parse_nodes(text: str) -> frozenset[int]:
    """``"1,2"`` -> {1, 2}."""
    try:
        nodes = frozenset(int(p, 0) for p in text.split(",") if p.strip())
    except ValueError as err:
        raise ConfigError(f"{text!r} is no list of node ids") from err
    if any(not 1 <= n <= 127 for n in nodes):
        raise ConfigError(f"node ids {text!r} outside 1..127")
    return nodes


@dataclass(frozen=True)
class Schedule:
    """Frames with their offsets from the start of play (s)."""

    frames: tuple[TraceFrame, ...]
    offsets_s: np.ndarray


def schedule(frames: Sequence[TraceFrame], speed: float = 1.0, loops: int = 1,
             skip_gaps_s: float | None = None) -> Schedule:
    """The deadline of every frame.

    Parameters
    ----------
    speed : trace seconds per wall second (2 = twice as fast)
    loops : times to play the trace; each loop starts one mean frame period
        after the previous one ended
    skip_gaps_s : a gap between frames longer than this is shortened to it
    """
    if speed <= 0:
        raise ConfigError(f"--speed {speed} must be positive")
    if loops < 1:
        raise ConfigError(f"--loop {loops} must be at least 1")
    if skip_gaps_s is not None and skip_gaps_s < 0:
        raise ConfigError(f"--skip-gaps {skip_gaps_s} must not be negative")
    if not frames:
        return Schedule((), np.zeros(0))
    t = np.array([f.t_s for f in frames], dtype=float)
    # Timestamps that run backwards (a merged log) are held, not reordered.
    gaps = np.diff(t, prepend=t[0]).clip(min=0.0)
    if skip_gaps_s is not None:
        gaps = np.minimum(gaps, skip_gaps_s)
    one = np.cumsum(gaps)
    period = one[-1] / (len(one) - 1) if len(one) > 1 else 0.0
    span = one[-1] + period
    offsets = np.concatenate([one + k * span for k in range(loops)]) / speed
    return Schedule(tuple(frames) * loops, offsets)


@dataclass
class PlayStats:
    """How a play went.

    Attributes
    ----------
    player : ``hilbench`` or ``python-can MessageSync``
    frames : frames sent
    wall_s : from the first scheduled send to the last actual one (s)
    scheduled_s : the schedule's span (s)
    errors_s : per frame, sent - scheduled (s)
    send_errors : frames the bus refused
    """

    player: str
    frames: int = 0
    wall_s: float = 0.0
    scheduled_s: float = 0.0
    errors_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    send_errors: int = 0

    def summary(self) -> dict[str, Any]:
        """p50 / p99 / max of |sent - scheduled| and the end drift, in us."""
        err = np.abs(self.errors_s)
        pct = (lambda q: float(np.percentile(err, q)) * 1e6) if len(err) else (lambda q: 0.0)
        return {
            "player": self.player, "frames": self.frames, "send_errors": self.send_errors,
            "scheduled_s": self.scheduled_s, "wall_s": self.wall_s,
            "abs_error_p50_us": pct(50), "abs_error_p99_us": pct(99),
            "abs_error_max_us": float(err.max()) * 1e6 if len(err) else 0.0,
            "end_drift_us": float(self.errors_s[-1]) * 1e6 if len(err) else 0.0,
            "rate_vs_trace": self.scheduled_s / self.wall_s if self.wall_s > 0 else 0.0,
        }

    def text(self) -> str:
        """One line for the terminal."""
        s = self.summary()
        return (f"{s['player']}: {s['frames']} frames in {s['wall_s']:.3f} s "
                f"(trace {s['scheduled_s']:.3f} s); |sent - scheduled| p50 "
                f"{s['abs_error_p50_us']:.1f} us, p99 {s['abs_error_p99_us']:.1f} us, max "
                f"{s['abs_error_max_us']:.1f} us; end drift {s['end_drift_us']:.1f} us"
                + (f"; {s['send_errors']} send errors" if s["send_errors"] else ""))


def messages_for(frames: Iterable[TraceFrame], fd_bus: bool) -> list[can.Message]:
    """python-can messages to send; FD frames of up to 8 bytes become classic on a
    classic bus.

    Raises
    ------
    ConfigError
        A frame longer than 8 bytes for a classic bus.
    """
    out = []
    for fr in frames:
        msg = fr.message(timestamp=0.0)
        if msg.is_fd and not fd_bus:
            if len(msg.data) > 8:
                raise ConfigError(f"frame 0x{fr.cob_id:X} at t = {fr.t_s:.6f} s has "
                                  f"{len(msg.data)} bytes: needs a CAN FD bus (--fd)")
            msg.is_fd = msg.bitrate_switch = False
        out.append(msg)
    return out


def play(bus: can.BusABC, messages: Sequence[can.Message], offsets_s: np.ndarray,
         timing: bool = True, spin_s: float = SPIN_S,
         clock: Callable[[], float] = time.perf_counter,
         sleep: Callable[[float], None] = time.sleep) -> PlayStats:
    """Send ``messages`` at ``start + offsets_s`` (or as fast as the bus takes them).

    Frames due at the same time go out in one ``send_batch`` call where the
    bus has one (the embedded bus: one system call for a cycle's frames). The
    thread's timer slack is lowered while it plays (:func:`fine_timer_slack`).

    Raises
    ------
    BusError
        The bus refuses every frame of the first hundred.
    """
    n = len(messages)
    errors = np.zeros(n)
    stats = PlayStats("hilbench", scheduled_s=float(offsets_s[-1]) if n else 0.0)
    send = bus.send
    send_batch = getattr(bus, "send_batch", None)
    offsets = offsets_s.tolist()
    with fine_timer_slack():
        start = clock() + 0.001
        _play(messages, offsets, timing, spin_s, clock, sleep, send, send_batch, start,
              errors, stats)
    stats.frames = n
    stats.errors_s = errors if timing else np.zeros(0)
    stats.wall_s = (clock() - start) if n else 0.0
    return stats


def _play(messages: Sequence[can.Message], offsets: list[float], timing: bool, spin_s: float,
          clock: Callable[[], float], sleep: Callable[[float], None],
          send: Callable[[can.Message], None], send_batch: Callable[..., None] | None,
          start: float, errors: np.ndarray, stats: PlayStats) -> None:
    n = len(messages)
    i = 0
    while i < n:
        j = i + 1
        while j < n and offsets[j] == offsets[i]:
            j += 1
        due = start + offsets[i]
        if timing:
            while True:
                left = due - clock()
                if left <= 0:
                    break
                if left > spin_s:
                    sleep(left - spin_s)
        try:
            if j - i > 1 and send_batch is not None:
                send_batch(messages[i:j])
            else:
                for k in range(i, j):
                    send(messages[k])
        except can.CanError as err:
            stats.send_errors += j - i
            if stats.send_errors == j >= 100:
                raise BusError(f"the bus refuses every frame: {err}") from err
        errors[i:j] = clock() - due
        i = j


def play_message_sync(bus: can.BusABC, messages: Sequence[can.Message],
                      offsets_s: np.ndarray, gap_s: float = 0.0001,
                      clock: Callable[[], float] = time.perf_counter) -> PlayStats:
    """The same frames through python-can's ``MessageSync`` (the loop of ``can.player``),
    measured the same way: the baseline. ``gap_s`` matters only without timestamps."""
    from can.io.player import MessageSync

    stamped = [can.Message(timestamp=float(off), arbitration_id=m.arbitration_id, data=m.data,
                           is_extended_id=m.is_extended_id, is_fd=m.is_fd,
                           bitrate_switch=m.bitrate_switch, is_remote_frame=m.is_remote_frame,
                           dlc=m.dlc) for m, off in zip(messages, offsets_s, strict=True)]
    n = len(stamped)
    errors = np.zeros(n)
    stats = PlayStats("python-can MessageSync",
                      scheduled_s=float(offsets_s[-1]) if n else 0.0)
    # MessageSync starts its clock when iteration starts, as this does.
    start = clock()
    for i, msg in enumerate(MessageSync(stamped, timestamps=True, gap=gap_s, skip=3600.0)):
        bus.send(msg)
        errors[i] = clock() - (start + msg.timestamp)
    stats.frames = n
    stats.errors_s = errors
    stats.wall_s = clock() - start if n else 0.0
    return stats
