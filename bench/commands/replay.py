"""``hilbench replay bus|drive|controller``: play a trace onto a bus; re-simulate a side.

``replay drive GOLDEN --update`` makes a golden recording again with the
command its manifest gives and shows what changed: the way to accept an
intended change to the physics, the protocol or a law.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict
from pathlib import Path

from bench.config import add_bus_arguments, bus_config_from_args
from bench.controller.laws import ControllerSpec
from bench.design import names
from bench.replay import bus as bus_replay
from bench.replay import golden as golden_module
from bench.replay.compare import parse_tolerances
from bench.replay.controller import CONTROLLER, replay_controller
from bench.replay.drive import DRIVE, DriveSetup, replay_drive, select_node
from bench.replay.report import check_writable, plot_signals, write_json
from bench.replay.trace import Trace, TraceError, read_trace
from protocols.errors import BusError, ConfigError

INPUTS = ("Input: a hilbench recording (.mcap, also one cut short: what is intact is "
          "replayed) or any log python-can reads (candump .log, .asc, .blf, .trc, .csv, ...).")

BUS_EPILOG = """exit codes:
  0  every frame was sent (and, with --max-p99-us, the timing held)
  1  the bus could not be opened or refused frames, or the timing missed
     --max-p99-us
  2  bad input: unknown format, unreadable or truncated trace (unless
     --accept-truncated), bad arguments; nothing is written
"""

DRIVE_EPILOG = f"""process config:
  inputs:   {DRIVE.inputs}
  outputs:  {DRIVE.outputs}
  compared: {DRIVE.compared}

exit codes:
  0  identical, or within the --tol tolerances
  1  divergence (the report names the first: cycle, time, COB-ID, object,
     expected vs got)
  2  bad input: unknown format, another EDS / PDO mapping, no SYNC, frames of
     several nodes without --node, a truncated recording (unless
     --accept-truncated), bad arguments; nothing is written

golden recordings (recordings/, listed in recordings/golden.json):
  --update re-runs the recording's command (a real, lockstep bench run),
  prints what changed against the old file (bus frames per COB-ID, stream
  fields), replaces the file and replays the new one: exit 0 when it replays
  identical. A run that is not valid leaves the old file as it was (exit 1).
"""

CONTROLLER_EPILOG = f"""process config:
  inputs:   {CONTROLLER.inputs}
  outputs:  {CONTROLLER.outputs}
  compared: {CONTROLLER.compared}

--controller-cmd 'CMD': the program runs as under hilbench run --controller-cmd
  (the same placeholders {{python}} {{interface}} {{channel}} {{node}}
  {{reference}} ... and HILBENCH_* environment; its own session, stopped with
  this command) on a private embedded bus, where this command plays the drive's
  recorded frames, each once the program has sent the NMT, SYNC and SDO frames
  that earned it in the recording.

exit codes:
  0  identical, or within the --tol tolerances
  1  divergence (the first is named: cycle, COB-ID, object, expected vs got),
     or the program exited with a code other than 0, stalled or timed out
  2  bad input: not a lockstep hilbench recording, another PDO mapping, no
     SYNC, an unreadable controller file, a program that cannot be started,
     bad arguments; nothing is written
  130 interrupted (the program is stopped)
