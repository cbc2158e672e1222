"""``hilbench run``: one scenario, with the drive and the controller as separate processes.

The runner owns every process it starts (the embedded bus broker, the
recorder, the drive emulator, the controller). Whatever happens (a process
crashes, the user hits Ctrl-C, a timeout) it stops the others and reports which
one failed and why; no process outlives it. Each child also watches the
runner's pid and exits on its own if the runner is killed.

The recording is written live: the drive and the controller publish their
per-cycle telemetry over Zenoh (:mod:`bench.telemetry`) to a ``hilbench
record`` process started first and stopped last. A recorder that fails never
fails the run; metrics.json and run.png come from the processes' own records.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.atomic import write_whole
from bench.childlog import LogTee
from bench.commands._args import EXIT_FAILED, EXIT_INVALID, EXIT_OK, integer, number
from bench.config import BusConfig, timing_slack
from bench.external import ExternalMaster, MasterOutcome
from bench.lifeline import child_env
from bench.metrics import MAX_LATE_FRACTION, move_metrics, verdict
from bench.records import Record, load_record, peak_rss_mib
from bench.reference import Reference, SCurve, parse_reference
from bench.rtsched import DEFAULT_SPIN_S, MAX_POLL_S, MAX_PRIORITY, broker_priority
from bench.telemetry.bustap import RunTap
from bench.telemetry.config import (
    PublishOptions,
    TelemetryConfig,
    add_zenoh_arguments,
    local_endpoint,
    safe_chunk,
    telemetry_from_args,
)
from bench.telemetry.live import LiveAddress
from drive_emulator.axis import PEAK_TORQUE_NM
from protocols.errors import ConfigError, HilBenchError, PeerLostError

#: The processes' per-cycle records in a run's directory (see :mod:`bench.records`).
DRIVE_RECORD = "drive.rec"
CONTROLLER_RECORD = "controller.rec"


@dataclass(frozen=True)
class Scenario:
    """What one run does.

    Attributes
    ----------
    load_kg : tip load of the emulated arm (15, 12.5, 10)
    law : shipped control law (``ppi``, ``2dof-ppi``) unless ``controller_file``
    controller_file : a controller file from ``hilbench design``
    ff_load_kg : load the feedforward model is built for
    duration_s : simulated time after enable (s)
    amplitude_deg, move_start_s, move_time_s : the S-curve move
    dead_time_us : drive dead time L (us)
    coulomb_nm : motor Coulomb friction (Nm)
    substeps : plant sub-steps per cycle
    ts_us : cycle time (us)
    clock : lockstep or realtime
    node_id : drive node id
    seed : seed for anything random (fault injection, noise); recorded
    reference : a ``--reference`` spec (:func:`bench.reference.parse_reference`) in place
        of the S-curve of ``amplitude_deg``, ``move_start_s``, ``move_time_s``
    rt_spin_us : real time: the master's busy-wait before each SYNC (us)
    rt_priority : real time: SCHED_FIFO priority of the master's and the drive's
        loop threads where permitted (0 = ordinary scheduling)
    rt_master_cpu, rt_drive_cpu : real time: the CPU each loop thread is pinned
        to (-1 = none)
    rt_poll_us : real time: how long the master and the drive poll the bus for a
        frame they expect before they sleep (us; 0 = sleep; :mod:`bench.rtsched`)
    rt_broker_priority : real time: SCHED_FIFO priority of the embedded bus's broker
        (-1 = by the data path, :func:`bench.rtsched.broker_priority`; 0 = ordinary)
    faults : fault specs (``--fault``, :mod:`bench.faults.spec`)
    """

    load_kg: float = 15.0
    law: str = "2dof-ppi"
    controller_file: str | None = None
    ff_load_kg: float = 15.0
    duration_s: float = 1.0
    amplitude_deg: float = 2.0
    move_start_s: float = 0.01
    move_time_s: float = 0.1
    dead_time_us: float = 250.0
    coulomb_nm: float = 0.0
    substeps: int = 4
    ts_us: float = 250.0
    clock: str = "lockstep"
    node_id: int = 1
    seed: int = 0
    reference: str | None = None
    rt_spin_us: float = DEFAULT_SPIN_S * 1e6
    rt_priority: int = 0
    rt_master_cpu: int = -1
    rt_drive_cpu: int = -1
    rt_poll_us: float = 0.0
    rt_broker_priority: int = -1
    faults: tuple[str, ...] = ()
    master_heartbeat_ms: int = 0
    heartbeat_consumer_ms: int = 0
    on_reboot: str = "stop"

    def profile(self) -> Reference:
        """The reference the controller follows and the run is scored against."""
        if self.reference is None:
            return SCurve(self.amplitude_deg, self.move_start_s, self.move_time_s)
        try:
            return parse_reference(self.reference)
        except ValueError as err:
            raise ConfigError(str(err)) from err

    def __post_init__(self) -> None:
        from bench.faults.spec import parse_all

        parse_all(self.faults)  # ConfigError on a bad spec
        for name in ("load_kg", "ff_load_kg", "duration_s", "amplitude_deg", "move_start_s",
                     "move_time_s", "dead_time_us", "coulomb_nm", "ts_us"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"{name} {getattr(self, name)} must be a finite number")
        if self.ts_us <= 0 or self.substeps < 1:
            raise ConfigError(f"cycle time {self.ts_us} us and substeps {self.substeps} "
                              "must be positive")
        if self.duration_s <= 0:
            raise ConfigError(f"duration {self.duration_s} s must be positive")
        # Metrics compare at least two samples after enable; fewer cycles measure nothing.
        if self.duration_s < 2 * self.ts_us * 1e-6:
            raise ConfigError(f"duration {self.duration_s:g} s is shorter than two cycles "
                              f"({2 * self.ts_us:g} us)")
        move_end_s = self.move_start_s + self.move_time_s
        if self.reference is not None:
            ref = self.profile()
            if self.law != "chirp" and ref.end_s is not None and self.duration_s < ref.end_s:
                raise ConfigError(
                    f"duration {self.duration_s:g} s ends before the reference "
                    f"{self.reference!r} does ({ref.end_s:g} s): the run would measure no "
                    "settling")
        elif self.law != "chirp" and self.duration_s < move_end_s:
            raise ConfigError(
                f"duration {self.duration_s:g} s ends before the move does (move start "
                f"{self.move_start_s:g} s + move time {self.move_time_s:g} s = "
                f"{move_end_s:g} s): the run would measure no settling")
        if self.move_start_s < 0 or self.move_time_s <= 0:
            raise ConfigError("move start must be >= 0 s and move time > 0 s")
        if self.dead_time_us < 0 or self.coulomb_nm < 0:
            raise ConfigError(f"dead time {self.dead_time_us} us and Coulomb friction "
                              f"{self.coulomb_nm} Nm must not be negative")
        if self.clock not in ("lockstep", "realtime"):
            raise ConfigError(f"clock {self.clock!r}: use lockstep or realtime")
        if not 1 <= self.node_id <= 127:
            raise ConfigError(f"node id {self.node_id} outside 1..127")
        if not (math.isfinite(self.rt_spin_us) and self.rt_spin_us >= 0):
            raise ConfigError(f"spin {self.rt_spin_us} us must be a number >= 0")
        if not 0 <= self.rt_priority <= MAX_PRIORITY:
            raise ConfigError(f"real-time priority {self.rt_priority} outside 0..{MAX_PRIORITY}")
        if min(self.rt_master_cpu, self.rt_drive_cpu) < -1:
            raise ConfigError("a CPU number is >= 0, or -1 for none")
        if not -1 <= self.rt_broker_priority <= MAX_PRIORITY:
            raise ConfigError(f"broker priority {self.rt_broker_priority} outside "
                              f"-1..{MAX_PRIORITY}")
        if not (math.isfinite(self.rt_poll_us) and 0 <= self.rt_poll_us <= MAX_POLL_S * 1e6):
            raise ConfigError(f"poll {self.rt_poll_us} us outside 0..{MAX_POLL_S * 1e6:g}")

    def broker_priority(self) -> int:
        """The embedded bus broker's SCHED_FIFO priority for this run (0: ordinary)."""
        if self.clock != "realtime" or not self.rt_priority:
            return 0
        if self.rt_broker_priority >= 0:
            return self.rt_broker_priority
        from bench.embedded_bus.broker import default_data_path

        return broker_priority(self.rt_priority, default_data_path())

    def rt_args(self, cpu: int) -> list[str]:
        """The real-time scheduling flags of a child (none in lockstep)."""
        if self.clock != "realtime":
            return []
        return ["--rt-priority", str(self.rt_priority), "--rt-cpu", str(cpu),
                "--rt-poll-us", str(self.rt_poll_us)]

    def plant_args(self) -> list[str]:
        """The drive's plant time: the wall clock's in real time."""
        return ["--plant-time", "wall"] if self.clock == "realtime" else []


