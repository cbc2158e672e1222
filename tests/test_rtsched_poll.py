"""The real-time loop's poll wait and stage log (:mod:`bench.rtsched`), on python-can's
virtual bus; a whole run with the poll option is in ``tests/test_realtime.py``.

Timing on a shared machine is loose, so these assert what the wait did (which
receives it made, what it returned), not how fast."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from bench import rtsched
from drive_emulator.runner import _NAP_MIN_S, _NAP_S, _nap_before_sync, _poll_for_sync


class Spy:
    """A real bus whose receives are logged: (timeout asked, when it returned)."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.calls: list[tuple[float | None, float]] = []

    def recv(self, timeout: float | None = None) -> Any:
        msg = self.bus.recv(timeout=timeout)
        self.calls.append((timeout, time.monotonic()))
        return msg


@pytest.fixture
def buses() -> Any:
    channel = f"poll{id(object())}"
    a = can.Bus(interface="virtual", channel=channel)
    b = can.Bus(interface="virtual", channel=channel)
    yield a, Spy(b)
    a.shutdown()
    b.shutdown()


def test_a_frame_that_arrives_while_polling_is_taken_without_a_sleeping_receive(
        buses: tuple[can.BusABC, Spy]) -> None:
    tx, rx = buses
    sender = threading.Timer(0.02, tx.send, [can.Message(arbitration_id=0x181, data=b"\1\2")])
    now = time.monotonic()
    sender.start()
    msg = rtsched.receive(rx, now + 5.0, now + 3.0, time.monotonic)
    sender.join()
    assert msg is not None and msg.arbitration_id == 0x181 and bytes(msg.data) == b"\1\2"
    # Every receive was a poll (timeout 0): it never slept in the bus.
    assert rx.calls and all(t == 0.0 for t, _ in rx.calls)
    assert len(rx.calls) > 1  # it polled before the frame came


def test_the_poll_gives_up_at_its_bound_then_sleeps_in_the_receive_until_the_deadline(
        buses: tuple[can.BusABC, Spy]) -> None:
    _, rx = buses
    now = time.monotonic()
    poll_until, deadline = now + 0.03, now + 0.08
    assert rtsched.receive(rx, deadline, poll_until, time.monotonic) is None
    polls = [at for t, at in rx.calls if t == 0.0]
    sleeps = [(t, at) for t, at in rx.calls if t]
    assert polls and polls[-1] >= poll_until - 1e-3  # polled up to the bound
    # Then one receive asleep for the rest, not a poll up to the deadline.
    assert len(sleeps) == 1 and rx.calls[-1][0] == sleeps[0][0]
    assert 0.0 < sleeps[0][0] <= deadline - poll_until + 1e-3
    assert sleeps[0][1] >= deadline - 1e-3


def test_no_poll_is_a_plain_receive(buses: tuple[can.BusABC, Spy]) -> None:
    tx, rx = buses
    tx.send(can.Message(arbitration_id=0x80, data=b""))
    now = time.monotonic()
    msg = rtsched.receive(rx, now + 1.0, now - 1.0, time.monotonic)
    assert msg is not None and msg.arbitration_id == 0x80
    assert len(rx.calls) == 1 and rx.calls[0][0] > 0.5


def test_the_drive_sleeps_until_its_poll_window_then_polls_for_the_sync(
        buses: tuple[can.BusABC, Spy]) -> None:
    tx, rx = buses
    now = time.monotonic()
    due, poll = now + 0.06, 0.02
    # Before the window: nothing queued, so it sleeps to the window's start (no frame).
    assert _poll_for_sync(rx, now, 0.5, due, poll) is None  # type: ignore[arg-type]
    assert time.monotonic() >= due - poll - 1e-3
    assert [t for t, _ in rx.calls] == [0.0]  # one look at the queue, no sleeping receive
    # In the window: the SYNC that comes is taken by polling.
    rx.calls.clear()
    sender = threading.Timer(0.01, tx.send, [can.Message(arbitration_id=0x80, data=b"")])
    sender.start()
    msg = _poll_for_sync(rx, time.monotonic(), 0.5, due, poll)  # type: ignore[arg-type]
    sender.join()
    assert msg is not None and msg.arbitration_id == 0x80
    assert all(t == 0.0 for t, _ in rx.calls)
    # A frame queued before the window is handed over at once (an RPDO before its SYNC).
    rx.calls.clear()
    tx.send(can.Message(arbitration_id=0x201, data=b"\0" * 4))
    later = time.monotonic() + 1.0
    msg = _poll_for_sync(rx, time.monotonic(), 0.5, later, poll)  # type: ignore[arg-type]
    assert msg is not None and msg.arbitration_id == 0x201


