"""The conformance suite against CANopen devices it did not write.

Two responders built on libraries from the registry (``tests/responders/``:
the canopen library's ``LocalNode`` with the glue a device needs, and the
``durand`` responder library) each run as their own process, importing
nothing from hilbench, on a fresh embedded-bus channel; the suite runs
against them as ``hilbench conformance --no-emulator`` does (the same
``run_suite`` on the same bus) and every check's verdict must be the one in
the device's committed table (``tests/data/conformance/expected-*.toml``):
a check that fails where the table says pass or skip is a false failure of
the suite, one that passes where the table names a deviation is a deviation
the suite missed; both break the test. The LocalNode device also runs on
vcan in the SocketCAN tier.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest

from bench.config import BusConfig
from bench.conformance import all_checks, run_suite
from bench.conformance.emulator import wait_for_boot
from bench.conformance.suite import SuiteResult
from bench.lifeline import child_env
from protocols import od
from protocols.errors import ConfigError
from tests.responders.durand_node import corrected_eds
from tests.vcan_support import needs_socketcan

ROOT = Path(__file__).resolve().parents[1]
RESPONDERS = ROOT / "tests" / "responders"
TABLES = ROOT / "tests" / "data" / "conformance"
IO_EDS = RESPONDERS / "io_device.eds"
VERDICTS = ("pass", "skip", "fail")
#: The durand runs, each against a fresh process (see the durand test).
DURAND_PARTS: tuple[tuple[str, dict[str, list[str]]], ...] = (
    ("all-but-nmt", {"skip_patterns": ["NMT"]}),
    ("nmt", {"only": ["NMT"], "skip_patterns": ["nmt.reset_node"]}),
    ("nmt.reset_node", {"only": ["nmt.reset_node"]}),
)

pytestmark = pytest.mark.timeout(240)


def load_table(device: str) -> dict[str, dict[str, str]]:
    """The committed verdict per check: {check: {"verdict", "deviation"?, "note"?}}."""
    data = tomllib.loads((TABLES / f"expected-{device}.toml").read_text())
    table: dict[str, dict[str, str]] = {}
    for name, entry in data["checks"].items():
        table[name] = {"verdict": entry} if isinstance(entry, str) else dict(entry)
    return table


def compare(result: SuiteResult, table: dict[str, dict[str, str]]) -> list[str]:
    """Every check whose verdict differs from the table, with its reason."""
    wrong = []
    for case in result.cases:
        got = "fail" if not case.result.passed else "skip" if case.result.skipped else "pass"
        want = table[case.check.name]["verdict"]
        if got != want:
            kind = ("false failure" if got == "fail" else
                    "missed deviation" if want == "fail" else "verdict changed")
            wrong.append(f"{case.check.name}: {got}, table says {want} ({kind}): "
                         f"{case.result.reason}")
    return wrong


@contextlib.contextmanager
def responder(script: str, bus: BusConfig, node_id: int, log: Path,
              *extra: str) -> Iterator[subprocess.Popen[bytes]]:
    """The responder running on ``bus`` as node ``node_id``, booted; stopped after."""
    cmd = [sys.executable, str(RESPONDERS / script), "--interface", bus.interface,
           "--channel", bus.channel, "--node", str(node_id), *extra]
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, env=child_env(), cwd=ROOT, stdout=out,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        probe = bus.open()
        try:
            wait_for_boot(probe, node_id, proc, 30.0, log)
        finally:
            probe.shutdown()
        yield proc
        assert proc.poll() is None, f"{script} exited during the suite: {log.read_text()}"
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextlib.contextmanager
def embedded_bus(name: str) -> Iterator[BusConfig]:
    """A fresh classic-CAN embedded-bus channel with its broker."""
    from bench.embedded_bus import BrokerConfig, BrokerProcess

    bus = BusConfig(interface="hilbench", channel=f"{name}{os.getpid()}", fd=False)
    with BrokerProcess(BrokerConfig(channel=bus.channel, bitrate=bus.bitrate)):
        yield bus


def run_against(bus: BusConfig, node_id: int, eds: Path, **kw: object) -> SuiteResult:
    suite_bus = bus.open()
    try:
        return run_suite(suite_bus, node_id, eds, **kw)  # type: ignore[arg-type]
    finally:
        suite_bus.shutdown()


# -- the tables themselves ---------------------------------------------------


@pytest.mark.parametrize("device", ["canopen-local-node", "durand"])
def test_the_table_names_every_check_and_every_deviation(device: str) -> None:
    table = load_table(device)
    names = [c.name for c in all_checks()]
    assert sorted(table) == sorted(names), (
        f"checks without a verdict: {sorted(set(names) - set(table))}; "
        f"verdicts of no check: {sorted(set(table) - set(names))}")
    for name, entry in table.items():
        assert entry["verdict"] in VERDICTS, f"{name}: {entry}"
        if entry["verdict"] == "fail":
            assert len(entry.get("deviation", "")) > 20, f"{name}: a failure names no deviation"
    fails = [n for n, e in table.items() if e["verdict"] == "fail"]
    passes = [n for n, e in table.items() if e["verdict"] == "pass"]
    assert fails and len(passes) >= 20, "a table that proves nothing either way"


def test_a_false_failure_and_a_missed_deviation_are_both_named() -> None:
    from bench.conformance.result import fail, ok, skip
    from bench.conformance.suite import CaseResult

    checks = {c.name: c for c in all_checks()}
    result = SuiteResult(5, IO_EDS, [
        CaseResult(checks["sdo.expedited"], fail("no answer"), 0.0),
        CaseResult(checks["od.absent"], ok("absent objects answer as missing"), 0.0),
        CaseResult(checks["sdo.block_upload"], skip("no block transfer"), 0.0),
        CaseResult(checks["sdo.abort.timeout"], fail("no abort within 5 s"), 0.0),
    ])
    wrong = compare(result, load_table("canopen-local-node"))
    assert wrong == [
        "sdo.expedited: fail, table says pass (false failure): no answer",
        "od.absent: pass, table says fail (missed deviation): absent objects answer as missing",
    ]


# -- the canopen library's LocalNode -----------------------------------------


def test_the_suite_judges_canopen_local_node_as_its_table_says(tmp_path: Path) -> None:
    with embedded_bus("rln") as bus, \
            responder("canopen_local_node.py", bus, 5, tmp_path / "responder.log"):
        result = run_against(bus, 5, IO_EDS)
    wrong = compare(result, load_table("canopen-local-node"))
    assert not wrong, "\n".join(wrong)


@needs_socketcan("vcan0")
def test_canopen_local_node_on_vcan_as_its_table_says(tmp_path: Path) -> None:
    bus = BusConfig(interface="socketcan", channel="vcan0", fd=False)
    with responder("canopen_local_node.py", bus, 5, tmp_path / "responder.log"):
        result = run_against(bus, 5, IO_EDS)
    wrong = compare(result, load_table("canopen-local-node"))
    assert not wrong, "\n".join(wrong)


# -- durand --------------------------------------------------------------------


def test_the_suite_judges_durand_as_its_table_says(tmp_path: Path) -> None:
    """durand's resets keep every written value (its table says so), so the
    7 ms heartbeat that ``nmt.reset_communication`` writes would stay on for
    the rest of the run and flood the bus (a tester waiting for a quiet bus
    could wait for ever): the NMT category runs against a durand process of
    its own, and ``nmt.reset_node``, which comes after it, against a third."""
    exported, eds = tmp_path / "durand-export.eds", tmp_path / "durand.eds"
    table = load_table("durand")
    results = []
    for part, kw in DURAND_PARTS:
        exported.unlink(missing_ok=True)
        with embedded_bus("rdu") as bus, \
                responder("durand_node.py", bus, 6, tmp_path / f"{part}.log",
                          "--write-eds", str(exported)):
            raw = _written(exported)
            eds.write_text(corrected_eds(raw))
            results.append(run_against(bus, 6, eds, **kw))
    wrong = [w for r in results for w in compare(r, table)]
    assert not wrong, "\n".join(wrong)
    assert len({c.check.name for r in results for c in r.cases}) == len(table)
    # The export as durand writes it is not a valid EDS (the table's first
    # deviation), and the corrected one differs from it only where said.
    with pytest.raises(ConfigError, match=r"\[1015\]: bad integer '0\.0'"):
        od.load_file(exported, 6)
    assert raw.count("\n[") == eds.read_text().count("\n[")


def _written(path: Path, timeout_s: float = 20.0) -> str:
    """The file once there (durand boots before it has written its EDS)."""
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert time.monotonic() < deadline, f"no {path.name} within {timeout_s:g} s"
        time.sleep(0.05)
    return path.read_text()


# -- no orphans ----------------------------------------------------------------


def test_the_responders_die_with_their_parent() -> None:
    """Without the bench's lifeline (a plain parent, killed with SIGKILL) each
    responder sees its parent gone (it polls every 0.2 s) and exits."""
    with embedded_bus("ror") as bus:
        for node_id, script in ((9, "canopen_local_node.py"), (10, "durand_node.py")):
            _dies_with_its_parent(script, bus, node_id)


def _dies_with_its_parent(script: str, bus: BusConfig, node_id: int) -> None:
    env = dict(os.environ)
    env.pop("HILBENCH_PARENT_PID", None)
    parent = subprocess.Popen(
        [sys.executable, "-c",
         "import subprocess, sys, time\n"
         f"p = subprocess.Popen([sys.executable, {str(RESPONDERS / script)!r}, "
         f"'--interface', 'hilbench', '--channel', {bus.channel!r}, '--node', '{node_id}'], "
         "stdin=subprocess.DEVNULL, stderr=subprocess.PIPE)\n"
         "sys.stdout.write(f'{p.pid}\\n'); sys.stdout.flush()\n"
         "p.stderr.readline(); sys.stdout.write('up\\n'); sys.stdout.flush()\n"
         "time.sleep(60)\n"],
        env=env, cwd=ROOT, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        assert parent.stdout.readline().strip() == b"up", f"{script} did not start"
        parent.kill()
        parent.wait()
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and _alive(child):
            time.sleep(0.05)
        alive = _alive(child)
        if alive:
            os.kill(child, signal.SIGKILL)
        assert not alive, f"{script} outlived its parent by 3 s"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        if parent.stdout is not None:
            parent.stdout.close()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    with contextlib.suppress(OSError):
        return stat.read_text().split(")")[-1].split()[0] != "Z"
    return False
