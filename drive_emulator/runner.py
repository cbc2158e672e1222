"""The drive emulator's process loop: bus in, node, bus out."""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import threading
import time
from array import array
from dataclasses import fields
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from bench import rtsched
from bench.records import SPILL_ROWS, RecordError, RecordWriter, peak_rss_mib, take
from bench.rtsched import Scheduling
from drive_emulator.faults import DriveFaults
from drive_emulator.node import CycleRecord, DriveNode, NodeClock
from protocols import cob
from protocols.cia402 import State
from protocols.errors import BusError

if TYPE_CHECKING:
    from bench.telemetry.publisher import Publisher

log = logging.getLogger(__name__)


class StopRequested(Exception):
    """SIGTERM or SIGINT arrived."""


def _on_signal(signum: int, frame: FrameType | None) -> None:
    raise StopRequested(signal.Signals(signum).name)


def serve(
    bus: can.BusABC,
    node: DriveNode,
    record_path: Path | None = None,
    parent_pid: int | None = None,
    stop: threading.Event | None = None,
    fd: bool = False,
    telemetry: Publisher | None = None,
    run_for_s: float | None = None,
    idle_timeout_s: float | None = None,
    start_timeout_s: float | None = None,
    ready_file: Path | None = None,
    scheduling: Scheduling | None = None,
    faults: DriveFaults | None = None,
) -> int:
    """Run the node on the bus until SIGTERM / SIGINT or the parent dies.

    Returns the process exit code: 0 after a requested stop, 3 if the parent
    process went away, 4 if the bus failed, 5 if the record could not be
    written (the reason is logged with the file's name; no partial record is left),
    6 if no SYNC came for ``idle_timeout_s`` wall-clock seconds (no master, or
    one that stalled; before the first SYNC ``start_timeout_s`` if given).
    With ``run_for_s`` it stops by itself (0) once that much simulated time
    has passed since it entered OPERATION ENABLED: a run whose master is not
    the bench's own ends on the drive's clock.

    With ``record_path`` the node's cycle record goes to that record directory
    (:mod:`bench.records`) every :data:`~bench.records.SPILL_ROWS` SYNCs as the
    run goes, so memory stays flat; the exit writes only the last rows.

    ``ready_file`` is created once the drive is on the bus and has sent its
    boot-up (an orchestrator starts a master only then).

    Whatever the master, the record also says how it behaved on the wire
    (:class:`WireLog`): when each SYNC and RPDO arrived, the frames between two
    SYNCs, and why the loop stopped.

    With ``telemetry`` the node's cycle record is published as
    ``drive<id>/state`` (:func:`bench.telemetry.sources.drive_tap`): a length
    check after each frame, a batch handed to the publisher thread every
    ``batch_cycles`` SYNCs, the rest when the bus is idle and on exit. Without
    ``record_path`` the record is drained as it is published.

    With a realtime node the loop also gives the node the wall clock
    (``time.monotonic``, read once per frame as it is taken off the bus; for
    a SYNC, the frame's time stamp: when it was on the bus), so its plant
    advances by the wall time between SYNCs, and polls its timers
    (heartbeat, SDO timeout, event timers) in time; a lockstep node never sees
    the wall clock. Its loop thread then also asks for ``scheduling``
    (SCHED_FIFO, CPU affinity; :mod:`bench.rtsched`); what it got goes into
    the record's counters as ``scheduling``.

    ``faults`` (:class:`drive_emulator.faults.DriveFaults`) act before each SYNC
    the node handles; their frames go out first.
    """
    main_thread = threading.current_thread() is threading.main_thread()
    if main_thread:
        signal.signal(signal.SIGTERM, _on_signal)
        signal.signal(signal.SIGINT, _on_signal)
    code = 0
    send = bus.send
    send_batch = getattr(bus, "send_batch", None)
    send_frames = getattr(bus, "send_frames", None)

    def make(arbitration_id: int, data: bytes, is_extended_id: bool) -> can.Message:
        # On a CAN FD bus the drive answers in FD frames with bit rate switch.
        return can.Message(arbitration_id=arbitration_id, data=data,
                           is_extended_id=is_extended_id, is_fd=fd, bitrate_switch=fd)
    cpu0 = (time.thread_time(), time.process_time())
    tap = None
    if telemetry is not None:
        from bench.telemetry.sources import drive_tap

        tap = drive_tap(telemetry, node, drain=record_path is None)
    realtime = node.clock is NodeClock.REALTIME
    granted: dict[str, object] = {}
    if realtime and scheduling is not None:
        got = rtsched.apply(scheduling)
        for why in got.refused:
            log.warning("real-time scheduling refused, running without: %s", why)
        granted = got.to_dict()
    # $HILBENCH_RT_STAGES: per-SYNC time stamps for bench_realtime.py --stages.
    stages = rtsched.stage_log("drive", DRIVE_STAGES) if realtime else None
    st = tuple(stages.add(c) for c in DRIVE_STAGES) if stages is not None else None
    after_step = 0.0
    # Real time: poll for the SYNC around when it is due (rtsched.Scheduling.poll_s).
    poll_s = scheduling.poll_s if realtime and scheduling is not None else 0.0
    ts_s = node.axis.config.ts_s
    clock = time.monotonic
    # Frame time stamps are time.time() (python-can); the node runs on monotonic.
    epoch_offset = time.time() - clock()
    last_sync_bus = -math.inf
    now: float | None = clock() if realtime else None
    # When each SYNC came in OPERATION ENABLED (monotonic s): the SYNC period the
    # run really got, seen from the drive, whatever paced it.
    sync = SyncPeriods(node.axis.config.ts_s)
    # Two drives in one process (the two-link arm) log the first node's RPDOs.
    wire = WireLog(getattr(node, "node_id", 1))
    enabled_at_s: float | None = None
    last_sync = time.monotonic()
    timeout, nap = 0.5, 0.0
    if idle_timeout_s is not None:
        timeout = min(timeout, idle_timeout_s / 4)
    if start_timeout_s is None:
        start_timeout_s = idle_timeout_s
    writer: RecordWriter | None = None
    spill = None
    if record_path is not None and node.record is not None:
        try:
            writer = RecordWriter(record_path, deferred=realtime)
        except RecordError as err:
            log.error("cannot write the drive's record: %s", err)
            bus.shutdown()
            if telemetry is not None:
                telemetry.close(timeout_s=5.0)
            return 5
        columns = _columns(node.record)
        release = tap.release if tap is not None else None
        time_s = node.record.time_s

        def spill() -> None:
            assert writer is not None
            take(writer, columns, release)
    try:
        if faults is not None and faults.boot_delay_s():
            wake = clock() + faults.boot_delay_s()
            while clock() < wake and (parent_pid is None or os.getppid() == parent_pid):
                time.sleep(min(0.05, max(0.0, wake - clock())))
            now = clock() if realtime else None
        for cob_id, data in node.boot(now):
            send(make(arbitration_id=cob_id, data=data, is_extended_id=False))
        if ready_file is not None:
            ready_file.touch()
        last_sync = time.monotonic()
        # Read once, not per frame (the SYNC COB-ID is the master's, CiA 301's default).
        sync_id, enabled, on_frame = cob.SYNC_ID, State.OPERATION_ENABLED, node.on_frame
        while True:
            if realtime:
                now = clock()
                for cob_id, data in node.poll(now):
                    send(make(arbitration_id=cob_id, data=data, is_extended_id=False))
                timer = node.next_deadline_s()
                timeout, nap = _wait(timer, now)
                due = last_sync_bus + ts_s  # the next SYNC's instant, by the last one
                nap = _nap_before_sync(nap, now, due, ts_s, poll_s)
                if poll_s and due + poll_s > now:
                    if now >= due - poll_s and nap:
                        # In the poll window with a timer close: poll up to the timer.
                        timeout, nap = max(0.0, min(timer or now, due + poll_s) - now), 0.0
                    msg = _poll_for_sync(bus, now, timeout, due, poll_s)
                else:
                    msg = bus.recv(timeout=timeout)
            else:
                msg = bus.recv(timeout=timeout)
            if stop is not None and stop.is_set():
                break
            if msg is None:
                if nap:
                    time.sleep(nap)
                if tap is not None:
                    tap.flush()
                if parent_pid is not None and os.getppid() != parent_pid:
                    log.error("parent process %d is gone; stopping", parent_pid)
                    code = 3
                    break
            limit = idle_timeout_s if wire.sync_rx_s else start_timeout_s
            if limit is not None and clock() - last_sync > limit:
                wire.stop = "idle"
                log.error("no SYNC on the bus for %g s; stopping", limit)
                code = 6
                break
            if msg is None:
                continue
            arrived = clock()
            cid = msg.arbitration_id
            is_sync = cid == sync_id
            wire.on_frame(cid, arrived)
            if is_sync:
                last_sync = arrived
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                node.stats["ignored_frames"] += 1
                continue
            if is_sync:
                # A SYNC counts from when it was on the bus, as a drive's CAN
                # controller stamps it, not from when this process got to it.
                arrived = last_sync_bus = _bus_time(msg.timestamp, epoch_offset, arrived,
                                                    last_sync_bus)
                if node.drive.state == enabled:
                    sync.arrival(arrived)
                if faults is not None:
                    for cob_id, data in faults.before_sync(node):
                        send(make(arbitration_id=cob_id, data=data, is_extended_id=False))
            # One reading for both: the plant advances by the period the drive timed.
            frames = on_frame(cid, bytes(msg.data), arrived if realtime else None)
            if st is not None:
                after_step = clock()
            if send_frames is not None:
                # One system call for the TPDOs of a SYNC, no messages built (the
                # embedded bus has it).
                if frames:
                    send_frames(frames, fd)
            elif len(frames) > 1 and send_batch is not None:
                send_batch([make(arbitration_id=c, data=d, is_extended_id=False)
                            for c, d in frames])
            else:
                for cob_id, data in frames:
                    send(make(arbitration_id=cob_id, data=data, is_extended_id=False))
            if st is not None and is_sync:
                st[0](msg.timestamp - epoch_offset if msg.timestamp else math.nan)
                st[1](wire.sync_rx_s[-1])
                st[2](after_step)
                st[3](clock())
                st[4](float(getattr(node, "_since_sample", 0)))
            if tap is not None:
                tap.poll()
            if spill is not None and len(time_s) >= SPILL_ROWS:
                spill()
            elif realtime and writer is not None and is_sync:
                writer.work()  # one piece of the record, in the time before the next SYNC
            if st is not None and is_sync:
                st[5](clock())  # the record and telemetry work after the SYNC done
            if run_for_s is not None and is_sync:
                if enabled_at_s is None and node.drive.state == State.OPERATION_ENABLED:
                    enabled_at_s = node.axis.time_s
                if (enabled_at_s is not None
                        and node.axis.time_s - enabled_at_s >= run_for_s - 1e-9):
                    wire.stop = "duration"
                    break
    except StopRequested as why:
        wire.stop = "signal"
        log.info("stop requested (%s)", why)
    except RecordError as err:
        log.error("cannot write the drive's record: %s", err)
        code = 5
        writer = None
    except (can.CanError, BusError, OSError) as err:
        wire.stop = "bus_failed"
        log.error("bus failed: %s", err)
        code = 4
    finally:
        if main_thread:
            # A stop request from now on waits for the record to be written.
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        if realtime and scheduling is not None:
            rtsched.collect_again()  # the loop is over (rtsched.apply stopped it)
        cpu = {"loop_thread_cpu_s": time.thread_time() - cpu0[0],
               "process_cpu_s": time.process_time() - cpu0[1]}
        bus.shutdown()
        if stages is not None:
            stages.save()
        if telemetry is not None:
            telemetry.close(timeout_s=5.0)
        if writer is not None:
            try:
                save_record(writer, node, cpu, sync.summary(), wire, granted)
            except RecordError as err:
                log.error("cannot write the drive's record: %s", err)
                code = code or 5
        if main_thread:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            signal.signal(signal.SIGINT, signal.SIG_DFL)
    return code