@dataclass
class RunResult:
    """What a run produced."""

    out_dir: Path
    metrics: dict[str, Any]
    exit_code: int
    error: str | None = None
    files: dict[str, str] = field(default_factory=dict)


class RunError(HilBenchError):
    """A process of the run failed; the message says which and why."""


@dataclass(frozen=True)
class RecordingPlan:
    """How a run is recorded: live telemetry over Zenoh into a recorder process.

    Attributes
    ----------
    telemetry : the drive and the controller publish (off: no recording at all,
        for measuring the loop without telemetry)
    recorder : start a local ``hilbench record`` (off: only publish, e.g. to a
        recorder on another host through ``net``)
    path : the recording (default: ``<out>/recording.mcap``)
    net : endpoints the children connect to / listen on besides the local
        recorder's (``--connect`` / ``--listen`` of ``hilbench run``)
    flush_interval_s : the recorder's chunk flush interval
    batch_cycles, queue_batches : the publishers' batching and hand-off queue
    allow_loss : a recording with lost or refused samples is still a valid run
        (off: such a run's verdict is ``telemetry_incomplete``, exit code 3)
    metadata : further metadata records (name, JSON object) for the recording, such as
        the scenario file the run came from
    live : where (and to whom) the recorder serves the run's channels to Foxglove
        while it runs (``--live``; :mod:`bench.telemetry.live`), None: no live view
    """

    telemetry: bool = True
    recorder: bool = True
    path: Path | None = None
    net: TelemetryConfig = field(default_factory=TelemetryConfig)
    flush_interval_s: float = 0.1
    batch_cycles: int = 64
    queue_batches: int = 256
    allow_loss: bool = False
    metadata: tuple[tuple[str, str], ...] = ()
    live: LiveAddress | None = None


def add_recording_arguments(parser: argparse.ArgumentParser) -> None:
    """The recording flags of ``hilbench run`` (Zenoh endpoints included)."""
    add_zenoh_arguments(parser)
    g = parser.add_argument_group("recording")
    g.add_argument("--recording", type=Path, metavar="FILE",
                   help="where the recorder writes (default: OUT/recording.mcap)")
    g.add_argument("--no-recorder", action="store_true",
                   help="start no recorder: only publish, for a `hilbench record` elsewhere "
                   "(--connect / --listen say where)")
    g.add_argument("--no-telemetry", action="store_true",
                   help="publish nothing and record nothing (metrics.json and run.png only)")
    g.add_argument("--flush-ms", type=number(gt=0, unit=" ms"), default=100.0,
                   help="the recorder's flush interval (default: %(default)s)")
    g.add_argument("--telemetry-batch", type=integer(ge=1), default=64,
                   help="cycles per telemetry put (default: %(default)s)")
    g.add_argument("--telemetry-queue", type=integer(ge=1), default=256,
                   help="batches the publishers may queue before dropping (default: %(default)s)")
    g.add_argument("--allow-loss", action="store_true",
                   help="accept a recording with lost or refused telemetry samples (default: "
                   "such a run is not valid, exit code 3)")


def recording_plan_from_args(args: argparse.Namespace) -> RecordingPlan:
    """The :class:`RecordingPlan` of the flags."""
    if args.flush_ms <= 0 or args.telemetry_batch < 1 or args.telemetry_queue < 1:
        raise ConfigError("--flush-ms, --telemetry-batch and --telemetry-queue must be positive")
    return RecordingPlan(
        telemetry=not args.no_telemetry, recorder=not args.no_recorder,
        path=args.recording.resolve() if args.recording else None,
        net=telemetry_from_args(args), flush_interval_s=args.flush_ms / 1000.0,
        batch_cycles=args.telemetry_batch, queue_batches=args.telemetry_queue,
        allow_loss=args.allow_loss)


@dataclass
class RecorderOutcome:
    """What the recorder reported: its stats, or why there is no complete recording."""

    path: Path | None = None
    stats: dict[str, Any] | None = None
    error: str | None = None


def _child_env() -> dict[str, str]:
    # This checkout; the children die with this process; their embedded buses
    # use the run's broker or none (a broker of their own would hide its death).
    from bench.embedded_bus.framing import ENV_AUTOSTART

    return {**child_env(), ENV_AUTOSTART: "0"}


def _drive_args(s: Scenario, bus: BusConfig, record: Path, telemetry: list[str]) -> list[str]:
    return [sys.executable, "-m", "drive_emulator", *bus.to_args(), "--node", str(s.node_id),
            "--load", str(s.load_kg), "--dead-time-us", str(s.dead_time_us),
            "--substeps", str(s.substeps), "--coulomb-nm", str(s.coulomb_nm),
            "--ts-us", str(s.ts_us), "--clock", s.clock, "--record", str(record),
            "--parent-pid", str(os.getpid()), *s.plant_args(), *s.rt_args(s.rt_drive_cpu),
            *_fault_args(s), *telemetry]


def _fault_args(s: Scenario) -> list[str]:
    """The faults for a child: each process picks its own side's."""
    if not s.faults:
        return []
    return ["--seed", str(s.seed), *(a for f in s.faults for a in ("--fault", f))]


def _controller_args(s: Scenario, bus: BusConfig, record: Path,
                     telemetry: list[str]) -> list[str]:
    law = ["--controller", s.controller_file] if s.controller_file else ["--law", s.law]
    return [sys.executable, "-m", "bench.controller", *bus.to_args(), "--node", str(s.node_id),
            *law, "--ff-load", str(s.ff_load_kg), "--duration", str(s.duration_s),
            "--amplitude-deg", str(s.amplitude_deg), "--move-start", str(s.move_start_s),
            "--move-time", str(s.move_time_s),
            *(["--reference", s.reference] if s.reference else []), "--clock", s.clock,
            "--ts-us", str(s.ts_us),
            "--record", str(record), "--rt-spin-us", str(s.rt_spin_us),
            *s.rt_args(s.rt_master_cpu), *_fault_args(s), *_heartbeat_args(s),
            *(["--on-reboot", s.on_reboot] if s.on_reboot != "stop" else []), *telemetry]


def _heartbeat_args(s: Scenario) -> list[str]:
    """The master's heartbeat and the drive's consumer of it (none by default)."""
    if not s.master_heartbeat_ms:
        return []
    return ["--heartbeat-ms", str(s.master_heartbeat_ms),
            "--consumer-ms", str(s.heartbeat_consumer_ms)]


