"""``python -m drive_emulator``: the emulated servo drive with its arm, on a CAN bus."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from bench.commands._args import Parser, integer, number
from bench.config import add_bus_arguments, bus_config_from_args
from bench.faults.spec import parse_all
from bench.telemetry.config import (
    add_publish_arguments,
    publish_options_from_args,
    telemetry_from_args,
)
from bench.telemetry.publisher import Publisher
from bench.telemetry.sources import drive_config
from drive_emulator.actuator import DEFAULT_DEAD_TIME_S
from drive_emulator.axis import PEAK_TORQUE_NM, Axis, AxisConfig
from drive_emulator.faults import DriveFaults
from drive_emulator.node import DriveNode, NodeClock
from drive_emulator.plant import Load, arm_params
from drive_emulator.runner import serve
from protocols import od as od_module
from protocols.errors import HilBenchError


def build_parser() -> argparse.ArgumentParser:
    """The command line of the drive emulator."""
    p = Parser(
        prog="python -m drive_emulator",
        description="Emulated CiA 402 servo drive with a three-mass flexible arm. "
        "Runs until SIGTERM / Ctrl-C.",
        epilog="Exit codes: 0 stopped on request; 2 bad arguments or configuration; 3 the "
        "parent process went away; 4 the bus failed; 5 the record could not be written.",
    )
    add_bus_arguments(p)
    p.add_argument("--node", type=integer(ge=1, le=127), default=1,
                   help="node id (default: %(default)s)")
    p.add_argument("--load", type=float, default=15.0, choices=[15.0, 12.5, 10.0],
                   help="tip load in kg, Table 3 (default: %(default)s)")
    p.add_argument("--dead-time-us", type=number(ge=0, le=1e6, unit=" us"),
                   default=DEFAULT_DEAD_TIME_S * 1e6,
                   help="torque dead time L in microseconds (default: %(default)s)")
    p.add_argument("--substeps", type=integer(ge=1, le=1000), default=4,
                   help="integration sub-steps per cycle (default: %(default)s)")
    p.add_argument("--coulomb-nm", type=number(ge=0, unit=" Nm"), default=0.0,
                   help="motor-side Coulomb friction in Nm (default: %(default)s)")
    p.add_argument("--max-torque-nm", type=number(gt=0, unit=" Nm"), default=PEAK_TORQUE_NM,
                   help="torque limit in Nm (default: %(default)s)")
    p.add_argument("--ts-us", type=number(gt=0, unit=" us"), default=250.0,
                   help="cycle time (SYNC period) in microseconds (default: %(default)s)")
    p.add_argument("--heartbeat-ms", type=integer(ge=0, le=0xFFFF), default=100,
                   help="producer heartbeat time in ms (simulated with --clock lockstep), 0 = off")
    p.add_argument("--clock", choices=[c.value for c in NodeClock], default="lockstep",
                   help="timers of heartbeat, SDO timeout, event timers: lockstep = simulated "
                   "time, advanced by SYNC (deterministic, for runs); realtime = the wall clock, "
                   "as CANopen tools expect (default: %(default)s)")
    p.add_argument("--eds", type=Path,
                   help="object dictionary to serve (default: the bundled hilbench_drive.eds)")
    p.add_argument("--sdo-timeout", type=number(gt=0, unit=" s"), default=1.0,
                   help="SDO transfer timeout in s on the --clock (default: %(default)s)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a drive-side fault (repeatable; grammar: docs/faults.md); "
                   "bus and master faults are ignored here")
    p.add_argument("--seed", type=integer(ge=0), default=0,
                   help="seed of the faults that give none (default: %(default)s)")
    p.add_argument("--record", type=Path, help="write the per-cycle record here (.npz) on exit")
    p.add_argument("--parent-pid", type=int, help="exit when this parent process is gone")
    p.add_argument("-v", "--verbose", action="store_true", help="log more")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    add_publish_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="drive_emulator: %(levelname)s: %(message)s")
    try:
        params = arm_params(Load.from_kg(args.load), coulomb_nm=args.coulomb_nm)
        axis = Axis(params, AxisConfig(
            ts_s=args.ts_us * 1e-6, substeps=args.substeps, dead_time_s=args.dead_time_us * 1e-6,
            max_torque_nm=args.max_torque_nm))
        faults = DriveFaults(parse_all(args.fault), args.ts_us * 1e-6, args.seed)
        od = od_module.load_file(args.eds, args.node) if args.eds else None
        publish = publish_options_from_args(args)
        node = DriveNode(args.node, axis, heartbeat_ms=args.heartbeat_ms,
                         record=args.record is not None or publish is not None, od=od,
                         clock=args.clock, sdo_timeout_s=args.sdo_timeout)
        bus_config = bus_config_from_args(args)
        telemetry = None
        if publish is not None:
            telemetry = Publisher(telemetry_from_args(args), publish)
            drive_config(telemetry, node, {
                "node_id": args.node, "load_kg": args.load, "dead_time_us": args.dead_time_us,
                "substeps": args.substeps, "coulomb_nm": args.coulomb_nm,
                "max_torque_nm": args.max_torque_nm, "ts_us": args.ts_us,
                "heartbeat_ms": args.heartbeat_ms, "clock": args.clock}, args.eds)
        try:
            bus = bus_config.open()
        except HilBenchError:
            if telemetry is not None:
                telemetry.close()
            raise
    except (HilBenchError, ValueError) as err:
        if args.debug:
            raise
        print(f"error: {err}", file=sys.stderr)
        return 2
    return serve(bus, node, args.record, args.parent_pid, fd=bus_config.fd, telemetry=telemetry,
                 faults=faults if faults.faults else None)


if __name__ == "__main__":
    sys.exit(main())
