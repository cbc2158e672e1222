"""The conformance suite: passes in full against the emulator, catches broken nodes.

The full run goes through ``hilbench conformance`` with its own emulator
process. The negative cases serve a node in this process (a thread on the
embedded bus), so that a test can break one behaviour of it and see the
suite name the failure.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path

import can
import pytest

from bench import cli
from bench.config import timing_slack
from bench.conformance import (
    CATEGORIES,
    CaseResult,
    SuiteResult,
    all_checks,
    fail,
    ok,
    run_suite,
    select,
    skip,
    to_xml,
)
from bench.conformance.registry import Check
from drive_emulator.axis import Axis
from drive_emulator.node import DriveNode, Frame, NodeClock
from drive_emulator.plant import arm_params
from protocols.nmt import NmtState
from protocols.od import EDS_PATH, AbortCode, Entry, Value, sdo_abort

ROOT = Path(__file__).resolve().parents[1]
NODE = 3


def test_the_suite_passes_in_full_against_the_emulator(tmp_path: Path) -> None:
    junit = tmp_path / "conformance.xml"
    proc = subprocess.run(
        [sys.executable, "-m", "bench.cli", "conformance", "--node", str(NODE),
         "--junit", str(junit), "--emulator-log", str(tmp_path / "drive.log")],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    checks = all_checks()
    assert f"{len(checks)} checks on node {NODE}: {len(checks)} passed, 0 skipped, 0 failed" \
        in proc.stdout, proc.stdout
    root = ET.parse(junit).getroot()
    assert root.tag == "testsuites" and root.get("failures") == "0"
    assert [s.get("name") for s in root] == list(CATEGORIES)
    cases = root.findall("testsuite/testcase")
    assert len(cases) == len(checks)
    assert not root.findall(".//failure") and not root.findall(".//skipped")
    # Every abort code the drive must give has its own check, and it passed.
    names = {c.get("name") for c in cases}
    for name in ("object_does_not_exist", "sub_index_does_not_exist", "write_read_only",
                 "read_write_only", "length_mismatch", "length_too_high", "length_too_low",
                 "invalid_value", "value_too_high", "value_too_low", "not_mappable",
                 "mapping_too_long", "invalid_command", "toggle_bit", "timeout",
                 "device_state"):
        assert f"sdo.abort.{name}" in names


# ---------------------------------------------------------------------------
# A node in this process, to break on purpose


def realtime_node() -> DriveNode:
    return DriveNode(NODE, Axis(arm_params()), record=False, clock=NodeClock.REALTIME)


def test_wrong_abort_codes_fail_with_the_code_seen(
    serve_node: Callable[[DriveNode], can.BusABC],
) -> None:
    node = realtime_node()
    respond = node.sdo.handle_all

    def general_error_only(data: bytes, now_s: float) -> list[bytes]:
        # A careless server: every abort says "general error".
        frames = respond(data, now_s)
        return [f[:4] + AbortCode.GENERAL_ERROR.to_bytes(4, "little") if f[0] == 0x80 else f
                for f in frames]

    node.sdo.handle_all = general_error_only  # type: ignore[method-assign]
    bus = serve_node(node)
    result = run_suite(bus, NODE, only=["sdo.abort.write_read_only", "sdo.abort.toggle_bit",
                                        "sdo.expedited"])
    by_name = {c.check.name: c.result for c in result.cases}
    assert by_name["sdo.expedited"].passed
    for name in ("sdo.abort.write_read_only", "sdo.abort.toggle_bit"):
        assert not by_name[name].passed
        assert "abort 0x08000000 (General error)" in by_name[name].reason
    assert not result.passed and result.failed == 2


def wrong_state_code_node() -> DriveNode:
    """A node that refuses PDO mapping in OPERATIONAL with the wrong abort code."""
    node = realtime_node()
    guard = node._w_pdo_map

    def general_error(entry: Entry, old: Value) -> None:
        if node.nmt_state == NmtState.OPERATIONAL:
            raise sdo_abort(AbortCode.GENERAL_ERROR)
        guard(entry, old)

    node.od.on_write(range(0x1A00, 0x1C00), None, general_error)
    return node


def test_remapping_in_operational_passes_allowed_or_refused_with_its_code(
    serve_node: Callable[[DriveNode], can.BusABC],
) -> None:
    # CiA 301 allows remapping an invalid PDO in OPERATIONAL where supported.
    allowing = realtime_node()
    allowing.od.on_write(range(0x1A00, 0x1C00), None, None)  # mapping in any state
    (case,) = run_suite(serve_node(allowing), NODE, only=["sdo.abort.device_state"]).cases
    assert case.result.passed and "allowed" in case.result.reason, case.result.reason


def test_a_refusal_with_the_wrong_code_fails_the_device_state_check(
    serve_node: Callable[[DriveNode], can.BusABC],
) -> None:
    bus = serve_node(wrong_state_code_node())
    (case,) = run_suite(bus, NODE, only=["sdo.abort.device_state"]).cases
    assert not case.result.passed
    assert "abort 0x08000000 (General error), expected 0x08000022" in case.result.reason


class LastPeriodsTpdo2(DriveNode):
    """A drive whose TPDO2 (type 4) carries the values of its previous transmission."""

    def __init__(self) -> None:
        super().__init__(NODE, Axis(arm_params()), record=False, clock=NodeClock.REALTIME)
        self.tpdo2 = 0x280 + NODE
        self.last: bytes | None = None

    def on_frame(self, cob_id: int, data: bytes, now_s: float | None = None) -> list[Frame]:
        out = []
        for cid, payload in super().on_frame(cob_id, data, now_s):
            if cid == self.tpdo2:
                self.last, payload = payload, self.last if self.last is not None else payload
            out.append((cid, payload))
        return out


def test_a_type_n_tpdo_with_stale_values_fails_the_sampling_check(
    serve_node: Callable[[DriveNode], can.BusABC],
) -> None:
    bus = serve_node(LastPeriodsTpdo2())
    result = run_suite(bus, NODE, only=["sync.tpdo_sampled_at_sync"])
    (case,) = result.cases
    assert not case.result.passed
    # The state changes right before the SYNC the TPDO answers: a TPDO with the
    # values of its previous period still carries the old state.
    assert "TPDO2 after the state changed carries SWITCH_ON_DISABLED" in case.result.reason


def test_the_suite_measures_against_the_eds_it_is_given(
    serve_node: Callable[[DriveNode], can.BusABC], tmp_path: Path,
) -> None:
    # An EDS that promises a 200 ms heartbeat and no heartbeat consumer.
    text = EDS_PATH.read_text()
    text = text.replace("[1017]\nParameterName=Producer heartbeat time\nObjectType=0x7\n"
                        "DataType=0x0006\nAccessType=rw\nDefaultValue=100",
                        "[1017]\nParameterName=Producer heartbeat time\nObjectType=0x7\n"
                        "DataType=0x0006\nAccessType=rw\nDefaultValue=200")
    assert "DefaultValue=200" in text
    eds = tmp_path / "other.eds"
    eds.write_text(text)
    bus = serve_node(realtime_node())
    result = run_suite(bus, NODE, eds, only=["od.comm_defaults", "eds.*"])
    by_name = {c.check.name: c.result for c in result.cases}
    assert all(by_name[c].passed for c in by_name if c.startswith("eds."))
    assert not by_name["od.comm_defaults"].passed
    assert "0x1017:00 = 6400 after reset, EDS default c800" in by_name["od.comm_defaults"].reason


def test_an_eds_that_does_not_load_fails_eds_loads_and_skips_the_rest(tmp_path: Path) -> None:
    eds = tmp_path / "broken.eds"
    eds.write_text("[1000]\nParameterName=Device type\nDataType=0x0099\n")
    bus = can.Bus(interface="virtual", channel=f"nowhere{os.getpid()}")
    try:
        result = run_suite(bus, NODE, eds)
    finally:
        bus.shutdown()
    by_name = {c.check.name: c.result for c in result.cases}
    assert not by_name["eds.loads"].passed and "does not load" in by_name["eds.loads"].reason
    assert all(r.skipped for n, r in by_name.items() if n != "eds.loads")
    assert result.failed == 1


def test_cli_exit_code_and_junit_on_a_failure(
    serve_node: Callable[[DriveNode], can.BusABC], channel: str, tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    serve_node(wrong_state_code_node())
    junit = tmp_path / "report.xml"
    # The node is served on a classic CAN channel (see serve_node).
    code = cli.main(["conformance", "--interface", "hilbench", "--channel", channel, "--no-fd",
                     "--node", str(NODE), "--no-emulator", "--only", "sdo.abort.*",
                     "--junit", str(junit)])
    assert code == 1
    out = capsys.readouterr().out
    assert "sdo.abort.device_state" in out and "FAIL" in out
    root = ET.parse(junit).getroot()
    (failure,) = root.findall(".//failure")
    assert "0x08000022" in (failure.get("message") or "")
    assert root.get("failures") == "1"


def test_no_node_fails_each_category_with_a_reason() -> None:
    bus = can.Bus(interface="virtual", channel=f"empty{os.getpid()}")
    try:
        result = run_suite(bus, NODE, only=["sdo.expedited"])
    finally:
        bus.shutdown()
    (case,) = result.cases
    assert not case.result.passed and "no boot-up within 5 s" in case.result.reason


# ---------------------------------------------------------------------------
# Reports and selection


def test_every_category_has_checks_and_names_are_unique() -> None:
    checks = all_checks()
    assert {c.category for c in checks} == set(CATEGORIES)
    assert len({c.name for c in checks}) == len(checks)
    assert [c.category for c in checks] == sorted((c.category for c in checks),
                                                 key=CATEGORIES.index)
    assert all(c.name.split(".")[0] in {"eds", "od", "sdo", "nmt", "sync", "pdo",
                                        "heartbeat", "emcy", "cia402"} for c in checks)


def test_select_by_name_and_category_patterns() -> None:
    checks = all_checks()
    aborts = select(checks, only=["sdo.abort.*"])
    assert aborts and all(c.name.startswith("sdo.abort.") for c in aborts)
    pdo = select(checks, only=["pdo"])
    assert pdo and all(c.category == "PDO" for c in pdo)
    rest = select(checks, skip=["cia402.mode_*", "Heartbeat"])
    assert not any(c.name.startswith("cia402.mode_") or c.category == "Heartbeat" for c in rest)
    assert all(c.moves for c in checks if c.name in
               ("cia402.mode_cst", "cia402.mode_csv", "cia402.mode_csp", "cia402.mode_voltage"))


def _fake_suite() -> SuiteResult:
    def check(name: str, category: str) -> Check:
        return Check(name, category, "title", lambda bus, node, eds: ok(""))

    return SuiteResult(7, EDS_PATH, [
        CaseResult(check("sdo.a", "SDO"), ok("fine"), 0.01),
        CaseResult(check("sdo.b", "SDO"), fail("wrong <code> & more"), 0.02),
        CaseResult(check("pdo.c", "PDO"), skip("not here"), 0.0),
    ], 0.5)


def test_table_and_junit_of_a_mixed_result() -> None:
    suite = _fake_suite()
    table = suite.table()
    assert "sdo.b" in table and "FAIL" in table and "SKIP" in table
    assert table.splitlines()[-1] == "3 checks on node 7: 1 passed, 1 skipped, 1 failed in 0.5 s"
    assert "..." in suite.table(width=10)
    root = to_xml(suite).getroot()
    assert (root.get("tests"), root.get("failures"), root.get("skipped")) == ("3", "1", "1")
    sdo, pdo = root.findall("testsuite")
    assert sdo.get("name") == "SDO" and sdo.get("failures") == "1"
    failure = sdo.find("testcase[@name='sdo.b']/failure")
    assert failure is not None and failure.get("message") == "wrong <code> & more"
    assert pdo.find("testcase/skipped") is not None
    # It parses back: the text is escaped.
    ET.fromstring(ET.tostring(root))


def test_cli_lists_the_checks(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["conformance", "--list", "--only", "cia402.*"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines and all(line.startswith("CiA 402") for line in lines)
    assert any("(moves)" in line for line in lines)


def test_cli_refuses_bad_arguments(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exited:  # argparse's own check of the flag
        cli.main(["conformance", "--node", "200", "--no-emulator"])
    assert exited.value.code == 2
    assert capsys.readouterr().err.startswith("error: hilbench conformance: argument --node: 200")
    assert cli.main(["conformance", "--eds", str(tmp_path / "none.eds")]) == 2
    assert "error: EDS" in capsys.readouterr().err


# ---------------------------------------------------------------------------
# Devices the suite did not write: profiles, importer limits


def test_cia402_checks_skip_with_one_reason_on_another_profile(
    serve_node: Callable[[DriveNode], can.BusABC],
) -> None:
    node = realtime_node()
    node.od.set(0x1000, 0, 0x00000191)  # CiA 401 (generic I/O), as a non-drive says
    node.od.entry(0x1000, 0).default = 0x00000191
    bus = serve_node(node)
    result = run_suite(bus, NODE, only=["CiA 402", "emcy.on_error"], motion=False)
    drive_checks = [c for c in result.cases if c.check.category == "CiA 402"]
    assert drive_checks and all(c.result.skipped for c in drive_checks)
    assert {c.result.reason for c in drive_checks} == {
        "device type 0x1000 = 0x00000191: profile 401, not CiA 402 (drives): "
        "the CiA 402 checks do not apply"}
    # The EMCY check still runs, leaving out the drive's warning bit and fault reset.
    (on_error,) = [c for c in result.cases if c.check.name == "emcy.on_error"]
    assert on_error.result.passed and not on_error.result.skipped, on_error.result.reason
    assert result.passed


def test_an_eds_the_canopen_library_cannot_import_is_a_warning(tmp_path: Path) -> None:
    # An empty optional [DeviceInfo] VendorNumber: valid CiA 306, canopen 2.4 raises.
    eds = tmp_path / "vendorless.eds"
    eds.write_text(EDS_PATH.read_text().replace("VendorNumber=0x48494C42", "VendorNumber="))
    bus = can.Bus(interface="virtual", channel=f"edsonly{os.getpid()}")
    try:
        result = run_suite(bus, NODE, eds, only=["EDS"])
    finally:
        bus.shutdown()
    by_name = {c.check.name: c.result for c in result.cases}
    assert by_name["eds.canopen_import"].skipped
    assert by_name["eds.canopen_import"].reason.startswith("warning: canopen")
    assert all(r.passed and not r.skipped for n, r in by_name.items()
               if n != "eds.canopen_import")
    assert result.passed


def test_draining_a_device_that_never_goes_quiet_is_bounded() -> None:
    # A device with a fast heartbeat (or a babbling one) never leaves the bus quiet for
    # 20 ms: draining must still end, so that one chatty device cannot hang the suite.
    from bench.conformance.client import Tester

    channel = f"drain{os.getpid()}"
    stop = threading.Event()
    with can.Bus(interface="virtual", channel=channel) as ours, \
            can.Bus(interface="virtual", channel=channel) as device:

        def chatter() -> None:
            while not stop.is_set():
                device.send(can.Message(arbitration_id=0x701, data=b"\x05",
                                        is_extended_id=False))
                time.sleep(0.005)

        t = threading.Thread(target=chatter)
        t.start()
        try:
            tester = Tester(ours, 1)
            t0 = time.monotonic()
            n = tester.drain(longest_s=0.5)
            took = time.monotonic() - t0
        finally:
            stop.set()
            t.join()
        # At least its longest; the upper bounds (a drain that never ends fails them)
        # leave room for a loaded machine.
        assert 0.5 <= took < 2.0 * timing_slack() and n > 10
        # Quiet again, it ends at once.
        tester.drain()
        t0 = time.monotonic()
        assert tester.drain() == 0 and time.monotonic() - t0 < 0.5 * timing_slack()
