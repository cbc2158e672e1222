"""The bench itself on real SocketCAN (vcan0): closed loop, can-utils, conformance.

These are the ``vcan`` tier's product tests (``tests/test_vcan_vm.py`` checks
the kernel, python-can and the VM underneath them). They skip where the host
has no SocketCAN and run inside ``tools/vcan-vm`` through ``tools/vcan-tier``,
where Python is about 20x slower than on the host: a 0.3 s ``hilbench run``
takes one to two minutes there, mostly process start-up. Waits are therefore
event-driven (a frame seen, a process exited) with generous upper bounds, never
fixed sleeps that a slow machine could outrun.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench import cli
from bench.records import load_record
from protocols import cia402
from protocols.cia402 import State
from tests.vcan_support import needs_socketcan

ROOT = Path(__file__).resolve().parents[1]
CHANNEL = "vcan0"
NODE = 1
TS_S = 250e-6
DURATION_S = 0.3

# Under emulation (VCAN_VM=1) or on a loaded CI runner, every bound gets room.
SLOW = os.environ.get("VCAN_VM") == "1" or os.environ.get("CI") == "true"
# A run takes 60-120 s in the VM (more on a loaded host); start-up and the
# report come on top of the runner's own 180 s limit for the processes.
RUN_TIMEOUT_S = 400.0 if SLOW else 180.0
FRAME_TIMEOUT_S = 120.0 if SLOW else 30.0
# pytest-timeout counts fixture set-up too: the closed loop's two runs.
TEST_TIMEOUT_S = int(2.5 * RUN_TIMEOUT_S)

# CiA 301 predefined connection set for node 1.
NMT, SYNC = 0x000, 0x080
TPDO1, TPDO2, RPDO1 = 0x180 + NODE, 0x280 + NODE, 0x200 + NODE
HEARTBEAT = 0x700 + NODE
BOOT_UP, OPERATIONAL, PRE_OPERATIONAL = b"\x00", b"\x05", b"\x7f"
PROCESS_DATA = (SYNC, RPDO1, TPDO1, TPDO2)
# A COB-ID no node of the bench uses, to learn what candump has seen so far.
MARKER = 0x7FE

Frame = tuple[int, bytes]


def need_tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.skip(f"{name} not installed (Debian package can-utils)")
    return path


def hilbench(*args: str, timeout: float = RUN_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def stop_process(proc: subprocess.Popen[bytes], timeout: float = 60.0) -> int:
    """SIGTERM (then SIGKILL) ``proc``; its exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise


# --------------------------------------------------------------------------
# candump as a witness


def parse_candump_line(line: str) -> Frame | None:
    """``(1700000000.123456) vcan0 181#0011223344556677`` -> (0x181, bytes)."""
    fields = line.split()
    if len(fields) != 3 or "#" not in fields[2]:
        return None
    ident, _, payload = fields[2].partition("#")
    if payload.startswith("#"):  # CAN FD: "##<flags nibble><data>"
        payload = payload[2:]
    elif payload.startswith("R"):  # remote frame: no data
        payload = ""
    return int(ident, 16), bytes.fromhex(payload)


