"""The drive emulator's process loop: bus in, node, bus out."""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import threading
import time
from dataclasses import asdict
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

import can
import numpy as np

from bench import rtsched
from bench.atomic import write_whole
from bench.rtsched import Scheduling
from drive_emulator.node import DriveNode, NodeClock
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
    scheduling: Scheduling | None = None,
) -> int:
    """Run the node on the bus until SIGTERM / SIGINT or the parent dies.

    Returns the process exit code: 0 after a requested stop, 3 if the parent
    process went away, 4 if the bus failed, 5 if the record could not be
    written (the reason is logged with the file's name; no partial file is left).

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
    granted: dict[str, object] = {}
    if realtime and scheduling is not None:
        got = rtsched.apply(scheduling)
        for why in got.refused:
            log.warning("real-time scheduling refused, running without: %s", why)
        granted = got.to_dict()
    clock = time.monotonic
    # Frame time stamps are time.time() (python-can); the node runs on monotonic.
    epoch_offset = time.time() - clock()
    last_sync = -math.inf
    now: float | None = clock() if realtime else None
    # When each SYNC came in OPERATION ENABLED (monotonic s): the SYNC period the
    # run really got, seen from the drive, whatever paced it.
    sync_arrivals: list[float] = []
    timeout, nap = 0.5, 0.0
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
            arrived = clock()
            if msg.arbitration_id == cob.SYNC_ID:
                # A SYNC counts from when it was on the bus, as a drive's CAN
                # controller stamps it, not from when this process got to it.
                arrived = last_sync = _bus_time(msg.timestamp, epoch_offset, arrived,
                                                last_sync)
                if node.drive.state == State.OPERATION_ENABLED:
                    sync_arrivals.append(arrived)
            # One reading for both: the plant advances by the period the drive timed.
            frames = node.on_frame(msg.arbitration_id, bytes(msg.data),
                                   arrived if realtime else None)
            if len(frames) > 1 and send_batch is not None:
                # One system call for the TPDOs of a SYNC (the embedded bus has it).
                send_batch([make(arbitration_id=c, data=d, is_extended_id=False)
                            for c, d in frames])
            else:
                for cob_id, data in frames:
                    send(make(arbitration_id=cob_id, data=data, is_extended_id=False))
            if tap is not None:
                tap.poll()
    except StopRequested as why:
        log.info("stop requested (%s)", why)
    except (can.CanError, BusError, OSError) as err:
        log.error("bus failed: %s", err)
        code = 4
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            signal.signal(signal.SIGINT, signal.SIG_DFL)
        cpu = {"loop_thread_cpu_s": time.thread_time() - cpu0[0],
               "process_cpu_s": time.process_time() - cpu0[1]}
        if record_path is not None and node.record is not None:
            try:
                save_record(record_path, node, cpu,
                            sync_period(sync_arrivals, node.axis.config.ts_s), granted)
            except OSError as err:
                log.error("cannot write the drive's record %s: %s", record_path,
                          err.strerror or err)
                code = code or 5
        bus.shutdown()
        if telemetry is not None:
            telemetry.close(timeout_s=5.0)
    return code


#: Receive timeouts may end this late (the embedded bus's SO_RCVTIMEO is
#: kernel-tick granular), so a timer closer than this is waited for in naps.
_COARSE_S = 0.01
_NAP_S = 0.0005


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


def save_record(path: Path, node: DriveNode, cpu: dict[str, float] | None = None,
                sync: dict[str, float | int] | None = None,
                scheduling: dict[str, object] | None = None) -> None:
    """Write the node's cycle record, counters, the serve loop's CPU time (s),
    the SYNC period deviation (:func:`sync_period`) and the loop's scheduling
    (:meth:`bench.rtsched.Granted.to_dict`) (numpy .npz, written atomically)."""
    assert node.record is not None
    arrays = {k: np.asarray(v) for k, v in asdict(node.record).items()}
    # The CPU times and SYNC timing go with the counters: all differ from run to run.
    arrays["stats_json"] = np.asarray(json.dumps(
        {**node.stats, "serve_cpu": cpu or {}, "sync_period": sync or {},
         "scheduling": scheduling or {}}))
    # A full disk must not leave a 0-byte temporary file that looks like a record.
    write_whole(path, lambda tmp: np.savez(tmp, **arrays))  # type: ignore[arg-type]
