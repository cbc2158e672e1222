"""The drive emulator's process loop: bus in, node, bus out."""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from dataclasses import fields
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from bench.records import SPILL_ROWS, RecordError, RecordWriter, peak_rss_mib, take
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
) -> int:
    """Run the node on the bus until SIGTERM / SIGINT or the parent dies.

    Returns the process exit code: 0 after a requested stop, 3 if the parent
    process went away, 4 if the bus failed, 5 if the record could not be
    written (the reason is logged with the file's name; no partial record is left).

    With ``record_path`` the node's cycle record goes to that record directory
    (:mod:`bench.records`) every :data:`~bench.records.SPILL_ROWS` SYNCs as the
    run goes, so memory stays flat; the exit writes only the last rows.

    With ``telemetry`` the node's cycle record is published as
    ``drive<id>/state`` (:func:`bench.telemetry.sources.drive_tap`): a length
    check after each frame, a batch handed to the publisher thread every
    ``batch_cycles`` SYNCs, the rest when the bus is idle and on exit. Without
    ``record_path`` the record is drained as it is published.

    With a realtime node the loop also gives the node the wall clock
    (``time.monotonic``) and polls its timers (heartbeat, SDO timeout, event
    timers) in time; a lockstep node never sees the wall clock.
    """
    main_thread = threading.current_thread() is threading.main_thread()
    if main_thread:
        signal.signal(signal.SIGTERM, _on_signal)
        signal.signal(signal.SIGINT, _on_signal)
    code = 0
    send = bus.send
    send_batch = getattr(bus, "send_batch", None)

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
    clock = time.monotonic
    now: float | None = clock() if realtime else None
    # When each SYNC came in OPERATION ENABLED (monotonic s): the SYNC period the
    # run really got, seen from the drive, whatever paced it.
    sync = SyncPeriods(node.axis.config.ts_s)
    timeout, nap = 0.5, 0.0
    writer: RecordWriter | None = None
    spill = None
    if record_path is not None and node.record is not None:
        try:
            writer = RecordWriter(record_path)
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
        for cob_id, data in node.boot(now):
            send(make(arbitration_id=cob_id, data=data, is_extended_id=False))
        while True:
            if realtime:
                now = clock()
                for cob_id, data in node.poll(now):
                    send(make(arbitration_id=cob_id, data=data, is_extended_id=False))
                timeout, nap = _wait(node.next_deadline_s(), now)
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
                continue
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                node.stats["ignored_frames"] += 1
                continue
            if msg.arbitration_id == cob.SYNC_ID and node.drive.state == State.OPERATION_ENABLED:
                sync.arrival(clock())
            frames = node.on_frame(msg.arbitration_id, bytes(msg.data),
                                   clock() if realtime else None)
            if len(frames) > 1 and send_batch is not None:
                # One system call for the TPDOs of a SYNC (the embedded bus has it).
                send_batch([make(arbitration_id=c, data=d, is_extended_id=False)
                            for c, d in frames])
            else:
                for cob_id, data in frames:
                    send(make(arbitration_id=cob_id, data=data, is_extended_id=False))
            if tap is not None:
                tap.poll()
            if spill is not None and len(time_s) >= SPILL_ROWS:
                spill()
    except StopRequested as why:
        log.info("stop requested (%s)", why)
    except RecordError as err:
        log.error("cannot write the drive's record: %s", err)
        code = 5
        writer = None
    except (can.CanError, BusError, OSError) as err:
        log.error("bus failed: %s", err)
        code = 4
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            signal.signal(signal.SIGINT, signal.SIG_DFL)
        cpu = {"loop_thread_cpu_s": time.thread_time() - cpu0[0],
               "process_cpu_s": time.process_time() - cpu0[1]}
        bus.shutdown()
        if telemetry is not None:
            telemetry.close(timeout_s=5.0)
        if writer is not None:
            try:
                save_record(writer, node, cpu, sync.summary())
            except RecordError as err:
                log.error("cannot write the drive's record: %s", err)
                code = code or 5
    return code


#: Receive timeouts may end this late (the embedded bus's SO_RCVTIMEO is
#: kernel-tick granular), so a timer closer than this is waited for in naps.
_COARSE_S = 0.01
_NAP_S = 0.0005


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
    (constant memory: a histogram of 0.1 us bins up to 100 ms, the maximum exact)."""

    _BIN_US = 0.1
    _BINS = 1_000_000

    def __init__(self, ts_s: float) -> None:
        self.ts_s = ts_s
        self._last: float | None = None
        self._seen = 0
        self._counts = np.zeros(self._BINS + 1, dtype=np.int64)
        self._max_us = 0.0
        self._pending: list[float] = []

    def arrival(self, t_s: float) -> None:
        """A SYNC arrived at ``t_s`` (monotonic s)."""
        last, self._last = self._last, t_s
        if last is None:
            return
        self._seen += 1
        if self._seen == 1:
            return  # the first period follows the enable sequence
        self._pending.append(abs(t_s - last - self.ts_s) * 1e6)
        if len(self._pending) >= 4096:
            self._fold()

    def _fold(self) -> None:
        dev = np.asarray(self._pending)
        self._pending.clear()
        if len(dev):
            self._max_us = max(self._max_us, float(dev.max()))
            idx = np.minimum((dev / self._BIN_US).astype(np.int64), self._BINS)
            self._counts += np.bincount(idx, minlength=self._BINS + 1)

    def summary(self) -> dict[str, float | int]:
        """``count``, ``p50_us``, ``p99_us``, ``max_us`` (0 without periods)."""
        self._fold()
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


def save_record(writer: RecordWriter, node: DriveNode, cpu: dict[str, float] | None = None,
                sync: dict[str, float | int] | None = None) -> None:
    """Write the rest of the node's cycle record, its counters, the serve loop's CPU
    time (s) and the SYNC period deviation (:func:`sync_period`), and close the
    record (a directory of :mod:`bench.records`)."""
    assert node.record is not None
    t0 = time.perf_counter()
    take(writer, _columns(node.record))
    # The CPU times and SYNC timing go with the counters: all differ from run to run.
    empty = {f.name: (np.float64 if "float" in str(f.type) else np.int64, ())
             for f in fields(node.record)}
    writer.close({"stats_json": json.dumps(
        {**node.stats, "serve_cpu": cpu or {}, "sync_period": sync or {},
         "peak_rss_mib": peak_rss_mib(), "save_s": time.perf_counter() - t0})}, empty)
