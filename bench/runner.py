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
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from bench.atomic import write_whole
from bench.commands._args import EXIT_FAILED, EXIT_INVALID, EXIT_OK, integer, number
from bench.config import BusConfig, timing_slack
from bench.lifeline import child_env
from bench.metrics import MAX_LATE_FRACTION, move_metrics, verdict
from bench.plots import plot_run
from bench.telemetry.config import (
    PublishOptions,
    TelemetryConfig,
    add_zenoh_arguments,
    local_endpoint,
    safe_chunk,
    telemetry_from_args,
)
from drive_emulator.axis import PEAK_TORQUE_NM
from protocols.errors import ConfigError, HilBenchError, PeerLostError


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
    faults: tuple[str, ...] = ()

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
        if self.law != "chirp" and self.duration_s < move_end_s:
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
    """

    telemetry: bool = True
    recorder: bool = True
    path: Path | None = None
    net: TelemetryConfig = field(default_factory=TelemetryConfig)
    flush_interval_s: float = 0.1
    batch_cycles: int = 64
    queue_batches: int = 256
    allow_loss: bool = False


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
    return child_env()  # this checkout; the children die with this process


def _drive_args(s: Scenario, bus: BusConfig, record: Path, telemetry: list[str]) -> list[str]:
    return [sys.executable, "-m", "drive_emulator", *bus.to_args(), "--node", str(s.node_id),
            "--load", str(s.load_kg), "--dead-time-us", str(s.dead_time_us),
            "--substeps", str(s.substeps), "--coulomb-nm", str(s.coulomb_nm),
            "--ts-us", str(s.ts_us), "--record", str(record), "--parent-pid", str(os.getpid()),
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
            "--move-time", str(s.move_time_s), "--clock", s.clock, "--ts-us", str(s.ts_us),
            "--record", str(record), *_fault_args(s), *telemetry]


class _Recorder:
    """The run's ``hilbench record`` process: started before the children, stopped after."""

    def __init__(self, s: Scenario, bus: BusConfig, plan: RecordingPlan, out_dir: Path,
                 run_name: str, env: dict[str, str], log: _LogTee) -> None:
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
                "--source", f"drive{s.node_id}", "--source", "controller", "--source", "bus",
                "--metadata", "scenario=" + json.dumps(asdict(s)),
                "--metadata", "run=" + json.dumps({"name": run_name, "out_dir": str(out_dir)})]
        if plan.net.zenoh_config is not None:
            args += ["--zenoh-config", str(plan.net.zenoh_config)]
        self.proc = log.start(args, env)
        deadline = time.monotonic() + 30.0 * timing_slack()
        while not ready.exists() and self.proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        self.ready = ready.exists()
        ready.unlink(missing_ok=True)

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


