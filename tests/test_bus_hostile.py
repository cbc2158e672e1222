"""The embedded bus broker against clients that break its protocol, and
against other local users.

A bystander pair of ordinary python-can buses keeps a numbered stream of
frames going while a hostile client talks to the broker over a raw socket;
every test checks that the broker stays up and that the bystander's stream
arrives whole and in order. Other users are kept out by the socket's mode,
which is tested for real as the user ``nobody`` (root only).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import pwd
import random
import shutil
import signal
import socket
import stat
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from bench.embedded_bus import BrokerConfig, BrokerProcess, EmbeddedBusError, bus_stats, ping
from bench.embedded_bus import framing as fr
from bench.embedded_bus.faults import FaultConfig
from protocols.errors import BusError, ConfigError

CH = "h"
ROOT = Path(__file__).resolve().parents[1]
BYSTANDER_ID = 0x7E5


# -- fixtures and helpers ---------------------------------------------------


@pytest.fixture
def rt() -> Iterator[str]:
    """A private runtime directory, short enough for AF_UNIX paths."""
    d = tempfile.mkdtemp(prefix="hbh-")
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def broker_log(rt: str) -> Path:
    return Path(rt) / "broker.log"


@pytest.fixture
def broker(rt: str, broker_log: Path) -> Iterator[BrokerProcess]:
    with BrokerProcess(BrokerConfig(channel=CH, runtime_dir=rt), log_path=broker_log) as b:
        yield b


class Bystander:
    """Two ordinary buses: ``tx`` sends numbered frames, ``rx`` checks them."""

    def __init__(self, rt: str) -> None:
        self.tx = _open(rt, node_name="bystander-tx")
        self.rx = _open(
            rt,
            node_name="bystander-rx",
            can_filters=[{"can_id": BYSTANDER_ID, "can_mask": 0x7FF, "extended": False}],
        )
        self.sent = 0
        self.received = 0

    def send(self, n: int = 1) -> None:
        for _ in range(n):
            data = struct.pack("<II", self.sent, 0xB15747D)
            self.tx.send(can.Message(arbitration_id=BYSTANDER_ID, is_extended_id=False, data=data))
            self.sent += 1

    def check(self) -> None:
        """Everything sent so far arrives, exactly once, in order, unchanged."""
        while self.received < self.sent:
            msg = self.rx.recv(5.0)
            assert msg is not None, f"bystander frame {self.received} of {self.sent} lost"
            assert msg.arbitration_id == BYSTANDER_ID and not msg.is_extended_id
            assert bytes(msg.data) == struct.pack("<II", self.received, 0xB15747D)
            self.received += 1
        assert self.rx.recv(0.0) is None, "the bystander received a frame nobody sent it"

    def identities(self) -> set[object]:
        ids: set[object] = {os.getpid(), "bystander-tx", "bystander-rx"}
        for bus in (self.tx, self.rx):
            ids.add(bus.client_id)  # type: ignore[attr-defined]
        return ids

    def close(self) -> None:
        self.tx.shutdown()
        self.rx.shutdown()


@pytest.fixture
def bystander(rt: str, broker: BrokerProcess) -> Iterator[Bystander]:
    b = Bystander(rt)
    b.send(3)
    b.check()
    yield b
    b.send(3)
    b.check()
    assert ping(CH, rt) == broker.pid
    b.close()


def _open(rt: str, **kw: Any) -> can.BusABC:
    return can.Bus(interface="hilbench", channel=CH, runtime_dir=rt, autostart=False, **kw)


def _connect(rt: str) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(5.0)
    sock.connect(os.fspath(Path(rt) / f"{CH}.sock"))
    return sock


def _send(sock: socket.socket, data: bytes) -> None:
    # The broker may cut us off mid-way; that is its right.
    with contextlib.suppress(BrokenPipeError, ConnectionResetError):
        sock.sendall(data)


def _read_to_end(sock: socket.socket, timeout_s: float = 5.0) -> bytes:
    """All the broker sends until it closes; fails if it does not close."""
    chunks = []
    deadline = time.monotonic() + timeout_s
    while True:
        sock.settimeout(max(deadline - time.monotonic(), 0.01))
        try:
            chunk = sock.recv(1 << 16)
        except ConnectionResetError:
            break
        except TimeoutError:
            raise AssertionError("the broker kept a hostile connection open") from None
        if not chunk:
            break
        chunks.append(chunk)
    return b"".join(chunks)


def _request(rt: str, line: bytes) -> dict[str, Any]:
    """Send one raw request line, return the broker's JSON answer."""
    with _connect(rt) as sock:
        _send(sock, line)
        with contextlib.suppress(OSError):
            sock.shutdown(socket.SHUT_WR)
        out = _read_to_end(sock)
    first, _, _ = out.partition(b"\n")
    reply = json.loads(first)
    assert isinstance(reply, dict)
    return reply


