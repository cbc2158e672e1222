"""``hilbench run``: one scenario over the bus; writes a recording, metrics and plots."""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from bench.commands._args import (
    EXIT_CODES_HELP,
    EXIT_FAILED,
    existing_file,
    integer,
    number,
    writable_dir,
    writable_file,
)
from bench.commands.record import add_live_arguments, live_banner, live_from_args
from bench.config import DEFAULT_CHANNEL, BusConfig, add_bus_arguments, bus_config_from_args
from bench.controller.options import LOADS_KG, add_scenario_arguments
from bench.external import DEFAULT_STALL_S, DEFAULT_START_S, ExternalMaster, check_startable
from bench.metrics import MAX_LATE_FRACTION
from bench.rtsched import DEFAULT_SPIN_S, MAX_POLL_S, MAX_PRIORITY, POLL_HELP
from bench.runner import (
    RunError,
    Scenario,
    add_recording_arguments,
    recording_plan_from_args,
    run,
    summary,
)
from bench.scenario import canonical
from bench.telemetry.live import free_port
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
        "code 3); one that merely does not settle within the run is. With --controller-cmd "
        "or --external the master is yours and the run is scored from the drive alone; a "
        "master that breaks the contract (README 'Test your own controller') fails the run "
        "(verdict 'failed', exit code 1) with the reason.",
        epilog=EXIT_CODES_HELP,
    )
    p.add_argument("scenario", nargs="?", type=Path, metavar="SCENARIO.toml",
                   help="a scenario file (docs/scenarios.md): its keys set the flags below, "
                   "flags given here override them; its [criteria] judge the run (a failed "
                   "criterion: exit code 1)")
    # A campaign's cell: the scenario record (JSON file) of a cell already expanded into
    # the flags given; its criteria judge the run as a scenario file's would.
    p.add_argument("--scenario-record", type=Path, help=argparse.SUPPRESS)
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
    p.add_argument("--master-heartbeat-ms", type=integer(ge=0, le=10_000), default=0,
                   help="the built-in master produces a heartbeat (node 127) with this "
                   "period and the drive consumes it (0x1016:01): a master silent for "
                   "longer than the consumer time makes the drive raise EMCY 0x8130 and "
                   "react as its 0x6007 says (0 = none, default)")
    p.add_argument("--heartbeat-consumer-ms", type=integer(ge=0, le=0xFFFF), default=0,
                   help="the drive's heartbeat consumer time for the master (ms; 0 = three "
                   "heartbeat periods, default)")
    p.add_argument("--on-reboot", choices=("stop", "reinit"), default="stop",
                   help="the built-in master, when the drive boots again during the move "
                   "(mapping and parameters back to defaults): stop the run safely "
                   "(default), or re-initialise it (configure, NMT START, CiA 402 enable) "
                   "and go on")
    p.add_argument("--out", type=Path,
                   help="output directory (default: runs/<time>-<law>-<load>kg)")
    p.add_argument("--json", action="store_true", help="print metrics.json instead of a summary")
    p.add_argument("--max-late-pct", type=number(ge=0, le=100, unit=" %"),
                   default=100 * MAX_LATE_FRACTION,
                   help="real time: the share of late cycles (no samples at the master, "
                   "or no command at the drive before its SYNC) above which the run is "
                   "not valid, exit code 3; 100 keeps going whatever the lateness "
                   "(default: %(default)g)")
    t = p.add_argument_group("two-link arm (--robot two-link, docs/two-link.md)")
    t.add_argument("--robot", choices=["single-axis", "two-link"], default="single-axis",
                   help="single-axis: the three-mass flexible arm on one node; two-link: the "
                   "two-link arm on nodes 1 and 2 in the voltage mode, --law h2 (what the "
                   "default law means there) or pid2 (default: %(default)s)")
    t.add_argument("--joint-reference", choices=["step", "sine"], default="step",
                   help="two-link reference: step = 30 deg, then 60 deg at 0.5 s; sine = "
                   "30 deg sin(t), 30 deg sin(2t) (default: %(default)s)")
    t.add_argument("--m2-step", metavar="AT_S:KG",
                   help="two-link: the gripper mass m2 becomes KG kg at AT_S s of the drives' "
                   "simulated time")
    t.add_argument("--arm-params", type=Path, help="two-link arm parameter file (TOML)")
    t.add_argument("--reference-filter", choices=["auto", "on", "off"], default="auto",
                   help="two-link: feed the reference through the controller file's reference "
                   "filter (auto: for the step, not the sine; docs/two-link.md) (default: "
                   "%(default)s)")
    rt = p.add_argument_group("real-time loop (--clock realtime; benchmarks/README.md has "
                              "what each buys)")
    rt.add_argument("--rt-spin-us", type=number(ge=0, le=1e5, unit=" us"),
                    default=DEFAULT_SPIN_S * 1e6,
                    help="the master busy-waits this long before each SYNC instead of "
                    "sleeping (default: %(default)g)")
    rt.add_argument("--rt-priority", type=integer(ge=0, le=MAX_PRIORITY), default=0,
                    help="SCHED_FIFO priority of the master's and the drive's loop threads "
                    "where permitted, else ordinary scheduling, said in metrics.json "
                    "loop_timing (0 = ordinary, default)")
    rt.add_argument("--rt-master-cpu", type=integer(ge=-1), default=-1,
                    help="pin the master's loop thread to this CPU (-1 = no pinning, default)")
    rt.add_argument("--rt-drive-cpu", type=integer(ge=-1), default=-1,
                    help="pin the drive's loop thread to this CPU (-1 = no pinning, default)")
    rt.add_argument("--rt-poll-us", type=number(ge=0, le=MAX_POLL_S * 1e6, unit=" us"),
                    default=0.0, help=POLL_HELP.removeprefix("real time: "))
    rt.add_argument("--rt-broker-priority", type=integer(ge=-1, le=MAX_PRIORITY), default=-1,
                    help="SCHED_FIFO priority of the run's embedded bus broker with "
                    "--rt-priority (-1 = by the data path, default: one above the loops on "
                    "the socket path, where every frame passes through it, one below on the "
                    "ring path, where it reads behind; 0 = ordinary scheduling)")
    add_recording_arguments(p)
    g = p.add_argument_group(
        "controller under test", "Run your own master instead of the bench's: the bench "
        "starts the bus, the recorder and the drive, then CMD (or waits for a master "
        "started elsewhere), ends the run on the drive's clock after --duration and scores "
        "it from the drive's truth. The README's 'Test your own controller' is the contract.")
    g.add_argument("--controller-cmd", metavar="'CMD ARGS'",
                   help="start this program as the master, split like a shell would (no shell "
                   "runs); placeholders {interface} {channel} {bitrate} {data_bitrate} {fd} "
                   "{node} {reference} {duration} {ts_us} {clock} {out}, also in the "
                   "environment as HILBENCH_CAN_INTERFACE, HILBENCH_CAN_CHANNEL, ..., "
                   "HILBENCH_REFERENCE (a CSV time_s,arm_deg)")
    g.add_argument("--external", action="store_true",
                   help="start no controller: wait for a master started elsewhere (e.g. on "
                   "can0) for --external-wait seconds")
    g.add_argument("--external-wait", type=number(gt=0, unit=" s"), default=None, metavar="S",
                   help="wall-clock seconds to wait for the master's first SYNC (default: "
                   f"{DEFAULT_START_S:g}; with --external 60)")
    g.add_argument("--stall-timeout", type=number(gt=0, unit=" s"), default=DEFAULT_STALL_S,
                   metavar="S", help="no SYNC for S wall-clock seconds mid-run: the master "
                   "stalled, a failed run (default: %(default)g)")
    g.add_argument("--controller-timeout", type=number(gt=0, unit=" s"), default=None,
                   metavar="S", help="wall-clock limit of the whole run with an external "
                   "master (default: from --duration)")
    add_live_arguments(p)
    p.set_defaults(func=_run)