class _Recorder:
    """The run's ``hilbench record`` process: started before the children, stopped after.

    With ``wait`` the constructor returns once the recorder is subscribed; without,
    at once (the children then start while the recorder does: their publishers wait
    for it before their first put, and keep what the loop gives them meanwhile), and
    :meth:`wait_ready` waits later."""

    def __init__(self, s: Any, bus: BusConfig, plan: RecordingPlan, out_dir: Path,
                 run_name: str, env: dict[str, str], log: LogTee,
                 sources: tuple[str, ...] | None = None, wait: bool = True) -> None:
        self.path = plan.path or out_dir / "recording.mcap"
        self.log = log
        # A socket of its own in the private runtime directory: parallel runs
        # (sweeps, campaigns) never meet, and other users cannot reach it.
        self.endpoint = local_endpoint(f"run{os.getpid()}-{secrets.token_hex(4)}")
        self.stats_path = out_dir / "recorder.json"
        ready = out_dir / ".recorder-ready"
        for stale in (ready, self.stats_path):
            stale.unlink(missing_ok=True)
        args = [sys.executable, "-m", "bench.commands.record", "--out", str(self.path),
                "--key", f"hilbench/{run_name}/**", "--listen", self.endpoint,
                "--flush-ms", str(plan.flush_interval_s * 1000), "--stats", str(self.stats_path),
                "--ready-file", str(ready), "--parent-pid", str(os.getpid()), "--quiet",
                *(w for src in (sources or (f"drive{s.node_id}", "controller", "bus"))
                  for w in ("--source", src)),
                "--metadata", "scenario=" + json.dumps(asdict(s)),
                "--metadata", "run=" + json.dumps({"name": run_name, "out_dir": str(out_dir)}),
                *(w for name, value in plan.metadata for w in ("--metadata", f"{name}={value}"))]
        if plan.net.zenoh_config is not None:
            args += ["--zenoh-config", str(plan.net.zenoh_config)]
        if plan.live is not None:
            args += ["--live", "--live-host", plan.live.host, "--live-port", str(plan.live.port),
                     *(["--live-allow-others"] if plan.live.allow_others else [])]
        self.proc = log.start(args, env)
        self._ready_path = ready
        self._deadline = time.monotonic() + 30.0 * timing_slack()
        self.ready = False
        if wait:
            self.wait_ready()

    def wait_ready(self) -> bool:
        """Wait (bounded) until the recorder is subscribed, or has exited; True if it is."""
        ready = self._ready_path
        while (not self.ready and not ready.exists() and self.proc.poll() is None
               and time.monotonic() < self._deadline):
            time.sleep(0.01)
        self.ready = self.ready or ready.exists()
        ready.unlink(missing_ok=True)
        return self.ready

    def stop(self) -> RecorderOutcome:
        """Let the recorder write what is in flight and its summary; report."""
        proc = self.proc
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=40.0 * timing_slack())
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                return RecorderOutcome(self.path, None, "recorder did not stop; killed")
        stats = None
        with contextlib.suppress(OSError, ValueError):
            stats = json.loads(self.stats_path.read_text())
        if proc.returncode == 0:
            return RecorderOutcome(self.path, stats, None)
        why = (stats or {}).get("error") or self.log.reason(3)
        if proc.returncode < 0:
            why = (f"recorder killed by {signal.Signals(-proc.returncode).name} during the run; "
                   f"{self.path} is truncated (hilbench inspect --recover {self.path})")
        elif self.path.exists():
            why += f"; what was written is recoverable: hilbench inspect --recover {self.path}"
        return RecorderOutcome(self.path, stats, f"recording failed: {why}")


@contextlib.contextmanager
def _tees(paths: dict[str, Path]) -> Iterator[dict[str, LogTee]]:
    tees = {name: LogTee(path) for name, path in paths.items()}
    try:
        yield tees
    finally:
        for tee in tees.values():
            tee.close()


@contextlib.contextmanager
def _processes() -> Iterator[list[subprocess.Popen[bytes]]]:
    procs: list[subprocess.Popen[bytes]] = []
    try:
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for p in procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _write_output(path: Path, write: Any) -> None:
    """Write one of the run's outputs through a temporary file: on a full disk the
    output is absent rather than half written, and the error names the file."""
    try:
        write_whole(path, write)
    except OSError as err:
        raise RunError(f"cannot write {path}: {err.strerror or err}") from err


@dataclass
class _RunTelemetry:
    """What a run's telemetry set-up started: its recorder, the tap on its bus, and the
    flags that make the children publish."""

    recorder: _Recorder | None = None
    tap: RunTap | None = None
    args: list[str] = field(default_factory=list)


def _start_telemetry(s: Any, bus: BusConfig, plan: RecordingPlan | None, out_dir: Path,
                     run_name: str, env: dict[str, str], tees: dict[str, LogTee],
                     procs: list[subprocess.Popen[bytes]], stack: contextlib.ExitStack,
                     sources: tuple[str, ...] | None = None,
                     parallel: bool = False) -> _RunTelemetry:
    """The recorder (if the plan has one) and the tap on the bus, started before the
    drive boots; the tap closes with ``stack``, so the caller's order of exits decides
    whether it takes the last frames (after the processes stop) or ends its streams first
    (before). ``parallel``: do not wait for the recorder to subscribe (the caller starts
    the children meanwhile and calls its ``wait_ready``); every publisher waits for it
    before its first put."""
    if plan is None or not plan.telemetry:
        return _RunTelemetry()
    connect = list(plan.net.connect)
    recorder = None
    if plan.recorder:
        recorder = _Recorder(s, bus, plan, out_dir, run_name, env, tees["recorder"],
                             sources=sources, wait=not parallel)
        procs.append(recorder.proc)
        connect.insert(0, recorder.endpoint)
    # Wait for a subscriber when one is expected: the local recorder, or wherever
    # --connect points (a remote recorder, a router). Without any endpoint the children
    # use the default (the private zenoh-telemetry.sock of a standalone `hilbench record`).
    expected = ((recorder is not None and (parallel or recorder.ready))
                or bool(plan.net.connect))
    net = TelemetryConfig(plan.net.mode, tuple(connect), plan.net.listen, plan.net.zenoh_config)
    options = PublishOptions(run_name, plan.batch_cycles, plan.queue_batches,
                             10.0 if expected else 0.0)
    # The bus channel is the bus: a listening client, on before the drive boots.
    tap = RunTap(bus, net, options, s.ts_us * 1e-6)
    stack.callback(tap.close)
    return _RunTelemetry(recorder, tap, [*net.to_args(), *options.to_args()])


def _with_recording_error(err: RunError, recorder: _Recorder | None) -> RunError:
    """A failed run's error, with what became of its recording (stopping the recorder):
    on a full disk the recording is the first to know. ``err`` itself when there is
    nothing to add."""
    if recorder is None:
        return err
    rec = recorder.stop()
    if rec.error is None:
        return err
    return RunError(f"{err}; {rec.error}")


def execute(s: Scenario, bus: BusConfig, out_dir: Path, timeout_s: float | None = None,
            recording: RecordingPlan | None = None, run_name: str | None = None,
            bus_gone: Callable[[], str | None] | None = None) -> RecorderOutcome:
    """Start the recorder, the drive and the controller; wait for the controller; stop the
    drive, then the recorder.

    A recorder that fails (cannot write, killed, disk full) never fails the run: the run
    goes on and the outcome says what happened to the recording.

    ``bus_gone`` says why the run's bus is gone (its broker exited), else None;
    the wait for the children checks it, so a dead broker ends the run at once
    with its own name, whatever the children make of it.

    Raises
    ------
    RunError
        If the drive or the controller fails, the bus goes, or the run times out.
    """
    plan = recording or RecordingPlan()
    run_name = safe_chunk(run_name or out_dir.name)
    out_dir.mkdir(parents=True, exist_ok=True)
    env = _child_env()
    timeout = (timeout_s if timeout_s is not None
               else (120.0 + 200.0 * s.duration_s) * timing_slack())
    logs = {name: out_dir / f"{name}.log" for name in ("drive", "controller", "recorder")}
    # The tees close after the processes stopped, with their last lines read.
    # Exit order: the processes are stopped first, then the tap takes the last frames.
    with _tees(logs) as tees, contextlib.ExitStack() as stack, _processes() as procs:
        # The recorder is subscribed before the drive and the controller start. Started
        # beside them, on a slow machine (the vcan VM tier) their publishers' wait for
        # it ran out before it subscribed, and the run's stop then waited on it.
        started = _start_telemetry(s, bus, plan, out_dir, run_name, env, tees, procs, stack)
        recorder, tap, telemetry = started.recorder, started.tap, started.args
        drive = tees["drive"].start(_drive_args(s, bus, out_dir / DRIVE_RECORD, telemetry),
                                    env)
        procs.append(drive)
        ctrl_telemetry = [*telemetry, "--frames-as", "controller"] if tap else telemetry
        ctrl = tees["controller"].start(
            _controller_args(s, bus, out_dir / CONTROLLER_RECORD, ctrl_telemetry), env)
        procs.append(ctrl)
        _arm_bus_faults(s, bus, {"drive": drive.pid, "master": ctrl.pid})
        if recorder is not None:
            recorder.wait_ready()
        try:
            _wait_for(drive, ctrl, tees, timeout, bus_gone, tolerate=_expected_stops(s))
            if tap is not None:
                tap.close()  # after the drive's last frame, before the recorder stops
        except RunError as err:
            wrapped = _with_recording_error(err, recorder)
            if wrapped is err:
                raise
            raise wrapped from err
        return recorder.stop() if recorder is not None else RecorderOutcome()


