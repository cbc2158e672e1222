"""Fault injection: the spec grammar, the windows on the embedded bus and in the
drive, and whole runs whose reactions are judged (real processes, real bus)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from bench.embedded_bus import BrokerConfig, BrokerProcess
from bench.embedded_bus.control import set_faults
from bench.embedded_bus.faults import FaultConfig, FaultEvent, FaultRule
from bench.faults.bus_side import fault_config
from bench.faults.spec import KINDS, parse, parse_all
from drive_emulator.axis import Axis
from drive_emulator.faults import DriveFaults
from drive_emulator.node import DriveNode
from drive_emulator.plant import Load, arm_params
from protocols import cob, nmt, sdo
from protocols.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def hilbench(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


# -- the grammar -------------------------------------------------------------


def test_a_spec_parses_into_kind_keys_and_window() -> None:
    spec = parse("drop:cob=0x181,at=0.5,for=0.02,p=0.5,seed=7")
    assert (spec.kind, spec.params, spec.side) == ("drop", {"cob": 0x181}, "bus")
    w = spec.window(250e-6)
    assert (w.start, w.length, w.every, w.p, w.seed) == (2000, 80, None, 0.5, 7)
    assert w.active(2000) and w.active(2079) and not w.active(2080) and not w.active(1999)


def test_windows_one_shot_periodic_and_states() -> None:
    one = parse("encoder-jump:counts=5,at=0.001").window(250e-6)
    assert (one.start, one.length) == (4, 1)
    periodic = parse("drop:cob=0x181,at=0.001,for=0.0005,every=0.002").window(250e-6)
    assert [c for c in range(4, 30) if periodic.active(c)] == [4, 5, 12, 13, 20, 21, 28, 29]
    state = parse("derate:nm=1,at=0.01").window(250e-6)
    assert state.length is None and state.active(10**6)
    # The run's seed is the default; a spec's own wins.
    assert parse("burst").window(250e-6, run_seed=3).seed == 3


@pytest.mark.parametrize(("text", "words"), [
    ("explode", "unknown kind 'explode'"),
    ("drop", "drop needs cob="),
    ("drop:cob=0x900", "bad value of cob"),
    ("drop:cob=0x181,at=-1", "must not be negative"),
    ("drop:cob=0x181,p=2", "p=2 outside 0-1"),
    ("drop:cob=0x181,colour=red", "unknown key 'colour'"),
    ("drop:cob=0x181,at", "'at' is not KEY=VALUE"),
    ("drop:cob=0x181,at=1,at=2", "given twice"),
    ("stall:ms=nan", "bad value of ms"),
    ("derate:nm=9", "nm must be 0..3.8"),
    ("busoff:node=broker", "use drive or master"),
    ("encoder-jump:counts=0", "non-zero"),
])
def test_a_bad_spec_is_one_clear_line(text: str, words: str) -> None:
    with pytest.raises(ConfigError, match=None) as err:
        parse(text)
    message = str(err.value)
    assert words in message and text in message and "\n" not in message


def test_every_kind_is_documented() -> None:
    doc = (ROOT / "docs" / "faults.md").read_text()
    for kind in KINDS:
        assert f"`{kind}" in doc, kind
    scenarios = {p.stem for p in (ROOT / "scenarios" / "faults").glob("*.toml")}
    assert len(scenarios) >= 8


def test_a_bad_fault_exits_2_before_anything_starts(tmp_path: Path) -> None:
    out = tmp_path / "never"
    proc = hilbench("run", "--out", str(out), "--fault", "drop:cob=0x181,for=0")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = (proc.stdout + proc.stderr).strip().splitlines()
    assert len(lines) == 1 and "for=0 s must be positive" in lines[0]
    assert not out.exists()


# -- the drive's hooks, in process -------------------------------------------


def _node() -> DriveNode:
    node = DriveNode(1, Axis(arm_params(Load.from_kg(15.0))), record=True)
    node.boot()
    return node


def _syncs(node: DriveNode, faults: DriveFaults, n: int) -> list[list[tuple[int, bytes]]]:
    out = []
    for _ in range(n):
        frames = faults.before_sync(node)
        out.append(frames + node.on_frame(cob.SYNC_ID, b""))
    return out


def test_drive_faults_are_deterministic_per_seed() -> None:
    specs = parse_all(["encoder-noise:counts=40,at=0.0005,for=0.002,p=0.5"])

    def readings(seed: int) -> list[int]:
        node = _node()
        faults = DriveFaults(specs, 250e-6, seed)
        _syncs(node, faults, 12)
        assert node.record is not None
        return list(node.record.arm_counts)
    first, again, other = readings(1), readings(1), readings(2)
    assert first == again and first != other
    # SYNC 2 (0.5 ms) to SYNC 9: record entries 1 to 8; the arm is at rest at count 0.
    assert first[0] == 0 and any(first[1:9]) and first[9:] == [0, 0, 0]
    assert all(abs(c) <= 40 for c in first)


def test_a_power_cycle_boots_the_drive_again_with_defaults() -> None:
    node = _node()
    node.od.set(0x1017, 0, 250)  # a parameter changed at run time
    faults = DriveFaults(parse_all(["power-cycle:at=0.001"]), 250e-6)
    frames = _syncs(node, faults, 5)
    boot = (cob.heartbeat_id(1), nmt.encode_heartbeat(nmt.NmtState.BOOT_UP))
    assert [i for i, f in enumerate(frames) if boot in f] == [3]  # SYNC 4 = 1 ms
    assert node.od.get(0x1017) == 100 and node.stats["fault_power-cycle"] == 1


@pytest.mark.parametrize(("inhibit_100us", "expected"), [(0, [0, 3, 3, 0]), (100, [0, 1, 0, 0])])
def test_emcy_storm_and_derate_act_in_their_window(inhibit_100us: int,
                                                   expected: list[int]) -> None:
    node = _node()
    # 0x1015 = 0: every EMCY of the storm goes out; the EDS default (10 ms) lets the
    # first go and holds the same code's repeats (one EMCY, one history entry).
    answer = [d for i, d in node.on_frame(cob.sdo_rx_id(1), sdo.encode_expedited_download(
        0x1015, 0, inhibit_100us.to_bytes(2, "little"))) if i == cob.sdo_tx_id(1)]
    assert answer and answer[0][0] == 0x60, answer
    faults = DriveFaults(parse_all(["emcy-storm:code=0xFF01,per=3,at=0.0005,for=0.0005",
                                    "derate:nm=0.5,at=0.00025,for=0.00025"]), 250e-6)
    limits = []
    emcys = []
    for _ in range(4):
        frames = _syncs(node, faults, 1)[0]
        limits.append(node.axis.max_torque_nm)
        emcys.append(sum(1 for c, d in frames if c == cob.emcy_id(1) and d[:2] == b"\x01\xff"))
    assert emcys == expected
    assert limits == [0.5, 3.8, 3.8, 3.8]


# -- the bus: windows counted in SYNCs, on a real broker ---------------------


def test_broker_rules_act_only_in_their_sync_window(tmp_path: Path) -> None:
    config = BrokerConfig(channel=f"flt{id(tmp_path) % 100000}", runtime_dir=str(tmp_path))
    with BrokerProcess(config) as broker:
        kw = {"interface": "hilbench", "channel": config.channel, "runtime_dir": str(tmp_path)}
        with can.Bus(**kw) as tx, can.Bus(**kw) as rx:
            set_faults(config.channel, FaultConfig(
                (FaultRule(0x181, "drop", start_sync=3, length_syncs=2, every_syncs=5),),
                events=(FaultEvent("babble", cob_id=0x001, count=2, start_sync=8,
                                   length_syncs=1),)), str(tmp_path))
            for _ in range(10):
                tx.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
                tx.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
            got: list[int] = []
            deadline = time.monotonic() + 10
            while len(got) < 10 + 6 + 2 and time.monotonic() < deadline:
                msg = rx.recv(timeout=1.0)
                if msg is not None:
                    got.append(msg.arbitration_id)
        stats = broker.stats()
    # Cycles 3, 4 and 8, 9 lose their 0x181; cycle 8 starts with two babble frames.
    cycles: list[list[int]] = []
    for cid in got:
        if cid == 0x080 or not cycles:
            cycles.append([])
        cycles[-1].append(cid)
    assert [0x181 in c for c in cycles] == [True, True, False, False, True, True, True,
                                            False, False, True]
    assert cycles[6][-2:] == [0x001, 0x001]
    assert stats.faults["drop"] == 4 and stats.faults["babble"] == 2


def test_bus_faults_compile_to_rules_and_events() -> None:
    specs = parse_all(["drop:cob=0x181,at=0.001,for=0.0005,seed=9", "burst:at=0.002",
                       "busoff:node=master,at=0.003,for=0.001", "babble:rate=4"])
    cfg = fault_config(specs, 250e-6, 0, {"drive": 11, "master": 22})
    assert cfg.seed == 9
    assert [(r.action, r.any_id, r.start_sync, r.length_syncs) for r in cfg.rules] == [
        ("drop", False, 4, 2), ("error", True, 8, 1)]
    assert [(e.op, e.node, e.start_sync, e.length_syncs, e.count) for e in cfg.events] == [
        ("bus_off", 22, 12, 4, 1), ("babble", None, 0, None, 4)]
    assert FaultConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


# -- whole runs --------------------------------------------------------------


def _run(out: Path, *faults: str, duration: str = "0.25") -> tuple[int, dict]:
    args = [a for f in faults for a in ("--fault", f)]
    proc = hilbench("run", "--out", str(out), "--duration", duration, "--no-telemetry", *args)
    assert "Traceback" not in proc.stdout + proc.stderr
    return proc.returncode, json.loads((out / "metrics.json").read_text())


def _reactions(metrics: dict) -> dict[str, dict]:
    return {f"{r['fault'].split(':')[0]}/{r['name']}": r for r in metrics["fault_reactions"]}


@pytest.mark.slow
def test_faults_the_master_rides_through_and_a_reaction_that_fails(tmp_path: Path) -> None:
    code, m = _run(tmp_path / "a",
                   "drop:cob=0x181,at=0.15,for=0.002,hold_deg=0.0001",
                   "emcy-storm:code=0xFF01,at=0.17,for=0.001",
                   "derate:nm=0.6,at=0.18,for=0.01",
                   "encoder-jump:counts=300,at=0.2")
    r = _reactions(m)
    lost = r["drop/master_reports_lost"]
    assert lost["passed"] and lost["measured"]["lost_cycles"] == 8
    assert lost["measured"]["first_lost_cycle"] == 600
    # Four EMCYs raised in 1 ms; the inhibit time (0x1015, 10 ms) sends the first, holds
    # the next and folds the repeats of the waiting code into it: two reach the master.
    assert r["emcy-storm/master_reports_emcy"]["measured"] == 2
    assert r["derate/torque_within_limit"]["measured"] <= 0.6
    assert r["encoder-jump/arm_holds"]["limit"] > 0.5  # the jump is allowed for
    assert all(v["passed"] for k, v in r.items() if k != "drop/arm_holds")
    # The deliberately tight limit fails, the run exits 1 and the verdict names it.
    assert not r["drop/arm_holds"]["passed"]
    assert code == 1 and "fault_reaction" in m["verdict"]["reasons"]
    assert "arm_holds (drop:cob=0x181" in m["verdict"]["explanations"]["fault_reaction"]


@pytest.mark.slow
def test_a_rebooting_drive_and_a_bus_off_master_stop_the_run_safely(tmp_path: Path) -> None:
    code, m = _run(tmp_path / "pc", "power-cycle:at=0.1")
    r = _reactions(m)
    assert code == 0, m["verdict"]
    assert r["power-cycle/master_detects_reboot"]["measured"]["rebooted_cycle"] == 400
    assert r["power-cycle/no_torque_after_reboot"]["passed"]
    assert m["verdict"]["notes"][-1] == "controller_stopped"
    code, m = _run(tmp_path / "bo", "busoff:node=master,at=0.1")
    assert code == 0 and _reactions(m)["busoff/master_reports_bus_off"]["passed"]


@pytest.mark.slow
def test_a_killed_master_leaves_no_process_and_says_so(tmp_path: Path) -> None:
    proc = hilbench("run", "--out", str(tmp_path / "die"), "--duration", "0.25",
                    "--no-telemetry", "--fault", "master-die:at=0.1")
    assert proc.returncode == 3, proc.stdout + proc.stderr
    m = json.loads((tmp_path / "die" / "metrics.json").read_text())
    assert m["verdict"]["reasons"] == ["controller_died"]
    assert all(r["passed"] for r in m["fault_reactions"])
    left = subprocess.run(["pgrep", "-f", str(tmp_path / "die")], capture_output=True)
    assert left.stdout == b""


# -- the master against a node served in this process ------------------------


class _Still:
    r_arm = 0.0

    def update(self, t_s: float, r: float, n_theta_a: float, w_m: float,
               n_acc_a: float = 0.0) -> float:
        return 0.0


def _master_run(tmp_path: Path, faults: FaultConfig, duration_s: float,
                node: DriveNode | None = None, drive_faults: DriveFaults | None = None,
                master_config=None):
    import threading

    from bench.controller.master import Master, MasterConfig
    from drive_emulator.runner import serve

    channel = f"fm{id(tmp_path) % 100000}"
    config = BrokerConfig(channel=channel, runtime_dir=str(tmp_path))
    kw = {"interface": "hilbench", "channel": channel, "runtime_dir": str(tmp_path)}
    node = node or DriveNode(1, Axis(arm_params(Load.from_kg(15.0))), record=False)
    with BrokerProcess(config):
        set_faults(channel, faults, str(tmp_path))
        drive_bus, bus = can.Bus(**kw, node_name="drive"), can.Bus(**kw)
        stop = threading.Event()
        thread = threading.Thread(target=serve, args=(drive_bus, node),
                                  kwargs={"stop": stop, "faults": drive_faults})
        thread.start()
        master = Master(bus, _Still(), lambda t: 0.0,
                        master_config or MasterConfig(boot_timeout_s=20.0))
        error = None
        try:
            master.run(duration_s)
        except Exception as err:  # the test looks at what the master raised
            error = err
        finally:
            stop.set()
            thread.join(timeout=10.0)
            bus.shutdown()
            drive_bus.shutdown()
    return master, error


def test_the_master_counts_lost_tpdos_and_holds(tmp_path: Path) -> None:
    rule = FaultRule(0x181, "drop", start_sync=40, length_syncs=3)
    master, error = _master_run(tmp_path, FaultConfig((rule,)), 0.02)
    assert error is None
    assert (master.lost_cycles, master.first_lost_cycle) == (3, 40)
    # The drive's answer to the SDO probe, not a timeout, told the loss.
    assert master._probes_sent >= 3


def test_the_master_stops_safely_after_its_limit_of_lost_cycles(tmp_path: Path) -> None:
    from bench.controller.master import TpdoLossError

    rule = FaultRule(0x080, "drop", start_sync=40)
    master, error = _master_run(tmp_path, FaultConfig((rule,)), 0.05)
    assert isinstance(error, TpdoLossError) and "20 cycles in a row" in str(error)
    assert master.first_lost_cycle == 40 and master.lost_cycles == 20
    # Every lost cycle is in the per-cycle record, the one that reached the limit too.
    assert sum(master.record.late) == 20 and len(master.record.late) == len(master.record.time_s)
    # The safe stop went out: SHUTDOWN with zero torque, then NMT STOP.
    tx = [(c, d) for _, way, c, d in master.record.frames if way == "tx"]
    assert tx[-1] == (0x000, bytes([0x02, 0x01]))


def test_the_master_stops_when_the_drive_reboots(tmp_path: Path) -> None:
    from bench.controller.master import DriveRebootedError

    faults = DriveFaults(parse_all(["power-cycle:at=0.01"]), 250e-6)
    master, error = _master_run(tmp_path, FaultConfig(), 0.05, drive_faults=faults)
    assert isinstance(error, DriveRebootedError) and "policy: stop" in str(error)
    assert master.rebooted_cycle == 40


def test_after_a_reboot_the_master_reinitialises_and_enables_the_drive_again(
        tmp_path: Path) -> None:
    from bench.controller.master import MasterConfig
    from protocols import cia402
    from protocols.cia402 import State

    # The master beats, so its configuration (the drive's heartbeat consumer 0x1016:01)
    # is lost in the reboot and must be written again.
    cfg = MasterConfig(boot_timeout_s=20.0, on_reboot="reinit", heartbeat_ms=1)
    node = DriveNode(1, Axis(arm_params(Load.from_kg(15.0))), record=False)
    faults = DriveFaults(parse_all(["power-cycle:at=0.01"]), 250e-6)
    master, error = _master_run(tmp_path, FaultConfig(), 0.04, node=node,
                                drive_faults=faults, master_config=cfg)
    assert error is None, error
    (reboot,) = master.reboots
    assert reboot["boot_up"] == 40 and reboot["enabled"] is not None
    # SWITCH ON DISABLED -> READY -> SWITCHED ON -> ENABLED, one TPDO2 (4 SYNCs) each.
    assert 40 < reboot["enabled"] <= 40 + 5 * 4
    assert master.lost_cycles == 0
    assert node.od.get(0x1016, 1) == (0x7F << 16) | 3  # configured again after the reboot
    writes = [d for _, way, c, d in master.record.frames
              if way == "tx" and c == 0x601 and d[:4] == bytes([0x23, 0x16, 0x10, 0x01])]
    assert len(writes) == 2
    # The move went on: the statusword of the last cycles is OPERATION ENABLED again.
    assert cia402.state_from_statusword(master.record.statusword[-1]) == State.OPERATION_ENABLED


@pytest.mark.parametrize("dropped", [1, 2])
def test_after_a_dropped_sync_the_master_relearns_the_tpdo2_phase(tmp_path: Path,
                                                                   dropped: int) -> None:
    # SYNCs from 41 on never reach the drive, so from then on the drive counts SYNCs
    # behind the master and sends TPDO2 (every 4 SYNCs) that much later than before.
    rule = FaultRule(0x080, "drop", start_sync=41, length_syncs=dropped)
    master, error = _master_run(tmp_path, FaultConfig((rule,)), 0.05)
    assert error is None
    # The dropped cycles are lost, not every fourth one to the end.
    assert (master.lost_cycles, master.first_lost_cycle) == (dropped, 41)
    assert (master.sync_skew, master.rephased) == (dropped, 1)
    tpdo2 = sorted({c for c, way, cid, _ in master.record.frames
                    if way == "rx" and cid == 0x281 and c > 41})
    assert tpdo2[0] == 44 + dropped and set(np.diff(tpdo2)) == {4}


def test_after_a_drive_bus_off_the_master_relearns_the_phase_though_its_probe_was_lost(
        tmp_path: Path) -> None:
    # Bus-off for SYNC 41: the drive misses that SYNC and the master's probe of it, so
    # the probe is never answered; the next probe's answer alone tells the phase shift.
    event = FaultEvent("bus_off", node="drive", start_sync=41, length_syncs=1)
    master, error = _master_run(tmp_path, FaultConfig(events=(event,)), 0.04)
    assert error is None
    assert (master.lost_cycles, master.first_lost_cycle) == (1, 41)
    assert (master.sync_skew, master.rephased) == (1, 1)
    assert master._probes_sent > master._probes_answered >= 1


# -- reactions judged on made-up records (what each measures, alone and mixed) --


def _facts(cycles: int = 480, lost: tuple[int, ...] = (), stop: dict | None = None,
           exit_code: int = 0, missed: int = 0, arm_off_deg: float = 0.0,
           off_at: tuple[int, int] = (0, 0), clock: str = "lockstep"):
    from bench.faults.reactions import RunFacts

    enable = 12
    n = cycles - enable
    ff = np.linspace(0.0, 2.0, n)  # the shaped reference, which the arm follows
    theta = np.zeros(cycles)
    theta[enable - 1:enable - 1 + n] = np.radians(ff)
    theta[off_at[0] - 1:off_at[1]] += np.radians(arm_off_deg)
    late = np.zeros(n, dtype=np.int8)
    for sync in lost:
        late[sync - enable - 1] = 1
    drive = {"time_s": np.arange(1, cycles + 1) * 250e-6, "theta_a": theta,
             "tau_applied_nm": np.full(cycles, 0.5), "state": np.full(cycles, 4)}  # ENABLED
    ctrl = {"enable_cycle": np.asarray(enable), "ref_deg": ff + 0.6, "ref_ff_deg": ff,
            "late": late, "emergencies": np.zeros((0, 3))}
    meta = {"lost_cycles": len(lost), "first_lost_cycle": lost[0] if lost else None,
            "stop": stop, "clock": clock}
    return RunFacts(ts_s=250e-6, seed=1, node_id=1, drive=drive, ctrl=ctrl, meta=meta,
                    drive_stats={"rpdo_missed": missed},
                    bus_faults={"drop": 1, "error": 3, "bus_off_events": 1},
                    controller_exit=exit_code, tpdo2_every=4)


def _judged(specs: list[str], facts, end: dict | None = None) -> dict[str, dict]:
    from bench.faults.reactions import judge

    out = judge(parse_all(specs), facts, end or {"final_error_deg": 0.01, "diverged": False})
    return {f"{r['fault'].split(':')[0]}/{r['name']}": r for r in out}


def test_arm_holds_measures_from_the_shaped_reference_the_law_steers_along() -> None:
    # The step reference runs 0.6 deg ahead of the shaped one during the move: no
    # fault's doing, so a derating in mid-move that changes nothing holds.
    r = _judged(["derate:nm=2,at=0.08,for=0.01"], _facts())
    assert r["derate/arm_holds"]["passed"] and r["derate/arm_holds"]["measured"] < 1e-9
    # An arm 0.8 deg off the shaped path in the window does not hold.
    r = _judged(["derate:nm=2,at=0.08,for=0.01"], _facts(arm_off_deg=0.8, off_at=(330, 340)))
    assert not r["derate/arm_holds"]["passed"]


def test_a_fault_open_to_the_end_is_not_blamed_for_the_arm_a_later_fault_moved() -> None:
    # A dead time changed from SYNC 186 to the end; TPDO1 half lost at 368-407 and the
    # held commands leave the arm 0.68 deg off at 412-440, after the drop's window.
    facts = _facts(arm_off_deg=0.68, off_at=(412, 440))
    specs = ["drop:cob=0x181,at=0.0919,for=0.01,p=0.5,seed=678", "dead-time:us=500,at=0.0465"]
    r = _judged(specs, facts)["dead-time/arm_holds"]
    assert r["passed"] and "cut at SYNC 367" in r["reason"]
    # Alone, the dead time answers for the whole run.
    assert not _judged(specs[1:], facts)["dead-time/arm_holds"]["passed"]


def test_lost_cycles_are_judged_in_the_window_of_the_fault_that_cost_them() -> None:
    # A drive bus-off at SYNC 357 costs cycles 357-360; error frames on SYNC at
    # 269-308 (retransmitted) cost none, and are not blamed for the bus-off's.
    busoff = (357, 358, 359, 360)
    r = _judged(["busoff:node=drive,at=0.0892,for=0.001", "error:cob=0x080,at=0.0672,for=0.01"],
                _facts(lost=busoff))
    assert r["error/no_lost_cycles"]["passed"]
    assert r["busoff/master_reports_lost"]["measured"]["first_lost_cycle"] == 357
    # The same error frames with a loss inside their window fail.
    r = _judged(["error:cob=0x080,at=0.0672,for=0.01"], _facts(lost=(280,)))
    assert not r["error/no_lost_cycles"]["passed"]


def test_a_tpdo_sent_every_fourth_sync_is_first_hit_up_to_three_syncs_late() -> None:
    # TPDO2 dropped from SYNC 274 for 40 SYNCs: its first frame in the window is at
    # 276; one lost cycle in four never makes 20 in a row, so no stop is expected.
    lost = tuple(range(276, 314, 4))
    r = _judged(["drop:cob=0x281,at=0.0684,for=0.01,p=1,seed=31"], _facts(lost=lost))
    assert r["drop/master_reports_lost"]["passed"], r["drop/master_reports_lost"]
    assert "drop/master_stops_safely" not in r
    # TPDO1 (every SYNC) lost first at 276 is late for a window that starts at 274.
    r = _judged(["drop:cob=0x181,at=0.0684,for=0.001,p=1"], _facts(lost=(276, 277)))
    assert not r["drop/master_reports_lost"]["passed"]


def test_after_a_dropped_sync_the_master_must_be_back_in_step() -> None:
    ok = _judged(["drop:cob=0x080,at=0.05"], _facts(lost=(200,)))
    assert ok["drop/master_recovers"]["passed"]
    # The signature of a master that counts SYNCs one ahead: every fourth cycle lost.
    bad = _judged(["drop:cob=0x080,at=0.05"], _facts(lost=(200, 204, 208, 212)))
    assert bad["drop/master_reports_lost"]["passed"]
    assert not bad["drop/master_recovers"]["passed"]
    assert bad["drop/master_recovers"]["measured"] == {"lost_after": 3, "first": 204}


def test_a_fault_after_the_runs_stop_is_not_reached_and_another_faults_stop_is_no_failure(
        ) -> None:
    reboot = {"reason": "DriveRebootedError", "cycle": 179,
              "message": "node 1 rebooted (boot-up at SYNC 179 ...): stopped the run"}
    facts = _facts(stop=reboot, exit_code=1)
    facts.meta["rebooted_cycle"] = 179
    facts.drive["state"][178:] = 1  # SWITCH ON DISABLED
    facts.drive["tau_applied_nm"][180:] = 0.0
    r = _judged(["busoff:node=master,at=0.0906,for=0.01", "power-cycle:at=0.0447",
                 "stall:ms=5,at=0.03"], facts)
    assert r["power-cycle/master_detects_reboot"]["passed"]
    assert r["busoff/not_reached"]["passed"] and "SYNC 179" in r["busoff/not_reached"]["measured"]
    assert "busoff/master_reports_bus_off" not in r
    # The stall's move did not complete because the reboot's expected stop ended it.
    assert r["stall/stopped_by_other_fault"]["passed"] and "stall/move_completes" not in r
    # Alone, a stall whose move does not complete fails.
    alone = _judged(["stall:ms=5,at=0.03"], _facts(stop=reboot, exit_code=1))
    assert not alone["stall/move_completes"]["passed"]


def test_a_lockstep_stall_is_not_blamed_for_what_other_faults_cost() -> None:
    r = _judged(["stall:ms=45,at=0.0434", "drop:cob=0x201,at=0.0817,for=0.004,p=0.2"],
                _facts(missed=1))
    assert r["stall/lockstep_unaffected"]["passed"]
    r = _judged(["stall:ms=45,at=0.0434", "drop:cob=0x181,at=0.0587"], _facts(lost=(235,)))
    assert r["stall/lockstep_unaffected"]["passed"]
    # Alone, a missing RPDO or a lost cycle at the stall fails it.
    assert not _judged(["stall:ms=45,at=0.0434"], _facts(missed=1))[
        "stall/lockstep_unaffected"]["passed"]
    assert not _judged(["stall:ms=45,at=0.0434"], _facts(lost=(174,)))[
        "stall/lockstep_unaffected"]["passed"]


# -- the drive's heartbeat consumer and the abort connection option (0x6007) -----


@pytest.mark.parametrize(("option", "state"), [
    (0, "OPERATION_ENABLED"), (1, "FAULT"), (2, "SWITCH_ON_DISABLED"),
    (3, "SWITCH_ON_DISABLED")])  # 3: quick stop, over at once at standstill (0x605A = 2)
def test_a_lost_heartbeat_raises_8130_and_reacts_as_0x6007_says(option: int,
                                                               state: str) -> None:
    from drive_emulator.node import NodeClock
    from protocols.cia402 import State
    from tests.test_node_services import enable, make_node, read, write_ok

    node = make_node(NodeClock.REALTIME)
    assert read(node, 0x6007, signed=True) == 1  # the EDS default: the fault reaction
    write_ok(node, 0x6007, 0, option, 2, signed=True)
    enable(node)
    write_ok(node, 0x1016, 1, 0x7F << 16 | 20, 4)
    node.on_frame(0x77F, b"\x05", 1.0)  # the master's first heartbeat: monitoring starts
    assert not [f for f in node.poll(1.019) if f[0] == cob.emcy_id(1)]
    emcys = [f for f in node.poll(1.021) if f[0] == cob.emcy_id(1)]
    assert [int.from_bytes(d[:2], "little") for _, d in emcys] == [0x8130]
    assert node.sm.state == State[state]


def test_a_realtime_master_stall_past_the_consumer_time_faults_the_drive(
        tmp_path: Path) -> None:
    import threading

    from bench.controller.master import Clock, DriveFaultError, Master, MasterConfig
    from bench.faults.master_side import master_hook
    from drive_emulator.node import NodeClock, PlantTime
    from drive_emulator.runner import serve

    channel = f"hb{id(tmp_path) % 100000}"
    kw = {"interface": "hilbench", "channel": channel, "runtime_dir": str(tmp_path)}
    node = DriveNode(1, Axis(arm_params(Load.from_kg(15.0))), record=False,
                     clock=NodeClock.REALTIME, plant_time=PlantTime.WALL)
    cfg = MasterConfig(boot_timeout_s=20.0, clock=Clock.REALTIME, ts_s=1e-3,
                       heartbeat_ms=5, consumer_ms=60)
    with BrokerProcess(BrokerConfig(channel=channel, runtime_dir=str(tmp_path))):
        drive_bus, bus = can.Bus(**kw, node_name="drive"), can.Bus(**kw)
        stop = threading.Event()
        thread = threading.Thread(target=serve, args=(drive_bus, node), kwargs={"stop": stop})
        thread.start()
        master = Master(bus, _Still(), lambda t: 0.0, cfg)
        master.fault_hook = master_hook(parse_all(["stall:ms=400,at=0.05"]), 1e-3)
        try:
            with pytest.raises(DriveFaultError) as err:
                master.run(0.5)
        finally:
            stop.set()
            thread.join(timeout=10.0)
            bus.shutdown()
            drive_bus.shutdown()
    # The drive consumed the master's heartbeat (0x1016:01 written before NMT START),
    # missed it during the stall, raised EMCY 0x8130 and went to FAULT (0x6007 = 1).
    assert node.od.get(0x1016, 1) == 0x7F << 16 | 60
    assert "EMCY 0x8130" in str(err.value)
    beats = [c for c, way, cid, _ in master.record.frames if way == "tx" and cid == 0x77F]
    assert len(beats) >= 5 and set(np.diff(beats)) == {5}


def test_a_realtime_master_stops_safely_when_the_tpdos_stay_away(tmp_path: Path) -> None:
    import threading

    from bench.controller.master import Clock, Master, MasterConfig, TpdoLossError
    from drive_emulator.node import NodeClock, PlantTime
    from drive_emulator.runner import serve

    channel = f"rl{id(tmp_path) % 100000}"
    kw = {"interface": "hilbench", "channel": channel, "runtime_dir": str(tmp_path)}
    node = DriveNode(1, Axis(arm_params(Load.from_kg(15.0))), record=False,
                     clock=NodeClock.REALTIME, plant_time=PlantTime.WALL)
    cfg = MasterConfig(boot_timeout_s=20.0, clock=Clock.REALTIME, ts_s=1e-3,
                       loss_timeout_s=0.2)
    with BrokerProcess(BrokerConfig(channel=channel, runtime_dir=str(tmp_path))):
        # TPDO1 never reaches the master from SYNC 60 on.
        set_faults(channel, FaultConfig((FaultRule(0x181, "drop", start_sync=60),)),
                   str(tmp_path))
        drive_bus, bus = can.Bus(**kw, node_name="drive"), can.Bus(**kw)
        stop = threading.Event()
        thread = threading.Thread(target=serve, args=(drive_bus, node), kwargs={"stop": stop})
        thread.start()
        master = Master(bus, _Still(), lambda t: 0.0, cfg)
        try:
            with pytest.raises(TpdoLossError) as err:
                master.run(5.0)
        finally:
            stop.set()
            thread.join(timeout=10.0)
            bus.shutdown()
            drive_bus.shutdown()
    assert "no TPDO1 for" in str(err.value) and "limits 20 cycles and 0.2 s" in str(err.value)
    # Stopped 0.2 s of wall time (at least 20 cycles) after the loss began, long before
    # the run's 5000 cycles; the safe stop (SHUTDOWN, NMT STOP) went out.
    assert 60 + 20 <= master._cycle < 3000
    assert master.lost_streak >= 20
    tx = [(c, d) for _, way, c, d in master.record.frames if way == "tx"]
    assert tx[-1] == (0x000, bytes([0x02, 0x01]))


def test_a_realtime_tpdo_loss_shorter_than_the_masters_time_limit_wants_no_stop() -> None:
    from bench.controller.master import MasterConfig
    from bench.faults.reactions import REALTIME_LOSS_S

    assert MasterConfig().loss_timeout_s == REALTIME_LOSS_S
    # 40 cycles without TPDO1: past the 20-cycle limit, so lockstep wants the stop;
    # in real time 40 cycles are 10 ms, short of the 1 s the master also waits.
    lost = tuple(range(200, 240))
    assert "drop/master_stops_safely" in _judged(["drop:cob=0x181,at=0.05,for=0.01"],
                                                 _facts(lost=lost))
    assert "drop/master_stops_safely" not in _judged(["drop:cob=0x181,at=0.05,for=0.01"],
                                                     _facts(lost=lost, clock="realtime"))


def test_a_realtime_stall_past_the_consumer_time_expects_the_heartbeat_fault() -> None:
    stop = {"reason": "DriveFaultError", "cycle": 485, "message": "node 1 in FAULT at cycle "
            "484 (statusword 0x02A8, EMCY 0x8130 at SYNC 400): stopped the run"}
    facts = _facts(stop=stop, exit_code=1, missed=300, clock="realtime")
    facts.meta["heartbeat_consumer_ms"] = 50
    facts.drive_stats["emcy_8130"] = 1
    facts.ctrl["emergencies"] = np.array([[400, 0x8130, 0x11]])
    r = _judged(["stall:ms=300,at=0.1"], facts)
    assert r["stall/drive_faults_on_lost_heartbeat"]["passed"]
    assert "stall/move_completes" not in r
    # No EMCY 0x8130 at the master: the reaction did not happen.
    facts.ctrl["emergencies"] = np.zeros((0, 3))
    assert not _judged(["stall:ms=300,at=0.1"], facts)[
        "stall/drive_faults_on_lost_heartbeat"]["passed"]
    # A stall shorter than the consumer time must let the move complete.
    short = _judged(["stall:ms=20,at=0.1"], facts)
    assert "stall/move_completes" in short and "stall/drive_faults_on_lost_heartbeat" not in short


def test_a_corrupted_controlword_that_disables_the_drive_stops_the_master(
        tmp_path: Path) -> None:
    from bench.controller.master import DriveDisabledError

    # Bit 7 of the RPDO is the controlword's bit 0 (switch on): 0x000F becomes 0x000E,
    # a shutdown the master never sent.
    rule = FaultRule(0x201, "corrupt", bit=7, start_sync=40, length_syncs=1)
    master, error = _master_run(tmp_path, FaultConfig((rule,)), 0.05)
    assert isinstance(error, DriveDisabledError), error
    assert "READY TO SWITCH ON" in str(error) and 41 <= master._cycle <= 48


def test_the_corrupted_controlword_reaction_wants_the_masters_stop() -> None:
    facts = _facts(stop={"reason": "DriveDisabledError", "cycle": 112,
                         "message": "node 1 left OPERATION ENABLED ..."}, exit_code=1)
    facts.drive["state"][107:] = 2  # READY TO SWITCH ON from SYNC 108
    r = _judged(["corrupt:cob=0x201,at=0.0267"], facts)
    assert r["corrupt/master_reports_disabled"]["passed"]
    facts.meta["stop"], facts.controller_exit = None, 0  # the master ran on
    assert not _judged(["corrupt:cob=0x201,at=0.0267"], facts)[
        "corrupt/master_reports_disabled"]["passed"]
    # A flipped bit that leaves the drive enabled asks for no stop; the master's own
    # SHUTDOWN at the end (the SYNC after its last cycle) is no reason either.
    facts = _facts()
    facts.drive["state"][12 + len(facts.ctrl["late"]):] = 2
    assert "corrupt/master_reports_disabled" not in _judged(["corrupt:cob=0x201,at=0.0267"],
                                                            facts)


def test_a_corrupted_controlword_is_not_blamed_for_the_end_or_later_faults() -> None:
    # The drive missed 8 SYNCs in a bus-off, so it has 8 entries fewer than the master
    # sent SYNCs; its last entry is the master's SHUTDOWN, no disabling by the bus.
    facts = _facts(cycles=481)
    for key in facts.drive:
        facts.drive[key] = facts.drive[key][:473]
    facts.drive["state"][-1] = 2
    r = _judged(["corrupt:cob=0x201,at=0.0317", "busoff:node=drive,at=0.0957,for=0.002"],
                facts)
    assert "corrupt/master_reports_disabled" not in r
    # A reboot long after the flipped bit takes the drive out of OPERATION ENABLED:
    # that is the reboot's doing, judged by the reboot's reactions.
    facts = _facts()
    facts.drive["state"][300:] = 1
    assert "corrupt/master_reports_disabled" not in _judged(
        ["corrupt:cob=0x201,at=0.0317", "power-cycle:at=0.075"], facts)


def test_a_reboot_under_policy_reinit_wants_the_drive_enabled_again_in_time() -> None:
    # Boot-up at SYNC 240; the drive, started again, walks SWITCH ON DISABLED ->
    # READY -> SWITCHED ON on the master's controlwords and is enabled at SYNC 254,
    # which the master sees in TPDO2 at 256.
    def facts(enabled: int | None, drive_on_at: int = 254, torque_from: int = 256):
        f = _facts()
        f.meta.update(on_reboot="reinit", rebooted_cycle=240,
                      reboots=[{"boot_up": 240, "enabled": enabled}])
        f.drive["state"][239:drive_on_at - 1] = 1
        f.drive["tau_applied_nm"][239:torque_from - 1] = 0.0
        return f

    r = _judged(["power-cycle:at=0.06"], facts(256))
    assert all(x["passed"] for x in r.values()), r
    assert set(r) >= {"power-cycle/master_recovers", "power-cycle/move_completes"}
    # Enabled too late (the limit is 5 TPDO2 periods + 1 cycle), or never.
    assert not _judged(["power-cycle:at=0.06"], facts(262))["power-cycle/master_recovers"][
        "passed"]
    never = _judged(["power-cycle:at=0.06"], facts(None, drive_on_at=481, torque_from=481))
    assert not never["power-cycle/master_recovers"]["passed"]
    # A drive that enabled itself before the master could have asked, or torque
    # before the new enable, fails.
    assert not _judged(["power-cycle:at=0.06"], facts(256, drive_on_at=243))[
        "power-cycle/drive_disabled_after_reboot"]["passed"]
    assert not _judged(["power-cycle:at=0.06"], facts(256, torque_from=250))[
        "power-cycle/no_torque_after_reboot"]["passed"]


def test_a_fault_inside_the_masters_run_is_reached_though_the_drive_missed_syncs() -> None:
    # 16 SYNCs dropped: the drive handled 16 fewer than the master sent, and a master
    # bus-off at SYNC 314 fell inside the master's run.
    facts = _facts(cycles=330, exit_code=4,
                   stop={"reason": "BusOffError", "cycle": 314, "message": "... bus-off"})
    facts.drive["time_s"] = facts.drive["time_s"][:298]
    r = _judged(["busoff:node=master,at=0.0784,for=0.002"], facts)
    assert "busoff/not_reached" not in r and r["busoff/master_reports_bus_off"]["passed"]


def test_a_drive_bus_off_that_stops_the_master_is_judged_on_the_masters_timeline() -> None:
    # The drive, bus-off from SYNC 220, handled 220 SYNCs; the master lost 220-239 and
    # stopped safely: its reactions count on its own SYNCs, not the drive's.
    stop = {"reason": "TpdoLossError", "cycle": 240,
            "message": "node 1: no TPDOs for 20 cycles in a row (SYNC 220-239; limit 20)"}
    facts = _facts(cycles=241, lost=tuple(range(220, 240)), stop=stop, exit_code=1)
    facts.drive["time_s"] = facts.drive["time_s"][:219]
    r = _judged(["busoff:node=drive,at=0.0551,for=0.01", "boot-delay:ms=109"], facts)
    assert r["busoff/master_reports_lost"]["measured"]["lost_cycles"] == 20
    assert r["busoff/master_stops_safely"]["passed"]
    assert r["boot-delay/stopped_by_other_fault"]["passed"]