def _hello(**over: Any) -> dict[str, Any]:
    hello = {
        "op": "hello",
        "version": fr.PROTOCOL_VERSION,
        "name": "hostile",
        "pid": os.getpid(),
        "fd": True,
        "receive_own": False,
        "bitrate": None,
        "data_bitrate": None,
        "filters": None,
    }
    hello.update(over)
    return hello


class Client:
    """A raw bus client that speaks the wire protocol by hand."""

    def __init__(self, rt: str, **hello: Any) -> None:
        self.sock = _connect(rt)
        self.sock.sendall(fr.encode_line(_hello(**hello)))
        line, self.rest = fr.read_line(self.sock, time.monotonic() + 5.0)
        welcome = json.loads(line)
        assert welcome["ok"], welcome
        self.client_id = int(welcome["client"])

    def record(
        self, cid: int, data: bytes = b"", flags: int = 0, length: int | None = None
    ) -> bytes:
        n = len(data) if length is None else length
        return fr.RECORD.pack(time.time(), cid, flags, n, self.client_id, data)

    def send_and_end(self, data: bytes) -> bytes:
        """Send ``data``, half-close, return what the broker sent until it closed."""
        _send(self.sock, data)
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_WR)
        out = self.rest + _read_to_end(self.sock)
        self.sock.close()
        return out


def _notices(out: bytes) -> list[tuple[int, str]]:
    """(code, text) of the broker notices in a client's byte stream."""
    found = []
    for off in range(0, len(out) - fr.RECORD_SIZE + 1, fr.RECORD_SIZE):
        _, cid, flags, length, src = fr.HEADER.unpack_from(out, off)
        if flags & fr.FLAG_NOTICE:
            assert src == fr.SOURCE_BROKER
            text = out[off + fr.HEADER_SIZE : off + fr.HEADER_SIZE + length].decode()
            found.append((cid, text))
    return found


def _disconnect_reason(out: bytes) -> str:
    notices = _notices(out)
    assert notices and notices[-1][0] == fr.NOTICE_ERROR, f"no error notice in {out[-80:]!r}"
    return notices[-1][1]


# -- malformed hellos and requests -------------------------------------------


@pytest.mark.parametrize(
    ("hello", "why"),
    [
        ({"pid": "abc"}, "'pid' must be an integer"),
        ({"pid": 1.5}, "'pid' must be an integer"),
        ({"pid": 2**31}, "'pid' must be an integer"),
        ({"filters": [{"can_id": "x", "can_mask": 1}]}, "'can_id' must be an integer"),
        ({"filters": [{"can_id": 1}]}, "'can_mask' must be an integer"),
        ({"filters": [1, 2]}, "each filter must be an object"),
        ({"filters": "abc"}, "filters must be a list"),
        ({"filters": {"can_id": 1, "can_mask": 2}}, "filters must be a list"),
        ({"filters": [{"can_id": -1, "can_mask": 0}]}, "'can_id' must be an integer"),
        ({"filters": [{"can_id": 1, "can_mask": 1, "extended": "yes"}]}, "'extended'"),
        ({"fd": "no"}, "'fd' must be true or false"),
        ({"name": "a\nb"}, "printable"),
        ({"name": 5}, "printable"),
        ({"bitrate": True}, "'bitrate' must be an integer"),
        ({"version": "1"}, "protocol version"),
        ({"evil": 1}, "unknown field"),
    ],
)
def test_malformed_hello_is_refused_with_a_reason(
    rt: str, bystander: Bystander, broker_log: Path, hello: dict[str, Any], why: str
) -> None:
    bystander.send()
    reply = _request(rt, fr.encode_line(_hello(**hello)))
    bystander.send()
    assert reply["ok"] is False and why in reply["error"]
    bystander.check()
    assert why in broker_log.read_text()