#: Stage time stamps per SYNC of a real-time drive (:class:`bench.rtsched.StageLog`):
#: the SYNC's bus stamp, its arrival in the loop, the plant stepped, the TPDOs sent,
#: the plant's sub-steps for it, and the record and telemetry work after it done.
DRIVE_STAGES = ("bus", "rx", "stepped", "tx", "substeps", "done")

#: Receive timeouts may end this late (the embedded bus's SO_RCVTIMEO is
#: kernel-tick granular), so a timer closer than this is waited for in naps.
_COARSE_S = 0.01
_NAP_S = 0.0005
#: The shortest nap when a SYNC is due sooner (s).
_NAP_MIN_S = 50e-6


def _nap_before_sync(nap: float, now: float, due: float, ts_s: float, poll_s: float) -> float:
    """The nap of :func:`_wait` (a timer is close, so the loop naps instead of a
    coarse receive timeout), cut so that it never lasts past the next SYNC's instant
    ``due`` (its poll window's start with ``poll_s``): a SYNC that came during a nap
    would wait for its end. Not cut (a SYNC is not expected) once ``due`` is more
    than a cycle ``ts_s`` past."""
    if not nap or due + ts_s <= now:
        return nap
    return min(nap, max(_NAP_MIN_S, due - poll_s - now))


