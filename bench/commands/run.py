"""``hilbench run``: one scenario over the bus; writes a recording, metrics and plots."""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

from bench.commands._args import (
    EXIT_CODES_HELP,
    EXIT_FAILED,
    existing_file,
    integer,
    number,
    writable_dir,
    writable_file,
)
from bench.config import DEFAULT_CHANNEL, BusConfig, add_bus_arguments, bus_config_from_args
from bench.controller.options import LOADS_KG, add_scenario_arguments
from bench.metrics import MAX_LATE_FRACTION
from bench.runner import (
    RunError,
    Scenario,
    add_recording_arguments,
    recording_plan_from_args,
    run,
    summary,
)
from drive_emulator.axis import PEAK_TORQUE_NM
from protocols.errors import BusError, ConfigError

#: A dead time beyond this is no drive's: the delay line would outgrow the run.
MAX_DEAD_TIME_US = 1e6


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``run``."""
    p = sub.add_parser(
        "run", help="run one scenario (drive emulator + controller over the bus)",
        description="Run one scenario: starts the bus (embedded by default), the drive "
        "emulator and the controller as separate processes, records the run and writes "
        "recording.mcap, metrics.json and run.png into the output directory. Every "
        "argument, the controller file and the output directory are checked before any "
        "process starts. The result is judged from the drive's side: a run that diverges, "
        "holds the torque at its limit for most of the run or (real time) runs more than "
        "--max-late-pct of its cycles late (the master had no samples of that SYNC, or the "
        "drive no command before it) is not a valid result (metrics.json 'verdict', exit "
        "code 3); one that merely does not settle within the run is.",
        epilog=EXIT_CODES_HELP,
    )
    add_bus_arguments(p)
    p.add_argument("--load", type=float, default=15.0, choices=LOADS_KG,
                   help="tip load in kg (default: %(default)s)")
    add_scenario_arguments(p)
    p.add_argument("--dead-time-us", type=number(ge=0, le=MAX_DEAD_TIME_US, unit=" us"),
                   default=250.0, help="drive dead time L in us (default: %(default)s)")
    p.add_argument("--coulomb-nm", type=number(ge=0, le=PEAK_TORQUE_NM, unit=" Nm"), default=0.0,
                   help="motor Coulomb friction in Nm (default: %(default)s)")
    p.add_argument("--seed", type=integer(ge=0), default=0,
                   help="seed for randomness (recorded)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault (repeatable): KIND[:KEY=VALUE,...], e.g. "
                   "drop:cob=0x181,at=0.5,for=0.002; windows at/for/every (simulated s), "
                   "p, seed; its expected reactions go into metrics.json "
                   "'fault_reactions', and one that does not happen fails the run (exit "
                   "1). Kinds: docs/faults.md")
    p.add_argument("--out", type=Path,
                   help="output directory (default: runs/<time>-<law>-<load>kg)")
    p.add_argument("--json", action="store_true", help="print metrics.json instead of a summary")
    p.add_argument("--max-late-pct", type=number(ge=0, le=100, unit=" %"),
                   default=100 * MAX_LATE_FRACTION,
                   help="real time: the share of late cycles (no samples at the master, "
                   "or no command at the drive before its SYNC) above which the run is "
                   "not valid, exit code 3; 100 keeps going whatever the lateness "
                   "(default: %(default)g)")
    add_recording_arguments(p)
    p.set_defaults(func=_run)


def _controller_file(path: Path, ts_us: float) -> str:
    """The controller file, checked the way the controller process will load it."""
    from bench.controller.laws import ControllerSpec

    existing_file(path, "controller file")
    try:
        spec = ControllerSpec.load(path)
    except ConfigError as err:
        if str(path) in str(err):
            raise
        raise ConfigError(f"controller file {path}: {err}") from err
    if abs(spec.ts_s - ts_us * 1e-6) > 1e-12:
        raise ConfigError(f"controller file {path} is designed for Ts = {spec.ts_s * 1e6:g} us, "
                          f"the bench cycles at {ts_us:g} us")
    return str(path.resolve())


def _bus(args: argparse.Namespace) -> BusConfig:
    """The run's bus, checked before anything starts."""
    bus = bus_config_from_args(args)
    if bus.interface == "hilbench":
        if bus.channel == DEFAULT_CHANNEL:
            # A private channel per run, so that parallel runs never share a bus.
            bus = replace(bus, channel=f"run{os.getpid()}")
        from bench.embedded_bus import BrokerConfig

        BrokerConfig(channel=bus.channel, bitrate=bus.bitrate,
                     data_bitrate=bus.data_bitrate if bus.fd else None)
        return bus
    try:
        bus.open().shutdown()
    except BusError as err:
        raise ConfigError(str(err)) from err
    return bus


def _check_fault_bus(scenario: Scenario, bus: BusConfig) -> None:
    """Bus faults need the embedded bus (SocketCAN cannot drop another node's frames)."""
    from bench.faults.bus_side import has_bus_faults
    from bench.faults.spec import parse_all

    if bus.interface != "hilbench" and has_bus_faults(parse_all(scenario.faults)):
        raise ConfigError(f"bus faults need the embedded bus (--interface hilbench); "
                          f"{bus.interface} cannot drop, delay or corrupt frames "
                          f"(docs/faults.md, 'SocketCAN')")


def _run(args: argparse.Namespace) -> int:
    name = args.controller.stem if args.controller else args.law
    try:
        scenario = Scenario(
            load_kg=args.load, law=args.law, controller_file=None,
            ff_load_kg=args.ff_load, duration_s=args.duration, amplitude_deg=args.amplitude_deg,
            move_start_s=args.move_start, move_time_s=args.move_time,
            dead_time_us=args.dead_time_us,
            coulomb_nm=args.coulomb_nm, clock=args.clock, seed=args.seed,
            faults=tuple(args.fault),
        )
    except ValueError as err:
        raise ConfigError(str(err)) from err
    bus = _bus(args)
    _check_fault_bus(scenario, bus)
    plan = recording_plan_from_args(args)
    if plan.net.zenoh_config is not None:
        existing_file(plan.net.zenoh_config, "Zenoh configuration")
    if args.controller is not None:
        scenario = replace(scenario, controller_file=_controller_file(args.controller,
                                                                      scenario.ts_us))
    out = args.out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-{name}-{args.load:g}kg"
    # A recording inside the output directory can only be checked once that exists.
    inside = plan.path is not None and out.resolve() in plan.path.parents
    if plan.path is not None and not inside:
        writable_file(plan.path, "recording")
    writable_dir(out, "output directory")
    if plan.path is not None and inside:
        writable_file(plan.path, "recording")
    try:
        result = run(scenario, bus, out, recording=plan,
                     max_late_fraction=args.max_late_pct / 100.0)
    except RunError as err:
        print(f"error: {err}")
        print(f"logs: {out}/drive.log, {out}/controller.log")
        return EXIT_FAILED
    if args.json:
        print(json.dumps(result.metrics, indent=2))
    else:
        print(f"run written to {out}/ ({', '.join(Path(f).name for f in result.files.values())})")
        print(summary(result.metrics))
    if result.error:
        print(f"error: {result.error}")
    return result.exit_code