"""


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``replay`` with its ``bus`` and ``drive`` subcommands."""
    p = sub.add_parser("replay", help="replay a trace onto a bus, or into the drive emulator",
                       description="Replay a recorded CAN trace. " + INPUTS)
    rsub = p.add_subparsers(dest="replay", metavar="WHAT", required=True)

    b = rsub.add_parser(
        "bus", help="play the trace's frames onto a bus with its timing",
        description="Play the frames of a trace onto any python-can bus (embedded, vcan, a "
        "real interface) on the trace's schedule, and measure how well: p50 / p99 / max of "
        "|sent - scheduled| and the drift at the end. " + INPUTS,
        epilog=BUS_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("file", type=Path, help="the trace")
    add_bus_arguments(b)
    b.add_argument("--speed", type=float, default=1.0,
                   help="trace seconds per second (default: %(default)s)")
    b.add_argument("--loop", type=int, default=1, metavar="N",
                   help="play the trace N times (default: %(default)s)")
    b.add_argument("--skip-gaps", type=float, metavar="S",
                   help="shorten every pause longer than S seconds to S")
    b.add_argument("--no-timing", action="store_true",
                   help="send as fast as the bus takes the frames")
    b.add_argument("--spin-us", type=float, default=bus_replay.SPIN_S * 1e6, metavar="US",
                   help="busy-wait the last US microseconds before each deadline; more is more "
                   "precise on an idle machine, worse on a loaded one (default: %(default)g)")
    b.add_argument("--include", default="", metavar="IDS",
                   help="play only these COB-IDs, e.g. 0x080,0x180-0x1FF")
    b.add_argument("--exclude", default="", metavar="IDS", help="do not play these COB-IDs")
    b.add_argument("--include-node", default="", metavar="NODES",
                   help="play only these nodes' frames (EMCY, PDO, SDO, heartbeat), e.g. 1,2")
    b.add_argument("--exclude-node", default="", metavar="NODES",
                   help="do not play these nodes' frames")
    b.add_argument("--baseline", action="store_true",
                   help="then play the same frames through python-can's MessageSync (the "
                   "loop of can.player) on the same bus and report both")
    b.add_argument("--max-p99-us", type=float, metavar="US",
                   help="exit 1 if the p99 of |sent - scheduled| exceeds US microseconds")
    b.add_argument("--json", type=Path, metavar="FILE", help="write the timing summary here")
    b.add_argument("--accept-truncated", action="store_true",
                   help="play what is intact of a truncated recording and exit 0 / 1")
    b.set_defaults(func=_bus)

    d = rsub.add_parser(
        "drive", help="re-simulate the drive against the trace's master frames",
        description="Feed the trace's master frames (NMT, SDO requests, SYNC, RPDOs) to "
        "today's drive emulator in recorded order, in this process (no bus), and compare "
        "every frame it sends with the recorded one: bit for bit, or per mapped object "
        "within --tol. The drive is configured as the recording says (its drive<id> "
        "metadata); the flags below change that (a deliberately different drive). Against "
        "a trace the bench did not write (a real drive), the per-object statistics are the "
        "emulator's error against that drive. " + INPUTS,
        epilog=DRIVE_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    d.add_argument("file", type=Path, help="the trace")
    d.add_argument("--node", type=int, help="the node to replay (default: the only drive)")
    d.add_argument("--tol", action="append", default=[], metavar="OBJECT=VALUE",
                   help="tolerance of a mapped object in its unit, e.g. 0x6064=2 "
                   "0x60E4:01=4 (repeat; default: bit for bit)")
    d.add_argument("--eds", type=Path, help="the drive's EDS (default: the bundled one)")
    d.add_argument("--load", type=float, dest="load_kg", help="tip load in kg (15, 12.5, 10)")
    d.add_argument("--dead-time-us", type=float, help="torque dead time in us")
    d.add_argument("--coulomb-nm", type=float, help="motor Coulomb friction in Nm")
    d.add_argument("--max-torque-nm", type=float, help="torque limit in Nm")
    d.add_argument("--substeps", type=int, help="plant sub-steps per cycle")
    d.add_argument("--ts-us", type=float, help="cycle time in us")
    d.add_argument("--heartbeat-ms", type=int, help="producer heartbeat time in ms")
    d.add_argument("--json", type=Path, metavar="FILE", help="write the comparison here")
    d.add_argument("--plot", type=Path, metavar="PNG",
                   help="overlay plot of every mapped object, recorded and replayed")
    d.add_argument("--accept-truncated", action="store_true",
                   help="replay what is intact of a truncated recording and exit 0 / 1")
    d.add_argument("--update", action="store_true",
                   help="a golden recording: make it again with the command of its manifest, "
                   "show what changed, replace it (to accept an intended change)")
    d.set_defaults(func=_drive)

    c = rsub.add_parser(
        "controller", help="re-run the controller open loop on the trace's drive frames",
        description="Feed the recorded drive frames (boot-up, heartbeats, SDO answers, TPDOs) "
        "to today's master and a law in this process (no bus, no clock: a drive frame is "
        "handed over once the master has sent the NMT, SYNC and SDO frames the recorded one "
        "had), and compare every frame it sends (NMT, SYNC, controlword and target torque) "
        "with the recorded one: bit for bit, or per mapped object within --tol. The loop is "
        "open. Needs a lockstep hilbench recording (its scenario gives the reference and "
        "the duration).",
        epilog=CONTROLLER_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("file", type=Path, help="the recording")
    c.add_argument("--node", type=int, help="the node (default: the only drive)")
    which = c.add_mutually_exclusive_group()
    which.add_argument("--law", choices=names.LAWS + names.EXCITATIONS,
                       help="a shipped law, built today (default: the recording's)")
    which.add_argument("--controller", type=Path, help="a controller file (hilbench design)")
    which.add_argument("--controller-cmd", metavar="CMD",
                       help="an external controller program, as for hilbench run, e.g. "
                       "'{python} examples/pd_controller.py --node {node}'")
    c.add_argument("--timeout", type=float, metavar="S",
                   help="with --controller-cmd: wall seconds before the program is stopped "
                   "(default: 60 + 200 x the recorded duration)")
    c.add_argument("--tol", action="append", default=[], metavar="OBJECT=VALUE",
                   help="tolerance of a mapped object in its unit, e.g. 0x6071=1 (repeat)")
    c.add_argument("--json", type=Path, metavar="FILE", help="write the comparison here")
    c.set_defaults(func=_controller)


def _read(path: Path, accept_truncated: bool) -> Trace:
    trace = read_trace(path)
    if not trace.frames:
        raise TraceError(f"{path} holds no CAN frames")
    if trace.truncated:
        msg = (f"{path} is truncated: {len(trace.frames)} frames up to t = "
               f"{trace.frames[-1].t_s:.6f} s are intact, the rest is lost")
        if not accept_truncated:
            raise TraceError(msg + " (--accept-truncated replays what is intact; "
                             "hilbench inspect --recover rewrites the file)")
        print(f"warning: {msg}", file=sys.stderr)
    return trace


def _fail(err: Exception, debug: bool) -> int:
    if debug:
        raise err
    print(f"error: {err}", file=sys.stderr)
    return 2


def _bus(args: argparse.Namespace) -> int:
    try:
        check_writable(args.json)
        keep = bus_replay.FrameFilter(
            bus_replay.parse_ids(args.include), bus_replay.parse_ids(args.exclude),
            bus_replay.parse_nodes(args.include_node), bus_replay.parse_nodes(args.exclude_node))
        trace = _read(args.file, args.accept_truncated)
        frames = [f for f in trace.frames if keep(f)]
        if not frames:
            raise ConfigError(f"{args.file}: no frame passes the filters")
        if args.spin_us < 0:
            raise ConfigError(f"--spin-us {args.spin_us:g} must not be negative")
        plan = bus_replay.schedule(frames, args.speed, args.loop, args.skip_gaps)
        config = bus_config_from_args(args)
        messages = bus_replay.messages_for(plan.frames, config.fd)
    except ConfigError as err:
        return _fail(err, args.debug)
    results = []
    try:
        with config.open() as bus:
            results.append(bus_replay.play(bus, messages, plan.offsets_s,
                                           timing=not args.no_timing,
                                           spin_s=args.spin_us * 1e-6))
            if args.baseline:
                results.append(bus_replay.play_message_sync(bus, messages, plan.offsets_s))
    except BusError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    for r in results:
        if args.no_timing and r is results[0]:
            print(f"{r.player}: {r.frames} frames in {r.wall_s:.3f} s (no timing)")
        else:
            print(r.text())
    ours = results[0].summary()
    code = 0
    if ours["send_errors"]:
        print(f"error: the bus refused {ours['send_errors']} of {ours['frames']} frames",
              file=sys.stderr)
        code = 1
    if (args.max_p99_us is not None and not args.no_timing
            and ours["abs_error_p99_us"] > args.max_p99_us):
        print(f"error: p99 |sent - scheduled| {ours['abs_error_p99_us']:.1f} us exceeds "
              f"--max-p99-us {args.max_p99_us:g}", file=sys.stderr)
        code = 1
    if args.json:
        write_json(args.json, {"file": str(args.file), "format": trace.fmt,
                               "truncated": trace.truncated, "speed": args.speed,
                               "loops": args.loop, "timing": not args.no_timing,
                               "bus": asdict(config),
                               "players": [r.summary() for r in results]})
    return code


_DRIVE_FLAGS = ("node", "eds", "load_kg", "dead_time_us", "coulomb_nm", "max_torque_nm",
                "substeps", "ts_us", "heartbeat_ms", "accept_truncated")


def _drive(args: argparse.Namespace) -> int:
    if args.update:
        given = [name for name in _DRIVE_FLAGS if getattr(args, name) not in (None, False)]
        if given or args.tol:
            flag = "--" + (given[0].replace("_kg", "").replace("_", "-") if given else "tol")
            return _fail(ConfigError(f"--update re-runs the recorded command; {flag} does not "
                                     "apply to it"), args.debug)
        try:
            golden = golden_module.find(args.file)
        except ConfigError as err:
            return _fail(err, args.debug)
        code = _update(golden)
        if code:
            return code
    try:
        check_writable(args.json, args.plot)
        tolerances = parse_tolerances(args.tol)
        if args.eds is not None and not args.eds.is_file():
            raise ConfigError(f"no EDS file {args.eds}")
        trace = _read(args.file, args.accept_truncated)
        node = select_node(trace, args.node)
        setup = DriveSetup.from_recording(trace, node, {
            "load_kg": args.load_kg, "dead_time_us": args.dead_time_us,
            "coulomb_nm": args.coulomb_nm, "max_torque_nm": args.max_torque_nm,
            "substeps": args.substeps, "ts_us": args.ts_us, "heartbeat_ms": args.heartbeat_ms,
            "eds": args.eds})
        result = replay_drive(trace, setup, tolerances)
    except ConfigError as err:
        return _fail(err, args.debug)
    cmp = result.comparison
    origin = "hilbench recording" if trace.from_bench else f"{trace.fmt} trace"
    print(f"{args.file} ({origin}): node {node}, {result.cycles} cycles, {result.inputs} "
          f"frames in, {result.outputs_got} out (recorded {result.outputs_expected})")
    for note in result.notes:
        print(f"note: {note}")
    print(cmp.report())
    if args.json:
        write_json(args.json, {"file": str(args.file), "format": trace.fmt,
                               "truncated": trace.truncated, "node": node,
                               "drive": {k: str(v) if isinstance(v, Path) else v
                                         for k, v in asdict(setup).items()},
                               "cycles": result.cycles, "inputs": result.inputs,
                               "outputs_expected": result.outputs_expected,
                               "outputs_got": result.outputs_got, "notes": result.notes,
                               **cmp.to_json()})
    if args.plot:
        plot_signals(args.plot, cmp.signals, f"replay drive {args.file.name}: {cmp.verdict}")
        print(f"plot written to {args.plot}")
    return 0 if cmp.ok else 1


def _update(golden: golden_module.Golden) -> int:
    """Re-record a golden recording and print what changed; 0 when it was replaced."""
    from bench.commands.compare import compare_frames, compare_streams

    print(f"re-recording {golden.path}: {golden.command}")
    with golden_module.temporary_workdir() as work:
        try:
            new = golden_module.rerecord(golden, Path(work))
        except ConfigError as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        if golden.path.is_file():
            try:
                old_trace, new_trace = read_trace(golden.path), read_trace(new)
                frames = compare_frames(old_trace, new_trace, {})
                fields = compare_streams(golden.path, new, {})
            except ConfigError as err:
                # An old file that no longer reads is replaced all the same: that is
                # what --update is for; say so.
                print(f"warning: the old recording does not compare: {err}", file=sys.stderr)
                frames, fields = None, []
            if frames is not None:
                print("bus frames (old -> new): " + frames.report().replace("\n", "\n  "))
            changed = [f for f in fields if f.max_abs]
            print(f"streams (old -> new): {len(fields)} fields, {len(changed)} changed")
            for f in changed:
                print(f"  {f.key}  max |d| {f.max_abs:.6g}  rms {f.rms:.4g}")
        else:
            print(f"{golden.path} is new")
        golden_module.replace_with(golden, new)
    print(f"{golden.path} replaced ({golden.path.stat().st_size} bytes); replaying it:")
    return 0


def _controller(args: argparse.Namespace) -> int:
    if args.controller_cmd is not None:
        return _controller_cmd(args)
    if args.timeout is not None:
        return _fail(ConfigError("--timeout applies to --controller-cmd only"), args.debug)
    try:
        check_writable(args.json)
        tolerances = parse_tolerances(args.tol)
        spec = ControllerSpec.load(args.controller) if args.controller else None
        trace = _read(args.file, False)
        node = select_node(trace, args.node)
        result = replay_controller(trace, node, args.law, spec, tolerances)
    except (ConfigError, ValueError) as err:
        return _fail(err, args.debug)
    cmp = result.comparison
    print(f"{args.file}: node {node}, law {result.law}, {result.inputs} drive frames in, "
          f"{result.outputs_got} out (recorded {result.outputs_expected})")
    for note in result.notes:
        print(f"note: {note}")
    print(cmp.report())
    if args.json:
        write_json(args.json, {"file": str(args.file), "node": node, "law": result.law,
                               "inputs": result.inputs,
                               "outputs_expected": result.outputs_expected,
                               "outputs_got": result.outputs_got, "notes": result.notes,
                               **cmp.to_json()})
    return 0 if cmp.ok else 1


def _controller_cmd(args: argparse.Namespace) -> int:
    from bench import external
    from bench.replay.program import describe, replay_program

    try:
        check_writable(args.json)
        tolerances = parse_tolerances(args.tol)
        if args.timeout is not None and not args.timeout > 0:
            raise ConfigError(f"--timeout {args.timeout:g} must be positive")
        external.check_startable(args.controller_cmd)
        trace = _read(args.file, False)
        node = select_node(trace, args.node)
        result = replay_program(trace, node, args.controller_cmd, tolerances, args.timeout)
    except ConfigError as err:
        return _fail(err, args.debug)
    except BusError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    cmp = result.comparison
    print(f"{args.file}: node {node}, program {args.controller_cmd!r}, {result.inputs} drive "
          f"frames played, {result.outputs_got} out (recorded {result.outputs_expected})")
    for line in describe(result):
        print(line)
    print(cmp.report())
    if args.json:
        write_json(args.json, {"file": str(args.file), "node": node,
                               "controller_cmd": args.controller_cmd,
                               "program": {"ended": result.ended,
                                           "exit_code": result.exit_code,
                                           "ok": result.program_ok, "log": result.log},
                               "inputs": result.inputs,
                               "outputs_expected": result.outputs_expected,
                               "outputs_got": result.outputs_got, "notes": result.notes,
                               **cmp.to_json()})
    return 0 if result.ok else 1