@pytest.mark.parametrize(
    ("request_line", "why"),
    [
        (b"[" * 200_000 + b"\n", "nested too deeply"),
        (b'{"op": "hello", "pid": ' + b"[" * 200_000 + b"\n", "nested too deeply"),
        (b'{"op":"error_frame","count":3000000}\n', "'count' must be an integer in 1..838860"),
        (b'{"op":"error_frame","count":1e400}\n', "'count' must be an integer"),
        (b'{"op":"error_frame","count":NaN}\n', "NaN is not a number"),
        (b'{"op":"error_frame","count":' + b"9" * 5000 + b"}\n", "bad request"),
        (b'{"op":"filters","client":1,"filters":[{"can_id":[],"can_mask":1}]}\n', "can_id"),
        (b'{"op":"filters","client":"1","filters":null}\n', "'client' must be an integer"),
        (b'{"op":"stats","since_cycle":-1}\n', "'since_cycle'"),
        (b'{"op":"bus_off","node":[1]}\n', "'node' must be"),
        (b'{"op":"bus_off","node":1,"duration_s":1e400}\n', "'duration_s'"),
        (
            b'{"op":"faults","faults":{"rules":[{"cob_id":1,"action":"drop",'
            b'"probability":1e999}]}}\n',
            "probability",
        ),
        (b'{"op":"faults","faults":{"rules":[7]}}\n', "a fault rule is an object"),
        (b'{"op":"faults","faults":[]}\n', "a fault config is an object"),
        (b'{"op":"ping","x":1}\n', "unknown field"),
        (b'{"op":{"a":1}}\n', "unknown op"),
        (b"\xff\xfe\n", "bad request"),
        (b"42\n", "a request is a JSON object"),
    ],
)
def test_malformed_request_is_refused_with_a_reason(
    rt: str, bystander: Bystander, broker_log: Path, request_line: bytes, why: str
) -> None:
    bystander.send()
    reply = _request(rt, request_line)
    bystander.send()
    assert reply["ok"] is False and why in reply["error"], reply
    bystander.check()
    assert why in broker_log.read_text()


def test_overlong_request_line_is_cut_off(rt: str, bystander: Bystander) -> None:
    reply = _request(rt, b'{"op":"ping","pad":"' + b"x" * (2 << 20))
    assert reply["ok"] is False and "longer than" in reply["error"]
    bystander.send()
    bystander.check()


# -- malformed records ---------------------------------------------------------


@pytest.mark.parametrize(
    ("flags", "length", "why"),
    [
        (fr.FLAG_FD, 9, "CAN FD length 9"),
        (fr.FLAG_FD, 200, "CAN FD length 200"),
        (0, 255, "classical CAN length 255"),
        (0, 9, "classical CAN length 9"),
        (fr.FLAG_BRS, 8, "BRS / ESI flags on a classical frame"),
        (0x40, 0, "unknown flags"),
    ],
)
def test_record_with_impossible_length_or_flags_ends_only_its_sender(
    rt: str, bystander: Bystander, broker_log: Path, flags: int, length: int, why: str
) -> None:
    watcher = _open(rt, fd=True, can_filters=[{"can_id": 0x100, "can_mask": 0x700}])
    hostile = Client(rt)
    good = hostile.record(0x181, b"\x01")
    bad = hostile.record(0x182, bytes(min(length, 64)), flags=flags, length=length)
    follower = hostile.record(0x183, b"\x03")
    bystander.send()
    out = hostile.send_and_end(good + bad + follower)
    bystander.send()
    assert why in _disconnect_reason(out)
    # What came before the bad record is on the bus; nothing after it.
    got = [m.arbitration_id for m in iter(lambda: watcher.recv(0.5), None)]
    assert got == [0x181]
    watcher.shutdown()
    bystander.check()
    lines = [ln for ln in broker_log.read_text().splitlines() if "disconnected" in ln]
    assert len(lines) == 1 and why in lines[0] and "record 1" in lines[0]