def _expected_stops(s: Scenario) -> frozenset[int]:
    """Controller exit codes that a fault schedule may cause as a reaction: 1 (the
    master stopped the run safely), 4 (its bus failed), -9 (killed by master-die)."""
    if not s.faults:
        return frozenset()
    from bench.faults.spec import parse_all

    kinds = {f.kind for f in parse_all(s.faults)}
    return frozenset({1, 4} | ({-signal.SIGKILL} if "master-die" in kinds else set()))


def _arm_bus_faults(s: Scenario, bus: BusConfig, pids: dict[str, int]) -> None:
    """Give the broker the run's bus faults (before the master's first SYNC: the
    children are still starting up)."""
    from bench.faults.bus_side import fault_config, has_bus_faults
    from bench.faults.spec import parse_all

    specs = parse_all(s.faults)
    if not has_bus_faults(specs) or bus.interface != "hilbench":
        return
    from bench.embedded_bus.control import set_faults

    set_faults(bus.channel, fault_config(specs, s.ts_us * 1e-6, s.seed, pids))


class ControllerDied(RunError):
    """The controller was killed as a fault schedule asked (master-die)."""


def _wait_for(drive: subprocess.Popen[bytes], ctrl: subprocess.Popen[bytes],
              tees: dict[str, LogTee], timeout: float,
              bus_gone: Callable[[], str | None] | None = None,
              tolerate: frozenset[int] = frozenset()) -> None:
    """Wait for the controller to end its run, then stop the drive; raise if either
    fails or the bus goes (``bus_gone``, see :func:`execute`).

    Controller exit codes in ``tolerate`` are fault reactions, judged later."""
    deadline = time.monotonic() + timeout
    while ctrl.poll() is None:
        gone = bus_gone() if bus_gone is not None else None
        if gone is not None:
            raise RunError(gone)
        if drive.poll() is not None:
            raise RunError(f"drive emulator exited early with code {drive.returncode}: "
                           f"{tees['drive'].reason()}")
        if time.monotonic() > deadline:
            raise RunError(f"run did not finish within {timeout:.0f} s")
        time.sleep(0.02)
    if ctrl.returncode != 0 and ctrl.returncode not in tolerate:
        raise RunError(f"controller exited with code {ctrl.returncode}: "
                       f"{tees['controller'].reason()}")
    died = ctrl.returncode < 0
    drive.send_signal(signal.SIGTERM)
    try:
        drive.wait(timeout=15.0 * timing_slack())
    except subprocess.TimeoutExpired as err:
        raise RunError("drive emulator did not stop on SIGTERM") from err
    if drive.returncode != 0:
        raise RunError(f"drive emulator exited with code {drive.returncode}: "
                       f"{tees['drive'].reason()}")
    if died:
        raise ControllerDied(f"controller killed by "
                             f"{signal.Signals(-ctrl.returncode).name} (fault master-die); "
                             f"the drive stopped cleanly on SIGTERM")


def _load_record(path: Path, who: str) -> Record:
    try:
        return load_record(path)
    except FileNotFoundError as err:
        raise PeerLostError(f"{who} wrote no record ({path})") from err


#: Frames handled at once by :func:`bus_load` (bounds its memory on long runs).
_LOAD_CHUNK = 1 << 16


def bus_load(ctrl: Mapping[str, np.ndarray], bus: BusConfig, ts_s: float) -> dict[str, Any]:
    """Bus load per cycle from the frames the master saw and sent.

    Every frame on the bus passes the master (it receives all others' and logs
    its own), so its log gives each cycle's frames; their wire time comes from
    the embedded bus's frame model (bit stuffing included), computed once per
    distinct frame of each chunk of the log.
    """
    from bench.embedded_bus.wire import frame_bits

    cycles = ctrl["frame_cycle"]
    if len(cycles) == 0:
        return {"cycles": 0}
    n_cycles = int(np.max(cycles)) + 1
    per_cycle_s = np.zeros(n_cycles)
    frames_per_cycle = np.zeros(n_cycles, dtype=np.int64)
    cache: dict[tuple[int, int], float] = {}
    for lo in range(0, len(cycles), _LOAD_CHUNK):
        hi = lo + _LOAD_CHUNK
        c = np.asarray(cycles[lo:hi])
        # A frame is (COB-ID, length, 8 payload bytes): two 64-bit keys, grouped by sort.
        head = (np.asarray(ctrl["frame_id"][lo:hi], dtype=np.uint64) << np.uint64(8)) \
            | np.asarray(ctrl["frame_len"][lo:hi], dtype=np.uint64)
        body = np.ascontiguousarray(ctrl["frame_data"][lo:hi], dtype=np.uint8) \
            .view("<u8").ravel()
        order = np.lexsort((body, head))
        h, b = head[order], body[order]
        new = np.ones(len(order), dtype=bool)
        new[1:] = (h[1:] != h[:-1]) | (b[1:] != b[:-1])
        group = np.cumsum(new) - 1
        seconds = np.empty(int(new.sum()))
        for g, (hk, bk) in enumerate(zip(h[new].tolist(), b[new].tolist(), strict=True)):
            hit = cache.get((hk, bk))
            if hit is None:
                n = hk & 0xFF
                data = int(bk).to_bytes(8, "little")[:n]
                hit = cache[(hk, bk)] = frame_bits(hk >> 8, data, fd=bus.fd, brs=bus.fd) \
                    .duration_s(bus.bitrate, bus.data_bitrate)
            seconds[g] = hit
        if len(cache) > 1 << 16:
            cache.clear()
        per_frame = np.empty(len(order))
        per_frame[order] = seconds[group]
        per_cycle_s += np.bincount(c, weights=per_frame, minlength=n_cycles)
        frames_per_cycle += np.bincount(c, minlength=n_cycles)
    load = per_cycle_s / ts_s
    first = int(ctrl["enable_cycle"]) if "enable_cycle" in ctrl else 0
    steady = load[max(first, 1):]
    return {
        "bitrate": bus.bitrate,
        "fd": bus.fd,
        "data_bitrate": bus.data_bitrate if bus.fd else None,
        "mean_pct": float(100 * steady.mean()) if len(steady) else 0.0,
        "max_pct": float(100 * steady.max()) if len(steady) else 0.0,
        "overloaded_cycles": int(np.count_nonzero(steady > 1.0)),
        "cycles_counted": len(steady),
        "frames_per_cycle": float(frames_per_cycle[max(first, 1):].mean()) if len(steady)
        else 0.0,
    }


def bus_load_of_recording(path: Path, bus: BusConfig, ts_s: float, first_cycle: int
                          ) -> dict[str, Any]:
    """:func:`bus_load` from the bus tap's ``bus/frames`` in a recording: whoever the
    master was, the tap saw every frame (cycle k opens with SYNC k).

    ``first_cycle`` is the SYNC at which the drive enabled (the steady load counts
    from there, as a built-in run's does). An empty dict when the recording has no
    ``bus/frames`` (no telemetry, or a recording that is not complete).
    """
    from bench.recording import RecordingError, read_columns

    try:
        frames = read_columns(path, "bus/frames")
    except (RecordingError, OSError):
        return {}
    frames = frames[~frames["is_error_frame"]]
    return bus_load({"frame_cycle": frames["cycle"], "frame_id": frames["id"],
                     "frame_len": frames["dlc"], "frame_data": frames["data"][:, :8],
                     "enable_cycle": np.asarray(first_cycle)}, bus, ts_s)


