"""Golden recordings: every one replays identical drive- and controller-side today.

The recordings in ``recordings/`` were made by real bench runs (lockstep) with
the commands of ``recordings/golden.json``. A failure here is an unintended
change to the drive's physics or protocol (drive side) or to the master or a
law (controller side), reported as the replay's first divergence; an intended one is accepted with
``hilbench replay drive recordings/FILE --update`` (see recordings/README.md).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from bench import cli
from bench.design.catalog import LAWS
from bench.replay.controller import replay_controller
from bench.replay.drive import DriveSetup, replay_drive, select_node
from bench.replay.golden import MANIFEST, Golden, load_manifest
from bench.replay.program import replay_program
from bench.replay.trace import Trace, TraceError, read_trace
from drive_emulator.node import NodeClock

ROOT = Path(__file__).resolve().parents[1]
RECORDINGS = ROOT / "recordings"
GOLDEN = load_manifest(RECORDINGS)
#: The S-curve move ends 110 ms after the drive is enabled (10 ms start, 100 ms).
MOVE_END_S = 0.11
MAX_BYTES = 400_000
#: Golden recordings made with a shipped law (the others: an external program, a fault).
RUNS = [g for g in GOLDEN if g.kind == "run"]
CONFORMANCE = [g for g in GOLDEN if g.kind == "conformance"]
LAW_GOLDEN = [g for g in RUNS if "--law" in g.run_args]
BUILT_IN = [g for g in RUNS if "--controller-cmd" not in g.run_args]
PROGRAM = [g for g in GOLDEN if "--controller-cmd" in g.run_args]
FAULTED = [g for g in GOLDEN if "--fault" in g.run_args]


def _arg(golden: Golden, flag: str) -> str:
    args = list(golden.run_args)
    return args[args.index(flag) + 1]


def _args(golden: Golden, flag: str) -> list[str]:
    args = list(golden.run_args)
    return [args[i + 1] for i, a in enumerate(args) if a == flag]


def _replay(trace: Trace, **overrides: object) -> tuple[str, bool, int]:
    setup = DriveSetup.from_recording(trace, select_node(trace, None), overrides)
    result = replay_drive(trace, setup)
    return result.comparison.report(), result.comparison.verdict == "identical", result.cycles


def test_every_shipped_law_has_a_golden_recording_at_15kg() -> None:
    plain = [g for g in LAW_GOLDEN if g not in FAULTED]
    assert sorted(_arg(g, "--law") for g in plain) == sorted(LAWS)
    assert PROGRAM and FAULTED and CONFORMANCE, (
        "golden recordings of an external program, of a fault and of a conformance session")
    assert {float(_arg(g, "--load")) for g in RUNS} == {15.0}
    for g in GOLDEN:
        assert g.path.is_file(), f"{g.path} is listed in {MANIFEST} but missing"
        assert g.path.stat().st_size <= MAX_BYTES, f"{g.path} is not small"
        assert g.purpose


@pytest.mark.parametrize("golden", RUNS, ids=[g.path.stem for g in RUNS])
def test_golden_recording_replays_identical_drive_side(golden: Golden) -> None:
    trace = read_trace(golden.path)
    assert not trace.truncated
    scenario = trace.metadata["scenario"]
    # The file is what the manifest says made it, and lockstep (deterministic).
    if golden in LAW_GOLDEN:
        assert scenario["law"] == _arg(golden, "--law")
    assert scenario["faults"] == _args(golden, "--fault")
    assert scenario["load_kg"] == float(_arg(golden, "--load"))
    assert trace.metadata["drive1"]["clock"] == NodeClock.LOCKSTEP.value
    report, identical, cycles = _replay(trace)
    assert identical, f"{golden.path.name} diverges drive-side:\n{report}"
    assert cycles * scenario["ts_us"] * 1e-6 >= MOVE_END_S


@pytest.mark.parametrize("golden", BUILT_IN, ids=[g.path.stem for g in BUILT_IN])
def test_golden_recording_replays_identical_controller_side(golden: Golden) -> None:
    trace = read_trace(golden.path)
    result = replay_controller(trace, select_node(trace, None))
    assert result.law == _arg(golden, "--law")
    assert result.comparison.verdict == "identical", (
        f"{golden.path.name} diverges controller-side:\n{result.comparison.report()}")
    assert not result.notes and result.outputs_got == result.outputs_expected > 0


@pytest.mark.parametrize("golden", PROGRAM, ids=[g.path.stem for g in PROGRAM])
def test_golden_program_replays_identical_and_a_changed_gain_diverges(
        golden: Golden, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """The external program itself, re-run open loop on the recorded drive frames."""
    monkeypatch.chdir(ROOT)  # the manifest's commands are relative to the repository
    trace = read_trace(golden.path)
    command = _arg(golden, "--controller-cmd")
    result = replay_program(trace, select_node(trace, None), command)
    assert result.ok and result.ended == "exited" and result.exit_code == 0, (
        f"{golden.path.name} diverges controller-side:\n{result.comparison.report()}\n"
        f"{result.notes}")
    assert result.comparison.verdict == "identical"
    assert result.outputs_got == result.outputs_expected > 0
    assert result.inputs == sum(fr.cob_id in (0x181, 0x281, 0x701) for fr in trace.frames)
    # The same program with 10 % more position gain: the torque frames tell.
    changed = tmp_path / "pd_gain.py"
    changed.write_text(PD_WITH_GAIN)
    code = cli.main(["replay", "controller", str(golden.path), "--controller-cmd",
                     command.replace("examples/pd_controller.py", f"{changed} 1.1"),
                     "--json", str(tmp_path / "out.json")])
    stdout = capsys.readouterr().out
    assert code == 1, stdout
    assert "program: exited (exit code 0)" in stdout
    assert "first divergence: cycle" in stdout and "0x6071 Target torque" in stdout
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["verdict"] == "divergent" and out["program"]["ok"]
    assert out["signals"]["0x6040"]["differing"] == 0 < out["signals"]["0x6071"]["differing"]


#: examples/pd_controller.py with its position gain scaled by the first argument.
PD_WITH_GAIN = f"""import sys
sys.path.insert(0, {str(ROOT / "examples")!r})
import pd_controller as pd
pd.KP_PER_S *= float(sys.argv.pop(1))
sys.exit(pd.main())
"""


def test_a_changed_law_fails_with_the_divergence_report() -> None:
    golden = next(g for g in LAW_GOLDEN if _arg(g, "--law") == "2dof-ppi" and g not in FAULTED)
    result = replay_controller(read_trace(golden.path), 1, law="ppi")
    report = result.comparison.report()
    assert not result.comparison.ok
    # The feedforward is what 2dof-ppi adds: the torque parts at the start of the move.
    assert "first divergence: cycle" in report and "0x6071 Target torque" in report


def test_a_changed_drive_fails_with_the_divergence_report() -> None:
    trace = read_trace(GOLDEN[0].path)
    report, identical, _ = _replay(trace, dead_time_us=500.0)
    assert not identical
    assert "first divergence: cycle" in report and "0x181" in report


@pytest.mark.parametrize("golden", CONFORMANCE, ids=[g.path.stem for g in CONFORMANCE])
def test_golden_conformance_session_replays_identical_drive_side(golden: Golden) -> None:
    trace = read_trace(golden.path)
    assert not trace.truncated and trace.metadata["drive1"]["clock"] == "realtime"
    assert trace.metadata["conformance"]["args"] == list(golden.run_args)
    setup = DriveSetup.from_recording(trace, select_node(trace, None))
    assert setup.clock == "realtime"
    result = replay_drive(trace, setup)
    assert result.comparison.verdict == "identical", (
        f"{golden.path.name} diverges drive-side:\n{result.comparison.report()}")
    # The whole session from the drive's power-on: its boot-up is compared too, and
    # what the checks asked: SDO answers (aborts among them), boot-ups after the NMT
    # resets, TPDOs at SYNC.
    assert result.power_on_skipped == 0 and not result.notes
    answers = [fr for fr in trace.frames if fr.cob_id == 0x581]
    assert len(answers) > 100 and any(fr.data[0] == 0x80 for fr in answers)
    assert sum(fr.cob_id == 0x701 and fr.data == b"\x00" for fr in trace.frames) > 1
    assert result.cycles > 10 and any(fr.cob_id == 0x181 for fr in trace.frames)
    assert result.comparison.compared == result.outputs_expected == result.outputs_got


@pytest.mark.parametrize("golden", FAULTED, ids=[g.path.stem for g in FAULTED])
def test_the_drive_replay_applies_the_recorded_drive_fault(golden: Golden) -> None:
    trace = read_trace(golden.path)
    setup = DriveSetup.from_recording(trace, 1)
    assert setup.faults == tuple(_args(golden, "--fault"))
    # Without the fault today's drive answers otherwise from the fault's cycle on.
    result = replay_drive(trace, replace(setup, faults=()))
    first = result.comparison.first
    assert first is not None and first.cob_id == 0x181
    assert first.t_s == pytest.approx(0.06, abs=0.001)


def test_run_specific_metadata_does_not_take_part() -> None:
    trace = read_trace(GOLDEN[0].path)
    meta = {k: v for k, v in trace.metadata.items() if k not in ("run", "recorder", "bus")}
    meta["scenario"] = {**meta["scenario"], "seed": 12345}
    _, identical, _ = _replay(replace(trace, metadata=meta))
    assert identical


# -- --update: re-recording on purpose ---------------------------------------------


def hilbench(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ})


def _golden_copy(tmp: Path, golden: Golden, run_args: list[str]) -> Path:
    shutil.copyfile(golden.path, tmp / golden.path.name)
    (tmp / MANIFEST).write_text(json.dumps({"recordings": {
        golden.path.name: {"run": run_args, "purpose": golden.purpose}}}))
    return tmp / golden.path.name


@pytest.mark.slow
def test_update_of_an_unchanged_bench_gives_the_same_frames(tmp_path: Path) -> None:
    golden = next(g for g in LAW_GOLDEN if _arg(g, "--law") == "ppi")
    path = _golden_copy(tmp_path, golden, list(golden.run_args))
    before = path.read_bytes()
    proc = hilbench("replay", "drive", str(path), "--update")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "bus frames (old -> new): identical" in proc.stdout, proc.stdout
    assert "identical: " in proc.stdout.rsplit("replaying it:", 1)[1]
    # A new recording of the same run: other run metadata, the same frames.
    assert path.read_bytes() != before
    assert not list(tmp_path.glob(".*tmp*"))


@pytest.mark.slow
def test_update_of_an_intended_change_shows_it_and_accepts_it(tmp_path: Path) -> None:
    golden = next(g for g in LAW_GOLDEN if _arg(g, "--law") == "ppi")
    path = _golden_copy(tmp_path, golden, [*golden.run_args, "--dead-time-us", "500"])
    assert hilbench("replay", "drive", str(path)).returncode == 0
    proc = hilbench("replay", "drive", str(path), "--update")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    changes, after = proc.stdout.split("replaying it:", 1)
    assert "bus frames (old -> new): divergent" in changes
    assert "first divergence" in changes and "drive1/state.theta_l" in changes
    assert "identical: " in after
    assert read_trace(path).metadata["drive1"]["dead_time_us"] == 500.0


def test_update_refuses_a_file_without_a_command_and_drive_flags(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    golden = GOLDEN[0]
    shutil.copyfile(golden.path, tmp_path / "x.mcap")
    assert cli.main(["replay", "drive", str(tmp_path / "x.mcap"), "--update"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and f"has no {MANIFEST}" in err
    (tmp_path / MANIFEST).write_text(json.dumps({"recordings": {}}))
    assert cli.main(["replay", "drive", str(tmp_path / "x.mcap"), "--update"]) == 2
    assert "is not listed in" in capsys.readouterr().err
    before = golden.path.read_bytes()
    assert cli.main(["replay", "drive", str(golden.path), "--update", "--load", "10"]) == 2
    assert capsys.readouterr().err.strip() == (
        "error: --update re-runs the recorded command; --load does not apply to it")
    assert golden.path.read_bytes() == before


def test_a_manifest_entry_may_not_choose_what_the_recording_chooses(tmp_path: Path) -> None:
    for kind, flag in (("run", "--out"), ("conformance", "--channel")):
        (tmp_path / MANIFEST).write_text(json.dumps({"recordings": {
            "x.mcap": {kind: ["--only", "SDO", flag, "y"]}}}))
        with pytest.raises(TraceError, match=f"{flag} is chosen by the re-recording"):
            load_manifest(tmp_path)
    (tmp_path / MANIFEST).write_text(json.dumps({"recordings": {
        "x.mcap": {"conformance": ["--only", "SDO"]}}}))
    (golden,) = load_manifest(tmp_path)
    assert golden.kind == "conformance"
    assert golden.command == "hilbench conformance --only SDO"


def test_replay_controller_command(capsys: pytest.CaptureFixture[str]) -> None:
    golden = next(g for g in LAW_GOLDEN if _arg(g, "--law") == "2dof-ppi" and g not in FAULTED)
    assert cli.main(["replay", "controller", str(golden.path)]) == 0
    assert "law 2dof-ppi" in capsys.readouterr().out
    assert cli.main(["replay", "controller", str(golden.path), "--law", "ppi"]) == 1
    assert "first divergence: cycle" in capsys.readouterr().out
    trace = read_trace(golden.path)
    realtime = replace(trace, metadata={**trace.metadata, "scenario": {
        **trace.metadata["scenario"], "clock": "realtime"}})
    with pytest.raises(TraceError, match="recorded in real time"):
        replay_controller(realtime, 1)
