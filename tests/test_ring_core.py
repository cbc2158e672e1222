"""The ring's compiled core (``_ringcore.c``) against the pure-Python one.

Same ring, both cores: a process on one core and a process on the other hear
each other with every kind of frame; corrupt records are found and counted
alike; filters; a batch is published whole (a reader process never sees part
of one); and without the compiled core a bus falls back to Python, saying so
once, unless ``$HILBENCH_RING_CORE=c`` insists on it.
"""

from __future__ import annotations

import json
import os
import struct
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from bench.embedded_bus import BrokerConfig, BrokerProcess, EmbeddedBusInitError
from bench.embedded_bus import framing as fr
from bench.embedded_bus import ring as rg
from bench.lifeline import child_env
from tests.procs import LinePeer

CORE = rg.load_core()
pytestmark = pytest.mark.skipif(
    CORE is None, reason="the ring's compiled core is not built (tools/bootstrap builds it)")
CH = "rc"
NO_END = (1 << 64) - 1

#: Frames of every kind a bus carries: (id, extended, remote, dlc, data, fd, brs, esi).
FRAMES = [
    (0x181, False, False, 8, bytes(range(8)), False, False, False),
    (0x000, False, False, 0, b"", False, False, False),
    (0x7FF, False, True, 5, b"", False, False, False),
    (0x1ABCDEF, True, False, 3, b"\x01\x02\x03", False, False, False),
    (0x1FFFFFFF, True, True, 0, b"", False, False, False),
    (0x281, False, False, 64, bytes(range(64)), True, True, False),
    (0x123456, True, False, 12, bytes(range(12)), True, False, True),
    (0x7FE, False, False, 0, b"", True, True, True),
]

#: A peer on the given core: sends FRAMES, then prints what it hears as one JSON line.
_PEER = """
import json, sys, can
rt = sys.argv[1]
frames = json.loads(sys.argv[2])
bus = can.Bus(interface="hilbench", channel="rc", runtime_dir=rt, fd=True, autostart=False)
print("ready", bus.data_path, bus.ring_core, flush=True)
sys.stdin.readline()
for (cid, ext, rtr, dlc, data, fd, brs, esi) in frames:
    bus.send(can.Message(arbitration_id=cid, is_extended_id=ext, is_remote_frame=rtr, dlc=dlc,
                         data=bytes.fromhex(data), is_fd=fd, bitrate_switch=brs,
                         error_state_indicator=esi))
print("sent", flush=True)
heard = []
for _ in frames:
    m = bus.recv(20)
    heard.append(None if m is None else [m.arbitration_id, m.is_extended_id,
        m.is_remote_frame, m.dlc, bytes(m.data).hex(), m.is_fd, m.bitrate_switch,
        m.error_state_indicator, m.is_rx, m.channel])
print(json.dumps(heard), flush=True)
sys.stdin.readline()
bus.shutdown()
"""


def _fields(m: can.Message) -> tuple[Any, ...]:
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc, bytes(m.data),
            m.is_fd, m.bitrate_switch, m.error_state_indicator)


def _expected() -> list[tuple[Any, ...]]:
    return [(c, e, r, d, b"" if r else data, fd, b, s) for c, e, r, d, data, fd, b, s in FRAMES]


@pytest.fixture
def rt() -> Iterator[str]:
    with tempfile.TemporaryDirectory(prefix="hbc-") as d:
        yield d


