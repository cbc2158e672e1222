"""The controller under test: a program of the user's, run and scored by the bench.

Every run here is a real one: broker, drive, recorder and the user's program
as processes on the embedded bus. The programs import nothing from hilbench
(``examples/pd_controller.py``, ``tests/data/bad_master.py``).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bench.config import timing_slack
from bench.scoring import Reference
from tests.procs import alive, children

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "pd_controller.py"
BAD = ROOT / "tests" / "data" / "bad_master.py"
SCENARIO = ROOT / "scenarios" / "external" / "pd_example.toml"
PY = sys.executable


def _run(out: Path, *args: str, timeout: float = 600.0) -> tuple[int, str, dict]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([PY, "-m", "bench.cli", "run", "--duration", "0.12", "--out", str(out),
                           *args], env=env, capture_output=True, text=True,
                          timeout=timeout * timing_slack())
    metrics_path = out / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
    return proc.returncode, proc.stdout + proc.stderr, metrics



def test_the_example_imports_nothing_from_hilbench() -> None:
    tree = ast.parse(EXAMPLE.read_text())
    mods = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import)
            for a in n.names}
    mods |= {n.module.split(".")[0] for n in ast.walk(tree)
             if isinstance(n, ast.ImportFrom) and n.module}
    assert mods <= {"__future__", "argparse", "csv", "math", "os", "struct", "sys", "time", "can"}


@pytest.mark.slow
def test_the_example_controller_passes_its_shipped_scenario(tmp_path: Path) -> None:
    # What CI runs: the example under `hilbench test`, judged by the scenario's criteria.
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    junit = tmp_path / "junit.xml"
    proc = subprocess.run([PY, "-m", "bench.cli", "test", str(SCENARIO), "--results",
                           str(tmp_path / "runs"), "--junit", str(junit), "--quiet"],
                          cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=900 * timing_slack())
    assert proc.returncode == 0, proc.stdout + proc.stderr
    import xml.etree.ElementTree as ET

    root = ET.parse(junit).getroot()
    assert root.get("tests") == "1" and root.get("failures") == "0"
    out = next((tmp_path / "runs").glob("*pd-example"))
    m = json.loads((out / "metrics.json").read_text())
    v = m["verdict"]
    assert v["valid"] and not v.get("failed"), v
    assert {c["name"] for c in m["criteria"]} >= {"overshoot_pct", "settling_time_s",
                                                   "late_cycles", "emcy", "bus_load_pct"}
    assert all(c["passed"] for c in m["criteria"]), m["criteria"]
    assert m["master"]["kind"] == "external" and m["master"]["exit_code"] == 0
    # The drive ran the scenario's time after enable: 0.5 s at 250 us, both ends.
    assert m["cycles"] == 2001
    assert m["wire"]["stop"] == "duration" and m["wire"]["flood_cycles"] == 0
    assert m["wire"]["rpdo_after_sync_us"]["cycles"] >= 2000
    # The PD law brings the arm to the 2 deg target, from the drive's true angle.
    assert abs(m["final_error_deg"]) < 0.02 and m["settling_time_s"] is not None
    assert m["peak_torque_applied_nm"] > 0.1
    # Bus load from the tap's frames: per cycle SYNC, RPDO1, TPDO1 and every 4th SYNC
    # TPDO2 (the default mapping), counted from enable to the end.
    load = m["bus_load"]
    assert load["frames_per_cycle"] == pytest.approx(3.25, abs=0.01)
    assert abs(load["cycles_counted"] - m["cycles"]) <= 1
    assert 0 < load["mean_pct"] <= load["max_pct"] < 100
    crit = {c["name"]: c for c in m["criteria"]}
    assert crit["bus_load_pct"]["measured"] == load["max_pct"]
    # Settling into another band, from the drive's truth (there is no controller channel).
    from bench.scenario.criteria import evaluate

    (same,) = evaluate({"band_deg": 0.0200001, "settling_time_s": 1.0}, m, out)
    assert same["measured"] == pytest.approx(m["settling_time_s"])
    (wide,) = evaluate({"band_deg": 0.1, "settling_time_s": 1.0}, m, out)
    assert wide["passed"] and 0 < wide["measured"] < m["settling_time_s"]
    ref = Reference.read_csv(out / "reference.csv")
    assert ref.arm_deg[0] == 0.0 and ref.arm_deg[-1] == pytest.approx(2.0)
    assert (out / "run.png").stat().st_size > 0
    # The recording holds the drive's channel, every cycle of it.
    from mcap.reader import make_reader

    with open(out / "recording.mcap", "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert any(t.endswith("/drive1/state") for t in topics)
    assert not any(t.endswith("/controller/state") for t in topics)
    # The recording alone gives the same metrics and the plots.
    from bench.cli import main

    again = tmp_path / "again.json"
    assert main(["inspect", str(out / "recording.mcap"), "--metrics", str(again),
                 "--plot", str(tmp_path / "plots")]) == 0
    m2 = json.loads(again.read_text())
    assert m2["verdict"]["valid"] and m2["cycles"] == m["cycles"]
    for key in ("iae_deg_s", "final_error_deg", "peak_torque_applied_nm"):
        assert m2[key] == pytest.approx(m[key], rel=1e-9), key
    assert (tmp_path / "plots" / "run.png").stat().st_size > 0
    # Against another reference (a step to 1 deg), scored as such.
    step = tmp_path / "step.csv"
    step.write_text("time_s,arm_deg\n0,1\n0.5,1\n")
    assert main(["inspect", str(out / "recording.mcap"), "--metrics", str(again),
                 "--reference", str(step)]) in (0, 3)
    assert json.loads(again.read_text())["target_deg"] == 1.0
    step.write_text("time_s,arm_deg\n0,1\n0,2\n")
    assert main(["inspect", str(out / "recording.mcap"), "--metrics", str(again),
                 "--reference", str(step)]) == 2


def test_a_command_that_cannot_start_is_refused_before_anything_runs(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bench.cli import main

    out = tmp_path / "run"
    assert main(["run", "--out", str(out), "--controller-cmd", "no-such-controller-xyz -v"]) == 2
    err = capsys.readouterr()
    text = (err.out + err.err).strip()
    assert "no-such-controller-xyz: command not found" in text
    assert len(text.splitlines()) == 1
    assert not out.exists()
    assert main(["run", "--out", str(out), "--controller-cmd", f"{PY} x.py {{nope}}"]) == 2
    assert "unknown placeholder {nope}" in capsys.readouterr().err
    assert main(["run", "--out", str(out), "--controller-cmd", "true", "--external"]) == 2
    assert not out.exists()


@pytest.mark.slow
@pytest.mark.parametrize(("mode", "reasons"), [
    ("no_nmt", {"never_operational", "controller_exited"}),
    ("no_enable", {"never_enabled", "controller_exited"}),
    ("abuse", {"bus_flood", "malformed_frames"}),
])
def test_a_master_that_breaks_the_contract_fails_with_the_reason(
        tmp_path: Path, mode: str, reasons: set[str]) -> None:
    out = tmp_path / "run"
    code, text, m = _run(out, "--controller-cmd", f"{PY} {BAD} {mode}", "--no-telemetry")
    assert code == 1, text
    v = m["verdict"]
    assert v["failed"] and not v["valid"] and set(v["reasons"]) == reasons, v
    assert "verdict: FAILED" in text
    for reason in reasons:
        assert v["explanations"][reason] in text
    if mode == "abuse":
        # The master still ran the whole scenario: only its conduct failed it.
        assert m["wire"]["stop"] == "duration" and m["cycles"] == 481
        assert m["wire"]["frames_per_cycle_max"] >= 22
        assert m["emergencies"].get("8210", 0) >= 1  # the drive's answer to a short RPDO
        from bench.scenario.criteria import evaluate

        (none,) = evaluate({"emcy": "none"}, m)
        assert not none["passed"] and 0x8210 in none["measured"]
        assert evaluate({"emcy": sorted(int(c, 16) for c in m["emergencies"])}, m)[0]["passed"]


def test_a_program_that_exits_at_once_fails_with_its_exit_code(tmp_path: Path) -> None:
    out = tmp_path / "run"
    code, text, m = _run(out, "--controller-cmd", f"{PY} -c 'import sys; sys.exit(3)'")
    assert code == 1, text
    # That one reason: the drive that never enabled and the recording with no cycle in
    # it follow from it, they are no failures of their own.
    assert m["verdict"]["reasons"] == ["controller_exited"], m["verdict"]
    assert "exited with code 3 after 0 SYNCs" in m["verdict"]["explanations"]["controller_exited"]
    assert m["telemetry"]["refused"] == {} and m["telemetry"]["error"] is None


@pytest.mark.slow
def test_a_master_that_hangs_mid_run_fails_is_stopped_and_leaves_its_recording(
        tmp_path: Path) -> None:
    out = tmp_path / "run"
    start = time.monotonic()
    code, text, m = _run(out, "--controller-cmd", f"{PY} {BAD} hang", "--stall-timeout", "1")
    assert code == 1, text
    assert "controller_stalled" in m["verdict"]["reasons"]
    # Far from its 600 s sleep: the stall was noticed and the program stopped.
    assert time.monotonic() - start < 400 * timing_slack()
    pid = int((out / "master.pid").read_text())
    assert not alive(pid)
    # The recording up to the stall is readable: the drive's cycles until it hung.
    from mcap.reader import make_reader

    with open(out / "recording.mcap", "rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert stats is not None and stats.message_count > 0
    assert 100 <= m["cycles"] < 481
    assert np.isfinite(m["iae_deg_s"])


def test_our_master_knows_only_the_wire_and_the_eds(tmp_path: Path) -> None:
    from bench.controller import master

    tree = ast.parse(Path(master.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not {m for m in imported if m.split(".")[0] == "drive_emulator"}
    units = master.load_process_data(1).units
    assert (units.motor_counts_per_rev, units.arm_counts_per_rev) == (2**17, 2**20)
    assert units.rated_torque_nm == pytest.approx(1.27)
    assert units.max_torque_nm == pytest.approx(2992 * 1.27 / 1000)
    # Another drive's EDS: other encoders and another rated torque, other scaling.
    from protocols.od import DEFAULT_EDS_NAME

    text = (ROOT / "protocols" / DEFAULT_EDS_NAME).read_text()
    for section, old, new in (("[2002sub1]", "131072", "4096"), ("[6076]", "1270", "500")):
        head, tail = text.split(section, 1)
        text = head + section + tail.replace(f"DefaultValue={old}", f"DefaultValue={new}", 1)
    eds = tmp_path / "other.eds"
    eds.write_text(text)
    other = master.load_process_data(1, str(eds)).units
    assert other.motor_counts_per_rev == 4096 and other.rated_torque_nm == pytest.approx(0.5)
    assert other.nm_to_per_mille(0.25) == 500 and other.per_mille_to_nm(-1000) == -0.5


@pytest.mark.slow
def test_external_waits_for_a_master_started_elsewhere(tmp_path: Path) -> None:
    out = tmp_path / "run"
    channel = f"ext{os.getpid()}"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    bench = subprocess.Popen([PY, "-m", "bench.cli", "run", "--external", "--channel", channel,
                              "--duration", "0.12", "--out", str(out), "--no-telemetry"],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 240 * timing_slack()
        while not (out / "reference.csv").exists() and time.monotonic() < deadline:
            assert bench.poll() is None, bench.communicate()[0]
            time.sleep(0.05)
        # Someone else's master, started by hand on the same bus.
        ctrl = subprocess.run([PY, str(EXAMPLE), "--interface", "hilbench", "--channel", channel,
                               "--reference", str(out / "reference.csv")],
                              capture_output=True, text=True, timeout=600 * timing_slack())
        assert ctrl.returncode == 0, ctrl.stderr
        text, _ = bench.communicate(timeout=300 * timing_slack())
    finally:
        if bench.poll() is None:
            bench.kill()
            bench.wait()
    assert bench.returncode == 0, text
    m = json.loads((out / "metrics.json").read_text())
    assert m["master"]["command"] is None and m["cycles"] == 481 and m["verdict"]["valid"]
    # Nobody comes: a failed run, said so, after the wait.
    code, text, m = _run(tmp_path / "nobody", "--external", "--external-wait", "1",
                         "--no-telemetry")
    assert code == 1, text
    assert "no_master" in m["verdict"]["reasons"] and m["verdict"]["failed"]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_a_recorder_that_comes_late_still_gets_the_first_cycle() -> None:
    # The publishers' default: wait for a subscriber and queue the cycles meanwhile.
    import argparse
    import threading

    from bench.telemetry.config import (
        PublishOptions,
        TelemetryConfig,
        add_publish_arguments,
        publish_options_from_args,
    )
    from bench.telemetry.encoding import KIND_BATCH, decode_packet
    from bench.telemetry.publisher import Publisher
    from bench.telemetry.sources import ColumnTap

    parser = argparse.ArgumentParser()
    add_publish_arguments(parser)
    opts = publish_options_from_args(parser.parse_args(["--telemetry", "--run-name", "late"]))
    assert opts is not None and opts.wait_s >= 5.0
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    pub = Publisher(TelemetryConfig(listen=(endpoint,)),
                    PublishOptions("late", batch_cycles=8, wait_s=opts.wait_s))
    t: list[float] = []
    x: list[float] = []
    tap = ColumnTap(pub, "drive1", "state", "test_msgs/msg/X", t, {"x": x})
    for k in range(200):  # the whole run, before anyone listens
        t.append(k * 250e-6)
        x.append(float(k))
        tap.poll()
    tap.flush()
    time.sleep(0.5)
    firsts: list[int] = []
    got = threading.Event()

    def on_sample(sample: object) -> None:
        packet = decode_packet(bytes(sample.payload))  # type: ignore[attr-defined]
        if packet.kind == KIND_BATCH:
            firsts.append(packet.first_seq)
            if packet.first_seq + packet.count >= 200:
                got.set()

    sub_session = TelemetryConfig(connect=(endpoint,)).open("recorder")
    try:
        sub = sub_session.declare_subscriber("hilbench/late/**", on_sample)
        assert got.wait(30 * timing_slack())
        sub.undeclare()
    finally:
        pub.close(timeout_s=5.0)
        sub_session.close()
    assert firsts[0] == 0 and sorted(firsts) == list(range(0, 200, 8))


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_killing_the_run_takes_the_program_under_test_along(tmp_path: Path) -> None:
    import signal

    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.Popen([PY, "-m", "bench.cli", "run", "--duration", "0.12", "--out", str(out),
                            "--no-telemetry", "--stall-timeout", "600",
                            "--controller-cmd", f"{PY} {BAD} hang"],
                           env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           start_new_session=True)
    try:
        deadline = time.monotonic() + 240 * timing_slack()
        while not (out / "master.pid").exists():
            assert run.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(0.1)
        pid = int((out / "master.pid").read_text())
        assert alive(pid)
        run.send_signal(signal.SIGKILL)
        run.wait()
        gone = time.monotonic() + 1.0 * timing_slack()
        while alive(pid) and time.monotonic() < gone:
            time.sleep(0.02)
        assert not alive(pid), "the program outlived the killed run"
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()



@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_ctrl_c_stops_an_external_run_and_leaves_its_recording(tmp_path: Path) -> None:
    import shutil
    import signal

    from mcap.reader import make_reader

    out = tmp_path / "run"
    bus_dir = Path(f"/tmp/hb-extint-{os.getpid()}")  # short: it holds Unix sockets
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HILBENCH_BUS_DIR": str(bus_dir)}
    with open(tmp_path / "run.log", "wb") as log:
        # Its own process group, as a shell's foreground job: Ctrl-C reaches all of it.
        run = subprocess.Popen([PY, "-m", "bench.cli", "run", "--duration", "120", "--out",
                                str(out), "--controller-cmd", f"{PY} {EXAMPLE}"],
                               env=env, stdout=log, stderr=subprocess.STDOUT,
                               process_group=0)
    kids: dict[int, str] = {}
    try:
        deadline = time.monotonic() + 120 * timing_slack()
        while time.monotonic() < deadline:
            kids = children(run.pid)
            names = " ".join(kids.values())
            recording = out / "recording.mcap"
            if all(n in names for n in ("drive_emulator", "pd_controller.py",
                                        "bench.commands.record", "bench.embedded_bus")) \
                    and recording.exists() and recording.stat().st_size > 200_000:
                break  # the loop runs: the drive's cycles reach the file
            assert run.poll() is None, (tmp_path / "run.log").read_text()
            time.sleep(0.1)
        else:
            pytest.fail(f"the run's children did not come up: {kids}")
        time.sleep(0.5)
        os.killpg(run.pid, signal.SIGINT)
        sent = time.monotonic()
        gone: dict[int, float] = {}
        while len(gone) < len(kids) and time.monotonic() - sent < 10:
            gone.update({p: time.monotonic() - sent for p in kids
                         if p not in gone and not alive(p)})
            time.sleep(0.01)
        code = run.wait(60 * timing_slack())
        left = {p: c for p, c in kids.items() if p not in gone}
        assert not left, f"still running 10 s after Ctrl-C: {left}"
        slow = {" ".join(kids[p].split()[1:3]): round(t, 2) for p, t in gone.items()
                if t >= 1.0 * timing_slack()}
        assert not slow, f"children gone only after (s): {slow}"
    finally:
        for p in children(run.pid):
            os.kill(p, signal.SIGKILL)
        if run.poll() is None:
            run.kill()
            run.wait()
        shutil.rmtree(bus_dir, ignore_errors=True)
    text = (tmp_path / "run.log").read_text()
    assert code == 130, text
    assert "interrupted" in text.splitlines()[-1]
    # The run's directory says so: no verdict of a run that did not end.
    m = json.loads((out / "metrics.json").read_text())
    assert m["verdict"]["reasons"] == ["interrupted"] and not m["verdict"]["valid"]
    # What was recorded until then reads with mcap's own reader, the drive's cycles in it.
    with open(out / "recording.mcap", "rb") as f:
        drive = [msg for _, ch, msg in make_reader(f).iter_messages()
                 if ch.topic.endswith("/drive1/state")]
    assert len(drive) > 10
