"""Replay: a recording onto a real embedded bus, into the drive, and two recordings compared.

The recordings are made by running the bench (``hilbench run``, real
processes, a fraction of a second each); the foreign traces are written by
python-can's own writers; the bus is a real embedded-bus broker with a real
receiver on it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from bench import cli
from bench.embedded_bus import BrokerConfig, BrokerProcess
from bench.replay import bus as bus_replay
from bench.replay.drive import DriveSetup, replay_drive, select_node
from bench.replay.trace import Trace, TraceFrame, read_trace, write_trace
from protocols.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
EDS = ROOT / "protocols" / "hilbench_drive.eds"
DURATION = "0.12"  # the move runs from 10 to 110 ms


def hilbench(*args: str, env: dict[str, str] | None = None,
             timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Three bench runs: a base, the same scenario again, and the 10 kg arm."""
    base = tmp_path_factory.mktemp("replay-runs")
    out = {}
    for name, args in (("base", ()), ("again", ()), ("load10", ("--load", "10"))):
        proc = hilbench("run", "--duration", DURATION, "--out", str(base / name), *args)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        out[name] = base / name
    return out


@pytest.fixture(scope="module")
def trace(runs: dict[str, Path]) -> Trace:
    return read_trace(runs["base"] / "recording.mcap")


# -- drive-side replay ---------------------------------------------------------


def test_an_unchanged_drive_answers_the_recording_identically(runs: dict[str, Path],
                                                              tmp_path: Path) -> None:
    out, plot = tmp_path / "drive.json", tmp_path / "drive.png"
    proc = hilbench("replay", "drive", str(runs["base"] / "recording.mcap"), "--json", str(out),
                    "--plot", str(plot))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "identical:" in proc.stdout
    summary = json.loads(out.read_text())
    assert summary["verdict"] == "identical"
    # Every drive frame of the run was compared: TPDO1 at every SYNC, TPDO2 at every 4th.
    assert summary["signals"]["0x6064"]["count"] == summary["cycles"]
    assert summary["signals"]["0x6041"]["count"] == summary["cycles"] // 4
    assert summary["compared"] == summary["outputs_expected"] == summary["outputs_got"]
    assert summary["first_divergence"] is None
    assert plot.stat().st_size > 10_000


def test_a_drive_with_another_load_diverges_where_the_arm_moves(trace: Trace) -> None:
    node = select_node(trace, None)
    setup = DriveSetup.from_recording(trace, node)
    same = replay_drive(trace, setup).comparison
    assert same.verdict == "identical"
    changed = replay_drive(trace, replace(setup, load_kg=10.0)).comparison
    assert changed.verdict == "divergent"
    first = changed.first
    assert first is not None and first.cob_id == 0x181
    # Nothing moves before the move starts (10 ms = cycle 40): the drives agree until then.
    assert first.cycle > 40 and first.t_s > 0.01
    assert changed.signals["0x60E4:01"].max_abs > 0
    # Open loop: the recorded torque commands are replayed, so the torque actual agrees.
    assert changed.signals["0x6077"].max_abs == 0


def test_a_lower_torque_limit_shows_in_the_torque_actual(trace: Trace) -> None:
    setup = DriveSetup.from_recording(trace, 1)
    result = replay_drive(trace, replace(setup, max_torque_nm=0.3)).comparison
    assert result.verdict == "divergent"
    assert result.signals["0x6077"].differing > 0
    # 0.3 Nm of 1.27 Nm rated is 236 per mille: the replayed drive never exceeds it.
    assert max(abs(v) for v in result.signals["0x6077"].got) <= 237


def test_the_cli_names_the_first_divergence_and_accepts_it_within_tolerance(
        runs: dict[str, Path], tmp_path: Path) -> None:
    rec = str(runs["base"] / "recording.mcap")
    proc = hilbench("replay", "drive", rec, "--load", "10")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    line = next(x for x in proc.stdout.splitlines() if x.startswith("first divergence"))
    assert "COB-ID 0x181" in line and "expected" in line and "got" in line
    out = tmp_path / "tol.json"
    proc = hilbench("replay", "drive", rec, "--load", "10", "--json", str(out),
                    "--tol", "0x6064=100000", "--tol", "0x60e4:1=100000")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads(out.read_text())
    assert summary["verdict"] == "within tolerance"
    assert 0 < summary["signals"]["0x60E4:01"]["max_abs"] <= 100000
    assert summary["signals"]["0x60E4:01"]["tolerance"] == 100000


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".log"])
def test_a_trace_written_by_python_can_replays_identically(trace: Trace, tmp_path: Path,
                                                           suffix: str) -> None:
    path = tmp_path / f"converted{suffix}"
    assert write_trace(trace.frames, path) == len(trace.frames)
    proc = hilbench("replay", "drive", str(path))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"({suffix[1:]} trace)" in proc.stdout and "identical:" in proc.stdout