def _poll_for_sync(bus: can.BusABC, now: float, timeout: float, due: float,
                   poll_s: float) -> can.Message | None:
    """A real-time drive's receive with a poll window of ``poll_s`` either side of
    the next SYNC's instant ``due`` (monotonic s): before the window, what is queued
    or a sleep up to its start (None: the loop calls again); in it, the bus polled
    (:func:`bench.rtsched.receive`) until the window's end, then a receive asleep
    for the rest of ``timeout``.

    The sleep before the window is ``time.sleep`` (a high-resolution timer; a
    receive timeout is kernel-tick granular, :data:`_COARSE_S`): a frame that
    comes meanwhile (an RPDO, an SDO request) waits at most until the window opens,
    before the SYNC it belongs to."""
    start = due - poll_s
    if now < start:
        msg = bus.recv(timeout=0.0)
        if msg is None:
            time.sleep(min(timeout, start - now))
        return msg
    return rtsched.receive(bus, now + timeout, due + poll_s, time.monotonic)


def _bus_time(stamp_s: float, epoch_offset_s: float, arrived_s: float,
              previous_s: float) -> float:
    """When a frame was on the bus, on the monotonic clock: its time stamp (s
    since the epoch; 0 = none) moved by ``epoch_offset_s``, no later than it
    arrived and no earlier than the previous SYNC's (monotonic s)."""
    if not stamp_s:
        return arrived_s
    return max(previous_s, min(arrived_s, stamp_s - epoch_offset_s))


