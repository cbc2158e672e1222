"""The two-link arm on the bench: two nodes on one plant, the MIMO master, conformance."""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from bench import cli
from bench.config import BusConfig
from bench.controller.mimo import build_mimo
from bench.design.two_link_offline import simulate
from bench.recording import read_columns
from bench.runner import RecordingPlan
from bench.two_link_reference import joint_reference
from bench.two_link_run import TwoLinkScenario, aligned, execute, metrics, plot_recording
from drive_emulator.two_link import TwoLinkArm, load_params
from drive_emulator.two_link_node import MAX_CATCH_UP_CYCLES, VOLT_PER_COUNT, TwoLinkDrives
from protocols import cob, nmt
from protocols.cia402 import State
from protocols.nmt import NmtCommand


def _enable(d: TwoLinkDrives, order: tuple[int, ...] = (1, 2)) -> None:
    d.boot()
    d.on_frame(cob.NMT_ID, nmt.encode_command(NmtCommand.START, 0))
    for cw in (0x06, 0x07, 0x0F):
        for n in order:
            d.on_frame(cob.rpdo_id(1, n), struct.pack("<Hh", cw, 0))
        d.on_frame(cob.SYNC_ID, b"")
    assert all(node.drive.state == State.OPERATION_ENABLED for node in d.nodes)


def test_coupled_plant_steps_once_per_sync_with_both_commands() -> None:
    params = load_params()
    drives = TwoLinkDrives(params, record=False)
    _enable(drives)
    reference = TwoLinkArm(params, 1e-3)
    reference.x = list(drives.arm.x)
    rng = np.random.default_rng(1)
    latched = (0.0, 0.0)
    for k in range(40):
        cmd = tuple(int(v) for v in rng.integers(-9000, 9000, size=2))
        # The order the RPDOs come in does not matter.
        for n in ((1, 2) if k % 2 else (2, 1)):
            drives.on_frame(cob.rpdo_id(1, n), struct.pack("<Hh", 0x0F, cmd[n - 1]))
        drives.on_frame(cob.SYNC_ID, b"")
        reference.cycle(latched)
        latched = (cmd[0] * VOLT_PER_COUNT, cmd[1] * VOLT_PER_COUNT)
        assert drives.arm.cycles == drives.nodes[0].axis.cycles == drives.nodes[1].axis.cycles
        assert drives.arm.x == reference.x
    # Each node reports its own joint.
    for j, node in enumerate(drives.nodes):
        assert node.axis.arm_counts == node.axis.arm_encoder.counts(drives.arm.x[2 * j])


def test_m2_step_changes_the_plant_at_its_time() -> None:
    drives = TwoLinkDrives(load_params(), record=False)
    m2 = drives.arm.params.joint2.mass_kg
    drives.schedule_m2(0.0055, m2 + 2.0)
    _enable(drives)
    seen = []
    for _ in range(10):
        drives.on_frame(cob.SYNC_ID, b"")
        seen.append((round(drives.arm.time_s, 6), drives.arm.params.joint2.mass_kg))
    # The first cycle that starts at or after 5.5 ms (6 -> 7 ms) runs with the new mass.
    assert all(kg == m2 for t, kg in seen if t <= 0.006)
    assert all(kg == m2 + 2.0 for t, kg in seen if t >= 0.007)
    with pytest.raises(ValueError, match="m2 step"):
        drives.schedule_m2(-1.0, 3.0)


def test_bench_run_matches_the_offline_loop_and_repeats(tmp_path: Path) -> None:
    """Over CAN in lockstep, the same counts and commands as the offline loop, every cycle;
    a second run, with the recorder, gives the same drive records, bit for bit, and its
    MCAP recording holds both drives' channels and the controller's, row for row."""
    s = TwoLinkScenario(law="h2", reference="step", duration_s=0.25)
    records = []
    outcome = None
    for i in range(2):
        bus = BusConfig(interface="hilbench", channel=f"tl{os.getpid()}x{i}", fd=True)
        out = tmp_path / f"run{i}"
        outcome = execute(s, bus, out, timeout_s=240,
                          recording=RecordingPlan() if i else None)
        records.append(out)
    data = aligned(records[0])
    offline = simulate(build_mimo("h2", 1e-3), load_params(), joint_reference("step"),
                       len(data["t_s"]))
    assert len(data["t_s"]) == 250
    np.testing.assert_array_equal(data["counts"], offline.counts)
    np.testing.assert_array_equal(data["command"], offline.command)
    # The master saw what the drives measured.
    np.testing.assert_array_equal(data["counts"], data["drive_counts"])
    # The arm rose towards 30 deg and the loop is valid.
    m = metrics(s, BusConfig(fd=True), data)
    assert m["verdict"]["valid"]
    assert np.degrees(data["q_rad"][-1]) == pytest.approx([30, 30], abs=1.0)
    with np.load(records[0] / "drive.npz") as a, np.load(records[1] / "drive.npz") as b:
        for key in a.files:
            if key != "stats_json":
                np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        # The recording, read back: every drive cycle of both joints, every master cycle.
        assert outcome is not None and outcome.error is None, outcome
        assert outcome.stats is not None and outcome.stats["lost_samples"] == 0
        mcap = records[1] / "recording.mcap"
        for j in (1, 2):
            rows = read_columns(mcap, f"/drive{j}/state")
            np.testing.assert_array_equal(rows["arm_counts"], b[f"drive{j}_arm_counts"])
            np.testing.assert_array_equal(rows["current_a"], b[f"drive{j}_current_a"])
        # The bus channel: a SYNC per drive cycle, and each node's TPDO1 after each.
        frames = read_columns(mcap, "/bus/frames")
        syncs = int(np.sum(frames["id"] == cob.SYNC_ID))
        assert syncs == len(b["drive1_arm_counts"])
        for n in (1, 2):
            assert int(np.sum(frames["id"] == cob.tpdo_id(1, n))) == syncs
    ctrl = read_columns(mcap, "/controller/state")
    np.testing.assert_array_equal(ctrl["counts1"], data["counts"][:, 0])
    np.testing.assert_array_equal(ctrl["command2"], data["command"][:, 1])
    assert [p.name for p in plot_recording(mcap, tmp_path / "plots")] == ["run.png"]
    assert (tmp_path / "plots" / "run.png").stat().st_size > 10_000