def test_forged_notice_cannot_put_others_bus_off(rt: str, bystander: Bystander) -> None:
    victim = _open(rt, node_name="victim")
    hostile = Client(rt)
    forged = fr.RECORD.pack(
        time.time(), fr.NOTICE_BUS_OFF, fr.FLAG_NOTICE, 0, fr.SOURCE_BROKER, b""
    )
    out = hostile.send_and_end(
        forged
        + fr.RECORD.pack(time.time(), fr.NOTICE_BUS_OFF, fr.FLAG_NOTICE, 0, hostile.client_id, b"")
    )
    assert "notices come only from the broker" in _disconnect_reason(out)
    assert victim.recv(0.3) is None
    assert victim.state == can.BusState.ACTIVE
    victim.send(can.Message(arbitration_id=0x181, is_extended_id=False))  # not BusOffError
    bystander.send()
    bystander.check()
    assert not any(c.bus_off for c in bus_stats(CH, rt).clients)
    victim.shutdown()


def test_records_cannot_impersonate_another_sender(rt: str, bystander: Bystander) -> None:
    hostile = Client(rt)
    own_id = bystander.tx.client_id  # type: ignore[attr-defined]
    rec = fr.RECORD.pack(time.time(), BYSTANDER_ID, 0, 8, own_id, struct.pack("<II", 0, 0))
    out = hostile.send_and_end(rec)
    assert "is not this client's id" in _disconnect_reason(out)
    bystander.send()
    bystander.check()


@pytest.mark.parametrize(
    "record",
    [
        fr.RECORD.pack(float("nan"), 0x181, 0, 0, 0, b""),
        fr.RECORD.pack(-1.0, 0x181, 0, 0, 0, b""),
        fr.RECORD.pack(1.0, 0x181 | fr.ID_ERROR, 0, 8, 0, b""),
        fr.RECORD.pack(1.0, 0x800, 0, 0, 0, b""),
        fr.RECORD.pack(1.0, 0x181 | fr.ID_REMOTE, fr.FLAG_FD, 0, 0, b""),
        fr.RECORD.pack(float("inf"), 0x181, 0, 1, 0, b"\x01"),
    ],
    ids=["nan-time", "negative-time", "error-frame", "11-bit-overflow", "fd-remote", "inf-time"],
)
def test_other_malformed_records(rt: str, bystander: Bystander, record: bytes) -> None:
    hostile = Client(rt)
    # The source field is the client's own: only the tested defect remains.
    rec = record[:14] + struct.pack("<H", hostile.client_id) + record[16:]
    assert fr.check_record(rec, 0, True, hostile.client_id) is not None
    _disconnect_reason(hostile.send_and_end(rec))
    bystander.send()
    bystander.check()


def test_bad_time_stamp_behind_a_known_header(rt: str, bystander: Bystander) -> None:
    hostile = Client(rt)
    good = hostile.record(0x181, b"\x01")
    _send(hostile.sock, good)
    time.sleep(0.2)  # a read of its own: the header is known now
    bad = fr.RECORD.pack(float("nan"), 0x181, 0, 1, hostile.client_id, b"\x01")
    assert "record 1: time stamp nan" in _disconnect_reason(hostile.send_and_end(bad))
    bystander.send()
    bystander.check()


def test_ten_random_records_after_hello(rt: str, bystander: Bystander) -> None:
    rng = random.Random(10)
    for _ in range(5):
        hostile = Client(rt)
        bystander.send()
        out = hostile.send_and_end(rng.randbytes(10 * fr.RECORD_SIZE))
        bystander.send()
        _disconnect_reason(out)
        bystander.check()


def test_random_bytes_instead_of_a_hello(rt: str, bystander: Bystander) -> None:
    rng = random.Random(11)
    for _ in range(5):
        with _connect(rt) as sock:
            _send(sock, rng.randbytes(800) + b"\n")
            out = _read_to_end(sock)
        assert json.loads(out.partition(b"\n")[0])["ok"] is False
    bystander.send()
    bystander.check()