def _external(args: argparse.Namespace) -> ExternalMaster | None:
    """The controller under test of the flags, checked before anything starts."""
    if args.controller_cmd is None and not args.external:
        return None
    if args.controller_cmd is not None and args.external:
        raise ConfigError("--controller-cmd and --external exclude each other: the first "
                          "starts the master, the second waits for one started elsewhere")
    if args.controller is not None:
        raise ConfigError("--controller (a controller file for the bench's master) and an "
                          "external master exclude each other")
    wait = args.external_wait if args.external_wait is not None else (
        60.0 if args.external else DEFAULT_START_S)
    ext = ExternalMaster(args.controller_cmd, start_timeout_s=wait,
                         stall_timeout_s=args.stall_timeout, timeout_s=args.controller_timeout)
    if ext.command is not None:
        check_startable(ext.command)
    return ext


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
    scenario_file = None
    if args.scenario is not None:
        args, scenario_file = _from_scenario(args)
    elif args.scenario_record is not None:
        try:
            scenario_file = json.loads(existing_file(args.scenario_record,
                                                     "scenario record").read_text())
        except ValueError as err:
            raise ConfigError(f"scenario record {args.scenario_record}: {err}") from err
    if args.robot == "two-link":
        return _run_two_link(args, scenario_file)
    from bench.controller.mimo import MIMO_LAWS

    if args.law in MIMO_LAWS:
        raise ConfigError(f"--law {args.law} is a law of the two-link arm: add --robot two-link")
    ext = _external(args)
    name = args.controller.stem if args.controller else ("external" if ext else args.law)
    scenario = scenario_of(args)
    bus = _bus(args)
    _check_fault_bus(scenario, bus)
    plan = recording_plan_from_args(args)
    live = live_from_args(args)
    if live is not None:
        if not plan.telemetry or not plan.recorder:
            raise ConfigError("--live serves what the run's recorder takes: it needs the "
                              "recorder (drop --no-recorder / --no-telemetry)")
        if live.port == 0:
            # Picked here, so that the line below names the port the view gets.
            live = live._replace(port=free_port(live.host))
        plan = replace(plan, live=live)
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
    if scenario_file is not None:
        plan = replace(plan, metadata=(*plan.metadata,
                                       ("scenario_file", canonical(scenario_file))))
    if plan.live is not None and not args.json:
        print(live_banner(*plan.live), flush=True)
    try:
        result = run(scenario, bus, out, recording=plan,
                     max_late_fraction=args.max_late_pct / 100.0, external=ext)
    except RunError as err:
        print(f"error: {err}")
        print(f"logs: {out}/drive.log, {out}/controller.log")
        return EXIT_FAILED
    criteria_passed = True
    if scenario_file is not None:
        criteria_passed = judge(result.metrics, scenario_file, out)
    if args.json:
        print(json.dumps(result.metrics, indent=2))
    else:
        print(f"run written to {out}/ ({', '.join(Path(f).name for f in result.files.values())})")
        print(summary(result.metrics))
    if result.error:
        print(f"error: {result.error}")
    for r in result.metrics.get("criteria", []):
        print(f"criterion {'passed' if r['passed'] else 'FAILED'}: {r['name']}: {r['reason']}")
    if result.exit_code == 0 and not criteria_passed:
        return EXIT_FAILED
    return result.exit_code