class _LogTee:
    """A child's output, into its log file while the disk takes it and its last lines
    in memory: a full disk (or a log file that cannot be written at all) never hides
    why a process failed."""

    def __init__(self, path: Path, keep: int = 50) -> None:
        self.path = path
        self.lines: deque[str] = deque(maxlen=keep)
        self._thread: threading.Thread | None = None
        self._file: IO[bytes] | None = None
        with contextlib.suppress(OSError):  # then the lines are kept in memory only
            self._file = open(path, "wb")  # noqa: SIM115 - closed by the pump or close()

    def start(self, args: list[str], env: dict[str, str]) -> subprocess.Popen[bytes]:
        """Start the child with its stdout and stderr into this tee."""
        proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
        assert proc.stdout is not None
        self._thread = threading.Thread(target=self._pump, args=(proc.stdout,),
                                        name=f"log {self.path.name}", daemon=True)
        self._thread.start()
        return proc

    def _pump(self, stream: IO[bytes]) -> None:
        with stream:
            for raw in iter(stream.readline, b""):
                self.lines.append(raw.decode(errors="replace").rstrip())
                if self._file is None:
                    continue
                try:
                    self._file.write(raw)
                    self._file.flush()
                except OSError:
                    self._close_file()

    def _close_file(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            with contextlib.suppress(OSError):  # the disk is full; the lines are in memory
                f.close()

    def close(self, timeout_s: float = 5.0) -> None:
        """Wait for the child's last lines (its pipe closes when it exits)."""
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
        self._close_file()

    def reason(self, lines: int = 5) -> str:
        """Why the (exited) child failed: its ``error`` lines if it wrote any (a process of
        the bench says why in one), else its last ``lines`` lines."""
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        return _reason(list(self.lines), lines)


@contextlib.contextmanager
def _tees(paths: dict[str, Path]) -> Iterator[dict[str, _LogTee]]:
    tees = {name: _LogTee(path) for name, path in paths.items()}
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


def _reason(text: list[str], lines: int = 5) -> str:
    errors = [line.strip().removeprefix("error: ") for line in text
              if line.lower().startswith("error:") or ": error: " in line.lower()]
    if errors:
        return " | ".join(dict.fromkeys(errors[-3:]))
    return " | ".join(line for line in text[-lines:] if line.strip()) or "(no output)"


def _write_output(path: Path, write: Any) -> None:
    """Write one of the run's outputs through a temporary file: on a full disk the
    output is absent rather than half written, and the error names the file."""
    try:
        write_whole(path, write)
    except OSError as err:
        raise RunError(f"cannot write {path}: {err.strerror or err}") from err


def execute(s: Scenario, bus: BusConfig, out_dir: Path, timeout_s: float | None = None,
            recording: RecordingPlan | None = None, run_name: str | None = None
            ) -> RecorderOutcome:
    """Start the recorder, the drive and the controller; wait for the controller; stop the
    drive, then the recorder.

    A recorder that fails (cannot write, killed, disk full) never fails the run: the run
    goes on and the outcome says what happened to the recording.

    Raises
    ------
    RunError
        If the drive or the controller fails or the run times out.
    """
    plan = recording or RecordingPlan()
    run_name = safe_chunk(run_name or out_dir.name)
    out_dir.mkdir(parents=True, exist_ok=True)
    env = _child_env()
    timeout = timeout_s if timeout_s is not None else 120.0 + 200.0 * s.duration_s
    logs = {name: out_dir / f"{name}.log" for name in ("drive", "controller", "recorder")}
    # The tees close after the processes stopped, with their last lines read.
    with _tees(logs) as tees, _processes() as procs:
        recorder = None
        telemetry: list[str] = []
        if plan.telemetry:
            connect = list(plan.net.connect)
            if plan.recorder:
                recorder = _Recorder(s, bus, plan, out_dir, run_name, env, tees["recorder"])
                procs.append(recorder.proc)
                connect.insert(0, recorder.endpoint)
            # Wait for a subscriber when one is expected: the local recorder, or wherever
            # --connect points (a remote recorder, a router).
            expected = (recorder is not None and recorder.ready) or bool(plan.net.connect)
            wait_s = 10.0 if expected else 0.0
            # Without any endpoint the children use the default (the private
            # zenoh-telemetry.sock of a standalone `hilbench record`).
            net = TelemetryConfig(plan.net.mode, tuple(connect), plan.net.listen,
                                  plan.net.zenoh_config)
            telemetry = [*net.to_args(), *PublishOptions(
                run_name, plan.batch_cycles, plan.queue_batches, wait_s).to_args()]
        drive = tees["drive"].start(_drive_args(s, bus, out_dir / "drive.npz", telemetry), env)
        procs.append(drive)
        ctrl = tees["controller"].start(
            _controller_args(s, bus, out_dir / "controller.npz", telemetry), env)
        procs.append(ctrl)
        _arm_bus_faults(s, bus, {"drive": drive.pid, "master": ctrl.pid})
        try:
            _wait_for(drive, ctrl, tees, timeout, tolerate=_expected_stops(s))
        except RunError as err:
            # Say what became of the recording too: on a full disk it is the first to know.
            if recorder is None:
                raise
            rec = recorder.stop()
            if rec.error is None:
                raise
            raise RunError(f"{err}; {rec.error}") from err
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
              tees: dict[str, _LogTee], timeout: float,
              tolerate: frozenset[int] = frozenset()) -> None:
    """Wait for the controller to end its run, then stop the drive; raise if either fails.

    Controller exit codes in ``tolerate`` are fault reactions, judged later."""
    deadline = time.monotonic() + timeout
    while ctrl.poll() is None:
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


