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
from dataclasses import asdict
from pathlib import Path

import can
import numpy as np

from bench.atomic import write_whole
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
from bench.design import catalog
from bench.faults.master_side import master_hook
from bench.faults.spec import parse_all
from bench.reference import SCurve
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
    p.add_argument("--record", type=Path, help="write the per-cycle record here (.npz)")
    p.add_argument("--boot-timeout", type=number(gt=0, unit=" s"), default=20.0,
                   help="seconds to wait for the drive's boot-up (default: %(default)s)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a master-side fault (stall, master-die; repeatable; grammar: "
                   "docs/faults.md); bus and drive faults are ignored here")
    p.add_argument("--seed", type=integer(ge=0), default=0,
                   help="seed of the faults that give none (default: %(default)s)")
    p.add_argument("-v", "--verbose", action="store_true", help="log more")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    add_publish_arguments(p)
    return p


class CycleTimer:
    """Wall time between consecutive control cycles, for the loop's timing figures."""

    def __init__(self) -> None:
        self._last: float | None = None
        self._cpu0 = (0.0, 0.0)
        self.intervals_s: list[float] = []

    def on_cycle(self, cycle: int) -> None:
        """Per-cycle hook (``Master.on_cycle``)."""
        now = time.perf_counter()
        if self._last is not None:
            self.intervals_s.append(now - self._last)
        else:
            self._cpu0 = (time.thread_time(), time.process_time())
        self._last = now

    def summary(self) -> dict[str, float]:
        """Interval mean, median, 99th percentile and maximum (us); CPU per cycle (us) of
        the loop's thread and of the whole process (publisher thread included)."""
        if not self.intervals_s:
            return {}
        x = np.asarray(self.intervals_s) * 1e6
        n = len(x)
        return {"cycles": n, "mean_us": float(x.mean()),
                "p50_us": float(np.percentile(x, 50)), "p99_us": float(np.percentile(x, 99)),
                "max_us": float(x.max()),
                "loop_thread_cpu_us": (time.thread_time() - self._cpu0[0]) * 1e6 / n,
                "process_cpu_us": (time.process_time() - self._cpu0[1]) * 1e6 / n}


def save_record(path: Path, rec: ControllerRecord, meta: dict[str, object]) -> None:
    """Write the master's record (numpy .npz, atomically)."""
    data = asdict(rec)
    frames = data.pop("frames")
    emergencies = data.pop("emergencies")
    arrays = {k: np.asarray(v) for k, v in data.items()}
    arrays["frame_cycle"] = np.asarray([f[0] for f in frames], dtype=np.int64)
    arrays["frame_tx"] = np.asarray([f[1] == "tx" for f in frames], dtype=bool)
    arrays["frame_id"] = np.asarray([f[2] for f in frames], dtype=np.int64)
    payload = np.zeros((len(frames), 8), dtype=np.uint8)
    lengths = np.zeros(len(frames), dtype=np.int64)
    for i, f in enumerate(frames):
        payload[i, : len(f[3])] = np.frombuffer(f[3], dtype=np.uint8)[:8]
        lengths[i] = len(f[3])
    arrays["frame_data"] = payload
    arrays["frame_len"] = lengths
    arrays["emergencies"] = np.asarray(emergencies, dtype=np.int64).reshape(-1, 3)
    arrays["meta_json"] = np.asarray(json.dumps(meta))
    write_npz(path, arrays)


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` to ``path`` (.npz) through a temporary file: ``path`` is either
    complete or absent, and no temporary file is left behind when the write fails.

    Raises
    ------
    OSError
        If the file cannot be written (disk full: ENOSPC, file size limit: EFBIG, ...).
    """
    write_whole(path, lambda tmp: np.savez(tmp, **arrays))  # type: ignore[arg-type]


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
                           eds_path=str(args.eds) if args.eds else None)
        law: Law
        if args.controller:
            spec = ControllerSpec.load(args.controller)
            if abs(spec.ts_s - ts_s) > 1e-12:
                raise ConfigError(f"controller designed for Ts={spec.ts_s} s, cycle is {ts_s} s")
            law = CascadeLaw(spec, cfg.max_torque_nm)
        elif args.law == "chirp":
            spec = catalog.build("ppi", ts_s=ts_s)  # recorded for provenance only
            law = ChirpExcitation(duration_s=args.duration)
        else:
            spec = catalog.build(args.law, Load.from_kg(args.ff_load), ts_s)
            law = CascadeLaw(spec, cfg.max_torque_nm)
        ref = SCurve(args.amplitude_deg, args.move_start, args.move_time)
        process_data = load_process_data(cfg.node_id, cfg.eds_path)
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
    if telemetry is not None:
        tap = ControllerTelemetry(telemetry, master, bus_config.bitrate,
                                  bus_config.data_bitrate, bus_config.fd,
                                  drain=args.record is None)
        telemetry.config("controller", {
            "name": spec.name, "law": args.law if not args.controller else str(args.controller),
            "ts_s": ts_s, "gear_ratio": cfg.gear_ratio, "node_id": args.node,
            "clock": args.clock, "duration_s": args.duration,
            "reference": {"kind": "quintic S-curve", "amplitude_deg": ref.amplitude_deg,
                          "start_s": ref.start_s, "duration_s": ref.duration_s}},
            [("controller.json", "application/json", json.dumps(spec.to_dict(), indent=1))])
        telemetry.config("bus", asdict(bus_config))

    def on_cycle(cycle: int) -> None:
        timer.on_cycle(cycle)
        if tap is not None:
            tap.on_cycle(cycle)

    master.on_cycle = on_cycle
    master.fault_hook = fault_hook
    code = 0
    stop: dict[str, object] | None = None
    try:
        master.run(args.duration)
    except DriveError as err:
        print(f"error: {err}", file=sys.stderr)
        code = 1
        stop = {"reason": type(err).__name__, "cycle": master._cycle, "message": str(err)}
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
        if args.record:
            meta = {"controller": spec.to_dict(), "law": args.law if not args.controller
                    else str(args.controller), "late_cycles": master.late_cycles,
                    "stale_frames": master.stale_frames, "held_cycles": master.held_cycles,
                    "lost_cycles": master.lost_cycles,
                    "first_lost_cycle": master.first_lost_cycle,
                    "rebooted_cycle": master.rebooted_cycle, "stop": stop,
                    "reference": {"kind": "quintic S-curve", "amplitude_deg": ref.amplitude_deg,
                                  "start_s": ref.start_s, "duration_s": ref.duration_s},
                    "exit_code": code, "loop_timing": timer.summary(),
                    "telemetry": telemetry_stats}
            try:
                save_record(args.record, master.record, meta)
            except OSError as err:
                print(f"error: cannot write the controller's record {args.record}: "
                      f"{err.strerror or err}", file=sys.stderr)
                code = code or EXIT_RECORD
    return code


if __name__ == "__main__":
    sys.exit(main())
