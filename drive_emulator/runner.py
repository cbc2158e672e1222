"""The drive emulator's process loop: bus in, node, bus out."""

from __future__ import annotations

import json
import logging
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

from bench.atomic import write_whole
from drive_emulator.faults import DriveFaults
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
    faults: DriveFaults | None = None,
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
    (``time.monotonic``) and polls its timers (heartbeat, SDO timeout, event
    timers) in time; a lockstep node never sees the wall clock.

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
    sync_arrivals: list[float] = []
    timeout, nap = 0.5, 0.0
    try:
        if faults is not None and faults.boot_delay_s():
            wake = clock() + faults.boot_delay_s()
            while clock() < wake and (parent_pid is None or os.getppid() == parent_pid):
                time.sleep(min(0.05, max(0.0, wake - clock())))
            now = clock() if realtime else None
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
                sync_arrivals.append(clock())
            if faults is not None and msg.arbitration_id == cob.SYNC_ID:
                for cob_id, data in faults.before_sync(node):
                    send(make(arbitration_id=cob_id, data=data, is_extended_id=False))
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
                            sync_period(sync_arrivals, node.axis.config.ts_s))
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
                sync: dict[str, float | int] | None = None) -> None:
    """Write the node's cycle record, counters, the serve loop's CPU time (s)
    and the SYNC period deviation (:func:`sync_period`) (numpy .npz, written
    atomically)."""
    assert node.record is not None
    arrays = {k: np.asarray(v) for k, v in asdict(node.record).items()}
    # The CPU times and SYNC timing go with the counters: all differ from run to run.
    arrays["stats_json"] = np.asarray(json.dumps(
        {**node.stats, "serve_cpu": cpu or {}, "sync_period": sync or {}}))
    # A full disk must not leave a 0-byte temporary file that looks like a record.
    write_whole(path, lambda tmp: np.savez(tmp, **arrays))  # type: ignore[arg-type]