class CanDump:
    """``candump -L vcan0`` into a file, read back as an ordered frame transcript.

    vcan hands every frame to every other socket in send order, so the
    transcript holds the frames that ``cansend`` and the bench sent and the
    drive's answers, in the order the drive saw and produced them: a test can
    ask what came after a given frame. candump flushes each line, so the file
    is always current.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.cansend = need_tool("cansend")
        candump = need_tool("candump")
        self._out = open(path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([candump, "-L", CHANNEL], stdout=self._out,
                                     stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)

    def frames(self) -> list[Frame]:
        # A line candump is still writing is left for the next read.
        lines = self.path.read_text().split("\n")[:-1]
        return [f for f in map(parse_candump_line, lines) if f is not None]

    def send(self, spec: str) -> int:
        """``cansend vcan0 SPEC``; the frame's index in the transcript, once it is there.

        Waiting for our own frame keeps the indexes exact: whatever candump
        shows after it was sent later.
        """
        frame = parse_candump_line(f"(0) {CHANNEL} {spec}")
        assert frame is not None, spec
        start = len(self.frames())
        subprocess.run([self.cansend, CHANNEL, spec], check=True, timeout=FRAME_TIMEOUT_S)
        return self.wait_for(lambda f: f == frame, after=start, what=f"our own {spec}")

    def wait_for(self, match: Callable[[Frame], bool], after: int = 0, what: str = "frame",
                 drive: subprocess.Popen[bytes] | None = None,
                 resend: str | None = None) -> int:
        """Index of the first frame at or after ``after`` that ``match``es."""
        deadline = time.monotonic() + FRAME_TIMEOUT_S
        while True:
            frames = self.frames()
            for i in range(after, len(frames)):
                if match(frames[i]):
                    return i
            if self.proc.poll() is not None:
                pytest.fail(f"candump exited with {self.proc.returncode}")
            if drive is not None and drive.poll() is not None:
                pytest.fail(f"the drive exited with {drive.returncode} before {what}")
            if time.monotonic() > deadline:
                pytest.fail(f"candump saw no {what} within {FRAME_TIMEOUT_S:g} s; "
                            f"frames since #{after}: {show(frames[after:][-20:])}")
            if resend is not None:
                subprocess.run([self.cansend, CHANNEL, resend], check=True,
                               timeout=FRAME_TIMEOUT_S)
            time.sleep(0.05)

    def ready(self) -> None:
        # candump cannot tell when its socket is bound: send a marker until it shows.
        self.wait_for(lambda f: f == (MARKER, b"\x00"), what="its start-up marker",
                      resend=f"{MARKER:03X}#00")

    def barrier(self) -> None:
        """Return once candump has seen every frame sent before this call."""
        self.send(f"{MARKER:03X}#01")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        if self.proc.stderr is not None:
            self.proc.stderr.close()
        self._out.close()


@contextlib.contextmanager
def candump_on_vcan0(path: Path) -> Iterator[CanDump]:
    dump = CanDump(path)
    try:
        dump.ready()
        yield dump
    finally:
        dump.stop()


def show(frames: list[Frame]) -> list[str]:
    """Frames in cansend notation, for failure messages."""
    return [f"{i:03X}#{d.hex().upper()}" for i, d in frames]


# --------------------------------------------------------------------------
# 1. the closed loop: hilbench run on vcan0, and the same scenario on the embedded bus


@dataclass
class Run:
    """One ``hilbench run``: its metrics and the processes' raw per-cycle records."""

    out: Path
    metrics: dict[str, Any]
    drive: dict[str, np.ndarray]
    ctrl: dict[str, np.ndarray]