def collect(s: Scenario, bus: BusConfig, out_dir: Path, run_name: str,
            recording: RecorderOutcome | None = None,
            allow_loss: bool = False,
            max_late_fraction: float = MAX_LATE_FRACTION,
            bus_faults: dict[str, int] | None = None) -> dict[str, Any]:
    """Turn the processes' records into metrics.json and run.png.

    A cycle is late when the master got no samples for it (``late_cycles``) or
    the drive no command before its SYNC (``missing_rpdo_cycles``); the larger
    of the two, as a share of the cycles, above ``max_late_fraction`` makes the
    verdict ``late_cycles`` (not valid). ``sync_period`` is the deviation of the
    SYNC period from Ts as the drive saw it on arrival (real time).

    The recording itself was written live by the recorder; its per-stream counts
    and gaps (or why it failed) go into the metrics under ``telemetry``. Lost or
    refused samples make the verdict ``telemetry_incomplete`` (not valid) unless
    ``allow_loss``, which turns it into a note.

    With faults, their expected reactions go under ``fault_reactions``
    (:mod:`bench.faults.reactions`); a failed one adds ``fault_reaction`` to the
    verdict. A master that stopped the run is ``controller_stopped`` (not
    valid) unless a passed reaction expected that stop (then a note).
    """
    t0 = time.perf_counter()
    drive: Mapping[str, np.ndarray] = _load_record(out_dir / DRIVE_RECORD, "drive emulator")
    ctrl: Mapping[str, np.ndarray] = _load_record(out_dir / CONTROLLER_RECORD, "controller")
    meta = json.loads(str(ctrl["meta_json"]))
    ts_s = s.ts_us * 1e-6
    enable = int(ctrl["enable_cycle"])
    t = ctrl["time_s"]
    n = len(t)
    # A drive that missed SYNCs (bus-off, SYNC lost) handled fewer cycles than the master
    # ran: the metrics cover the cycles both have.
    n = max(0, min(n, len(drive["time_s"]) - enable + 1))
    if n < 2:
        why = (meta.get("stop") or {}).get("message", "no control cycles")
        raise RunError(f"the controller stopped before the run began: {why}")
    full_ctrl = ctrl  # the master's whole timeline, for the fault reactions
    if n < len(t):
        ctrl = {k: (v[:n] if k in _PER_CYCLE else v) for k, v in ctrl.items()}
        t = ctrl["time_s"]
    # Controller sample k is the drive's sample of SYNC enable + k (record index - 1).
    idx = slice(enable - 1, enable - 1 + n)  # a view of the mapped column, not a copy
    if len(drive["time_s"]) < enable - 1 + n:
        raise PeerLostError(f"the drive's record ends before the controller's "
                            f"({len(drive['time_s'])} SYNCs for {enable - 1 + n})")
    arm_true_deg = np.degrees(drive["theta_a"][idx])
    arm_meas_deg = ctrl["arm_counts"] * 360.0 / 2**20
    ref = ctrl["ref_deg"]
    applied = drive["tau_applied_nm"][idx]
    profile = s.profile()
    m = move_metrics(t, arm_meas_deg, ref, ctrl["tau_cmd_nm"], profile.start_s,
                     move_end_s=profile.end_s, torque_limit_nm=PEAK_TORQUE_NM,
                     applied_torque_nm=applied)
    closed_loop = s.controller_file is not None or s.law != "chirp"
    beyond_true = float(np.max(arm_true_deg - ref[-1])) if m.overshoot_deg is not None else None
    stats = json.loads(str(drive["stats_json"]))
    load = bus_load(ctrl, bus, ts_s)
    late = int(meta.get("late_cycles", 0))
    missing = int(stats.get("rpdo_missed", 0))
    judged_missing = missing
    if s.faults and s.clock == "lockstep":
        # Cycles an injected fault cost (lost TPDOs at the master, missing RPDOs at the
        # drive: in lockstep nothing else loses them) are the fault's, judged by its
        # reactions.
        # The cycle in which the drive's boot-up came (a reboot) is the fault's too.
        late -= min(late, int(meta.get("lost_cycles", 0))
                    + (meta.get("rebooted_cycle") is not None))
        judged_missing = 0
    metrics: dict[str, Any] = {
        "scenario": asdict(s),
        "bus": asdict(bus),
        "verdict": verdict(m, closed_loop, late_fraction=max(late, judged_missing) / max(1, n),
                           max_late_fraction=max_late_fraction),
        **m.to_dict(),
        "overshoot_true_deg": None if beyond_true is None else max(0.0, beyond_true),
        "peak_torque_applied_nm": float(np.max(np.abs(applied))),
        "cycles": n,
        "enable_cycle": enable,
        "late_cycles": late,
        "stale_frames": int(meta.get("stale_frames", 0)),
        "held_cycles": int(meta.get("held_cycles", 0)),
        "max_late_fraction": max_late_fraction,
        "loop_wall_s": float(ctrl["loop_wall_s"]),
        "sim_per_wall": float(n * ts_s / float(ctrl["loop_wall_s"]) if ctrl["loop_wall_s"] else 0),
        "loop_timing": {**meta.get("loop_timing", {}),
                        "drive_scheduling": stats.get("scheduling") or None},
        "drive_cpu": _drive_cpu(drive),
        "missing_rpdo_cycles": missing,
        "sync_period": stats.get("sync_period", {}) if s.clock == "realtime" else {},
        "malformed_frames": int(sum(v for k, v in stats.items() if k.startswith("malformed"))),
        "emergencies": ctrl["emergencies"].tolist(),
        "bus_load": load,
        "telemetry": _telemetry_metrics(recording, meta.get("telemetry")),
    }
    _judge_telemetry(metrics["verdict"], metrics["telemetry"], allow_loss)
    # Peak resident memory of each process (MiB): flat however long the run.
    metrics["peak_rss_mib"] = {"drive": stats.get("peak_rss_mib"),
                               "controller": meta.get("peak_rss_mib"),
                               "runner": peak_rss_mib()}
    # What the end of the run cost beyond the loop (s): the last rows of each record,
    # and these metrics (run.png follows).
    metrics["save_s"] = {"drive": stats.get("save_s"), "controller": meta.get("save_s"),
                         "metrics": time.perf_counter() - t0}

    if s.faults or meta.get("stop"):
        _judge_faults(s, metrics, drive, full_ctrl, meta, stats, bus_faults or {})
    if load.get("overloaded_cycles"):
        kind = f"CAN FD {bus.bitrate}/{bus.data_bitrate}" if bus.fd else f"CAN {bus.bitrate}"
        need_us = load["max_pct"] * s.ts_us / 100.0
        fix = ("a higher data bit rate, fewer frames per cycle (PDO remapping)" if bus.fd
               else "CAN FD (--fd), a higher bit rate")
        metrics["warnings"] = [
            f"bus overloaded: {load['overloaded_cycles']} of {load['cycles_counted']} cycles (from "
            f"enable to shutdown) carry more frames than fit "
            f"into Ts = {s.ts_us:g} us on {kind} bit/s (up to {need_us:.0f} us of wire time per "
            f"cycle); lockstep is unaffected, but real hardware would need {fix} or a longer "
            f"cycle"]
    text = json.dumps(metrics, indent=2)
    _write_output(out_dir / "metrics.json", lambda tmp: tmp.write_text(text))
    title = (f"{meta['controller']['name']}, {s.load_kg:g} kg load, "
             + (f"{s.amplitude_deg:g} deg S-curve" if s.reference is None
                else f"reference {s.reference}"))
    # A long run is drawn from each pixel column's extremes: no peak is lost and
    # matplotlib never holds millions of points.
    k = envelope(n, [arm_meas_deg, ctrl["tau_cmd_nm"], applied])
    from bench.plots import plot_run  # matplotlib: once the run is over, not to start one

    _write_output(out_dir / "run.png", lambda tmp: plot_run(
        tmp, t[k], arm_meas_deg[k], ref[k], ctrl["tau_cmd_nm"][k], applied[k], title))
    return metrics


def envelope(n: int, series: list[np.ndarray], buckets: int = 4000) -> np.ndarray:
    """Indices of at most ``4 * buckets * len(series)`` samples of ``n`` that keep, in
    each of ``buckets`` spans, the first, last, smallest and largest sample of every
    series (all indices when ``n`` is small)."""
    if n <= 4 * buckets:
        return np.arange(n)
    edges = np.linspace(0, n, buckets + 1).astype(np.int64)
    keep = [edges[:-1], edges[1:] - 1]
    for y in series:
        y = np.asarray(y[:n])
        for agg in (np.minimum, np.maximum):
            # Index of each span's extreme: reduceat gives the value, a match its place.
            ext = agg.reduceat(y, edges[:-1])
            hit = np.flatnonzero(y == np.repeat(ext, np.diff(edges)))
            span = np.searchsorted(edges, hit, side="right") - 1
            first = np.unique(span, return_index=True)[1]
            keep.append(hit[first])
    return np.unique(np.concatenate(keep))


#: Reactions that expect the master to stop the run.
_STOP_REACTIONS = frozenset({"master_stops_safely", "master_detects_reboot",
                             "master_reports_bus_off", "drive_faults_on_lost_heartbeat",
                             "master_reports_disabled"})


#: The controller record's per-cycle arrays (cut to the cycles the drive handled).
_PER_CYCLE = frozenset({"time_s", "ref_deg", "ref_ff_deg", "motor_counts", "arm_counts",
                        "w_m_rad_s", "tau_cmd_nm", "tau_actual_nm", "statusword", "late"})


