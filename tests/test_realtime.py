"""Real time: a run counts its late cycles and SYNC jitter, and says when it is not valid.

The whole-run test is a real ``--clock realtime`` run (broker, drive and
controller processes) on a shared machine, so it asserts what must hold at any
load: every figure is there and consistent, the verdict follows the
threshold, and the arm stays near its target instead of running away on old
samples. The master's handling of stale samples is tested cycle by cycle in
``tests/test_master.py`` against a scripted drive.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench.commands._args import EXIT_INVALID, EXIT_OK
from bench.config import BusConfig, timing_slack
from bench.metrics import MAX_LATE_FRACTION, move_metrics, verdict
from bench.records import load_record
from bench.runner import Scenario, run
from drive_emulator.axis import Axis
from drive_emulator.node import MAX_SYNC_GAP_S, DriveNode, NodeClock
from drive_emulator.plant import arm_params
from drive_emulator.runner import _bus_time, sync_period
from tests.test_node_services import SYNC, enable, start, write_ok

TS = 250e-6


def _torque_node(clock: NodeClock) -> DriveNode:
    """An enabled CST drive with 0x6071 = 500 per mille (0.635 Nm), set by SDO."""
    node = DriveNode(1, Axis(arm_params()), record=True, clock=clock,
                      plant_time="wall" if clock is NodeClock.REALTIME else "sync")
    node.boot(0.0)
    write_ok(node, 0x6060, 0, 10, 1, signed=True)
    start(node)
    enable(node)
    write_ok(node, 0x6071, 0, 500, 2, signed=True)
    return node


def test_the_realtime_plant_advances_by_the_wall_time_between_syncs() -> None:
    rt = _torque_node(NodeClock.REALTIME)
    lock = _torque_node(NodeClock.LOCKSTEP)
    # SYNCs late and early around a 250 us grid: 1, 3, 0.5 (rounded to the
    # sub-step of 62.5 us: 2 sub-steps), 1.5, 2 cycles.
    gaps = [1.0, 3.0, 0.5, 1.5, 2.0]
    t = 10.0
    for gap in gaps:
        t += gap * TS
        rt.on_frame(SYNC, b"", t)
    for _ in range(int(sum(gaps))):
        lock.on_frame(SYNC, b"")
    # The first SYNC is one cycle, then the wall time between SYNCs.
    assert rt.axis.time_s == pytest.approx(sum(gaps) * TS, abs=1e-12)
    assert lock.axis.time_s == pytest.approx(sum(gaps) * TS, abs=1e-12)
    # Same torque held throughout: the same motion as the lockstep plant over
    # the same simulated time, although the cycles had other lengths.
    assert rt.axis.arm.x[1] > 1.0  # the motor did accelerate
    np.testing.assert_allclose(rt.axis.arm.x, lock.axis.arm.x, rtol=1e-9, atol=1e-12)
    assert rt.record is not None
    assert np.diff(rt.record.time_s) == pytest.approx(np.array(gaps[1:]) * TS, abs=1e-12)


def test_a_realtime_node_for_tools_keeps_one_cycle_per_sync() -> None:
    # Wall-clock timers, SYNC-stepped plant (what the conformance suite and
    # CANopen tools get): gaps of seconds between SYNCs are still one Ts each.
    node = DriveNode(1, Axis(arm_params()), record=False, clock=NodeClock.REALTIME)
    node.boot(0.0)
    for k in range(3):
        node.on_frame(SYNC, b"", 2.0 * k)
    assert node.axis.time_s == pytest.approx(3 * TS)
    with pytest.raises(ValueError, match="needs the realtime clock"):
        DriveNode(1, Axis(arm_params()), plant_time="wall")


def test_a_late_sync_finds_the_drive_having_run_its_own_cycles_in_csv() -> None:
    def csv_node(clock: NodeClock) -> DriveNode:
        node = DriveNode(1, Axis(arm_params()), record=True, clock=clock,
                      plant_time="wall" if clock is NodeClock.REALTIME else "sync")
        node.boot(0.0)
        write_ok(node, 0x6060, 0, 9, 1, signed=True)  # CSV: the drive's velocity loop
        start(node)
        enable(node)
        write_ok(node, 0x60FF, 0, 200_000, 4, signed=True)  # motor counts/s
        return node

    rt, lock = csv_node(NodeClock.REALTIME), csv_node(NodeClock.LOCKSTEP)
    t = 5.0
    for _ in range(40):  # after the first (one cycle), every SYNC two cycles late
        t += 3 * TS
        rt.on_frame(SYNC, b"", t)
    for _ in range(1 + 3 * 39):
        lock.on_frame(SYNC, b"")
    # Between the SYNCs the velocity loop ran at its own Ts: the same motion as
    # with a SYNC every cycle (held to a loop that saw only every third sample,
    # the motor would not follow the same path).
    assert lock.axis.arm.x[1] > 0.1
    np.testing.assert_allclose(rt.axis.arm.x, lock.axis.arm.x, rtol=1e-6, atol=1e-9)
    assert rt.axis.time_s == pytest.approx(lock.axis.time_s, abs=1e-9)


def test_the_realtime_plant_keeps_pace_with_the_wall_clock_over_many_jittered_syncs() -> None:
    node = _torque_node(NodeClock.REALTIME)
    rng = np.random.default_rng(7)
    t0 = t = 50.0
    node.on_frame(SYNC, b"", t)
    for _ in range(2000):
        t += TS + rng.uniform(-100e-6, 100e-6)  # never a whole number of sub-steps
        node.on_frame(SYNC, b"", t)
    # The rounding of each period carries over: no drift, at most half a sub-step off.
    assert node.axis.time_s == pytest.approx(TS + (t - t0), abs=TS / 4 / 2 + 1e-9)


def test_a_long_pause_between_syncs_advances_the_plant_at_most_the_cap() -> None:
    node = _torque_node(NodeClock.REALTIME)
    node.on_frame(SYNC, b"", 1.0)
    node.on_frame(SYNC, b"", 1.0 + 5.0)
    assert node.stats["sync_gap_capped"] == 1
    assert node.axis.time_s == pytest.approx(TS + MAX_SYNC_GAP_S, abs=1e-9)
    # After the pause the plant is on the wall clock again from where it stands.
    node.on_frame(SYNC, b"", 6.0 + 2 * TS)
    assert node.axis.time_s == pytest.approx(3 * TS + MAX_SYNC_GAP_S, abs=1e-9)
    assert np.isfinite(node.axis.arm.x).all()


def test_sync_period_is_the_deviation_from_ts_after_the_enable_sequence() -> None:
    ts = 250e-6
    # The enable sequence runs unpaced (the first, short period), then one late SYNC.
    arrivals = np.cumsum([0.0, 1e-5, ts, ts, ts + 400e-6, ts - 400e-6, ts])
    got = sync_period(arrivals.tolist(), ts)
    assert got["count"] == 5
    assert got["p50_us"] == pytest.approx(0.0, abs=1e-6)
    assert got["max_us"] == pytest.approx(400.0, rel=1e-6)
    assert got["p50_us"] <= got["p99_us"] <= got["max_us"]
    assert sync_period([0.0], ts)["count"] == 0


def test_a_sync_is_timed_by_its_bus_stamp_within_arrival_and_order() -> None:
    offset = 1.7e9  # time.time() - time.monotonic()
    # Stamped 3 ms before a late read: the stamp counts.
    assert _bus_time(offset + 10.0, offset, 10.003, 9.0) == pytest.approx(10.0)
    # A stamp from the future (another host's clock) is cut to the arrival,
    # one before the previous SYNC to that one, and no stamp is the arrival.
    assert _bus_time(offset + 11.0, offset, 10.003, 9.0) == pytest.approx(10.003)
    assert _bus_time(offset + 8.0, offset, 10.003, 9.0) == pytest.approx(9.0)
    assert _bus_time(0.0, offset, 10.003, 9.0) == 10.003


def _still_metrics():
    t = np.arange(4000) * 250e-6
    ref = np.where(t > 0.1, 2.0, 20.0 * t)
    return move_metrics(t, ref, ref, np.zeros_like(t), 0.0, move_end_s=0.1,
                        torque_limit_nm=3.8)


def test_the_late_threshold_defaults_to_one_percent_and_is_configurable() -> None:
    m = _still_metrics()
    assert MAX_LATE_FRACTION == 0.01
    assert verdict(m, late_fraction=0.009)["valid"]
    v = verdict(m, late_fraction=0.02)
    assert not v["valid"] and v["reasons"] == ["late_cycles"]
    assert "2.00 % of the cycles ran late" in v["explanations"]["late_cycles"]
    assert verdict(m, late_fraction=0.02, max_late_fraction=0.05)["valid"]
    assert verdict(m, late_fraction=1.0, max_late_fraction=1.0)["valid"]


def test_a_realtime_run_counts_its_lateness_and_keeps_the_arm_near_its_target(
        tmp_path: Path) -> None:
    s = Scenario(clock="realtime", duration_s=1.0)
    result = run(s, BusConfig(channel=f"rt{id(tmp_path) % 100000}"), tmp_path / "rt")
    m = result.metrics
    n = m["cycles"]
    assert n == 4000
    assert 0 <= m["late_cycles"] <= n and 0 <= m["missing_rpdo_cycles"] <= n + 1
    # The master holds its command (sends no RPDO) in a cycle without samples,
    # so the drive sees at least those cycles without a command (give or take
    # the first and the shutdown cycle).
    assert m["held_cycles"] <= m["late_cycles"]
    assert m["missing_rpdo_cycles"] >= m["held_cycles"] - 2
    # The drive timed every SYNC of the loop, the enable sequence's excepted.
    sync = m["sync_period"]
    assert abs(sync["count"] - n) <= 3
    assert 0.0 <= sync["p50_us"] <= sync["p99_us"] <= sync["max_us"]
    late = max(m["late_cycles"], m["missing_rpdo_cycles"]) / n
    if late > MAX_LATE_FRACTION:
        assert "late_cycles" in m["verdict"]["reasons"]
        assert result.exit_code == EXIT_INVALID
    else:
        assert "late_cycles" not in m["verdict"]["reasons"]
        assert result.exit_code in (EXIT_OK, EXIT_INVALID)
    # The drive's plant ran on the wall clock: from enable to the last SYNC of
    # the loop it advanced about as long as the loop took (the SYNC's delivery
    # to a descheduled drive shifts it), and a SYNC period that strayed by
    # more than a sub-step (62.5 us) gave a cycle of another length.
    drive = load_record(tmp_path / "rt" / "drive.rec")
    first = m["enable_cycle"] - 1
    cycle_s = np.diff(drive["time_s"][first:first + n + 1])
    assert cycle_s.sum() <= m["loop_wall_s"] + 0.5
    # A master stalled for more than MAX_SYNC_GAP_S (seen on a machine with
    # 15 runnable processes per core) advances the plant by that much only.
    if not json.loads(str(drive["stats_json"])).get("sync_gap_capped"):
        assert cycle_s.sum() >= m["loop_wall_s"] - 2 * TS - 0.05
    if sync["max_us"] > 2 * TS / 4:
        assert cycle_s.max() - cycle_s.min() >= TS / 4 - 1e-9
    # Late cycles cost accuracy but must not cost the loop: acting on samples
    # that grew older with every late cycle, the arm once ended 904 deg off a
    # 2 deg move. With the jitter in the physics, held commands and bunched
    # SYNCs on a loaded 2-core machine (most cycles late) swing it by up to
    # ~25 deg, so the bounds are loose, far from that; a valid run is in band.
    if late <= MAX_LATE_FRACTION:
        assert m["reached_band"]
    assert abs(m["final_error_deg"]) < 45.0 * timing_slack()
    assert m["max_error_after_move_deg"] < 90.0 * timing_slack()


def test_a_broker_killed_before_its_clients_connect_fails_the_run_at_once(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os
    import signal
    import time

    from bench.embedded_bus import control
    from bench.runner import RunError

    start = control.BrokerProcess.start

    def start_and_kill(self: control.BrokerProcess) -> control.BrokerProcess:
        started = start(self)
        os.kill(self.pid, signal.SIGKILL)  # ready, then gone before the drive connects
        return started

    monkeypatch.setattr(control.BrokerProcess, "start", start_and_kill)
    t0 = time.monotonic()
    with pytest.raises(RunError, match=r"embedded bus broker \(pid \d+, channel 'rtk\d+'\) "
                       r"was killed by SIGKILL"):
        run(Scenario(duration_s=0.2), BusConfig(channel=f"rtk{os.getpid() % 100000}"),
            tmp_path / "k")
    # Neither a hang on the dead socket nor a run on a broker a client started.
    assert time.monotonic() - t0 < 15.0 * timing_slack()


def test_a_loop_thread_s_scheduling_freezes_the_heap_stops_the_gc_and_shortens_the_switch(
) -> None:
    """What a real-time loop asks for on top of SCHED_FIFO: the set-up's objects out of
    the collector's reach, and other threads handing the interpreter lock back within
    :data:`bench.rtsched.SWITCH_INTERVAL_S` instead of Python's 5 ms."""
    import gc
    import sys

    from bench import rtsched

    before = sys.getswitchinterval()  # an in-process real-time run may have set it
    try:
        gc.unfreeze()
        sys.setswitchinterval(0.005)  # Python's default
        got = rtsched.apply(rtsched.Scheduling())  # no FIFO, no pinning: nothing refused
        assert got.refused == () and got.policy == "other"
        assert gc.get_freeze_count() > 1000
        assert sys.getswitchinterval() == pytest.approx(rtsched.SWITCH_INTERVAL_S)
        assert rtsched.SWITCH_INTERVAL_S < 0.005
        assert not gc.isenabled()  # no collection at a random cycle
        rtsched.collect_again()
        assert gc.isenabled()
    finally:
        gc.enable()
        gc.unfreeze()
        sys.setswitchinterval(before)