def test_a_logger_s_own_frames_before_the_boot_up_do_not_hide_the_power_on(
        trace: Trace, tmp_path: Path) -> None:
    # A candump log of a vcan run holds the witness's marker frames (another ID, no
    # node's) before the drive boots: the power-on is in the trace and is compared.
    assert trace.frames[0].cob_id == 0x701 and trace.frames[0].data == b"\x00"
    first = trace.frames[0]
    marker = replace(first, cob_id=0x7FE, data=b"\x00", t_s=first.t_s - 1e-3)
    path = _frames_to(tmp_path / "marked.log", [marker, *trace.frames])
    proc = hilbench("replay", "drive", str(path))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "identical:" in proc.stdout and "power-on" not in proc.stdout


# -- bad input -----------------------------------------------------------------


@pytest.fixture
def here(capsys: pytest.CaptureFixture[str]
         ) -> Callable[..., subprocess.CompletedProcess[str]]:
    """``hilbench ARGS`` in this process, for refusals decided before anything starts
    (the process start is what a subprocess would add; exit codes as ``main`` returns them)."""
    def run(*args: str) -> subprocess.CompletedProcess[str]:
        capsys.readouterr()
        code = cli.main(list(args))
        out = capsys.readouterr()
        return subprocess.CompletedProcess(args, code, out.out, out.err)
    return run


def _bad(proc: subprocess.CompletedProcess[str], *words: str) -> None:
    assert proc.returncode == 2, proc.stdout + proc.stderr
    err = proc.stderr.strip().splitlines()
    assert err and err[-1].startswith("error: "), proc.stderr
    for w in words:
        assert w in err[-1], err[-1]


def test_an_unknown_format_is_refused(tmp_path: Path, here: Callable[..., Any]) -> None:
    path = tmp_path / "trace.xyz"
    path.write_text("not a trace\n")
    _bad(here("replay", "drive", str(path)), "unknown trace format", ".xyz")
    _bad(here("replay", "bus", str(path)), "unknown trace format")
    fake = tmp_path / "fake.mcap"
    fake.write_bytes(b"not mcap at all")
    _bad(here("replay", "drive", str(fake)), "not an MCAP file")


