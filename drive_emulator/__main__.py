"""``python -m drive_emulator``: the emulated servo drive with its arm, on a CAN bus."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from bench import rtsched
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
from drive_emulator.node import DriveNode, NodeClock, PlantTime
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
    p.add_argument("--robot", choices=["single-axis", "two-link"], default="single-axis",
                   help="single-axis: one node (--node) with the three-mass flexible arm; "
                   "two-link: nodes 1 and 2 on the coupled two-link arm with DC motors in "
                   "the voltage mode (docs/two-link.md); default: %(default)s")
    t = p.add_argument_group("two-link")
    t.add_argument("--params", type=Path,
                   help="two-link arm parameter file (default: drive_emulator/data/two_link.toml)")
    t.add_argument("--m2-step", metavar="AT_S:KG",
                   help="the gripper mass m2 becomes KG kg at simulated time AT_S s")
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
    p.add_argument("--ts-us", type=number(gt=0, unit=" us"),
                   help="cycle time (SYNC period) in microseconds (default: 250; two-link: 1000)")
    p.add_argument("--heartbeat-ms", type=integer(ge=0, le=0xFFFF), default=100,
                   help="producer heartbeat time in ms (simulated with --clock lockstep), 0 = off")
    p.add_argument("--clock", choices=[c.value for c in NodeClock], default="lockstep",
                   help="lockstep = simulated time, one cycle per SYNC (deterministic); "
                   "realtime = the wall clock: the plant advances by the time between SYNCs, "
                   "heartbeat, SDO timeout and event timers run as CANopen tools expect "
                   "(default: %(default)s)")
    p.add_argument("--plant-time", choices=[t.value for t in PlantTime], default="sync",
                   help="how far a SYNC advances the plant: sync = one cycle (default); "
                   "wall = the wall time since the previous SYNC, as a real-time run "
                   "(hilbench run --clock realtime) has it; needs --clock realtime")
    p.add_argument("--eds", type=Path,
                   help="object dictionary to serve (default: the bundled hilbench_drive.eds)")
    p.add_argument("--sdo-timeout", type=number(gt=0, unit=" s"), default=1.0,
                   help="SDO transfer timeout in s on the --clock (default: %(default)s)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a drive-side fault (repeatable; grammar: docs/faults.md); "
                   "bus and master faults are ignored here")
    p.add_argument("--seed", type=integer(ge=0), default=0,
                   help="seed of the faults that give none (default: %(default)s)")
    rtsched.add_arguments(p, "the drive's serve loop; with --clock realtime")
    p.add_argument("--record", type=Path,
                   help="write the per-cycle record into this directory as the run goes "
                   "(see bench.records)")
    p.add_argument("--parent-pid", type=int, help="exit when this parent process is gone")
    p.add_argument("--run-for", type=number(gt=0, unit=" s"), metavar="S",
                   help="stop (exit 0) once S simulated seconds have passed since the drive "
                   "entered OPERATION ENABLED (default: serve until stopped)")
    p.add_argument("--idle-timeout", type=number(gt=0, unit=" s"), metavar="S",
                   help="stop (exit 6) when no SYNC has come from the bus for S wall-clock "
                   "seconds: no master appeared, or it stalled (default: wait forever)")
    p.add_argument("--ready-file", type=Path, metavar="FILE",
                   help="create FILE once on the bus, boot-up sent (for orchestrators)")
    p.add_argument("--start-timeout", type=number(gt=0, unit=" s"), metavar="S",
                   help="the same before the first SYNC (default: --idle-timeout)")
    p.add_argument("-v", "--verbose", action="store_true", help="log more")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    add_publish_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="drive_emulator: %(levelname)s: %(message)s")
    if args.robot == "two-link":
        return _two_link(args)
    try:
        params = arm_params(Load.from_kg(args.load), coulomb_nm=args.coulomb_nm)
        axis = Axis(params, AxisConfig(
            ts_s=(args.ts_us or 250.0) * 1e-6, substeps=args.substeps,
            dead_time_s=args.dead_time_us * 1e-6,
            max_torque_nm=args.max_torque_nm))
        faults = DriveFaults(parse_all(args.fault), (args.ts_us or 250.0) * 1e-6, args.seed)
        od = od_module.load_file(args.eds, args.node) if args.eds else None
        publish = publish_options_from_args(args)
        node = DriveNode(args.node, axis, heartbeat_ms=args.heartbeat_ms,
                         record=args.record is not None or publish is not None, od=od,
                         clock=args.clock, sdo_timeout_s=args.sdo_timeout,
                         plant_time=args.plant_time)
        bus_config = bus_config_from_args(args)
        telemetry = None
        if publish is not None:
            telemetry = Publisher(telemetry_from_args(args), publish)
            drive_config(telemetry, node, {
                "node_id": args.node, "load_kg": args.load, "dead_time_us": args.dead_time_us,
                "substeps": args.substeps, "coulomb_nm": args.coulomb_nm,
                "max_torque_nm": args.max_torque_nm, "ts_us": args.ts_us or 250.0,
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
                 run_for_s=args.run_for, idle_timeout_s=args.idle_timeout,
                 start_timeout_s=args.start_timeout, ready_file=args.ready_file,
                 scheduling=rtsched.from_args(args),
                 faults=faults if faults.faults else None)


def _two_link(args: argparse.Namespace) -> int:
    from drive_emulator.two_link import load_params
    from drive_emulator.two_link_node import TwoLinkDrives, save_records

    try:
        params = load_params(args.params)
        publish = publish_options_from_args(args)
        ts_us = args.ts_us if args.ts_us is not None else 1000.0
        drives = TwoLinkDrives(params, ts_us * 1e-6, heartbeat_ms=args.heartbeat_ms,
                               record=args.record is not None or publish is not None,
                               clock=args.clock,
                               sdo_timeout_s=args.sdo_timeout,
                               plant_time=args.plant_time)
        if args.m2_step:
            at, _, kg = args.m2_step.partition(":")
            try:
                drives.schedule_m2(float(at), float(kg))
            except ValueError as err:
                raise ValueError(f"--m2-step {args.m2_step!r}: expected AT_S:KG ({err})") from err
        drives.keeps_record = args.record is not None
        bus_config = bus_config_from_args(args)
        telemetry = None
        if publish is not None:
            telemetry = Publisher(telemetry_from_args(args), publish)
            for node in drives.nodes:
                drive_config(telemetry, node, {
                    "node_id": node.node_id, "robot": "two-link", "ts_us": ts_us,
                    "params": params.to_dict(), "m2_step": args.m2_step,
                    "heartbeat_ms": args.heartbeat_ms, "clock": args.clock})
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
    code = serve(bus, drives, None, args.parent_pid, fd=bus_config.fd,  # type: ignore[arg-type]
                 telemetry=telemetry)
    if args.record is not None:
        try:
            save_records(args.record, drives)
        except OSError as err:
            print(f"error: cannot write the drives' record {args.record}: "
                  f"{err.strerror or err}", file=sys.stderr)
            code = code or 5
    return code


if __name__ == "__main__":
    sys.exit(main())