@pytest.mark.parametrize("dead_time_us", [250.0, 300.0])
def test_the_realtime_plant_s_composed_sub_steps_are_the_sub_steps_one_by_one(
        dead_time_us: float) -> None:
    """A SYNC's sub-steps as one product (friction-free plant) move the arm as the
    sub-steps one after the other do, for cycles of any length and a dead time
    that is (250 us) or is not (300 us) a whole number of sub-steps."""
    from drive_emulator.axis import AxisConfig

    one_product = Axis(arm_params(), AxisConfig(dead_time_s=dead_time_us * 1e-6))
    stepwise = Axis(arm_params(), AxisConfig(dead_time_s=dead_time_us * 1e-6,
                                             compose_substeps=False))
    rng = np.random.default_rng(7)
    for steps in [4, 4, 3, 5, 1, 0, 8, 4, 2, 4]:
        tau = float(rng.uniform(-3.0, 3.0))
        one_product.advance(tau, steps)
        stepwise.advance(tau, steps)
        np.testing.assert_allclose(one_product.arm.x, stepwise.arm.x, rtol=1e-9, atol=1e-12)
        assert one_product.tau_applied_nm == stepwise.tau_applied_nm
    assert abs(stepwise.arm.x[1]) > 0.1  # the arm did move


def test_a_realtime_run_with_fifo_pinning_and_poll_applies_them_in_its_children(
        tmp_path: Path) -> None:
    """The loop options reach the drive's and the controller's processes: each loop
    thread pinned to its CPU and polling as asked, FIFO where permitted (else the
    refusal is named); the run is valid or says why not."""
    import os

    from bench import rtsched

    cpus = sorted(os.sched_getaffinity(0))
    master_cpu, drive_cpu = cpus[-1], cpus[0]
    s = Scenario(clock="realtime", duration_s=0.3, rt_priority=10, rt_master_cpu=master_cpu,
                 rt_drive_cpu=drive_cpu, rt_poll_us=80.0, rt_spin_us=50.0)
    result = run(s, BusConfig(channel=f"rtp{os.getpid() % 100000}"), tmp_path / "rt")
    m = result.metrics
    for got, cpu in ((m["loop_timing"]["scheduling"], master_cpu),
                     (m["loop_timing"]["drive_scheduling"], drive_cpu)):
        assert got["cpus"] == [cpu]
        assert got["poll_us"] == pytest.approx(80.0)
        if got["refused"]:
            assert got["policy"] == "other" and "SCHED_FIFO" in " ".join(got["refused"])
        else:
            assert got["policy"] == "fifo" and got["priority"] == 10
    late = max(m["late_cycles"], m["missing_rpdo_cycles"]) / m["cycles"]
    assert ("late_cycles" in m["verdict"]["reasons"]) == (late > MAX_LATE_FRACTION)
    if late > MAX_LATE_FRACTION:
        assert result.exit_code == EXIT_INVALID
    # The broker's priority follows the data path unless given.
    assert s.broker_priority() == rtsched.broker_priority(10, os.environ.get(
        "HILBENCH_BUS_PATH") or "socket")
    assert rtsched.broker_priority(10, "socket") == 11
    assert rtsched.broker_priority(10, "ring") == 9
    assert rtsched.broker_priority(rtsched.MAX_PRIORITY, "socket") == rtsched.MAX_PRIORITY
    assert Scenario(clock="realtime", rt_priority=10, rt_broker_priority=0).broker_priority() == 0
    assert Scenario(clock="lockstep", rt_priority=10).broker_priority() == 0