def _judge_faults(s: Scenario, metrics: dict[str, Any], drive: Mapping[str, np.ndarray],
                  ctrl: Mapping[str, np.ndarray], meta: dict[str, Any], stats: dict[str, Any],
                  bus_faults: dict[str, int]) -> None:
    """``fault_reactions``, the master's stop and their verdict (see :func:`collect`)."""
    from bench.controller.master import load_process_data
    from bench.faults.reactions import RunFacts, judge
    from bench.faults.spec import parse_all

    v = metrics["verdict"]
    stop = meta.get("stop")
    exit_code = int(meta.get("exit_code", 0))
    facts = RunFacts(ts_s=s.ts_us * 1e-6, seed=s.seed, node_id=s.node_id, drive=drive,
                     ctrl=ctrl, meta={**meta, "clock": s.clock,
                                      "dead_time_s": s.dead_time_us * 1e-6,
                                      "heartbeat_consumer_ms": s.master_heartbeat_ms and (
                                          s.heartbeat_consumer_ms
                                          or 3 * s.master_heartbeat_ms)},
                     drive_stats=stats, bus_faults=bus_faults, controller_exit=exit_code,
                     tpdo2_every=load_process_data(s.node_id).tpdo2_every)
    reactions = judge(parse_all(s.faults), facts, metrics)
    metrics["fault_reactions"] = reactions
    metrics["lost_cycles"] = int(meta.get("lost_cycles", 0))
    metrics["controller_stop"] = stop
    metrics["bus_faults"] = bus_faults
    failed = [r for r in reactions if not r["passed"]]
    if failed:
        v["reasons"].append("fault_reaction")
        v["explanations"]["fault_reaction"] = "expected reaction did not happen: " + "; ".join(
            f"{r['name']} ({r['fault']}: measured {r['measured']}, limit {r['limit']})"
            for r in failed)
    if stop:
        expected = any(r["passed"] and r["name"] in _STOP_REACTIONS for r in reactions)
        (v["notes"] if expected else v["reasons"]).append("controller_stopped")
        v["explanations"]["controller_stopped"] = (
            f"the master stopped the run at SYNC {stop.get('cycle')}: {stop.get('message')}"
            + (" (the expected reaction to the fault; the metrics cover the cycles before)"
               if expected else ""))
    v["valid"] = not v["reasons"]


def _judge_telemetry(v: dict[str, Any], telemetry: dict[str, Any], allow_loss: bool) -> None:
    """Add ``telemetry_incomplete`` to the verdict ``v`` when samples were lost or refused."""
    lost = int(telemetry.get("lost_samples") or 0)
    refused = int(telemetry.get("refused_samples") or 0)
    refused_packets = sum((telemetry.get("refused") or {}).values())
    if not (lost or refused or refused_packets):
        return
    parts = [f"{lost} samples lost"] if lost else []
    if refused or refused_packets:
        parts.append(f"{refused_packets} packets ({refused} samples) refused")
    v["explanations"]["telemetry_incomplete"] = (
        "the recording is incomplete: " + ", ".join(parts)
        + (" (accepted with --allow-loss)" if allow_loss else " (--allow-loss accepts it)"))
    (v["notes"] if allow_loss else v["reasons"]).append("telemetry_incomplete")
    v["valid"] = not v["reasons"]


def _drive_cpu(drive: Mapping[str, np.ndarray]) -> dict[str, float]:
    """CPU per SYNC (us) of the drive's serve loop thread and of its whole process."""
    cpu = json.loads(str(drive["stats_json"])).get("serve_cpu", {})
    n = len(drive["time_s"])
    if not n:
        return {}
    return {f"{k.removesuffix('_s')}_us": 1e6 * v / n for k, v in cpu.items()}


def _telemetry_metrics(outcome: RecorderOutcome | None,
                       controller: dict[str, Any] | None) -> dict[str, Any]:
    """The recording's part of metrics.json: per-stream counts and gaps, or the failure."""
    out: dict[str, Any] = {"recording": None, "error": None}
    if outcome is not None:
        out["recording"] = str(outcome.path) if outcome.path else None
        out["error"] = outcome.error
        if outcome.stats:
            out.update({k: outcome.stats[k] for k in ("lost_samples", "gaps", "refused",
                                                      "refused_samples", "streams")
                        if k in outcome.stats})
    if controller:
        out["controller_publisher"] = controller
    return out


def execute_external(s: Scenario, bus: BusConfig, out_dir: Path, ext: ExternalMaster,
                     timeout_s: float | None = None, recording: RecordingPlan | None = None,
                     run_name: str | None = None) -> tuple[RecorderOutcome, MasterOutcome]:
    """Start the recorder and the drive, then the user's program (or wait for a master
    started elsewhere); the drive ends the run on its own clock (:mod:`bench.external`).

    Writes the scenario's reference to ``OUT/reference.csv`` first. A program that cannot
    start raises :class:`~protocols.errors.ConfigError` (exit code 2) with everything
    stopped; every other end of the program is an outcome for the verdict.
    """
    from bench import external
    from bench.scoring import Reference

    plan = recording or RecordingPlan()
    run_name = safe_chunk(run_name or out_dir.name)
    out_dir.mkdir(parents=True, exist_ok=True)
    ts_s = s.ts_us * 1e-6
    ref_path = out_dir / "reference.csv"
    shape = (parse_reference(s.reference) if s.reference
             else SCurve(s.amplitude_deg, s.move_start_s, s.move_time_s))
    ref = Reference.s_curve(shape, s.duration_s, ts_s)
    _write_output(ref_path, ref.write_csv)
    env = _child_env()
    timeout = (ext.timeout_s if ext.timeout_s is not None
               else ext.start_timeout_s + 60.0 + 200.0 * s.duration_s)
    logs = {name: out_dir / f"{name}.log" for name in ("drive", "controller", "recorder")}
    # The tap (in the stack) closes before the processes are stopped: on Ctrl-C its
    # streams end at once and the recorder need not wait for them to go quiet.
    with _tees(logs) as tees, _processes() as procs, contextlib.ExitStack() as stack:
        # The master is not the bench's: the tap is the only bus channel there is.
        started = _start_telemetry(s, bus, plan, out_dir, run_name, env, tees, procs, stack)
        recorder, tap, telemetry = started.recorder, started.tap, started.args
        drive_args = [*_drive_args(s, bus, out_dir / DRIVE_RECORD, telemetry),
                      "--run-for", str(s.duration_s),
                      "--idle-timeout", str(ext.stall_timeout_s),
                      "--start-timeout", str(ext.start_timeout_s)]
        ready = out_dir / ".drive-ready"
        ready.unlink(missing_ok=True)
        drive = tees["drive"].start([*drive_args, "--ready-file", str(ready)], env)
        procs.append(drive)
        program = None
        # The program starts once the drive is on the bus (its boot-up sent), so that
        # nothing it sends first is lost.
        deadline = time.monotonic() + 30.0 * timing_slack()
        while not ready.exists() and drive.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        ready.unlink(missing_ok=True)
        if ext.command is None:
            print(f"waiting up to {ext.start_timeout_s:g} s for a master on {bus.interface} "
                  f"channel {bus.channel} (node {s.node_id}); the reference is {ref_path}",
                  flush=True)
        elif drive.poll() is None:
            values = external.settings(bus, s.node_id, ref_path, s.duration_s, s.ts_us,
                                       s.clock, out_dir)
            # The program is no process of the bench: it gets the user's environment
            # (not this checkout on PYTHONPATH) plus the run's settings.
            program = external.start(external.argv(ext.command, values),
                                     external.environment(dict(os.environ), values),
                                     tees["controller"])
        try:
            master = external.supervise(drive, program, timeout, tees["controller"],
                                        tees["drive"])
        finally:
            if program is not None and program.poll() is None:
                external.stop_group(program)
        if tap is not None:
            tap.close()  # after the drive's last frame, before the recorder stops
        return (recorder.stop() if recorder is not None else RecorderOutcome()), master