def hilbench_run(out: Path, *bus: str) -> Run:
    proc = hilbench("run", *bus, "--duration", str(DURATION_S), "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    with load_record(out / "drive.rec") as drive, load_record(out / "controller.rec") as ctrl:
        return Run(out, json.loads((out / "metrics.json").read_text()),
                   {k: drive[k] for k in drive.files}, {k: ctrl[k] for k in ctrl.files})


@dataclass
class ClosedLoop:
    vcan: Run
    embedded: Run
    #: What candump saw on vcan0 during the vcan run; None without can-utils.
    transcript: list[Frame] | None
    #: The log file ``candump -l`` wrote of the vcan run; None without can-utils.
    candump_log: Path | None = None


@contextlib.contextmanager
def candump_log_file(where: Path) -> Iterator[list[Path]]:
    """``candump -l vcan0`` in ``where`` (it names its own file there); yields, once
    candump has stopped and written it out, the one log file it made."""
    where.mkdir()
    proc = subprocess.Popen([need_tool("candump"), "-l", CHANNEL], cwd=where,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            stdin=subprocess.DEVNULL)
    made: list[Path] = []
    try:
        yield made
    finally:
        stop_process(proc)  # SIGTERM: candump flushes and closes its log
        if proc.stderr is not None:
            proc.stderr.close()
        made += sorted(where.glob("candump-*.log"))


@pytest.fixture(scope="module")
def closed_loop(tmp_path_factory: pytest.TempPathFactory) -> ClosedLoop:
    # The runs cost minutes under emulation: made once, shared by the tests.
    base = tmp_path_factory.mktemp("closed-loop")
    vcan_args = ("--interface", "socketcan", "--channel", CHANNEL)
    transcript = None
    candump_log = None
    if shutil.which("candump") and shutil.which("cansend"):
        # candump -l starts first: bound before the -L witness is ready, so
        # its log holds the whole session from the drive's boot-up on.
        with candump_log_file(base / "candump-l") as logs, \
                candump_on_vcan0(base / "candump.log") as dump:
            vcan = hilbench_run(base / "vcan", *vcan_args)
            dump.barrier()
            transcript = [f for f in dump.frames() if f[0] != MARKER]
        assert len(logs) == 1, logs
        candump_log = logs[0]
    else:
        vcan = hilbench_run(base / "vcan", *vcan_args)
    # The embedded bus by default: `hilbench run` starts its broker for the run.
    # This run is only the reference for the loop's data, which telemetry does not
    # touch; without the Zenoh recorder it costs half as much under emulation.
    embedded = hilbench_run(base / "embedded", "--no-telemetry")
    return ClosedLoop(vcan, embedded, transcript, candump_log)


LOOP_METRICS = ("scenario", "cycles", "enable_cycle", "late_cycles", "missing_rpdo_cycles",
                "malformed_frames", "emergencies", "overshoot_deg", "overshoot_true_deg",
                "settled", "settling_time_s", "iae_deg_s", "final_error_deg", "peak_torque_nm",
                "peak_torque_applied_nm", "bus_load")


def frames_of(ctrl: dict[str, np.ndarray], first_cycle: int = 0) -> list[Frame]:
    """The frames the master logged (sent and received), from ``first_cycle`` on."""
    return [(int(i), bytes(d[:n])) for c, i, d, n in zip(
        ctrl["frame_cycle"], ctrl["frame_id"], ctrl["frame_data"], ctrl["frame_len"],
        strict=True) if c >= first_cycle]


@needs_socketcan()
@pytest.mark.slow
@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_closed_loop_on_vcan0_runs_every_cycle_in_lockstep(closed_loop: ClosedLoop) -> None:
    run = closed_loop.vcan
    m = run.metrics
    assert m["bus"]["interface"] == "socketcan" and m["bus"]["channel"] == CHANNEL
    assert m["cycles"] == round(DURATION_S / TS_S) == 1200
    # Lockstep waits for every TPDO, so nothing can be late or missing, however slow.
    assert m["late_cycles"] == 0 and m["missing_rpdo_cycles"] == 0
    assert m["malformed_frames"] == 0 and m["emergencies"] == []
    ids = [i for i, _ in frames_of(run.ctrl)]
    syncs = ids.count(SYNC)
    # Every SYNC the master sent (enable sequence, run, final shutdown) was answered
    # by TPDO1, every 4th also by TPDO2 (EDS defaults), and integrated by the
    # drive once.
    assert syncs == len(run.drive["time_s"]) > m["cycles"]
    assert ids.count(TPDO1) == ids.count(RPDO1) == syncs
    assert ids.count(TPDO2) == syncs // 4
    # The default bus is CAN FD (1 / 5 Mbit/s), on vcan0 as on the embedded bus.
    assert m["bus"]["fd"] and not m.get("warnings"), m.get("warnings")
    # Heartbeats ride on SYNCs (simulated time), one per 100 ms = 400 cycles.
    assert ids.count(HEARTBEAT) >= syncs // 400
    for name in ("recording.mcap", "run.png"):
        assert (run.out / name).stat().st_size > 1000, name
    # The recording came live over Zenoh from both processes, even this slowly.
    telemetry = m["telemetry"]
    assert telemetry["error"] is None and telemetry["lost_samples"] == 0, telemetry


@needs_socketcan()
@pytest.mark.slow
@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_closed_loop_frames_crossed_vcan0_as_the_master_logged_them(
        closed_loop: ClosedLoop) -> None:
    if closed_loop.transcript is None:
        pytest.skip("candump / cansend not installed (Debian package can-utils)")
    # candump is a third party on vcan0: it proves the process data really went
    # over the kernel's bus, byte for byte and in the order the master logged.
    on_wire = [f for f in closed_loop.transcript if f[0] in PROCESS_DATA]
    logged = [f for f in frames_of(closed_loop.vcan.ctrl) if f[0] in PROCESS_DATA]
    assert len(on_wire) == len(logged) > 3.25 * closed_loop.vcan.metrics["cycles"]
    assert on_wire == logged


@needs_socketcan()
@pytest.mark.slow
@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_a_candump_log_of_the_run_replays_identically_on_the_drive(
        closed_loop: ClosedLoop) -> None:
    if closed_loop.candump_log is None:
        pytest.skip("candump / cansend not installed (Debian package can-utils)")
    # A trace the bench did not write: can-utils' own log of the vcan run, with
    # the witness's marker frames in it. Today's drive, fed the master's
    # frames from it, answers with every frame candump saw the drive send.
    log = closed_loop.candump_log
    proc = hilbench("replay", "drive", str(log))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "(log trace)" in proc.stdout and "identical:" in proc.stdout, proc.stdout
    compared = int(proc.stdout.split("identical:")[1].split()[0])
    # TPDO1 at every SYNC and TPDO2 at every 4th, for every cycle of the run.
    assert compared >= 1.25 * closed_loop.vcan.metrics["cycles"], proc.stdout


@needs_socketcan()
@pytest.mark.slow
@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_closed_loop_is_identical_on_vcan0_and_on_the_embedded_bus(
        closed_loop: ClosedLoop) -> None:
    vcan, embedded = closed_loop.vcan, closed_loop.embedded
    # Lockstep is deterministic whatever the bus: the same scenario gives the same
    # plant states, encoder counts, torques and statuswords, cycle for cycle.
    # Excluded: wall-clock figures, the drive's counters (they also count foreign
    # frames, which a shared vcan0 may carry), and frames before enable (how many
    # NMT resets the master sent depends on how fast the drive process started).
    excluded = {"stats_json", "meta_json", "loop_wall_s", "frame_cycle", "frame_tx", "frame_id",
                "frame_data", "frame_len"}
    for name, a, b in (("drive", vcan.drive, embedded.drive), ("ctrl", vcan.ctrl, embedded.ctrl)):
        keys = set(a) - excluded
        assert keys == set(b) - excluded
        for k in sorted(keys):
            assert np.array_equal(a[k], b[k]), f"{name}.{k} differs between the buses"
    enable = int(vcan.ctrl["enable_cycle"])
    assert enable == int(embedded.ctrl["enable_cycle"])
    assert frames_of(vcan.ctrl, enable) == frames_of(embedded.ctrl, enable)
    # Of metrics.json, what the loop's data decide (the rest is wall-clock timing,
    # the bus and the recording, which differ by design).
    for key in LOOP_METRICS:
        assert vcan.metrics[key] == embedded.metrics[key], key


# --------------------------------------------------------------------------
# 2. cansend / candump (Debian's can-utils) against the drive emulator process


@contextlib.contextmanager
def drive_on_vcan0(log: Path) -> Iterator[subprocess.Popen[bytes]]:
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "drive_emulator", "--interface", "socketcan",
             "--channel", CHANNEL, "--node", str(NODE), "--parent-pid", str(os.getpid())],
            cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            yield proc
        finally:
            stop_process(proc)


