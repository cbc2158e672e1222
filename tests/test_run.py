"""`hilbench run` end to end: drive and controller as separate processes over the embedded bus."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bench import cli
from bench.identify import frequency_response, modes
from bench.recording import read_series
from bench.records import load_record
from drive_emulator.plant import Load, arm_params
from tests.test_plant import table2_modes

ROOT = Path(__file__).resolve().parents[1]


def hilbench(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def run_ok(out: Path, *args: str) -> dict:
    proc = hilbench("run", "--out", str(out), *args)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, dict]]:
    base = tmp_path_factory.mktemp("runs")
    out = {}
    for name, load in (("15kg", "15"), ("10kg", "10")):
        d = base / name
        out[name] = (d, run_ok(d, "--load", load, "--duration", "1.0"))
    return out


def test_2dof_at_15kg_settles_into_the_band(runs: dict[str, tuple[Path, dict]]) -> None:
    _, m = runs["15kg"]
    assert m["cycles"] == 4000
    assert m["settled"] and m["settling_time_s"] is not None
    assert abs(m["final_error_deg"]) <= 0.02
    assert m["late_cycles"] == 0 and m["missing_rpdo_cycles"] == 0
    assert 0.3 < m["peak_torque_nm"] < 3.8


def test_10kg_with_15kg_feedforward_overshoots_more(runs: dict[str, tuple[Path, dict]]) -> None:
    # The trend of Fig. 8: the feedforward built for 15 kg fits 10 kg worse.
    assert runs["10kg"][1]["overshoot_deg"] > 2 * runs["15kg"][1]["overshoot_deg"]
    assert runs["10kg"][1]["scenario"]["ff_load_kg"] == 15.0


def test_run_writes_a_readable_recording_and_a_plot(runs: dict[str, tuple[Path, dict]]) -> None:
    d, m = runs["15kg"]
    assert (d / "run.png").stat().st_size > 10_000
    drive = read_series(d / "recording.mcap", "/drive1/state")
    ctrl = read_series(d / "recording.mcap", "/controller/state")
    frames = read_series(d / "recording.mcap", "/bus/frames")
    assert len(ctrl) == m["cycles"]
    assert [s["seq"] for s in drive] == list(range(len(drive)))
    # Every SYNC the master sent is on the frame channel, with the TPDOs answering
    # it: TPDO1 every SYNC, TPDO2 every 4th (EDS defaults).
    ids = [f["id"] for f in frames]
    assert ids.count(0x080) == len(drive)
    assert ids.count(0x181) == ids.count(0x080)
    assert ids.count(0x281) == ids.count(0x080) // 4
    # The controller's arm counts are the drive's quantized true position.
    e = m["enable_cycle"]
    assert ctrl[100]["arm_counts"] == math.floor(drive[e + 99]["theta_a"] * 2**20 / (2 * math.pi))


def test_the_default_run_fits_its_bus_with_headroom(runs: dict[str, tuple[Path, dict]]) -> None:
    m = runs["15kg"][1]
    assert m["bus"]["fd"] and m["bus"]["bitrate"] == 1_000_000
    assert m["bus"]["data_bitrate"] == 5_000_000
    load = m["bus_load"]
    # RPDO1 + SYNC + TPDO1 each cycle, TPDO2 every 4th, a heartbeat every 400th.
    assert load["frames_per_cycle"] == pytest.approx(3.25, abs=0.01)
    # README "Bus budget": 141-188 us of 250 us per cycle at worst-case stuffing;
    # the busiest cycle keeps room for an 8-byte SDO frame (55 us).
    assert 50 < load["mean_pct"] < 62
    assert load["max_pct"] < 78
    assert load["overloaded_cycles"] == 0 and "warnings" not in m


def test_a_bus_that_does_not_fit_still_warns(tmp_path: Path) -> None:
    # The same process data on classic CAN at 1 Mbit/s: 221-265 us for SYNC,
    # RPDO1 and TPDO1 alone, more than Ts = 250 us with TPDO2.
    m = run_ok(tmp_path / "classic", "--no-fd", "--duration", "0.15")
    assert not m["bus"]["fd"]
    load = m["bus_load"]
    assert load["mean_pct"] > 95 and load["max_pct"] > 100
    assert load["overloaded_cycles"] >= load["cycles_counted"] // 4
    (warning,) = m["warnings"]
    assert warning.startswith("bus overloaded:") and "CAN 1000000 bit/s" in warning


def test_lockstep_runs_are_deterministic(runs: dict[str, tuple[Path, dict]],
                                        tmp_path: Path) -> None:
    # The same scenario as the module's 15 kg run, once more in processes of its own.
    again = tmp_path / "again"
    run_ok(again, "--load", "15", "--duration", "1.0")
    arrays = []
    for d in (runs["15kg"][0], again):
        with load_record(d / "drive.rec") as drive, load_record(d / "controller.rec") as ctrl:
            arrays.append({**{f"drive.{k}": drive[k] for k in drive.files if k != "stats_json"},
                           **{f"ctrl.{k}": ctrl[k] for k in ctrl.files
                              if k not in ("meta_json", "loop_wall_s")}})
    a, b = arrays
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    # RPDO1 + SYNC + TPDO1 every cycle, TPDO2 every 4th.
    assert len(a["ctrl.frame_id"]) > 3.25 * 4000


@pytest.mark.parametrize("load", list(Load))
def test_modes_through_the_whole_loop_match_table2(load: Load, tmp_path: Path) -> None:
    # An open-loop torque chirp sent by the controller over the bus; the frequency
    # response torque -> motor angle is estimated from the motor encoder counts
    # the controller received.
    d = tmp_path / "chirp"
    run_ok(d, "--law", "chirp", "--load", str(load.kg), "--duration", "2.0")
    with load_record(d / "controller.rec") as ctrl:
        # The torque command of cycle k acts one cycle (SYNC latch) + L later; a
        # delay is only phase, so magnitudes stay as they are.
        tau = ctrl["tau_cmd_nm"][:-2]
        theta = ctrl["motor_counts"][2:] * 2 * math.pi / 2**17
    f, h = frequency_response(tau, theta, 250e-6, nperseg=len(tau) - 1)
    peaks, notches = modes(f, h, (4.0, 120.0))
    r1, r2, a1, a2 = (w / (2 * math.pi) for w in table2_modes(arm_params(load)))
    assert len(peaks) == 2 and len(notches) == 2, (peaks, notches)
    for measured, expected in zip(peaks + notches, (r1, r2, a1, a2), strict=True):
        assert measured == pytest.approx(expected, rel=0.03)


def _refused(capsys: pytest.CaptureFixture[str], *args: str) -> str:
    """``hilbench ARGS`` in this process (nothing starts before the refusal): its stderr,
    after asserting exit code 2."""
    with pytest.raises(SystemExit) as exit_:
        cli.main(list(args))
    err = capsys.readouterr().err
    assert exit_.value.code == 2, err
    return err


def test_a_bad_dead_time_is_refused_before_the_drive_starts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Once found by the drive process after it started (exit 1); now an argument error.
    err = _refused(capsys, "run", "--out", str(tmp_path / "x"), "--dead-time-us", "-5")
    assert "--dead-time-us" in err and not (tmp_path / "x").exists()


def test_bad_arguments_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert "invalid choice" in _refused(capsys, "run", "--load", "11")


def test_ctrl_c_stops_every_process(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "bench.cli", "run", "--out", str(tmp_path / "x"),
         "--duration", "60"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        start_new_session=True)
    # Wait until the controller is cycling (its log exists), then Ctrl-C the group.
    deadline = time.monotonic() + 60
    while not (tmp_path / "x" / "controller.log").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.5)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert b"interrupted" in err
    time.sleep(0.5)
    leftovers = subprocess.run(["pgrep", "-f", str(tmp_path / "x")], capture_output=True)
    assert leftovers.stdout == b"", "processes of the run survived Ctrl-C"


@pytest.mark.parametrize("victim", ["drive_emulator", "bench.controller"])
def test_a_process_that_dies_mid_run_fails_the_run_cleanly(victim: str, tmp_path: Path) -> None:
    out = tmp_path / "x"
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "run", "--out", str(out),
                             "--duration", "60"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    pid = None
    deadline = time.monotonic() + 60
    while pid is None and time.monotonic() < deadline:
        found = subprocess.run(["pgrep", "-f", f"{victim} .*{out}"], capture_output=True,
                               text=True).stdout.split()
        pid = int(found[0]) if found else None
        time.sleep(0.1)
    assert pid is not None, "the run's process never appeared"
    time.sleep(1.0)  # let it cycle
    os.kill(pid, signal.SIGKILL)
    stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 1
    name = "drive emulator" if victim == "drive_emulator" else "controller"
    assert f"{name} exited" in stdout and "-9" in stdout
    time.sleep(0.5)
    leftovers = subprocess.run(["pgrep", "-f", str(out)], capture_output=True)
    assert leftovers.stdout == b""


def test_a_broker_that_dies_mid_run_is_named_as_the_cause(tmp_path: Path) -> None:
    out = tmp_path / "x"
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "run", "--out", str(out),
                             "--duration", "60"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    pid = None
    deadline = time.monotonic() + 60
    while pid is None and time.monotonic() < deadline:
        found = subprocess.run(["pgrep", "-P", str(proc.pid), "-f", "bench.embedded_bus"],
                               capture_output=True, text=True).stdout.split()
        pid = int(found[0]) if found else None
        time.sleep(0.1)
    assert pid is not None, "the run's broker never appeared"
    recording = out / "recording.mcap"
    while time.monotonic() < deadline and not (
            recording.exists() and recording.stat().st_size > 200_000):
        time.sleep(0.1)  # until the loop cycles (telemetry beyond the EDS and metadata)
    os.kill(pid, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 1
    said = stdout + stderr
    assert "embedded bus broker (pid" in said and "killed by SIGKILL" in said, said
    time.sleep(0.5)
    leftovers = subprocess.run(["pgrep", "-f", str(out)], capture_output=True)
    assert leftovers.stdout == b""