def collect_external(s: Scenario, bus: BusConfig, out_dir: Path, ext: ExternalMaster,
                     master: MasterOutcome, recording: RecorderOutcome | None = None,
                     allow_loss: bool = False,
                     max_late_fraction: float = MAX_LATE_FRACTION) -> dict[str, Any]:
    """metrics.json and run.png of a run with an external master, from the drive alone.

    Beyond the verdict of a built-in run, the controller under test fails
    (``verdict["failed"]``, exit code 1) with the reason: ``no_master``,
    ``never_operational``, ``never_enabled``, ``left_enabled``, ``controller_exited``,
    ``controller_stalled``, ``controller_timeout``, ``bus_flood``, ``malformed_frames``,
    ``drive_failed``.
    """
    from bench.scoring import (
        MAX_FLOOD_FRACTION,
        Reference,
        enable_index,
        fail,
        score_drive,
        wire_metrics,
    )

    ts_s = s.ts_us * 1e-6
    ref = Reference.read_csv(out_dir / "reference.csv")
    try:
        drive = _load_record(out_dir / DRIVE_RECORD, "drive emulator")
    except PeerLostError as err:
        drive = None
        why = f"{err}; {master.detail}"
    if drive is not None:
        m, series = score_drive(drive, ref, s.move_start_s, PEAK_TORQUE_NM, s.duration_s)
        stats = json.loads(str(drive["stats_json"]))
        wire = wire_metrics(stats.get("wire") or {}, ts_s, bus.fd, bus.bitrate,
                            bus.data_bitrate)
    else:
        m, series, stats, wire = {"cycles": 0}, None, {}, {}
        m["verdict"] = {"valid": False, "reasons": [], "notes": [], "explanations": {}}
        fail(m["verdict"], "drive_failed", why)
    v = m["verdict"]
    cycles = int(m.get("cycles", 0))
    syncs = int(wire.get("syncs", 0))
    command = ext.command or "(--external: a master started elsewhere)"
    if master.ended == "drive_failed":
        fail(v, "drive_failed", master.detail)
    elif master.ended == "program_exited" and wire.get("stop") != "duration":
        fail(v, "controller_exited", f"the controller exited with code {master.exit_code} "
             f"after {syncs} SYNCs, {cycles} of {round(s.duration_s / ts_s) + 1} cycles "
             f"enabled: {master.detail}")
    elif master.exit_code not in (0, None):
        fail(v, "controller_exited", f"the controller exited with code {master.exit_code} "
             f"at the end of the run: {master.detail}")
    elif master.ended == "timeout":
        fail(v, "controller_timeout", f"the run did not end: {master.detail}")
    elif master.ended == "idle" and syncs == 0:
        fail(v, "no_master", f"no SYNC came within {ext.start_timeout_s:g} s "
             + (f"of starting {command!r}" if ext.command else "(--external-wait)"))
    elif master.ended == "idle":
        fail(v, "controller_stalled", f"the master stopped sending SYNC after {syncs} SYNCs "
             f"({cycles} cycles enabled): none for {ext.stall_timeout_s:g} s")
    if drive is not None and not stats.get("nmt_operational") and syncs:
        fail(v, "never_operational", "the master never started the drive with NMT "
             "(command 0x01 'start remote node' to node "
             f"{s.node_id}): no PDO was exchanged")
    if "never_enabled" in v["reasons"] and (
            "never_operational" in v["reasons"]
            or (syncs == 0 and "controller_exited" in v["reasons"])):
        # Not a second failure: the program never got that far.
        v["reasons"].remove("never_enabled")
        v["explanations"].pop("never_enabled")
    flood = int(wire.get("flood_cycles", 0))
    if flood > max(1, MAX_FLOOD_FRACTION * syncs):
        fail(v, "bus_flood", f"{flood} of {syncs} SYNC intervals carried more frames than one "
             f"cycle of {s.ts_us:g} us can on this bus (up to {wire['frames_per_cycle_max']} "
             f"frames, room for {wire['frames_per_cycle_capacity']})")
    malformed = {k: int(n) for k, n in stats.items()
                 if k.startswith("malformed") or k == "sdo_bad_length"}
    if sum(malformed.values()):
        fail(v, "malformed_frames", "the master sent malformed frames: " + ", ".join(
            f"{n} {k}" for k, n in malformed.items() if n))
    missing = int(stats.get("rpdo_missed", 0))
    if s.clock == "realtime" and cycles and missing / cycles > max_late_fraction:
        v["reasons"].append("late_cycles")
        v["explanations"]["late_cycles"] = (
            f"{100 * missing / cycles:.2f} % of the cycles had no command before their SYNC "
            f"(more than {100 * max_late_fraction:g} %; --max-late-pct)")
        v["valid"] = False
    enable = enable_index(drive["state"]) if drive is not None else None
    load: dict[str, Any] = {}
    if recording is not None and recording.path is not None and recording.path.exists() \
            and enable is not None:
        # Drive sample j answers SYNC j + 1, the tap's cycle j + 1.
        load = bus_load_of_recording(recording.path, bus, ts_s, enable + 1)
    metrics: dict[str, Any] = {
        "scenario": asdict(s),
        "bus": asdict(bus),
        **m,
        "master": {"kind": "external", "command": ext.command, **master.to_dict()},
        "enable_cycle": enable,
        "missing_rpdo_cycles": missing,
        "late_cycles": missing,
        "malformed_frames": sum(malformed.values()),
        # EMCY sent per error code (hex); the drive's coalesced/dropped counts aside.
        "emergencies": {k.removeprefix("emcy_"): int(n) for k, n in stats.items()
                        if re.fullmatch(r"emcy_[0-9A-F]{4}", k)},
        "wire": wire,
        "bus_load": load,
        "max_late_fraction": max_late_fraction,
        "telemetry": _telemetry_metrics(recording, None),
    }
    _judge_telemetry(v, metrics["telemetry"], allow_loss)
    text = json.dumps(metrics, indent=2)
    _write_output(out_dir / "metrics.json", lambda tmp: tmp.write_text(text))
    if series is not None and len(series.time_s) >= 2:
        title = f"external controller, {s.load_kg:g} kg load, {s.amplitude_deg:g} deg S-curve"
        from bench.plots import plot_run  # matplotlib: once the run is over, not to start one

        _write_output(out_dir / "run.png", lambda tmp: plot_run(
            tmp, series.time_s, series.arm_deg, series.ref_deg, series.tau_cmd_nm,
            series.tau_applied_nm, title, arm_label="arm position θa (true, from the drive)"))
    return metrics


def run(s: Scenario, bus: BusConfig, out_dir: Path, timeout_s: float | None = None,
        recording: RecordingPlan | None = None,
        max_late_fraction: float = MAX_LATE_FRACTION,
        external: ExternalMaster | None = None) -> RunResult:
    """Execute and collect one scenario. Starts (and stops) an embedded bus if needed.

    ``RunResult.error`` is set (exit code 1) when the recording failed; metrics.json
    and run.png are written all the same. A run whose result is not valid (metrics
    ``verdict``: diverged, saturated, too many late cycles, telemetry lost or
    refused) has exit code 3.
    """
    started = time.monotonic()
    try:
        return _run(s, bus, out_dir, timeout_s, recording, max_late_fraction, external)
    except KeyboardInterrupt:
        # Everything is stopped by now (each part's cleanup ran on the way out): say in
        # the run's directory that this run did not end, so no earlier verdict stands.
        _interrupted(s, out_dir, time.monotonic() - started)
        raise


def _interrupted(s: Scenario, out_dir: Path, after_s: float) -> None:
    recording = out_dir / "recording.mcap"
    why = (f"the run was interrupted (Ctrl-C / SIGINT) {after_s:.1f} s after it started"
           + (f"; {recording} holds what was recorded until then" if recording.exists()
              else ""))
    v = {"valid": False, "reasons": ["interrupted"], "notes": [],
         "explanations": {"interrupted": why}}
    if out_dir.is_dir():
        with contextlib.suppress(RunError):
            text = json.dumps({"scenario": asdict(s), "verdict": v}, indent=2)
            _write_output(out_dir / "metrics.json", lambda tmp: tmp.write_text(text))