@pytest.mark.parametrize(("here", "there"), [("c", "python"), ("python", "c")])
def test_a_process_on_each_core_hear_each_other_with_every_kind_of_frame(
        rt: str, here: str, there: str, monkeypatch: pytest.MonkeyPatch) -> None:
    frames = [[c, e, r, d, data.hex(), fd, b, s] for c, e, r, d, data, fd, b, s in FRAMES]
    env = child_env()
    env[rg.ENV_CORE] = there
    with BrokerProcess(BrokerConfig(channel=CH, runtime_dir=rt, data_path="ring")):
        monkeypatch.setenv(rg.ENV_CORE, here)
        bus = can.Bus(interface="hilbench", channel=CH, runtime_dir=rt, fd=True,
                      autostart=False)
        peer = LinePeer([sys.executable, "-c", _PEER, rt, json.dumps(frames)], env=env)
        try:
            assert bus.ring_core == here  # type: ignore[attr-defined]
            assert peer.line() == f"ready ring {there}"
            peer.tell()
            assert peer.line() == "sent"
            got = [bus.recv(10.0) for _ in FRAMES]
            assert all(m is not None and m.is_rx and m.channel == CH for m in got)
            assert [_fields(m) for m in got if m is not None] == _expected()
            for c, e, r, d, data, fd, b, s in FRAMES:
                bus.send(can.Message(arbitration_id=c, is_extended_id=e, is_remote_frame=r,
                                     dlc=d, data=data, is_fd=fd, bitrate_switch=b,
                                     error_state_indicator=s))
            heard = json.loads(peer.line())
            assert None not in heard
            assert [(*h[:4], bytes.fromhex(h[4]), *h[5:8]) for h in heard] == _expected()
            assert all(h[8] is True and h[9] == CH for h in heard)
            peer.tell()
            assert peer.proc.wait(10) == 0
        finally:
            peer.close()
            bus.shutdown()


def _all_records() -> bytes:
    """Every flags byte and length byte, with a few identifiers each."""
    ids = (0x181, 0x7FF, 0x800, 0x800 | fr.ID_EXTENDED, 0x181 | fr.ID_REMOTE,
           0x1FFFFFFF | fr.ID_EXTENDED | fr.ID_REMOTE, 0x181 | fr.ID_ERROR)
    head = struct.Struct("<dIBBH")
    out = bytearray()
    for flags in range(256):
        for length in range(256):
            for cid in ids:
                out += head.pack(1.5, cid, flags, length, 7) + bytes(64)
    return bytes(out)


def test_both_cores_find_the_same_records_corrupt() -> None:
    assert CORE is not None
    data = _all_records()
    n = len(data) // fr.RECORD_SIZE
    py = [rg.bad_record(data, i * fr.RECORD_SIZE) for i in range(n)]
    c = [CORE.bad_record(data, i * fr.RECORD_SIZE) for i in range(n)]
    assert py == c
    assert 0 < sum(py) < n  # both kinds are there


def _ring(tmp: Path, records: int = 1 << 20) -> rg.Ring:
    ring = rg.Ring.create(tmp / "x.ring", records)
    ring.lock()
    try:
        ring.claim(1, os.getpid(), 0)   # slot 0: the writer
        ring.claim(2, os.getpid(), 0)   # slot 1: the reader
    finally:
        ring.unlock()
    return ring


def test_the_c_core_counts_and_skips_the_corrupt_records_python_would(tmp_path: Path) -> None:
    assert CORE is not None
    data = _all_records()
    n = len(data) // fr.RECORD_SIZE
    ring = _ring(tmp_path)
    try:
        ring.lock()
        try:
            assert ring.publish(data, 0) == []   # the Python writer
        finally:
            ring.unlock()
        view = ring.view(CORE)
        out: list[can.Message] = []
        # A bus that takes everything: FD, error frames, its own frames.
        ctx = (7, True, True, True, None, CH, can.Message)
        r, bad = 0, 0
        while r < n:
            r, b = view.take(1, r, NO_END, 4096, ctx, out)
            bad += b
        assert r == n and ring.read_index(1) == n
        good = [i for i in range(n) if not rg.bad_record(data, i * fr.RECORD_SIZE)]
        assert bad == n - len(good) and len(out) == len(good)
        for m, i in zip(out, good, strict=True):
            _, cid, flags, length, _ = fr.HEADER.unpack_from(data, i * fr.RECORD_SIZE)
            assert (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame,
                    m.dlc, m.is_fd, m.bitrate_switch, m.error_state_indicator, m.is_rx) == (
                    cid & fr.ID_MASK, bool(cid & fr.ID_EXTENDED), bool(cid & fr.ID_REMOTE),
                    bool(cid & fr.ID_ERROR), length, bool(flags & fr.FLAG_FD),
                    bool(flags & fr.FLAG_BRS), bool(flags & fr.FLAG_ESI), False)
            assert len(m.data) == (0 if cid & fr.ID_REMOTE else length)
    finally:
        ring.close()