def _run_two_link(args: argparse.Namespace, scenario_file: dict[str, Any] | None = None) -> int:
    from bench.controller.mimo import MIMO_LAWS, MimoSpec
    from bench.two_link_run import TwoLinkScenario, run, summary
    from drive_emulator.two_link import load_params

    ts_us = 1000.0
    if args.law == "2dof-ppi":
        args.law = "h2"  # the single-axis default stands for the two-link arm's own
    if args.controller is None and args.law not in MIMO_LAWS:
        raise ConfigError(f"--robot two-link runs --law {' or '.join(MIMO_LAWS)} (or a MIMO "
                          f"--controller file), not {args.law}")
    controller = None
    if args.controller is not None:
        existing_file(args.controller, "controller file")
        spec = MimoSpec.load(args.controller)
        if abs(spec.ts_s - ts_us * 1e-6) > 1e-12:
            raise ConfigError(f"controller file {args.controller} is for Ts = "
                              f"{spec.ts_s * 1e6:g} us, the two-link bench cycles at {ts_us:g} us")
        controller = str(args.controller.resolve())
    if args.arm_params is not None:
        existing_file(args.arm_params, "parameter file")
        load_params(args.arm_params)
    m2 = None
    if args.m2_step is not None:
        at, sep, kg = args.m2_step.partition(":")
        try:
            m2 = (float(at), float(kg))
        except ValueError:
            m2 = None
        if not sep or m2 is None or not (
                m2[0] >= 0 and m2[1] > 0 and all(map(math.isfinite, m2))):
            raise ConfigError(f"--m2-step {args.m2_step!r}: expected AT_S:KG with AT_S >= 0, "
                              f"KG > 0")
    if args.reference is not None:
        raise ConfigError("--robot two-link takes --joint-reference step or sine, not "
                          "--reference")
    law = "custom" if controller else args.law
    scenario = TwoLinkScenario(law=args.law if controller is None else "h2",
                               controller_file=controller, reference=args.joint_reference,
                               duration_s=args.duration, ts_us=ts_us, m2_step=m2,
                               reference_filter=args.reference_filter,
                               clock=args.clock, spin_us=args.rt_spin_us,
                               params_file=(str(args.arm_params.resolve()) if args.arm_params
                                            else None))
    bus = _bus(args)
    plan = recording_plan_from_args(args)
    out = args.out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-two-link-{law}"
    writable_dir(out, "output directory")
    try:
        metrics, code = run(scenario, bus, out, recording=plan,
                            max_late_fraction=args.max_late_pct / 100.0)
    except RunError as err:
        print(f"error: {err}")
        print(f"logs: {out}/drive.log, {out}/controller.log")
        return EXIT_FAILED
    criteria_passed = True
    if scenario_file is not None:
        criteria_passed = judge(metrics, scenario_file, out)
    if args.json:
        print(json.dumps(metrics, indent=2))
    else:
        print(f"run written to {out}/ (metrics.json, run.png, drive.npz, controller.npz)")
        print(summary(metrics))
    for r in metrics.get("criteria", []):
        print(f"criterion {'passed' if r['passed'] else 'FAILED'}: {r['name']}: {r['reason']}")
    if code == 0 and not criteria_passed:
        return EXIT_FAILED
    return code