@pytest.mark.slow
def test_realtime_run_counts_its_late_cycles(tmp_path: Path) -> None:
    """`--clock realtime`: SYNC on the wall clock, the late-cycle accounting in
    metrics.json, and an exit code that says whether the run is valid. The host's
    load decides how many cycles are late, so the test holds whatever it is: the
    counts are consistent and the verdict and exit code follow from them."""
    out = tmp_path / "rt"
    code = cli.main(["run", "--robot", "two-link", "--clock", "realtime", "--duration", "0.2",
                     "--no-telemetry", "--interface", "hilbench",
                     "--channel", f"tlrt{os.getpid()}", "--out", str(out)])
    m = json.loads((out / "metrics.json").read_text())
    n = m["cycles"]
    assert m["clock"] == "realtime" and n == 200
    assert 0 <= m["held_cycles"] <= m["late_cycles"] <= n
    # A held cycle sends no RPDO: the drives count it missing at their next SYNC.
    assert m["missing_rpdo_cycles"] >= m["held_cycles"] - 1
    assert m["sync_period"]["count"] == n - 1
    assert m["sim_per_wall"] > 0
    late = max(m["late_cycles"], m["missing_rpdo_cycles"], m["plant_dropped_cycles"]) / n
    late = late > m["max_late_fraction"]
    assert ("late_cycles" in m["verdict"]["reasons"]) == late
    assert code == (0 if m["verdict"]["valid"] else 3)
    # The drives' plant kept the wall clock's time: a cycle per SYNC they handled, and
    # the cycles between late SYNCs, counted.
    with np.load(out / "drive.npz") as d:
        t = d["drive1_time_s"]
        stats = json.loads(str(d["stats_json"]))["drive1"]
        assert round(t[-1] / 1e-3) == len(t) + stats.get("wall_extra_cycles", 0)
        assert m["plant_dropped_cycles"] == stats.get("wall_dropped_cycles", 0)
        assert np.all(np.diff(t) > 0)
        np.testing.assert_array_equal(d["drive1_time_s"], d["drive2_time_s"])


def test_wall_plant_time_runs_the_cycles_between_late_syncs() -> None:
    params = load_params()
    with pytest.raises(ValueError, match="realtime clock"):
        TwoLinkDrives(params, record=False, plant_time="wall")
    d = TwoLinkDrives(params, record=False, clock="realtime", plant_time="wall")
    d.boot(0.0)
    d.on_frame(cob.NMT_ID, nmt.encode_command(NmtCommand.START, 0), 0.0)
    c0 = d.arm.cycles
    # On time, two cycles late, early (the plant never goes back), on time again.
    for now, cycles in ((0.010, c0 + 1), (0.011, c0 + 2), (0.014, c0 + 5), (0.0141, c0 + 6),
                        (0.016, c0 + 7), (0.017, c0 + 8)):
        d.on_frame(cob.SYNC_ID, b"", now)
        assert d.arm.cycles == cycles
        assert all(node.axis.cycles == cycles for node in d.nodes)
    assert d.stats["wall_extra_cycles"] == 2
    # A long gap runs at most MAX_CATCH_UP_CYCLES; the rest is dropped and counted.
    d.on_frame(cob.SYNC_ID, b"", 0.5)
    assert d.arm.cycles == c0 + 8 + MAX_CATCH_UP_CYCLES + 1
    assert d.stats["wall_dropped_cycles"] == round(0.5 / 1e-3) - 17 - MAX_CATCH_UP_CYCLES - 1
    # ... and the schedule goes on from there.
    d.on_frame(cob.SYNC_ID, b"", 0.501)
    assert d.arm.cycles == c0 + 8 + MAX_CATCH_UP_CYCLES + 2


def test_both_nodes_pass_conformance_checks() -> None:
    from bench.conformance import run_suite
    from bench.conformance.emulator import emulator

    bus = BusConfig(interface="hilbench", channel=f"tlc{os.getpid()}", fd=True)
    only = ["nmt.boot_up*", "nmt.reset_node", "sdo.expedited*", "pdo.default_mapping",
            "sync.tpdo_on_every_sync", "heartbeat.producer_period", "cia402.objects",
            "cia402.enable", "cia402.modes", "cia402.mode_voltage", "eds.*"]
    # A loaded machine can take long to start the interpreter and its imports.
    with emulator(bus, 1, robot="two-link", boot_timeout_s=120.0):
        for node in (1, 2):
            b = bus.open()
            try:
                result = run_suite(b, node, only=only)
            finally:
                b.shutdown()
            assert result.passed, result.table(120)
            assert len(result.cases) >= 8


@pytest.mark.parametrize("argv, message", [
    (["run", "--robot", "two-link", "--law", "ppi"], "--law h2 or pid2"),
    (["run", "--law", "h2"], "add --robot two-link"),
    (["run", "--robot", "two-link", "--m2-step", "soon"], "--m2-step"),
    (["conformance", "--robot", "two-link", "--node", "3"], "nodes 1 and 2"),
])
def test_bad_two_link_arguments_exit_2(argv: list[str], message: str, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([*argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