def test_records_the_c_core_publishes_are_the_bytes_python_reads(tmp_path: Path) -> None:
    assert CORE is not None
    ring = _ring(tmp_path, 1024)
    try:
        view = ring.view(CORE)
        recs = [fr.RECORD.pack(float(k), 0x100 + k, 0, 8, 1, struct.pack("<Q", k))
                for k in range(3000)]
        r = 0
        for start in range(0, 3000, 300):   # wraps around the 1024 records twice
            batch = b"".join(recs[start : start + 300])
            status, w0, ids = view.publish(0, batch, {})
            assert (status, w0, ids) == (0, start, [])
            assert ring.write_index == start + 300
            got = bytearray(len(batch))
            ring.copy_out(r, ring.write_index, got, 0)
            assert bytes(got) == batch
            r = ring.write_index
            ring.set_read_index(1, r)
            ring.set_read_index(0, r)
        # Full: the reader that lags is named, nothing is written.
        ring.set_read_index(1, r - 1000)
        status, w0, ids = view.publish(0, b"".join(recs[:30]), {})
        assert (status, w0, ids) == (1, 3000, [2]) and ring.write_index == 3000
        # A sleeping reader is woken (its flag cleared; no wake socket given: its id back).
        ring.set_read_index(1, r)
        ring.set_sleeping(1, True)
        status, _, ids = view.publish(0, recs[0], {})
        assert (status, ids) == (0, [2]) and ring.slot(1)[3] == 0
        # Faults on: counted as sent through the broker, not written.
        ring.set_flags(rg.RING_VIA_BROKER)
        assert view.publish(0, recs[0], {})[0] == 3 and ring.pending_via_broker(0)
        assert ring.write_index == 3001
    finally:
        ring.close()
    with pytest.raises(ValueError, match="released"):
        view.take(1, 0, NO_END, 1, (7, True, True, True, None, CH, can.Message), [])