def test_interface_reports_why_the_broker_cut_it_off(rt: str, broker: BrokerProcess) -> None:
    bus = _open(rt)
    sock = bus._sock  # type: ignore[attr-defined]
    sock.sendall(fr.RECORD.pack(time.time(), 0x181, 0, 255, bus.client_id, b""))  # type: ignore[attr-defined]
    with pytest.raises(EmbeddedBusError, match="disconnected this bus: record 0: classical CAN"):
        bus.recv(5.0)
    with pytest.raises(EmbeddedBusError, match="disconnected this bus"):
        bus.send(can.Message(arbitration_id=0x1, is_extended_id=False))
    bus.shutdown()


# -- what a request can make the broker hold ------------------------------------


def test_error_frames_are_bounded_by_the_receivers_queue(rt: str, broker_log: Path) -> None:
    bound = fr.RECORD_SIZE * 5000
    config = BrokerConfig(channel=CH, runtime_dir=rt, max_queue_bytes=bound)
    with BrokerProcess(config, log_path=broker_log):
        laggard = _open(rt, receive_error_frames=True)  # reads nothing until the end
        accepted = refused = 0
        for _ in range(200):
            reply = _request(rt, b'{"op":"error_frame","count":1000}\n')
            if reply["ok"]:
                accepted += 1
            else:
                assert "do not fit into the queue" in reply["error"]
                refused += 1
                break
        assert refused == 1, "the broker kept queueing error frames"
        queued = max(c.queued_bytes for c in bus_stats(CH, rt).clients)
        assert 0 < queued <= bound
        assert not _request(rt, b'{"op":"error_frame","count":5001}\n')["ok"]
        # Nothing accepted was lost.
        got = sum(1 for _ in iter(lambda: laggard.recv(1.0), None))
        assert got == 1000 * accepted
        laggard.shutdown()


def test_held_back_frames_are_bounded(rt: str) -> None:
    config = BrokerConfig(channel=CH, runtime_dir=rt, max_queue_bytes=fr.RECORD_SIZE * 100)
    with BrokerProcess(config):
        tx, rx = _open(rt), _open(rt)
        reply = _request(
            rt,
            fr.encode_line(
                {
                    "op": "faults",
                    "faults": {
                        "rules": [{"cob_id": 0x181, "action": "delay", "delay_frames": 10**12}]
                    },
                }
            ),
        )
        assert reply["ok"]
        for k in range(1000):
            tx.send(
                can.Message(arbitration_id=0x181, is_extended_id=False, data=struct.pack("<I", k))
            )
        got = [struct.unpack("<I", m.data)[0] for m in iter(lambda: rx.recv(1.0), None)]
        # At most 100 frames are held; the rest go out early, in order.
        assert got == list(range(900))
        assert bus_stats(CH, rt).faults["delay"] == 1000
        tx.shutdown()
        rx.shutdown()


def test_statistics_larger_than_the_queue_bound_still_come(rt: str) -> None:
    config = BrokerConfig(channel=CH, runtime_dir=rt, max_queue_bytes=fr.RECORD_SIZE * 10)
    with BrokerProcess(config):
        tx, rx = _open(rt), _open(rt)
        for _ in range(500):
            tx.send(can.Message(arbitration_id=0x080, is_extended_id=False))
        assert sum(1 for _ in iter(lambda: rx.recv(1.0), None)) == 500
        # 499 cycles of 24 bytes: more than the 800-byte bound, and nothing else waits.
        assert len(bus_stats(CH, rt).cycle_frames) == 499
        tx.shutdown()
        rx.shutdown()


def test_stalled_handshakes_are_timed_out_and_capped(rt: str, bystander: Bystander) -> None:
    socks = [_connect(rt) for _ in range(70)]
    try:
        for s in socks:
            _send(s, b'{"op":"ping"')  # never finished
        # The oldest were cut off to make room; new requests still work.
        assert ping(CH, rt) > 0
        first = _read_to_end(socks[0])
        assert b"too many connections in handshake" in first
        bystander.send()
        bystander.check()
    finally:
        for s in socks:
            s.close()