def has_id(cob_id: int) -> Callable[[Frame], bool]:
    return lambda frame: frame[0] == cob_id


def answer_to(dump: CanDump, drive: subprocess.Popen[bytes], spec: str,
              ids: tuple[int, ...], what: str) -> list[Frame]:
    """Send ``spec`` with cansend; the frames after it until one of each of ``ids`` came.

    Whatever the drive sends in between is in the answer too, so a test that
    compares the whole answer also sees frames that should not be there.
    """
    sent = dump.send(spec)
    end = max(dump.wait_for(has_id(cob_id), after=sent + 1, what=f"0x{cob_id:03X} ({what})",
                            drive=drive) for cob_id in ids)
    return dump.frames()[sent + 1:end + 1]


def tpdo_values(answer: list[Frame]) -> tuple[int, int, State, int]:
    """(motor counts, arm counts, CiA 402 state, torque per mille) from TPDO1 + TPDO2."""
    data = dict(answer)
    assert len(data[TPDO1]) == 8 and len(data[TPDO2]) == 4, show(answer)
    motor, arm = struct.unpack("<ii", data[TPDO1])
    statusword, torque = struct.unpack("<Hh", data[TPDO2])
    assert statusword & cia402.SW_REMOTE
    return motor, arm, cia402.state_from_statusword(statusword), torque