def test_a_truncated_recording_is_refused_unless_accepted(runs: dict[str, Path],
                                                          tmp_path: Path) -> None:
    data = (runs["base"] / "recording.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    out = tmp_path / "cut.json"
    _bad(hilbench("replay", "drive", str(cut), "--json", str(out)), "truncated")
    assert not out.exists()
    proc = hilbench("replay", "drive", str(cut), "--accept-truncated", "--json", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "truncated" in proc.stderr and "intact" in proc.stdout
    summary = json.loads(out.read_text())
    full = read_trace(runs["base"] / "recording.mcap")
    assert 0 < summary["cycles"] < sum(f.cob_id == 0x080 for f in full.frames)
    assert summary["verdict"] == "identical"


def test_a_recording_made_with_another_pdo_mapping_is_refused(runs: dict[str, Path],
                                                              tmp_path: Path) -> None:
    # The process data before TPDO2 moved to every 4th SYNC.
    old = EDS.read_text().replace("[1801sub2]\nParameterName=Transmission type\n"
                                  "ObjectType=0x7\nDataType=0x0005\nAccessType=rw\n"
                                  "DefaultValue=4", "[1801sub2]\nParameterName=Transmission "
                                  "type\nObjectType=0x7\nDataType=0x0005\nAccessType=rw\n"
                                  "DefaultValue=1")
    assert old != EDS.read_text()
    eds = tmp_path / "old.eds"
    eds.write_text(old)
    _bad(hilbench("replay", "drive", str(runs["base"] / "recording.mcap"), "--eds", str(eds)),
         "another PDO mapping", "0x1801:02", "recording 0x4, EDS 0x1")


def _frames_to(path: Path, frames: list[TraceFrame]) -> Path:
    write_trace(frames, path)
    return path


def test_a_foreign_trace_with_other_pdo_lengths_is_refused(trace: Trace,
                                                           tmp_path: Path) -> None:
    frames = [replace(f, data=f.data[:6]) if f.cob_id == 0x181 else f for f in trace.frames]
    _bad(hilbench("replay", "drive", str(_frames_to(tmp_path / "short.log", frames))),
         "TPDO1", "6 bytes", "maps 8", "another PDO mapping")


def test_a_trace_without_sync_is_refused(trace: Trace, tmp_path: Path) -> None:
    frames = [f for f in trace.frames if f.cob_id != 0x080]
    _bad(hilbench("replay", "drive", str(_frames_to(tmp_path / "nosync.asc", frames))),
         "no SYNC")


def test_frames_of_several_nodes_need_a_choice(trace: Trace, tmp_path: Path) -> None:
    frames: list[TraceFrame] = []
    for f in trace.frames:
        frames.append(f)
        if f.cob_id == 0x181:
            frames.append(replace(f, cob_id=0x182))
    path = _frames_to(tmp_path / "two.log", frames)
    _bad(hilbench("replay", "drive", str(path)), "nodes 1, 2", "--node")
    proc = hilbench("replay", "drive", str(path), "--node", "1")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    _bad(hilbench("replay", "drive", str(path), "--node", "5"), "node 5 sent no frames")


def test_bad_tolerances_are_refused(runs: dict[str, Path], here: Callable[..., Any]) -> None:
    rec = str(runs["base"] / "recording.mcap")
    _bad(here("replay", "drive", rec, "--tol", "0x6064"), "--tol")
    _bad(here("replay", "drive", rec, "--tol", "0x6064=-1"), "--tol")


# -- onto a bus ----------------------------------------------------------------


@pytest.fixture
def embedded(tmp_path: Path) -> Iterator[str]:
    rt = str(tmp_path / "rt")
    os.makedirs(rt)
    with BrokerProcess(BrokerConfig(channel="rp", runtime_dir=rt,
                                    data_bitrate=5_000_000)):
        yield rt


def _drain(bus: can.BusABC, timeout: float = 1.0) -> list[can.Message]:
    got = []
    while (msg := bus.recv(timeout=timeout)) is not None:
        got.append(msg)
        timeout = 0.2
    return got


def test_play_puts_every_frame_on_the_bus_in_order_on_schedule(trace: Trace,
                                                               embedded: str) -> None:
    plan = bus_replay.schedule(trace.frames)
    with can.Bus(interface="hilbench", channel="rp", runtime_dir=embedded, fd=True) as rx, \
            can.Bus(interface="hilbench", channel="rp", runtime_dir=embedded, fd=True) as tx:
        stats = bus_replay.play(tx, bus_replay.messages_for(plan.frames, True), plan.offsets_s)
        got = _drain(rx)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (f.cob_id, f.data) for f in trace.frames]
    assert stats.frames == len(trace.frames) and stats.send_errors == 0
    # Never early: a frame goes out at its deadline or after it.
    assert stats.errors_s.min() >= 0
    assert stats.wall_s >= trace.span_s
    s = stats.summary()
    assert s["abs_error_p50_us"] <= s["abs_error_p99_us"] <= s["abs_error_max_us"]


def test_schedule_speed_loops_and_gaps() -> None:
    frames = [TraceFrame(i, t, 0x80, b"") for i, t in enumerate((10.0, 10.001, 10.001, 15.0))]
    plan = bus_replay.schedule(frames)
    assert np.allclose(plan.offsets_s, [0, 0.001, 0.001, 5.0])
    assert np.allclose(bus_replay.schedule(frames, speed=2).offsets_s, [0, 0.0005, 0.0005, 2.5])
    assert np.allclose(bus_replay.schedule(frames, skip_gaps_s=0.5).offsets_s,
                       [0, 0.001, 0.001, 0.501])
    two = bus_replay.schedule(frames, loops=2)
    assert len(two.frames) == 8 and np.all(np.diff(two.offsets_s) >= 0)
    assert two.offsets_s[4] > two.offsets_s[3]
    with pytest.raises(ConfigError):
        bus_replay.schedule(frames, speed=0)


def test_the_cli_filters_loops_and_reports_both_players(runs: dict[str, Path], trace: Trace,
                                                        embedded: str, tmp_path: Path) -> None:
    out = tmp_path / "bus.json"
    with can.Bus(interface="hilbench", channel="rp", runtime_dir=embedded, fd=True) as rx:
        proc = hilbench("replay", "bus", str(runs["base"] / "recording.mcap"), "--channel", "rp",
                        "--include", "0x080,0x181", "--exclude-node", "1", "--loop", "2",
                        "--baseline", "--json", str(out), env={"HILBENCH_BUS_DIR": embedded})
        assert proc.returncode == 0, proc.stdout + proc.stderr
        got = _drain(rx)
    syncs = sum(f.cob_id == 0x080 for f in trace.frames)
    # 0x181 is node 1's TPDO1, excluded by node; two loops, twice (ours, then the baseline).
    assert [m.arbitration_id for m in got] == [0x080] * (syncs * 4)
    summary = json.loads(out.read_text())
    players = [p["player"] for p in summary["players"]]
    assert players == ["hilbench", "python-can MessageSync"]
    assert all(p["frames"] == syncs * 2 for p in summary["players"])
    assert "end drift" in proc.stdout


def test_a_frame_filter_that_keeps_nothing_is_bad_input(runs: dict[str, Path],
                                                        here: Callable[..., Any]) -> None:
    _bad(here("replay", "bus", str(runs["base"] / "recording.mcap"), "--include", "0x7FF"),
         "no frame passes")
    _bad(here("replay", "bus", str(runs["base"] / "recording.mcap"), "--include", "zz"),
         "no COB-ID")


# -- compare -------------------------------------------------------------------


def test_the_same_scenario_twice_compares_identical(runs: dict[str, Path],
                                                    tmp_path: Path) -> None:
    out, plot = tmp_path / "cmp.json", tmp_path / "cmp.png"
    proc = hilbench("compare", str(runs["base"]), str(runs["again"]), "--json", str(out),
                    "--plot", str(plot))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads(out.read_text())
    assert summary["verdict"] == "identical"
    assert summary["frames"]["verdict"] == "identical"
    assert summary["fields"]["drive1/state.theta_l"]["max_abs"] == 0
    assert summary["metrics"]["overshoot_deg"]["base"] == summary["metrics"]["overshoot_deg"]["new"]
    assert plot.stat().st_size > 10_000


def test_another_load_compares_divergent_with_its_first_divergence(runs: dict[str, Path],
                                                                   tmp_path: Path) -> None:
    out = tmp_path / "cmp.json"
    proc = hilbench("compare", str(runs["base"]), str(runs["load10"]), "--json", str(out))
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "first divergence (streams)" in proc.stdout and "verdict: divergent" in proc.stdout
    summary = json.loads(out.read_text())
    assert summary["frames"]["first_divergence"]["t_s"] > 0.01
    theta = summary["fields"]["drive1/state.theta_l"]
    assert theta["max_abs"] > 0 and theta["first_t_s"] > 0.01
    m = summary["metrics"]["iae_deg_s"]
    assert m["new"] != m["base"]
    # A tolerance that covers the difference makes that field pass.
    proc = hilbench("compare", str(runs["base"]), str(runs["load10"]), "--json", str(out),
                    "--tol", f"theta_l={theta['max_abs'] * 1.01}")
    assert json.loads(out.read_text())["fields"]["drive1/state.theta_l"]["first_t_s"] is None


def test_compare_refuses_missing_and_truncated_recordings(runs: dict[str, Path],
                                                          tmp_path: Path) -> None:
    _bad(hilbench("compare", str(runs["base"]), str(tmp_path / "nothing")), "no recording")
    data = (runs["again"] / "recording.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    _bad(hilbench("compare", str(runs["base"]), str(cut)), "truncated")


# -- the comparison itself -------------------------------------------------------


def test_compare_matches_per_cob_id_and_counts_what_differs() -> None:
    from bench.replay.compare import OutFrame, PdoDecoder, compare
    from protocols import od as od_module

    decoder = PdoDecoder(od_module.load_default(1))

    def tpdo1(seq: int, motor: int, arm: int) -> OutFrame:
        data = motor.to_bytes(4, "little", signed=True) + arm.to_bytes(4, "little", signed=True)
        return OutFrame(TraceFrame(seq, seq * 250e-6, 0x181, data), seq,
                        decoder.decode(0x181, data))

    hb = OutFrame(TraceFrame(9, 0.0, 0x701, b"\x05"), 0)
    expected = [tpdo1(1, 100, 10), hb, tpdo1(2, 200, 20), tpdo1(3, 300, 30)]
    # Another interleaving of the identifiers is no difference.
    assert compare(expected, [hb, *expected[:1], *expected[2:]]).verdict == "identical"
    got = [tpdo1(1, 100, 10), hb, tpdo1(2, 203, 20), tpdo1(3, 300, 31), tpdo1(4, 1, 1)]
    exact = compare(expected, got)
    assert (exact.identical, exact.differing, exact.missing, exact.extra) == (2, 2, 0, 1)
    assert exact.first is not None and exact.first.cycle == 2 and exact.first.what.startswith(
        "0x6064") and (exact.first.expected, exact.first.got) == ("200", "203")
    assert exact.signals["0x6064"].max_abs == 3 and exact.signals["0x60E4:01"].max_abs == 1
    loose = compare(expected, got[:4], {"0x6064": 3, "0x60E4:01": 1})
    assert loose.verdict == "within tolerance" and loose.ok
    tight = compare(expected, got[:4], {"0x6064": 2.9, "0x60E4:01": 1})
    assert tight.verdict == "divergent" and tight.differing == 1
    short = compare(expected, got[:2])
    assert short.missing == 2 and not short.ok
    assert compare(expected, [*expected[:1], OutFrame(TraceFrame(9, 0.0, 0x701, b"\x7f"), 0),
                              *expected[2:]]).first.what.startswith("heartbeat")


# -- controller-side replay of a program (--controller-cmd) ------------------------

PD_GOLDEN = ROOT / "recordings" / "pd-example-15kg.mcap"


def test_a_program_that_fails_fails_the_replay(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    code = cli.main(["replay", "controller", str(PD_GOLDEN), "--controller-cmd",
                     "{python} -c \"import sys; print('error: no drive here'); sys.exit(3)\"",
                     "--json", str(tmp_path / "out.json")])
    stdout = capsys.readouterr().out
    assert code == 1, stdout
    assert "program: exited (exit code 3)" in stdout
    assert "the program exited with code 3: no drive here" in stdout
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["program"] == {"ended": "exited", "exit_code": 3, "ok": False,
                              "log": "no drive here"}
    assert out["missing"] == out["outputs_expected"] > 0


def test_a_hung_program_is_stopped_at_the_timeout_with_its_children(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pids = tmp_path / "pids"
    # The program starts a child and both hang: the whole group must go.
    hang = tmp_path / "hang.py"
    hang.write_text(
        "import os, subprocess, sys, time\n"
        "child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)'])\n"
        f"open({str(pids)!r}, 'w').write(f'{{os.getpid()}} {{child.pid}}')\n"
        "time.sleep(120)\n")
    code = cli.main(["replay", "controller", str(PD_GOLDEN), "--controller-cmd",
                     f"{{python}} {hang}", "--timeout", "4"])
    stdout = capsys.readouterr().out
    assert code == 1, stdout
    assert "program: timeout" in stdout
    assert "did not finish within 4 s and was stopped" in stdout
    for pid in map(int, pids.read_text().split()):
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(
            f"/proc/{pid}/status").read_text(), f"pid {pid} outlived the replay"


def test_a_program_that_cannot_start_is_bad_input(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    for cmd, why in (("./no-such-program --node {node}", "command not found"),
                     ("{python} x.py {nodes}", "unknown placeholder {nodes}")):
        code = cli.main(["replay", "controller", str(PD_GOLDEN), "--controller-cmd", cmd,
                         "--json", str(tmp_path / "out.json")])
        out, err = capsys.readouterr()
        assert code == 2, out + err
        assert err.startswith("error: --controller-cmd") and why in err
        assert len(err.strip().splitlines()) == 1 and not out
        assert not (tmp_path / "out.json").exists()
    with pytest.raises(SystemExit) as exited:
        cli.main(["replay", "controller", str(PD_GOLDEN), "--law", "ppi",
                  "--controller-cmd", "{python} x.py"])
    assert exited.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_ctrl_c_stops_the_program_and_its_bus(tmp_path: Path) -> None:
    import signal
    import time

    pids = tmp_path / "pids"
    hang = tmp_path / "hang.py"
    hang.write_text(f"import os, time\nopen({str(pids)!r}, 'w').write(str(os.getpid()))\n"
                    "time.sleep(120)\n")
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "replay", "controller",
                             str(PD_GOLDEN), "--controller-cmd", f"{{python}} {hang}"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 120
        while not pids.exists() or not pids.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.05)
        children = [int(x) for x in Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
                    .read_text().split()]
        program = int(pids.read_text())
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, out + err
    assert "interrupted" in err
    # The program and the broker (the replay's other child) are gone with it.
    assert program in children and len(children) >= 2
    for pid in children:
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(
            f"/proc/{pid}/status").read_text(), f"pid {pid} outlived the replay"