def test_the_poll_window_is_bounded() -> None:
    with pytest.raises(ValueError, match="poll"):
        rtsched.Scheduling(poll_s=rtsched.MAX_POLL_S * 2)
    try:
        got = rtsched.apply(rtsched.Scheduling(poll_s=100e-6))
    finally:
        rtsched.collect_again()
    assert got.to_dict()["poll_us"] == pytest.approx(100.0)


def test_a_stage_log_writes_its_columns_and_the_collections_it_saw(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import gc

    monkeypatch.delenv(rtsched.ENV_STAGES, raising=False)
    assert rtsched.stage_log("master", ("a",)) is None
    monkeypatch.setenv(rtsched.ENV_STAGES, str(tmp_path))
    log = rtsched.stage_log("master", ("a", "b"))
    assert log is not None
    add_a, add_b = log.add("a"), log.add("b")
    for k in range(3):
        add_a(float(k))
        add_b(2.0 * k)
    gc.collect(0)
    log.save()
    gc.collect(0)  # after save: no longer logged
    (path,) = tmp_path.glob("master-*.npz")
    data = np.load(path)
    assert list(data["a"]) == [0.0, 1.0, 2.0] and list(data["b"]) == [0.0, 2.0, 4.0]
    assert len(data["gc"]) == len(data["gc_generation"]) >= 1
    assert 0.0 in list(data["gc_generation"])


@pytest.mark.parametrize("flag", [["--rt-poll-us", "20000"], ["--rt-poll-us", "-1"],
                                  ["--rt-broker-priority", "50"]])
def test_a_poll_or_broker_priority_out_of_range_is_refused_with_exit_2(
        flag: list[str], tmp_path: Path) -> None:
    import subprocess
    import sys

    from bench.commands._args import EXIT_USAGE

    r = subprocess.run([sys.executable, "-m", "bench.cli", "run", "--clock", "realtime",
                        *flag, "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == EXIT_USAGE
    assert flag[0] in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_a_nap_before_a_close_timer_ends_at_the_next_sync_s_instant() -> None:
    ts = 250e-6
    # A SYNC due in 120 us: the 0.5 ms nap is cut to it (to its poll window with a poll).
    assert _nap_before_sync(_NAP_S, 10.0, 10.0 + 120e-6, ts, 0.0) == pytest.approx(120e-6)
    assert _nap_before_sync(_NAP_S, 10.0, 10.0 + 120e-6, ts, 50e-6) == pytest.approx(70e-6)
    assert _nap_before_sync(_NAP_S, 10.0, 10.0 + 120e-6, ts, 100e-6) == _NAP_MIN_S
    # Due now or just past (the SYNC is late): short naps only.
    assert _nap_before_sync(_NAP_S, 10.0, 10.0 - 50e-6, ts, 0.0) == _NAP_MIN_S
    # No SYNC expected (none yet, or the master stopped): the nap stands; no nap stays none.
    assert _nap_before_sync(_NAP_S, 10.0, float("-inf"), ts, 0.0) == _NAP_S
    assert _nap_before_sync(_NAP_S, 10.0, 10.0 - 2 * ts, ts, 0.0) == _NAP_S
    assert _nap_before_sync(0.0, 10.0, 10.0 + 120e-6, ts, 0.0) == 0.0
    # A SYNC far off: the nap stands.
    assert _nap_before_sync(_NAP_S, 10.0, 10.0 + 0.2, 1.0, 0.0) == _NAP_S