def ids_of(answer: list[Frame]) -> list[int]:
    return sorted(i for i, _ in answer)


def syncs_until_tpdo2(dump: CanDump, drive: subprocess.Popen[bytes], what: str) -> list[Frame]:
    """Three SYNCs answered by TPDO1 alone, then the 4th, answered by TPDO1 + TPDO2.

    TPDO2 has transmission type 4 (EDS default), counted from the NMT start;
    the answer to the 4th SYNC is returned.
    """
    for k in range(3):
        answer = answer_to(dump, drive, "080#", (TPDO1,), f"TPDO1 of SYNC {k + 1} ({what})")
        assert TPDO2 not in ids_of(answer), show(answer)
    return answer_to(dump, drive, "080#", (TPDO1, TPDO2), f"TPDOs of SYNC 4 ({what})")


@needs_socketcan()
@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_cansend_and_candump_drive_the_emulator_through_nmt(tmp_path: Path) -> None:
    with candump_on_vcan0(tmp_path / "candump.log") as dump, \
            drive_on_vcan0(tmp_path / "drive.log") as drive:
        # Power on: the boot-up message, then pre-operational.
        dump.wait_for(lambda f: f == (HEARTBEAT, BOOT_UP), what="the boot-up 701#00",
                      drive=drive)
        # SYNC advances simulated time, so the first one carries the heartbeat; in
        # pre-operational there are no PDOs.
        answer = answer_to(dump, drive, "080#", (HEARTBEAT,), "heartbeat in pre-operational")
        assert answer == [(HEARTBEAT, PRE_OPERATIONAL)], show(answer)

        # NMT start: now every SYNC brings TPDO1 (8 bytes), every 4th also TPDO2
        # (4 bytes); the next heartbeat is 100 ms (400 SYNCs) away.
        dump.send("000#0101")
        answer = syncs_until_tpdo2(dump, drive, "after NMT start")
        assert ids_of(answer) == [TPDO1, TPDO2], show(answer)
        assert tpdo_values(answer) == (0, 0, State.SWITCH_ON_DISABLED, 0)

        # An RPDO from cansend (controlword shutdown, torque 0) acts at the next
        # SYNC; the statusword shows it with the next TPDO2, 4 SYNCs on.
        dump.send("201#06000000")
        answer = syncs_until_tpdo2(dump, drive, "after the RPDO")
        assert ids_of(answer) == [TPDO1, TPDO2], show(answer)
        assert tpdo_values(answer)[2] == State.READY_TO_SWITCH_ON

        # NMT stop: SYNC brings nothing. The drive handles frames in order, so the
        # boot-up answering the reset proves the SYNC before it was handled.
        stopped = dump.send("000#0201")
        dump.send("080#")
        answer = answer_to(dump, drive, "000#8101", (HEARTBEAT,), "boot-up after reset node")
        assert answer == [(HEARTBEAT, BOOT_UP)], show(answer)
        assert dump.frames()[stopped:stopped + 3] == [(NMT, b"\x02\x01"), (SYNC, b""),
                                                      (NMT, b"\x81\x01")]

        # After the reset the CiA 402 state machine starts over, and the first SYNC
        # carries the heartbeat again, now with the operational state.
        dump.send("000#0101")
        answer = answer_to(dump, drive, "080#", (TPDO1, HEARTBEAT),
                           "TPDO1 and heartbeat after the reset")
        assert ids_of(answer) == [TPDO1, HEARTBEAT], show(answer)
        assert dict(answer)[HEARTBEAT] == OPERATIONAL
        for k in range(2):
            answer = answer_to(dump, drive, "080#", (TPDO1,), f"TPDO1 of SYNC {k + 2}")
            assert ids_of(answer) == [TPDO1], show(answer)
        answer = answer_to(dump, drive, "080#", (TPDO1, TPDO2), "TPDOs of SYNC 4")
        assert ids_of(answer) == [TPDO1, TPDO2], show(answer)
        assert tpdo_values(answer)[2] == State.SWITCH_ON_DISABLED
        assert drive.poll() is None
        assert stop_process(drive) == 0, (tmp_path / "drive.log").read_text()


