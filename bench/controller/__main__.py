"""``python -m bench.controller``: the CANopen master and control law, on a CAN bus.

Exit codes: 0 run completed, 1 the drive failed (fault, timeout, not enabled),
2 bad arguments or configuration, 4 the bus failed, 5 the record could not be
written (disk full, file too large: the message names the file), 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import asdict, fields, replace
from pathlib import Path

import can
import numpy as np

from bench import rtsched
from bench.commands._args import Parser, integer, number
from bench.config import add_bus_arguments, bus_config_from_args
from bench.controller.laws import CascadeLaw, ChirpExcitation, ControllerSpec, Law
from bench.controller.master import (
    Clock,
    ControllerRecord,
    Master,
    MasterConfig,
    load_process_data,
)
from bench.controller.options import add_scenario_arguments
from bench.faults.master_side import master_hook
from bench.faults.spec import parse_all
from bench.records import SPILL_ROWS, RecordError, RecordWriter, peak_rss_mib, take
from bench.reference import Reference, SCurve, describe, parse_reference
from bench.rtsched import DEFAULT_SPIN_S
from bench.telemetry.config import (
    add_publish_arguments,
    publish_options_from_args,
    telemetry_from_args,
)
from bench.telemetry.publisher import Publisher
from bench.telemetry.sources import ControllerTelemetry
from drive_emulator.plant import Load
from protocols.errors import BusError, ConfigError, DriveError, HilBenchError

#: Exit code when the record could not be written.
EXIT_RECORD = 5


def build_parser() -> argparse.ArgumentParser:
    """The command line of the controller process."""
    p = Parser(
        prog="python -m bench.controller",
        description="CANopen master: boots and enables the drive, produces SYNC, runs the "
        "control law over PDOs, and moves the arm along an S-curve.",
        epilog="Exit codes: 0 run completed; 1 the drive failed (fault, timeout, not "
        "enabled); 2 bad arguments or configuration; 4 the bus failed; 5 the record could "
        "not be written; 130 interrupted.",
    )
    add_bus_arguments(p)
    p.add_argument("--node", type=integer(ge=1, le=127), default=1,
                   help="drive node id (default: %(default)s)")
    add_scenario_arguments(p)
    p.add_argument("--ts-us", type=number(gt=0, unit=" us"), default=250.0,
                   help="cycle time in microseconds")
    p.add_argument("--eds", type=Path,
                   help="the drive's EDS, for its process data layout (default: the emulator's)")
    p.add_argument("--record", type=Path,
                   help="write the per-cycle record into this directory as the run goes "
                   "(see bench.records)")
    p.add_argument("--frames-as", choices=("bus", "controller"), default="bus",
                   help="publish the master's frame log as bus/frames and bus/load (bus), or "
                   "as controller/frames when a bus tap records the bus (default: %(default)s)")
    p.add_argument("--boot-timeout", type=number(gt=0, unit=" s"), default=20.0,
                   help="seconds to wait for the drive's boot-up (default: %(default)s)")
    p.add_argument("--rt-spin-us", type=number(ge=0, le=1e5, unit=" us"),
                   default=DEFAULT_SPIN_S * 1e6,
                   help="real time: busy-wait this long before each SYNC instead of "
                   "sleeping (default: %(default)s)")
    rtsched.add_arguments(p, "the master's loop")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a master-side fault (stall, master-die; repeatable; grammar: "
                   "docs/faults.md); bus and drive faults are ignored here")
    p.add_argument("--seed", type=integer(ge=0), default=0,
                   help="seed of the faults that give none (default: %(default)s)")
    p.add_argument("--heartbeat-ms", type=integer(ge=0, le=10_000), default=0,
                   help="produce a heartbeat (node 127) with this period and make the drive "
                   "consume it (0x1016:01, written before NMT START; 0 = none, default)")
    p.add_argument("--consumer-ms", type=integer(ge=0, le=0xFFFF), default=0,
                   help="the drive's consumer time for that heartbeat (ms; 0 = three "
                   "periods, default)")
    p.add_argument("--on-reboot", choices=("stop", "reinit"), default="stop",
                   help="when the drive boots again during the move: stop the run safely "
                   "(default), or configure, start and enable it again and go on")
    p.add_argument("-v", "--verbose", action="store_true", help="log more")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    add_publish_arguments(p)
    return p


class CycleTimer:
    """Wall time between consecutive control cycles, for the loop's timing figures.

    Constant memory however long the run: intervals go into a histogram of 1 us
    bins up to 1 s (the mean and the maximum are exact). Each cycle adds to its bin
    at once: folding a batch with ``np.bincount(..., minlength=1_000_001)`` built an
    8 MB array and stalled a real-time master for milliseconds every 4096 cycles.
    """

    _BINS = 1_000_000

    def __init__(self) -> None:
        self._last: float | None = None
        self._cpu0 = (0.0, 0.0)
        self._counts = np.zeros(self._BINS + 1, dtype=np.int64)
        self._n = 0
        self._sum_us = 0.0
        self._max_us = 0.0

    def on_cycle(self, cycle: int) -> None:
        """Per-cycle hook (``Master.on_cycle``)."""
        now = time.perf_counter()
        if self._last is not None:
            self.add(now - self._last)
        else:
            self._cpu0 = (time.thread_time(), time.process_time())
        self._last = now

    def add(self, interval_s: float) -> None:
        """One interval between cycles (s)."""
        x = interval_s * 1e6
        self._n += 1
        self._sum_us += x
        if x > self._max_us:
            self._max_us = x
        self._counts[min(int(x), self._BINS)] += 1

    def summary(self) -> dict[str, float]:
        """Interval mean, median, 99th percentile and maximum (us); CPU per cycle (us) of
        the loop's thread and of the whole process (publisher thread included)."""
        n = self._n
        if not n:
            return {}
        cum = np.cumsum(self._counts)

        def pct(q: float) -> float:
            k = int(np.searchsorted(cum, q / 100.0 * (n - 1) + 1))
            return min(self._max_us, k + 0.5)

        return {"cycles": n, "mean_us": self._sum_us / n,
                "p50_us": pct(50), "p99_us": pct(99), "max_us": self._max_us,
                "loop_thread_cpu_us": (time.thread_time() - self._cpu0[0]) * 1e6 / n,
                "process_cpu_us": (time.process_time() - self._cpu0[1]) * 1e6 / n}