def _wait(deadline: float | None, now: float) -> tuple[float, float]:
    """(receive timeout, nap after an empty receive) until the node's next timer."""
    if deadline is None:
        return 0.5, 0.0
    left = deadline - now
    if left > _COARSE_S:
        return min(0.5, left - _COARSE_S), 0.0
    return 0.0, max(0.0, min(_NAP_S, left))


def sync_period(arrivals_s: list[float], ts_s: float) -> dict[str, float | int]:
    """How far the SYNC periods seen on arrival strayed from ``ts_s``.

    The first period is left out: it follows the enable sequence, which a
    real-time master runs unpaced. Returns ``count`` (periods) and the median,
    99th percentile and maximum of ``|period - ts_s|`` in us (0 without periods).
    """
    periods = np.diff(np.asarray(arrivals_s, dtype=float))[1:]
    if not len(periods):
        return {"count": 0, "p50_us": 0.0, "p99_us": 0.0, "max_us": 0.0}
    dev_us = np.abs(periods - ts_s) * 1e6
    return {"count": len(periods), "p50_us": float(np.percentile(dev_us, 50)),
            "p99_us": float(np.percentile(dev_us, 99)), "max_us": float(dev_us.max())}


class SyncPeriods:
    """The SYNC period deviation of :func:`sync_period`, accumulated as SYNCs arrive
    (constant memory: a histogram of 0.1 us bins up to 100 ms, the maximum exact).

    Each SYNC adds to its bin at once, a fraction of a microsecond: folding a batch
    into the histogram with ``np.bincount(..., minlength=1_000_001)`` built an 8 MB
    array and stalled a real-time drive for milliseconds every 4096 SYNCs."""

    _BIN_US = 0.1
    _BINS = 1_000_000

    def __init__(self, ts_s: float) -> None:
        self.ts_s = ts_s
        self._last: float | None = None
        self._seen = 0
        self._counts = np.zeros(self._BINS + 1, dtype=np.int64)
        self._max_us = 0.0

    def arrival(self, t_s: float) -> None:
        """A SYNC arrived at ``t_s`` (monotonic s)."""
        last, self._last = self._last, t_s
        if last is None:
            return
        self._seen += 1
        if self._seen == 1:
            return  # the first period follows the enable sequence
        dev = abs(t_s - last - self.ts_s) * 1e6
        if dev > self._max_us:
            self._max_us = dev
        self._counts[min(int(dev / self._BIN_US), self._BINS)] += 1

    def summary(self) -> dict[str, float | int]:
        """``count``, ``p50_us``, ``p99_us``, ``max_us`` (0 without periods)."""
        n = int(self._counts.sum())
        if not n:
            return {"count": 0, "p50_us": 0.0, "p99_us": 0.0, "max_us": 0.0}
        cum = np.cumsum(self._counts)

        def pct(q: float) -> float:
            k = int(np.searchsorted(cum, q / 100.0 * (n - 1) + 1))
            return min(self._max_us, (k + 0.5) * self._BIN_US)

        return {"count": n, "p50_us": pct(50), "p99_us": pct(99), "max_us": self._max_us}


def _columns(record: CycleRecord) -> dict[str, list[Any]]:
    return {f.name: getattr(record, f.name) for f in fields(record)}