# --------------------------------------------------------------------------
# 3. the conformance suite on vcan0

CONFORMANCE = ROOT / "bench" / "commands" / "conformance.py"


@needs_socketcan()
@pytest.mark.slow
@pytest.mark.timeout(TEST_TIMEOUT_S)
def test_conformance_suite_passes_against_the_emulator_on_vcan0(tmp_path: Path) -> None:
    # Issue 3 brings `hilbench conformance`; until it is there this test skips,
    # saying so, and it becomes the real test without an edit once it lands.
    if not CONFORMANCE.exists():
        pytest.skip("`hilbench conformance` does not exist yet "
                    "(bench/commands/conformance.py, issue 3)")
    if "conformance" not in cli.SUBCOMMANDS:
        pytest.skip("`hilbench conformance` is not wired into bench/cli.py yet (issue 3)")
    # The command line of issue 3 (bad flags fail the run with exit 2). Off the
    # embedded bus the suite tests a node that is already there unless told to
    # start the emulator for the run.
    junit = tmp_path / "conformance.xml"
    log = tmp_path / "emulator.log"
    proc = hilbench("conformance", "--interface", "socketcan", "--channel", CHANNEL,
                    "--node", str(NODE), "--emulator", "--emulator-log", str(log),
                    "--junit", str(junit))
    # The table is long: the message keeps what failed and the summary line.
    lines = proc.stdout.splitlines()
    failed = [ln for ln in lines if " FAIL " in ln or " ERROR " in ln] + lines[-2:]
    assert proc.returncode == 0, "\n".join(
        [*failed, proc.stderr[-3000:], log.read_text()[-2000:] if log.exists() else ""])
    root = ET.parse(junit).getroot()
    suites = [root] if root.tag == "testsuite" else list(root.iter("testsuite"))
    count = {k: sum(int(s.get(k, 0)) for s in suites)
             for k in ("tests", "failures", "errors", "skipped")}
    assert count["failures"] == count["errors"] == 0, count
    assert count["tests"] - count["skipped"] > 0, count


# --------------------------------------------------------------------------
# 3. a recording converted by python-can itself (no SocketCAN needed)


def test_a_recording_converted_to_asc_and_blf_by_python_can_replays_identically(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import can

    # python-can's own reader (the bench's MCAP plugin) and writers (Vector ASC
    # and BLF): the files are python-can's, written without any code of the bench.
    golden = ROOT / "recordings" / "2dof-ppi-15kg.mcap"
    for suffix in (".asc", ".blf"):
        out = tmp_path / f"converted{suffix}"
        count = 0
        with can.LogReader(golden) as reader, can.Logger(out) as writer:
            for msg in reader:
                writer.on_message_received(msg)
                count += 1
        assert count > 1000
        assert cli.main(["replay", "drive", str(out)]) == 0
        stdout = capsys.readouterr().out
        assert f"({suffix[1:]} trace)" in stdout and "identical:" in stdout, stdout
        assert " 0 differing, 0 missing, 0 extra" in stdout, stdout
