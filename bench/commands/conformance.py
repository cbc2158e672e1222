"""``hilbench conformance``: the CiA 301 / CiA 402 suite against a node on a bus.

By default (the embedded bus) it starts a drive emulator for the purpose on
a private channel and stops it after; with ``--no-emulator`` it tests
whatever node answers on the bus given (a real drive on ``can0``). Exit code
0 when every check passed (skips allowed), 1 when one failed or the node or
bus could not be reached (the message gives the emulator's own reason), 2 on
bad arguments (an EDS that does not load included: checked before anything starts).
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

from bench.commands._args import existing_file, integer, writable_file
from bench.config import DEFAULT_CHANNEL, add_bus_arguments, bus_config_from_args
from protocols.errors import ConfigError


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``conformance``."""
    p = sub.add_parser(
        "conformance", help="check a node against CiA 301 / CiA 402 (the emulator by default)",
        description="Run the conformance suite against node --node on the bus: EDS, object "
        "dictionary against the EDS, SDO (each abort code), NMT, SYNC, PDO, heartbeat, EMCY "
        "and CiA 402. Prints a table, writes JUnit XML with --junit. Exit code 0 when every "
        "check passed, 1 when one failed, 2 on bad arguments.",
    )
    add_bus_arguments(p)
    p.add_argument("--node", type=integer(ge=1, le=127), default=1,
                   help="node id to test (default: %(default)s)")
    p.add_argument("--eds", type=Path,
                   help="the node's EDS (default: the bundled hilbench_drive.eds)")
    p.add_argument("--junit", type=Path, help="write a JUnit XML report here")
    p.add_argument("--emulator", action=argparse.BooleanOptionalAction, default=None,
                   help="start a drive emulator for the run (default: yes on the embedded bus, "
                   "no on any other)")
    p.add_argument("--only", action="append", default=[], metavar="PATTERN",
                   help="run only checks whose name or category matches (repeatable), "
                   "e.g. 'sdo.abort.*' or PDO")
    p.add_argument("--skip", action="append", default=[], metavar="PATTERN",
                   help="leave out matching checks (repeatable)")
    p.add_argument("--no-motion", action="store_true",
                   help="leave out the checks that turn the motor (CiA 402 modes)")
    p.add_argument("--list", action="store_true", help="list the checks and exit")
    p.add_argument("--width", type=integer(ge=0), default=0,
                   help="cut reasons in the table to this many characters (0: full)")
    p.add_argument("--emulator-log", type=Path, help="log file of the started emulator")
    p.add_argument("--robot", choices=["single-axis", "two-link"], default="single-axis",
                   help="the emulator to start: the single-axis arm, or the two-link arm's "
                   "nodes 1 and 2 (test one with --node); default: %(default)s")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from bench.conformance import all_checks, run_suite, select, write_junit
    from bench.conformance.emulator import emulator

    if args.list:
        for c in select(all_checks(), args.only, args.skip):
            print(f"{c.category:10} {c.name:40} {c.title}{'  (moves)' if c.moves else ''}")
        return 0
    # Everything the suite and the emulator would refuse, refused before either starts.
    if not 1 <= args.node <= 127:
        raise ConfigError(f"node id {args.node} outside 1..127")
    if args.robot == "two-link" and args.node not in (1, 2):
        raise ConfigError(f"the two-link arm has nodes 1 and 2, not {args.node}")
    if args.eds is not None:
        from protocols import od

        existing_file(args.eds, "EDS")
        od.load_file(args.eds, args.node)
    for path, what in ((args.junit, "JUnit report"), (args.emulator_log, "emulator log")):
        if path is not None:
            writable_file(path, what)
    bus_config = bus_config_from_args(args)
    start_emulator = args.emulator if args.emulator is not None else (
        bus_config.interface == "hilbench")
    if start_emulator and bus_config.interface == "hilbench" and bus_config.channel == (
            DEFAULT_CHANNEL):
        # A private channel, so that the suite never meets another bench's bus.
        bus_config = replace(bus_config, channel=f"conf{os.getpid()}")

    def progress(case: object) -> None:
        print(".", end="", file=sys.stderr, flush=True)

    def suite() -> int:
        bus = bus_config.open()
        try:
            result = run_suite(bus, args.node, args.eds, only=args.only,
                               skip_patterns=args.skip, motion=not args.no_motion,
                               progress=progress)
        finally:
            bus.shutdown()
        print(file=sys.stderr)
        print(result.table(args.width))
        if args.junit is not None:
            write_junit(result, args.junit)
            print(f"JUnit report: {args.junit}")
        return 0 if result.passed else 1

    if not start_emulator:
        return suite()
    with emulator(bus_config, args.node, eds=args.eds, log_path=args.emulator_log,
                  robot=args.robot):
        return suite()