class WireLog:
    """How the master behaved on the wire, seen from the drive.

    Attributes
    ----------
    sync_rx_s : wall-clock arrival of every SYNC (monotonic s)
    rpdo_rx_s : wall-clock arrival of every RPDO addressed to this node (monotonic s)
    rx_per_sync : frames received between one SYNC and the next (the first entry
        counts the frames before the first SYNC: boot, SDO configuration)
    stop : why the serve loop ended (``duration``, ``idle``, ``signal``,
        ``bus_failed``; empty while running)
    """

    def __init__(self, node_id: int) -> None:
        # Compact arrays (8 or 4 bytes a cycle), not lists of Python objects: a long
        # run's log stays a few tens of MiB.
        self.sync_rx_s = array("d")
        self.rpdo_rx_s = array("d")
        self.rx_per_sync = array("l", [0])
        self.stop = ""
        self._rpdo_ids = frozenset(base + node_id for base in (0x200, 0x300, 0x400, 0x500))

    def on_frame(self, cob_id: int, now_s: float) -> None:
        """Count one received frame (any identifier) that arrived at ``now_s``."""
        if cob_id == cob.SYNC_ID:
            self.sync_rx_s.append(now_s)
            self.rx_per_sync.append(1)
            return
        self.rx_per_sync[-1] += 1
        if cob_id in self._rpdo_ids:
            self.rpdo_rx_s.append(now_s)

    def summary(self) -> dict[str, object]:
        """The log in a few figures (JSON-ready; wall-clock figures in us).

        ``cycle_time_us`` and ``jitter_us`` (p50 / p99 / max of |period - mean|)
        are the SYNC period on arrival, the first period left out (it follows the
        enable sequence); ``rpdo_after_sync_us`` is how long after each SYNC the
        first RPDO before the next SYNC came; ``rx_per_sync`` counts the SYNC
        intervals by the number of frames received in them (frames before the
        first SYNC apart).
        """
        sync = np.asarray(self.sync_rx_s, dtype=float)
        rpdo = np.asarray(self.rpdo_rx_s, dtype=float)
        per = self.rx_per_sync[1:]
        hist: dict[str, int] = {}
        for n in per:
            hist[str(n)] = hist.get(str(n), 0) + 1
        out: dict[str, object] = {"stop": self.stop, "syncs": len(sync), "rpdos": len(rpdo),
                                  "frames_before_first_sync": self.rx_per_sync[0],
                                  "rx_per_sync": dict(sorted(hist.items(),
                                                             key=lambda kv: int(kv[0])))}

        def figures(values: np.ndarray) -> dict[str, float]:
            return {"p50": float(np.percentile(values, 50)),
                    "p99": float(np.percentile(values, 99)), "max": float(values.max())}
        if len(sync) >= 3:
            period = np.diff(sync)[1:]
            out["cycle_time_us"] = float(period.mean() * 1e6)
            out["jitter_us"] = figures(np.abs(period - period.mean()) * 1e6)
        if len(sync) and len(rpdo):
            k = np.minimum(np.searchsorted(rpdo, sync), len(rpdo) - 1)
            nxt = np.append(sync[1:], np.inf)
            answered = (rpdo[k] >= sync) & (rpdo[k] < nxt)
            if answered.any():
                out["rpdo_after_sync_us"] = {**figures((rpdo[k] - sync)[answered] * 1e6),
                                             "cycles": int(answered.sum())}
        return out


def save_record(writer: RecordWriter, node: DriveNode, cpu: dict[str, float] | None = None,
                sync: dict[str, float | int] | None = None,
                wire: WireLog | None = None,
                scheduling: dict[str, object] | None = None) -> None:
    """Write the rest of the node's cycle record, its counters, the serve loop's CPU
    time (s), the SYNC period deviation (:func:`sync_period`), the
    :class:`WireLog`'s summary and the loop's scheduling
    (:meth:`bench.rtsched.Granted.to_dict`), and close the record (a directory of
    :mod:`bench.records`)."""
    assert node.record is not None
    t0 = time.perf_counter()
    take(writer, _columns(node.record))
    # The CPU times and SYNC timing go with the counters: all differ from run to run.
    empty = {f.name: (np.float64 if "float" in str(f.type) else np.int64, ())
             for f in fields(node.record)}
    writer.close({"stats_json": json.dumps(
        {**node.stats, "serve_cpu": cpu or {}, "sync_period": sync or {},
         "wire": wire.summary() if wire is not None else {},
         "scheduling": scheduling or {},
         "peak_rss_mib": peak_rss_mib(), "save_s": time.perf_counter() - t0})}, empty)