def _run(s: Scenario, bus: BusConfig, out_dir: Path, timeout_s: float | None,
         recording: RecordingPlan | None, max_late_fraction: float,
         external: ExternalMaster | None) -> RunResult:
    run_name = safe_chunk(out_dir.name)
    allow_loss = recording is not None and recording.allow_loss
    bus_faults: dict[str, int] = {}
    if external is not None:
        with _bus_service(bus):
            outcome, master = execute_external(s, bus, out_dir, external, timeout_s, recording,
                                               run_name)
        metrics = collect_external(s, bus, out_dir, external, master, outcome, allow_loss,
                                   max_late_fraction)
    else:
        with _bus_service(bus, s.broker_priority()) as bus_gone:
            try:
                outcome = execute(s, bus, out_dir, timeout_s, recording, run_name, bus_gone)
            except ControllerDied as err:
                return _master_died(s, out_dir, err)
            if s.faults and bus.interface == "hilbench":
                from bench.embedded_bus.control import bus_stats

                with contextlib.suppress(HilBenchError):
                    bus_faults = dict(bus_stats(bus.channel).faults)
        metrics = collect(s, bus, out_dir, run_name, outcome, allow_loss=allow_loss,
                          max_late_fraction=max_late_fraction, bus_faults=bus_faults)
    files = {k: str(out_dir / k) for k in ("metrics.json", "run.png") if (out_dir / k).exists()}
    if outcome.path is not None and outcome.path.exists():
        files["recording.mcap"] = str(outcome.path)
    v = metrics["verdict"]
    failed = any(not r["passed"] for r in metrics.get("fault_reactions", []))
    code = EXIT_FAILED if outcome.error or v.get("failed") or failed else (
        EXIT_OK if v["valid"] else EXIT_INVALID)
    return RunResult(out_dir, metrics, code, error=outcome.error, files=files)


def _master_died(s: Scenario, out_dir: Path, err: ControllerDied) -> RunResult:
    """The master was killed (fault master-die): judge what is left.

    There is no master record, so no move metrics: the run is not a valid
    measurement (exit code 3) even when the bench coped; a failed reaction
    (the drive left no record, or did not stop cleanly) makes it exit 1.
    """
    drive_ok = (out_dir / DRIVE_RECORD).is_dir()
    reactions: list[dict[str, Any]] = [
        {"name": "master_death_reported", "passed": True, "limit": "controller exit by SIGKILL",
         "measured": str(err), "reason": "the runner sees the master die and stops the drive",
         "fault": next(f for f in s.faults if f.startswith("master-die"))},
        {"name": "drive_stops_cleanly", "passed": drive_ok, "limit": "drive record written",
         "measured": f"{DRIVE_RECORD} written" if drive_ok else "no drive record",
         "reason": "the drive exits 0 on SIGTERM with its record: no orphan, nothing lost",
         "fault": next(f for f in s.faults if f.startswith("master-die"))},
    ]
    failed = [r for r in reactions if not r["passed"]]
    v: dict[str, Any] = {"valid": False, "reasons": ["controller_died"], "notes": [],
                         "explanations": {"controller_died": str(err)}}
    if failed:
        v["reasons"].append("fault_reaction")
        v["explanations"]["fault_reaction"] = "expected reaction did not happen: " + ", ".join(
            r["name"] for r in failed)
    metrics = {"scenario": asdict(s), "verdict": v, "fault_reactions": reactions}
    text = json.dumps(metrics, indent=2)
    _write_output(out_dir / "metrics.json", lambda tmp: tmp.write_text(text))
    return RunResult(out_dir, metrics, EXIT_FAILED if failed else EXIT_INVALID,
                     files={"metrics.json": str(out_dir / "metrics.json")})


@contextlib.contextmanager
def _bus_service(bus: BusConfig, rt_priority: int = 0) -> Iterator[Callable[[], str | None]]:
    """Own the embedded bus's broker for the run; other interfaces need nothing.

    With ``rt_priority`` the broker's thread runs SCHED_FIFO at it where
    permitted: every frame of a real-time loop passes through the broker, so a
    broker left to ordinary scheduling delays a FIFO master and drive alike.

    Yields a check that says why the broker is gone (None while it runs). A
    process failure while the broker is gone is the broker's: the drive and the
    controller only lost their bus, and the error says so.
    """
    if bus.interface != "hilbench":
        yield lambda: None
        return
    from bench.embedded_bus import BrokerConfig, BrokerProcess

    config = BrokerConfig(channel=bus.channel, bitrate=bus.bitrate,
                          data_bitrate=bus.data_bitrate if bus.fd else None)
    with BrokerProcess(config) as broker:
        pid = broker.pid
        if rt_priority:
            try:
                os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(rt_priority))
            except OSError as err:
                print(f"warning: real-time scheduling of the bus broker refused, running "
                      f"without: {err.strerror or err}", file=sys.stderr)

        def gone() -> str | None:
            code = broker.exit_code()
            if code is None:
                return None
            how = (f"was killed by {signal.Signals(-code).name}" if code < 0
                   else f"exited with code {code}")
            return (f"embedded bus broker (pid {pid}, channel {bus.channel!r}) {how} "
                    "during the run, so the drive and the controller lost their bus")
        try:
            yield gone
        except RunError as err:
            why = gone()
            if why is None or str(err) == why:
                raise
            raise RunError(f"{why}: {err}") from err


def summary(metrics: dict[str, Any]) -> str:
    """A few lines for the terminal."""
    if "settling_time_s" not in metrics and "fault_reactions" in metrics:  # master-die
        v = metrics["verdict"]
        return "\n".join(["verdict: NOT VALID: " + "; ".join(
            v["explanations"][c] for c in v["reasons"])] + [
            f"fault {r['fault']}: {r['name']} {'ok' if r['passed'] else 'FAILED'} "
            f"({r['measured']})" for r in metrics.get("fault_reactions", [])])
    if "iae_deg_s" not in metrics:  # the controller under test never ran the move
        v = metrics["verdict"]
        return "verdict: FAILED (exit code 1): " + "; ".join(
            v["explanations"][c] for c in v["reasons"])
    st = metrics["settling_time_s"]
    load = metrics.get("bus_load", {})
    over = metrics["overshoot_deg"]
    overshoot = (f"overshoot {over * 1000:.1f} mdeg ({metrics['overshoot_pct']:.2f} %)"
                 if over is not None else "overshoot n/a (the arm never reached the target)")
    if st is not None:
        settling = f"{st * 1000:.1f} ms"
    else:
        settling = "not settled" if metrics.get("reached_band", True) else "never reached"
    sat = metrics.get("saturated_fraction")
    lines = [
        f"cycles {metrics['cycles']}, late {metrics['late_cycles']}, "
        f"missing RPDO {metrics['missing_rpdo_cycles']}"
        + (f", stale TPDOs dropped {metrics['stale_frames']}"
           if metrics.get("stale_frames") else ""),
        f"{overshoot}, settling into ±0.02 deg: {settling}",
        f"IAE {metrics['iae_deg_s'] * 1000:.2f} mdeg·s, peak torque "
        f"{metrics['peak_torque_nm']:.3f} Nm"
        + (f", at the limit {100 * sat:.1f} % of cycles" if sat else ""),
    ]
    v = metrics.get("verdict")
    if v is not None:
        why = "; ".join(v["explanations"][c] for c in v["reasons"] + v["notes"])
        head = ("verdict: FAILED (exit code 1)" if v.get("failed") else
                "verdict: valid" if v["valid"] else "verdict: NOT VALID (exit code 3)")
        lines.append(head + (f": {why}" if why else ""))
    if "mean_pct" in load:
        rate = f"{load['bitrate'] // 1000} kbit/s"
        if load.get("fd"):
            rate = f"CAN FD {rate}, data {load['data_bitrate'] // 1000} kbit/s"
        lines.append(f"bus load {load['mean_pct']:.1f} % mean, {load['max_pct']:.1f} % max on "
                     f"{rate}")
    wire = metrics.get("wire") or {}
    if "cycle_time_us" in wire:
        reply = wire.get("rpdo_after_sync_us") or {}
        lines.append(f"master (seen by the drive): SYNC every {wire['cycle_time_us']:.0f} us "
                     f"mean, jitter {wire['jitter_us']['p99']:.0f} us p99"
                     + (f", RPDO {reply['p50']:.0f} us after its SYNC p50" if reply else ""))
    sync = metrics.get("sync_period") or {}
    if sync.get("count"):
        lines.append(f"SYNC period off Ts by {sync['p50_us']:.0f} us p50, "
                     f"{sync['p99_us']:.0f} us p99, {sync['max_us']:.0f} us max "
                     f"(at the drive, {sync['count']} periods)")
    for r in metrics.get("fault_reactions", []):
        lines.append(f"fault {r['fault']}: {r['name']} "
                     f"{'ok' if r['passed'] else 'FAILED'} (measured {r['measured']}, "
                     f"limit {r['limit']})")
    lines += metrics.get("warnings", [])
    return "\n".join(lines)