def _load_npz(path: Path, who: str) -> dict[str, np.ndarray]:
    if not path.exists():
        raise PeerLostError(f"{who} wrote no record ({path})")
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def bus_load(ctrl: dict[str, np.ndarray], bus: BusConfig, ts_s: float) -> dict[str, Any]:
    """Bus load per cycle from the frames the master saw and sent.

    Every frame on the bus passes the master (it receives all others' and logs
    its own), so its log gives each cycle's frames; their wire time comes from
    the embedded bus's frame model (bit stuffing included).
    """
    from bench.embedded_bus.wire import frame_bits

    cycles = ctrl["frame_cycle"]
    if len(cycles) == 0:
        return {"cycles": 0}
    seconds = np.array([
        frame_bits(int(i), bytes(d[:n]), fd=bus.fd, brs=bus.fd).duration_s(
            bus.bitrate, bus.data_bitrate)
        for i, d, n in zip(ctrl["frame_id"], ctrl["frame_data"], ctrl["frame_len"], strict=True)
    ])
    n_cycles = int(cycles.max()) + 1
    per_cycle_s = np.bincount(cycles, weights=seconds, minlength=n_cycles)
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
        "frames_per_cycle": float(np.bincount(cycles)[max(first, 1):].mean()) if len(steady)
        else 0.0,
    }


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
    drive = _load_npz(out_dir / "drive.npz", "drive emulator")
    ctrl = _load_npz(out_dir / "controller.npz", "controller")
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
    if n < len(t):
        ctrl = {k: (v[:n] if k in _PER_CYCLE else v) for k, v in ctrl.items()}
        t = ctrl["time_s"]
    # Controller sample k is the drive's sample of SYNC enable + k (record index - 1).
    idx = np.arange(n) + enable - 1
    arm_true_deg = np.degrees(drive["theta_a"][idx])
    arm_meas_deg = ctrl["arm_counts"] * 360.0 / 2**20
    ref = ctrl["ref_deg"]
    applied = drive["tau_applied_nm"][idx]
    m = move_metrics(t, arm_meas_deg, ref, ctrl["tau_cmd_nm"], s.move_start_s,
                     move_end_s=s.move_start_s + s.move_time_s, torque_limit_nm=PEAK_TORQUE_NM,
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
        late -= min(late, int(meta.get("lost_cycles", 0)))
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
        "loop_timing": meta.get("loop_timing", {}),
        "drive_cpu": _drive_cpu(drive),
        "missing_rpdo_cycles": missing,
        "sync_period": stats.get("sync_period", {}) if s.clock == "realtime" else {},
        "malformed_frames": int(sum(v for k, v in stats.items() if k.startswith("malformed"))),
        "emergencies": ctrl["emergencies"].tolist(),
        "bus_load": load,
        "telemetry": _telemetry_metrics(recording, meta.get("telemetry")),
    }
    _judge_telemetry(metrics["verdict"], metrics["telemetry"], allow_loss)
    if s.faults or meta.get("stop"):
        _judge_faults(s, metrics, drive, ctrl, meta, stats, bus_faults or {})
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
             f"{s.amplitude_deg:g} deg S-curve")
    _write_output(out_dir / "run.png", lambda tmp: plot_run(
        tmp, t, arm_meas_deg, ref, ctrl["tau_cmd_nm"], applied, title))
    return metrics


#: Reactions that expect the master to stop the run.
_STOP_REACTIONS = frozenset({"master_stops_safely", "master_detects_reboot",
                             "master_reports_bus_off"})


#: The controller record's per-cycle arrays (cut to the cycles the drive handled).
_PER_CYCLE = frozenset({"time_s", "ref_deg", "ref_ff_deg", "motor_counts", "arm_counts",
                        "w_m_rad_s", "tau_cmd_nm", "tau_actual_nm", "statusword", "late"})


def _judge_faults(s: Scenario, metrics: dict[str, Any], drive: dict[str, np.ndarray],
                  ctrl: dict[str, np.ndarray], meta: dict[str, Any], stats: dict[str, Any],
                  bus_faults: dict[str, int]) -> None:
    """``fault_reactions``, the master's stop and their verdict (see :func:`collect`)."""
    from bench.faults.reactions import RunFacts, judge
    from bench.faults.spec import parse_all

    v = metrics["verdict"]
    stop = meta.get("stop")
    exit_code = int(meta.get("exit_code", 0))
    facts = RunFacts(ts_s=s.ts_us * 1e-6, seed=s.seed, node_id=s.node_id, drive=drive,
                     ctrl=ctrl, meta={**meta, "clock": s.clock,
                                      "dead_time_s": s.dead_time_us * 1e-6},
                     drive_stats=stats, bus_faults=bus_faults, controller_exit=exit_code)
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


def _drive_cpu(drive: dict[str, np.ndarray]) -> dict[str, float]:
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


