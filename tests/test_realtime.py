"""Real time: a run counts its late cycles and SYNC jitter, and says when it is not valid.

The whole-run test is a real ``--clock realtime`` run (broker, drive and
controller processes) on a shared machine, so it asserts what must hold at any
load: every figure is there and consistent, the verdict follows the
threshold, and the arm stays near its target instead of running away on old
samples. The master's handling of stale samples is tested cycle by cycle in
``tests/test_master.py`` against a scripted drive.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench.commands._args import EXIT_INVALID, EXIT_OK
from bench.config import BusConfig, timing_slack
from bench.metrics import MAX_LATE_FRACTION, move_metrics, verdict
from bench.runner import Scenario, run
from drive_emulator.runner import sync_period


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
    # Late cycles cost accuracy but must not cost the loop: acting on samples
    # that grew older with every late cycle, the arm once ended 904 deg off a
    # 2 deg move. Held commands on a loaded 2-core machine (most cycles late)
    # still swing it by up to ~25 deg, so the bounds are loose, far from that.
    assert m["reached_band"]
    assert abs(m["final_error_deg"]) < 45.0 * timing_slack()
    assert m["max_error_after_move_deg"] < 90.0 * timing_slack()