#: Payload bytes kept per frame in the record (classic CAN; FD frames are cut).
_FRAME_BYTES = 8


def frame_columns(frames: list[tuple[int, str, int, bytes]]) -> dict[str, np.ndarray]:
    """The record's frame columns of logged frames (cycle, "rx"/"tx", COB-ID, payload)."""
    n = len(frames)
    return {
        "frame_cycle": np.fromiter((f[0] for f in frames), dtype=np.int64, count=n),
        "frame_tx": np.fromiter((f[1] == "tx" for f in frames), dtype=bool, count=n),
        "frame_id": np.fromiter((f[2] for f in frames), dtype=np.int64, count=n),
        "frame_data": np.frombuffer(b"".join(
            f[3][:_FRAME_BYTES].ljust(_FRAME_BYTES, b"\0") for f in frames),
            dtype=np.uint8).reshape(n, _FRAME_BYTES),
        "frame_len": np.fromiter((len(f[3]) for f in frames), dtype=np.int64, count=n),
    }


_FRAME_EMPTY = {"frame_cycle": (np.int64, ()), "frame_tx": (np.bool_, ()),
                "frame_id": (np.int64, ()), "frame_data": (np.uint8, (_FRAME_BYTES,)),
                "frame_len": (np.int64, ())}


class RecordSpool:
    """The master's record, to a record directory (:mod:`bench.records`) as the run goes.

    Every :data:`~bench.records.SPILL_ROWS` cycles the per-cycle lists and the
    frames of the cycles before the current one go to disk and leave memory
    (telemetry, if any, hands over what it holds first).
    """

    def __init__(self, path: Path, rec: ControllerRecord,
                 telemetry: ControllerTelemetry | None, deferred: bool = False) -> None:
        self.writer = RecordWriter(path, deferred=deferred)
        self.rec = rec
        self.telemetry = telemetry
        self.lists = {f.name: getattr(rec, f.name) for f in fields(rec)
                      if f.name not in ("frames", "emergencies")
                      and isinstance(getattr(rec, f.name), list)}

    def on_cycle(self, cycle: int) -> None:
        """Per-cycle hook (after telemetry's). A deferred writer's pieces are written
        by :meth:`work` (``Master.on_idle``), in the time before the next SYNC."""
        if len(self.rec.time_s) >= SPILL_ROWS:
            self.spill(cycle)

    def work(self) -> None:
        """One piece of a deferred writer's rows (``Master.on_idle``)."""
        self.writer.work()

    def spill(self, cycle: int | None) -> None:
        """Write every row, and the frames of cycles before ``cycle`` (None: all)."""
        frames = self.rec.frames
        k = len(frames)
        if cycle is not None:
            while k and frames[k - 1][0] >= cycle:
                k -= 1
        self.writer.append_rows(frame_columns, frames[:k])
        before = len(frames)
        tel = self.telemetry
        take(self.writer, self.lists,
             (lambda: tel.release(cycle)) if tel is not None and cycle is not None else None)
        # The telemetry's release may have dropped some of the k frames written.
        del frames[:k - (before - len(frames))]

    def close(self, meta: dict[str, object]) -> None:
        """Write the rest and the record's summary; make the record visible.

        ``meta`` gains ``save_s``: the wall time (s) this took, up to the summary.
        """
        t0 = time.perf_counter()
        self.spill(None)
        rec = self.rec
        meta = {**meta, "save_s": time.perf_counter() - t0}
        emergencies = np.asarray(rec.emergencies, dtype=np.int64).reshape(-1, 3)
        self.writer.close({"meta_json": json.dumps(meta), "enable_cycle": rec.enable_cycle,
                           "loop_wall_s": rec.loop_wall_s,
                           "emergencies": emergencies.tolist()},
                          {**{name: (np.float64 if "float" in str(f.type) else np.int64, ())
                              for f in fields(rec) if (name := f.name) in self.lists},
                           **_FRAME_EMPTY})


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="controller: %(levelname)s: %(message)s")
    ts_s = args.ts_us * 1e-6
    try:
        bus_config = bus_config_from_args(args)
        cfg = MasterConfig(node_id=args.node, ts_s=ts_s, clock=Clock(args.clock),
                           boot_timeout_s=args.boot_timeout, fd=bus_config.fd,
                           eds_path=str(args.eds) if args.eds else None,
                           spin_s=args.rt_spin_us * 1e-6, scheduling=rtsched.from_args(args),
                           heartbeat_ms=args.heartbeat_ms, consumer_ms=args.consumer_ms,
                           on_reboot=args.on_reboot)
        if not args.fault:
            # Without faults the lockstep bus loses nothing: no probe frames, whatever
            # the host's speed (the run's frames stay the same run to run); a drive
            # that stops answering for frame_timeout_s stops the run.
            cfg = replace(cfg, probe_after_s=None, loss_timeout_s=cfg.frame_timeout_s,
                          max_lost_cycles=1)
        process_data = load_process_data(cfg.node_id, cfg.eds_path)
        max_torque_nm = process_data.units.override(cfg).max_torque_nm
        law: Law
        if not args.controller:
            # python-control and scipy take seconds to import: only to build a shipped law.
            from bench.design import catalog
        if args.controller:
            spec = ControllerSpec.load(args.controller)
            if abs(spec.ts_s - ts_s) > 1e-12:
                raise ConfigError(f"controller designed for Ts={spec.ts_s} s, cycle is {ts_s} s")
            law = CascadeLaw(spec, max_torque_nm)
        elif args.law == "chirp":
            spec = catalog.build("ppi", ts_s=ts_s)  # recorded for provenance only
            law = ChirpExcitation(duration_s=args.duration)
        else:
            spec = catalog.build(args.law, Load.from_kg(args.ff_load), ts_s)
            law = CascadeLaw(spec, max_torque_nm)
        ref: Reference = (parse_reference(args.reference) if args.reference
                          else SCurve(args.amplitude_deg, args.move_start, args.move_time))
        fault_hook = master_hook(parse_all(args.fault), ts_s, args.seed)
        publish = publish_options_from_args(args)
        bus = bus_config.open()
        try:
            telemetry = Publisher(telemetry_from_args(args), publish) if publish else None
        except HilBenchError:
            bus.shutdown()
            raise
    except (HilBenchError, ValueError) as err:
        if args.debug:
            raise
        print(f"error: {err}", file=sys.stderr)
        return 2
    master = Master(bus, law,
                    lambda t: ref.motor_side_rad(t, cfg.gear_ratio), cfg,
                    log_frames=args.record is not None or telemetry is not None,
                    process_data=process_data)
    timer = CycleTimer()
    tap = None
    spool: RecordSpool | None = None
    if telemetry is not None:
        tap = ControllerTelemetry(telemetry, master, bus_config.bitrate,
                                  bus_config.data_bitrate, bus_config.fd,
                                  drain=args.record is None, frames_as=args.frames_as)
        telemetry.config("controller", {
            "name": spec.name, "law": args.law if not args.controller else str(args.controller),
            "ts_s": ts_s, "gear_ratio": cfg.gear_ratio, "node_id": args.node,
            "clock": args.clock, "duration_s": args.duration,
            "reference": describe(ref)},
            [("controller.json", "application/json", json.dumps(spec.to_dict(), indent=1))])
        telemetry.config("bus", asdict(bus_config))
    if args.record is not None:
        try:
            spool = RecordSpool(args.record, master.record, tap,
                                deferred=args.clock == "realtime")
        except RecordError as err:
            print(f"error: cannot write the controller's record: {err}", file=sys.stderr)
            bus.shutdown()
            if telemetry is not None:
                telemetry.close()
            return EXIT_RECORD

    def on_cycle(cycle: int) -> None:
        timer.on_cycle(cycle)
        if tap is not None:
            tap.on_cycle(cycle)
        if spool is not None:
            spool.on_cycle(cycle)

    master.on_cycle = on_cycle
    if spool is not None and spool.writer.deferred:
        master.on_idle = spool.work
    master.fault_hook = fault_hook
    code = 0
    stop: dict[str, object] | None = None
    try:
        master.run(args.duration)
    except DriveError as err:
        print(f"error: {err}", file=sys.stderr)
        code = 1
        stop = {"reason": type(err).__name__, "cycle": master._cycle, "message": str(err)}
    except RecordError as err:
        print(f"error: cannot write the controller's record: {err}", file=sys.stderr)
        code = EXIT_RECORD
        spool = None
    except (BusError, can.CanError, OSError) as err:
        print(f"error: bus failed: {err}", file=sys.stderr)
        code = 4
        stop = {"reason": type(err).__name__, "cycle": master._cycle, "message": str(err)}
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        code = 130
    finally:
        bus.shutdown()
        telemetry_stats = telemetry.close().to_dict() if telemetry is not None else None
        if spool is not None:
            meta = {"controller": spec.to_dict(), "law": args.law if not args.controller
                    else str(args.controller), "late_cycles": master.late_cycles,
                    "stale_frames": master.stale_frames, "held_cycles": master.held_cycles,
                    "lost_cycles": master.lost_cycles,
                    "first_lost_cycle": master.first_lost_cycle,
                    "rebooted_cycle": master.rebooted_cycle, "stop": stop,
                    "on_reboot": master.cfg.on_reboot, "reboots": master.reboots,
                    "reference": describe(ref),
                    "exit_code": code, "loop_timing": {
                        **timer.summary(), "spin_us": args.rt_spin_us,
                        "scheduling": master.scheduling.to_dict() if master.scheduling
                        else None},
                    "peak_rss_mib": peak_rss_mib(),
                    "telemetry": telemetry_stats}
            try:
                spool.close(meta)
            except RecordError as err:
                print(f"error: cannot write the controller's record: {err}", file=sys.stderr)
                code = code or EXIT_RECORD
    return code


if __name__ == "__main__":
    sys.exit(main())