def run(s: Scenario, bus: BusConfig, out_dir: Path, timeout_s: float | None = None,
        recording: RecordingPlan | None = None,
        max_late_fraction: float = MAX_LATE_FRACTION) -> RunResult:
    """Execute and collect one scenario. Starts (and stops) an embedded bus if needed.

    ``RunResult.error`` is set (exit code 1) when the recording failed; metrics.json
    and run.png are written all the same. A run whose result is not valid (metrics
    ``verdict``: diverged, saturated, too many late cycles, telemetry lost or
    refused) has exit code 3.
    """
    run_name = safe_chunk(out_dir.name)
    bus_faults: dict[str, int] = {}
    with _bus_service(bus):
        try:
            outcome = execute(s, bus, out_dir, timeout_s, recording, run_name)
        except ControllerDied as err:
            return _master_died(s, out_dir, err)
        if s.faults and bus.interface == "hilbench":
            from bench.embedded_bus.control import bus_stats

            with contextlib.suppress(HilBenchError):
                bus_faults = dict(bus_stats(bus.channel).faults)
    metrics = collect(s, bus, out_dir, run_name, outcome,
                      allow_loss=recording is not None and recording.allow_loss,
                      max_late_fraction=max_late_fraction, bus_faults=bus_faults)
    files = {k: str(out_dir / k) for k in ("metrics.json", "run.png")}
    if outcome.path is not None and outcome.path.exists():
        files["recording.mcap"] = str(outcome.path)
    failed = any(not r["passed"] for r in metrics.get("fault_reactions", []))
    code = EXIT_FAILED if outcome.error or failed else (
        EXIT_OK if metrics["verdict"]["valid"] else EXIT_INVALID)
    return RunResult(out_dir, metrics, code, error=outcome.error, files=files)


def _master_died(s: Scenario, out_dir: Path, err: ControllerDied) -> RunResult:
    """The master was killed (fault master-die): judge what is left.

    There is no master record, so no move metrics: the run is not a valid
    measurement (exit code 3) even when the bench coped; a failed reaction
    (the drive left no record, or did not stop cleanly) makes it exit 1.
    """
    drive_ok = (out_dir / "drive.npz").exists()
    reactions: list[dict[str, Any]] = [
        {"name": "master_death_reported", "passed": True, "limit": "controller exit by SIGKILL",
         "measured": str(err), "reason": "the runner sees the master die and stops the drive",
         "fault": next(f for f in s.faults if f.startswith("master-die"))},
        {"name": "drive_stops_cleanly", "passed": drive_ok, "limit": "drive record written",
         "measured": "drive.npz written" if drive_ok else "no drive record",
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
def _bus_service(bus: BusConfig) -> Iterator[None]:
    """Own the embedded bus's broker for the run; other interfaces need nothing.

    A process failure while the broker is gone is the broker's: the drive and the
    controller only lost their bus, and the error says so.
    """
    if bus.interface != "hilbench":
        yield
        return
    from bench.embedded_bus import BrokerConfig, BrokerProcess

    config = BrokerConfig(channel=bus.channel, bitrate=bus.bitrate,
                          data_bitrate=bus.data_bitrate if bus.fd else None)
    with BrokerProcess(config) as broker:
        try:
            yield
        except RunError as err:
            code = broker.exit_code()
            if code is None:
                raise
            raise RunError(f"embedded bus broker exited with code {code} (so the drive "
                           f"and the controller lost their bus): {err}") from err


def summary(metrics: dict[str, Any]) -> str:
    """A few lines for the terminal."""
    if "settling_time_s" not in metrics:  # no master record (master-die)
        v = metrics["verdict"]
        return "\n".join(["verdict: NOT VALID: " + "; ".join(
            v["explanations"][c] for c in v["reasons"])] + [
            f"fault {r['fault']}: {r['name']} {'ok' if r['passed'] else 'FAILED'} "
            f"({r['measured']})" for r in metrics.get("fault_reactions", [])])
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
        lines.append(("verdict: valid" if v["valid"] else
                      "verdict: NOT VALID (exit code 3)") + (f": {why}" if why else ""))
    if "mean_pct" in load:
        rate = f"{load['bitrate'] // 1000} kbit/s"
        if load.get("fd"):
            rate = f"CAN FD {rate}, data {load['data_bitrate'] // 1000} kbit/s"
        lines.append(f"bus load {load['mean_pct']:.1f} % mean, {load['max_pct']:.1f} % max on "
                     f"{rate}")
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