# -- the socket, its directory, stale files --------------------------------------


def test_socket_is_0600_whatever_the_umask(rt: str) -> None:
    old = os.umask(0)
    try:
        proc = BrokerProcess(BrokerConfig(channel=CH, runtime_dir=rt)).start()
    finally:
        os.umask(old)
    try:
        st = os.lstat(Path(rt) / f"{CH}.sock")
        assert stat.S_ISSOCK(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o600
        assert st.st_uid == os.getuid()
    finally:
        proc.stop()


def test_default_directory_is_created_private(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(fr.ENV_DIR, raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    old = os.umask(0)
    try:
        path = fr.runtime_dir()
    finally:
        os.umask(old)
    assert path == tmp_path / "hilbench"
    assert stat.S_IMODE(path.stat().st_mode) == 0o700


def test_directory_writable_by_others_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    open_dir = tmp_path / "open"
    open_dir.mkdir()
    open_dir.chmod(0o777)
    monkeypatch.setenv(fr.ENV_DIR, str(open_dir))
    assert can.detect_available_configs(interfaces=["hilbench"]) == []
    with pytest.raises(ConfigError, match=r"writable by group or others \(mode 0777\).*chmod go-w"):
        can.Bus(interface="hilbench", channel=CH, runtime_dir=open_dir)
    with pytest.raises(ConfigError, match="writable by group or others"):
        BrokerProcess(BrokerConfig(channel=CH, runtime_dir=str(open_dir)))
    out = subprocess.run(
        [sys.executable, "-m", "bench.embedded_bus", "--channel", CH],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, fr.ENV_DIR: str(open_dir)},
        timeout=30,
    )
    assert out.returncode == 1
    assert out.stderr.count("\n") == 1 and out.stderr.startswith(
        f"error: embedded bus directory {open_dir}"
    )
    assert not list(open_dir.iterdir()), "nothing may be created in a refused directory"


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to give a directory to another user")
def test_directory_of_another_user_is_refused(tmp_path: Path) -> None:
    theirs = tmp_path / "theirs"
    theirs.mkdir(mode=0o700)
    nobody = pwd.getpwnam("nobody")
    os.chown(theirs, nobody.pw_uid, nobody.pw_gid)
    with pytest.raises(ConfigError, match=f"belongs to uid {nobody.pw_uid}, not to you"):
        fr.runtime_dir(theirs)


def test_stale_socket_and_lock_of_a_killed_broker(rt: str) -> None:
    first = BrokerProcess(BrokerConfig(channel=CH, runtime_dir=rt)).start()
    first_pid = first.pid
    sock_path, lock_path = Path(rt) / f"{CH}.sock", Path(rt) / f"{CH}.lock"
    os.kill(first.pid, signal.SIGKILL)
    first.stop()
    assert sock_path.exists() and lock_path.exists()  # what SIGKILL leaves
    with pytest.raises(BusError, match="no embedded bus broker"):
        _open(rt, connect_timeout_s=0.5)
    # A bus that starts its broker on demand is not blocked by the leftovers.
    bus = can.Bus(interface="hilbench", channel=CH, runtime_dir=rt, broker_idle_s=0.2)
    try:
        pid = bus.broker_pid  # type: ignore[attr-defined]
        assert pid != first_pid
        with _open(rt) as other:
            bus.send(can.Message(arbitration_id=0x181, is_extended_id=False))
            assert other.recv(5.0) is not None
    finally:
        bus.shutdown()
    deadline = time.monotonic() + 10.0
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not _alive(pid)
    assert not sock_path.exists() and not lock_path.exists()


def test_path_that_is_not_a_socket_is_reported(rt: str) -> None:
    (Path(rt) / f"{CH}.sock").mkdir()
    with pytest.raises(BusError, match="exists and is not a socket: remove it"):
        BrokerProcess(BrokerConfig(channel=CH, runtime_dir=rt)).start()


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in "ZX"
    except FileNotFoundError:
        return False


def _as_nobody(action: str, path: Path) -> int:
    """errno of ``action`` (connect / rename) on ``path`` done as user nobody; 0 = it worked."""
    nobody = pwd.getpwnam("nobody")
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child reports through the pipe
        code = 0
        try:
            os.close(r)
            os.setgroups([])
            os.setgid(nobody.pw_gid)
            os.setuid(nobody.pw_uid)
            if action == "connect":
                s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                s.settimeout(2.0)
                s.connect(os.fspath(path))
                with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                    # A broker that refuses us may have closed already.
                    s.sendall(fr.encode_line(_hello(name="intruder")))
                reply = s.recv(4096)
                code = 0 if b'"ok":true' in reply else 255
            else:
                os.rename(path, path.with_name("stolen.sock"))
        except OSError as err:
            code = err.errno or 254
        except BaseException:
            code = 253
        os.write(w, struct.pack("<i", code))
        os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        data = f.read()
    os.waitpid(pid, 0)
    return int(struct.unpack("<i", data)[0])


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to act as the user nobody")
def test_another_user_cannot_connect_or_move_the_socket(rt: str, broker: BrokerProcess) -> None:
    # The directory lets others look in, so only the socket's own mode stops them.
    os.chmod(rt, 0o755)
    path = Path(rt) / f"{CH}.sock"
    assert _as_nobody("connect", path) == errno.EACCES
    assert _as_nobody("rename", path) == errno.EACCES
    assert path.exists() and ping(CH, rt) == broker.pid


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to act as the user nobody")
def test_broker_refuses_another_users_peer_even_on_an_open_socket(
    rt: str, broker: BrokerProcess, broker_log: Path
) -> None:
    # A user who opened the socket up by hand: the peer check still holds.
    os.chmod(rt, 0o755)
    path = Path(rt) / f"{CH}.sock"
    os.chmod(path, 0o666)
    assert _as_nobody("connect", path) == 255
    assert "not the owner of this bus" in broker_log.read_text()
    assert not bus_stats(CH, rt).clients


# -- hypothesis over the wire protocol --------------------------------------------

_OPS = [
    "hello",
    "ping",
    "stats",
    "reset_stats",
    "faults",
    "get_faults",
    "error_frame",
    "bus_off",
    "bus_on",
    "filters",
    "nonsense",
    "",
]

_huge_ints = st.integers(min_value=-(10**40), max_value=10**40) | st.sampled_from(
    [2**31, 2**32, 2**63, 2**64, 10**300, -1, 0, 1]
)
_json_scalars = (
    st.none()
    | st.booleans()
    | _huge_ints
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20)
)
_json_values = st.recursive(
    _json_scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
_field_names = st.sampled_from(
    [
        "version",
        "name",
        "pid",
        "fd",
        "receive_own",
        "bitrate",
        "data_bitrate",
        "filters",
        "since_cycle",
        "faults",
        "count",
        "node",
        "duration_s",
        "client",
        "x",
    ]
)
_requests = st.builds(
    lambda op, fields: {"op": op, **fields},
    st.sampled_from(_OPS),
    st.dictionaries(
        _field_names,
        _json_values
        | st.builds(
            lambda rules: {"rules": rules, "seed": 1},
            st.lists(
                st.dictionaries(
                    st.sampled_from(
                        ["cob_id", "action", "probability", "delay_frames", "bit", "extended"]
                    ),
                    _json_values | st.sampled_from(["drop", "delay", "corrupt", "error"]),
                ),
                max_size=3,
            ),
        ),
        max_size=5,
    ),
)


def _record_strategy() -> st.SearchStrategy[tuple[float, int, int, int, int, bytes]]:
    return st.tuples(
        st.floats(allow_nan=True, allow_infinity=True) | st.just(1.7e9),
        st.integers(0, 0xFFFF_FFFF) | st.sampled_from([0x181, 0x80, 0x7FF, 0x8000_0181]),
        st.integers(0, 255) | st.sampled_from([0, fr.FLAG_FD, fr.FLAG_FD | fr.FLAG_BRS]),
        st.integers(0, 255) | st.sampled_from([0, 8, 9, 12, 64, 65]),
        st.integers(0, 0xFFFF) | st.just(-1),  # -1 = the client's own id
        st.binary(min_size=0, max_size=64),
    ).filter(lambda r: (r[1] & 0x9FFF_FFFF) != BYSTANDER_ID)


def _deep(depth: int, opener: bytes) -> bytes:
    return b'{"op":"stats","since_cycle":' + opener * depth + b"\n"


_hostile = st.one_of(
    st.tuples(st.just("bytes"), st.binary(max_size=4000)),
    st.tuples(
        st.just("line"), st.binary(max_size=400).map(lambda b: b.replace(b"\n", b"") + b"\n")
    ),
    st.tuples(st.just("json"), _requests),
    st.tuples(
        st.just("deep"), st.tuples(st.integers(1, 300_000), st.sampled_from([b"[", b'{"a":']))
    ),
    st.tuples(
        st.just("huge"),
        st.tuples(
            st.sampled_from(["count", "pid", "since_cycle", "client"]), st.integers(300, 6000)
        ),
    ),
    st.tuples(
        st.just("records"), st.tuples(st.lists(_record_strategy(), max_size=12), st.integers(0, 79))
    ),
)


def _disturbs_bystander(req: dict[str, Any], bystander: Bystander) -> bool:
    """True for a *valid* request that may legitimately change the bystander's traffic."""
    op = req.get("op")
    if op in ("bus_off", "bus_on"):
        node = req.get("node")
        return type(node) in (int, str) and node in bystander.identities()
    if op == "filters":
        client = req.get("client")
        return type(client) is int and client in bystander.identities()
    if op == "faults":
        try:
            faults = FaultConfig.from_dict(req.get("faults"))
        except (ValueError, TypeError):
            return False
        return any(r.cob_id == BYSTANDER_ID and not r.extended for r in faults.rules)
    return False


HYPOTHESIS_EXAMPLES = 250


def test_hostile_wire_input_never_hurts_the_bus(
    rt: str, bystander: Bystander, broker: BrokerProcess
) -> None:
    cases: dict[str, int] = {}

    @settings(
        max_examples=HYPOTHESIS_EXAMPLES,
        deadline=5000,
        database=None,
        suppress_health_check=[
            HealthCheck.too_slow,
            HealthCheck.data_too_large,
            HealthCheck.large_base_example,
        ],
    )
    @given(_hostile)
    def one(case: tuple[str, Any]) -> None:
        kind, value = case
        if kind == "json":
            assume(not _disturbs_bystander(value, bystander))
        cases[kind] = cases.get(kind, 0) + 1
        bystander.send()
        if kind == "records":
            records, tail = value
            client = Client(rt)
            data = b"".join(
                fr.RECORD.pack(ts, cid, flags, length, client.client_id if src < 0 else src, pad)
                for ts, cid, flags, length, src, pad in records
            )
            out = client.send_and_end(data + bytes(tail))
            valid = all(
                fr.check_record(data, off, True, client.client_id) is None
                for off in range(0, len(data), fr.RECORD_SIZE)
            )
            if not valid:
                _disconnect_reason(out)
        else:
            if kind in ("bytes", "line"):
                payload = value
            elif kind == "json":
                payload = json.dumps(value).encode() + b"\n"
            elif kind == "deep":
                depth, opener = value
                payload = _deep(depth, opener)
            else:
                field, digits = value
                payload = f'{{"op":"stats","{field}":{"9" * digits}}}\n'.encode()
            with _connect(rt) as sock:
                _send(sock, payload)
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_WR)
                out = _read_to_end(sock)
            if out:
                reply = json.loads(out.partition(b"\n")[0])
                assert isinstance(reply, dict) and "ok" in reply
        # Undo what a valid request may do on purpose (the owner's cleanup).
        fr.request(Path(rt) / f"{CH}.sock", {"op": "faults", "faults": {"rules": []}})
        bystander.send()
        bystander.check()

    one()
    assert ping(CH, rt) == broker.pid
    print(f"hypothesis cases by kind: {cases} (total {sum(cases.values())})")
    assert sum(cases.values()) >= HYPOTHESIS_EXAMPLES // 2