def scenario_of(args: argparse.Namespace) -> Scenario:
    """The runner's :class:`Scenario` of the run flags (its checks included)."""
    try:
        return Scenario(
            load_kg=args.load, law=args.law, controller_file=None,
            ff_load_kg=args.ff_load, duration_s=args.duration, amplitude_deg=args.amplitude_deg,
            move_start_s=args.move_start, move_time_s=args.move_time,
            dead_time_us=args.dead_time_us,
            coulomb_nm=args.coulomb_nm, clock=args.clock, seed=args.seed,
            reference=args.reference,
            rt_spin_us=args.rt_spin_us, rt_priority=args.rt_priority,
            rt_master_cpu=args.rt_master_cpu, rt_drive_cpu=args.rt_drive_cpu,
            rt_poll_us=args.rt_poll_us, rt_broker_priority=args.rt_broker_priority,
            faults=tuple(args.fault),
            master_heartbeat_ms=args.master_heartbeat_ms,
            heartbeat_consumer_ms=args.heartbeat_consumer_ms, on_reboot=args.on_reboot,
        )
    except ValueError as err:
        raise ConfigError(str(err)) from err


def _from_scenario(args: argparse.Namespace) -> tuple[argparse.Namespace, dict[str, Any]]:
    """The flags of the scenario file with the command line's on top, and its record."""
    from bench.scenario import load, merge, run_parser

    path: Path = args.scenario
    existing_file(path, "scenario")
    sf = load(path)
    if len(sf.cells) != 1:
        raise ConfigError(f"{path}: a [matrix] of {len(sf.cells)} cells: run it with "
                          f"`hilbench test {path}`")
    words = list(getattr(args, "argv", []))
    cli = words[words.index("run") + 1:] if "run" in words else []
    cli = [w for w in cli if w.startswith("-") or Path(w) != args.scenario]
    parser = run_parser()
    merged = parser.parse_args(merge(sf.cells[0].argv, cli, parser))
    merged.func, merged.debug, merged.argv = args.func, args.debug, words
    record = sf.record(sf.cells[0])
    record["cli"] = cli
    return merged, record


def judge(metrics: dict[str, Any], record: dict[str, Any], out: Path) -> bool:
    """Check a scenario's criteria on a run's metrics; rewrite its metrics.json with the
    scenario (``scenario_file``) and the results (``criteria``)."""
    from bench.atomic import write_whole
    from bench.scenario.criteria import apply, evaluate

    metrics["scenario_file"] = record
    passed = apply(metrics, evaluate(record["criteria"], metrics, out))
    text = json.dumps(metrics, indent=2)
    write_whole(out / "metrics.json", lambda tmp: tmp.write_text(text))
    return passed