def test_filters_in_the_c_core_are_python_cans(rt: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(rg.ENV_CORE, "c")
    filters = [{"can_id": 0x180, "can_mask": 0x7F0, "extended": False},
               {"can_id": 0x1234, "can_mask": 0xFFF, "extended": True},
               {"can_id": 0x005, "can_mask": 0x00F}]
    sent = [(0x181, False), (0x18F, False), (0x181, True), (0x190, False), (0x1234, True),
            (0x234, False), (0x015, False), (0x1005, True), (0x016, False)]
    with BrokerProcess(BrokerConfig(channel=CH, runtime_dir=rt, data_path="ring")):
        tx = can.Bus(interface="hilbench", channel=CH, runtime_dir=rt, autostart=False)
        rx = can.Bus(interface="hilbench", channel=CH, runtime_dir=rt, autostart=False,
                     can_filters=filters)
        try:
            assert rx.ring_core == "c"  # type: ignore[attr-defined]
            msgs = [can.Message(arbitration_id=c, is_extended_id=e) for c, e in sent]
            want = [(m.arbitration_id, m.is_extended_id) for m in msgs
                    if rx._matches_filters(m)]
            assert 0 < len(want) < len(sent)
            for m in msgs:
                tx.send(m)
            got = []
            while (m := rx.recv(0.3)) is not None:
                got.append((m.arbitration_id, m.is_extended_id))
            assert got == want
            rx.set_filters([{"can_id": 0x190, "can_mask": 0x7FF}])
            tx.send(msgs[0])
            tx.send(msgs[3])
            m = rx.recv(5.0)
            assert m is not None and m.arbitration_id == 0x190 and rx.recv(0.1) is None
        finally:
            rx.shutdown()
            tx.shutdown()


#: Maps the ring without a slot and checks that each write index it sees ends a
#: whole batch of K records (batch b: records (b, 0) .. (b, K - 1)).
_WATCHER = """
import struct, sys, time
from pathlib import Path
from bench.embedded_bus import ring as rg
ring = rg.Ring.open(rg.ring_path(Path(sys.argv[1]), "rc"))
k = int(sys.argv[2])
buf = bytearray(80 * k)
looks, torn, last = 0, 0, 0
print("ready", flush=True)
deadline = time.monotonic() + 30
while time.monotonic() < deadline:
    w = ring.write_index
    if w == last:
        continue
    last = w
    looks += 1
    ring.copy_out(w - k, w, buf, 0)
    # Records carry (batch, index); from another writer than the batches: none.
    seen = [struct.unpack_from("<II", buf, 80 * i + 16) for i in range(k)]
    if seen == [(0xFFFFFFFF, i) for i in range(k)]:
        break
    torn += w % k != 0 or seen != [(w // k - 1, i) for i in range(k)]
print("looked", looks, "torn", torn, flush=True)
"""


def test_a_batch_is_published_whole_for_a_reader_process(rt: str,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(rg.ENV_CORE, "c")
    k, batches = 8, 4000
    with BrokerProcess(BrokerConfig(channel=CH, runtime_dir=rt, data_path="ring")):
        bus = can.Bus(interface="hilbench", channel=CH, runtime_dir=rt, autostart=False)
        watcher = LinePeer([sys.executable, "-c", _WATCHER, rt, str(k)], env=child_env())
        try:
            assert bus.ring_core == "c"  # type: ignore[attr-defined]
            assert watcher.line() == "ready"
            time.sleep(0.05)
            for b in range(batches):
                bus.send_frames(  # type: ignore[attr-defined]
                    [(0x100 + i, struct.pack("<II", b, i)) for i in range(k)])
            bus.send_frames(  # type: ignore[attr-defined]
                [(0x100, struct.pack("<II", 0xFFFFFFFF, i)) for i in range(k)])
            words = watcher.line().split()
            assert words[0] == "looked" and int(words[1]) > 50, words
            assert words[2:] == ["torn", "0"]
        finally:
            watcher.close()
            bus.shutdown()


_BLOCKED = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name == "bench.embedded_bus._ringcore":
            raise ImportError("blocked for the test")
sys.meta_path.insert(0, Block())
import can
rt = sys.argv[1]
try:
    for _ in range(2):
        bus = can.Bus(interface="hilbench", channel="rc", runtime_dir=rt, autostart=False)
        print(bus.data_path, bus.ring_core, flush=True)
        bus.shutdown()
except Exception as err:
    print(type(err).__name__, err, flush=True)
"""


@pytest.mark.parametrize("forced", [None, "c", "rust"])
def test_without_the_compiled_core_a_bus_falls_back_to_python_once_said(
        rt: str, forced: str | None) -> None:
    import subprocess
    env = child_env()
    env.pop(rg.ENV_CORE, None)
    if forced:
        env[rg.ENV_CORE] = forced
    with BrokerProcess(BrokerConfig(channel=CH, runtime_dir=rt, data_path="ring")):
        done = subprocess.run([sys.executable, "-c", _BLOCKED, rt], env=env, capture_output=True,
                              text=True, timeout=60)
    lines = done.stdout.splitlines()
    if forced is None:
        assert lines == ["ring python", "ring python"]
        assert done.stderr.count("compiled core is not built") == 1, done.stderr
    elif forced == "c":
        assert lines[0].startswith(EmbeddedBusInitError.__name__)
        assert "HILBENCH_RING_CORE=c" in lines[0] and "cannot be imported" in lines[0]
    else:
        assert lines[0].startswith("ConfigError") and "'rust'" in lines[0]
