"""The live view: a WebSocket client subscribes to a recorded channel and decodes it;
another local user is turned away before it sees a byte."""

from __future__ import annotations

import asyncio
import json
import os
import secrets
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import websockets
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory

from bench.telemetry.config import PublishOptions, TelemetryConfig, local_endpoint
from bench.telemetry.publisher import ColumnTap, Publisher

ROOT = Path(__file__).resolve().parents[1]
SUBPROTOCOL = "foxglove.sdk.v1"  # what Foxglove asks for (ws-protocol v1 messages)
OP_MESSAGE_DATA = 0x01


# A hostile local user's first tries, in the system python (the other user cannot
# read our virtualenv): a raw connection, then Foxglove's own handshake. Prints
# what came back for each.
PROBE = r"""
import base64, json, os, socket, sys
port = int(sys.argv[1])
out = {}
for kind in ("raw", "ws"):
    s = socket.create_connection(("127.0.0.1", port), timeout=3)
    got = b""
    try:
        if kind == "ws":
            key = base64.b64encode(os.urandom(16)).decode()
            s.sendall(("GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                       "Connection: Upgrade\r\nSec-WebSocket-Key: " + key + "\r\n"
                       "Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: "
                       "foxglove.sdk.v1\r\n\r\n").encode())
        while True:
            chunk = s.recv(4096)
            if not chunk:
                break
            got += chunk
        out[kind] = "closed, %d bytes" % len(got)
    except socket.timeout:
        out[kind] = "left open, %d bytes" % len(got)
    except ConnectionResetError:
        out[kind] = "closed, 0 bytes"
    finally:
        s.close()
print(json.dumps(out))
"""


def _as_nobody_connect(port: int) -> dict[str, str] | None:
    """What the user ``nobody`` gets from the view; None where we cannot switch users."""
    import pwd

    if os.geteuid() != 0 or shutil.which("su") is None:
        return None
    try:
        pwd.getpwnam("nobody")
    except KeyError:
        return None
    done = subprocess.run(["su", "nobody", "-s", "/bin/sh", "-c",
                           f"/usr/bin/python3 -c \"$0\" {port}", PROBE],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    return dict(json.loads(done.stdout))


def _start(out: Path, endpoint: str, *extra: str) -> tuple[subprocess.Popen[bytes], dict]:
    ready = out.with_suffix(".ready")
    proc = subprocess.Popen([sys.executable, "-m", "bench.commands.record", "--out", str(out),
                             "--listen", endpoint, "--ready-file", str(ready), "--linger",
                             "0.5", "--stats", str(out.with_suffix(".stats.json")), *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 30
    while not (ready.exists() and ready.read_text()):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "recorder did not get ready"
        time.sleep(0.02)
    return proc, json.loads(ready.read_text())


async def _first_messages(port: int, topic: str, want: int) -> tuple[dict, list[Any]]:
    """Subscribe to ``topic`` as Foxglove does; decode ``want`` messages."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                                  open_timeout=10) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        channel: dict | None = None
        while channel is None:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 20))
            if msg["op"] == "advertise":
                channel = next((c for c in msg["channels"] if c["topic"] == topic), None)
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))
        decode = DecoderFactory().decoder_for(channel["encoding"], Schema(
            id=1, name=channel["schemaName"], encoding=channel["schemaEncoding"],
            data=channel["schema"].encode()))
        assert decode is not None
        got: list[Any] = []
        while len(got) < want:
            frame = await asyncio.wait_for(ws.recv(), 20)
            if isinstance(frame, bytes) and frame[0] == OP_MESSAGE_DATA:
                sub, stamp = struct.unpack_from("<IQ", frame, 1)
                assert sub == 7
                sample = decode(frame[13:])
                assert stamp == round(sample.t * 1e9)
                got.append(sample)
        return channel, got


def test_a_websocket_client_subscribes_to_a_live_channel_and_decodes_it(tmp_path: Path) -> None:
    endpoint = local_endpoint(f"live{os.getpid()}-{secrets.token_hex(3)}")
    out = tmp_path / "live.mcap"
    proc, ready = _start(out, endpoint, "--live", "--live-port", "0")
    port = ready["live_port"]
    assert port > 0
    assert proc.stdout is not None
    banner = proc.stdout.readline().decode()
    assert f"ws://127.0.0.1:{port} " in banner, banner  # the port it got, not 0
    refused = _as_nobody_connect(port)
    pub = Publisher(TelemetryConfig(connect=(endpoint,)), PublishOptions("live", batch_cycles=8,
                                                                          wait_s=10))
    t: list[float] = []
    cols: dict[str, list[Any]] = {"theta_l": [], "tau_applied_nm": []}
    tap = ColumnTap(pub, "drive1", "state", "hilbench_msgs/msg/DriveState", t, cols)
    stop = threading.Event()

    def produce() -> None:
        k = 0
        while not stop.is_set() and k < 200_000:
            for _ in range(8):
                t.append(k * 250e-6)
                cols["theta_l"].append(0.001 * k)
                cols["tau_applied_nm"].append(-0.5 * k)
                k += 1
                tap.poll()
            time.sleep(0.002)

    producer = threading.Thread(target=produce, name="producer")
    producer.start()
    try:
        channel, samples = asyncio.run(_first_messages(port, "hilbench/live/drive1/state", 20))
    finally:
        stop.set()
        producer.join(10)
        pub.close()
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)
    if refused is not None:
        # Another user's raw connection and WebSocket handshake: closed unanswered.
        assert refused == {"raw": "closed, 0 bytes", "ws": "closed, 0 bytes"}, refused
        stats = json.loads(out.with_suffix(".stats.json").read_text())
        assert stats["live"]["refused_connections"] >= 2
        assert stats["live"]["clients"] == 1
    assert channel["encoding"] == "cdr" and channel["schemaEncoding"] == "ros2msg"
    # Consecutive samples of the stream, with the values that were published.
    seqs = [s.seq for s in samples]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    for s in samples:
        assert s.t == pytest.approx(s.seq * 250e-6)
        assert s.theta_l == pytest.approx(0.001 * s.seq)
        assert s.tau_applied_nm == pytest.approx(-0.5 * s.seq)
    assert proc.returncode == 0


def test_a_taken_live_port_is_one_line_and_no_recording(tmp_path: Path) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = subprocess.run(
            [sys.executable, "-m", "bench.commands.record", "--out", str(tmp_path / "x.mcap"),
             "--listen", local_endpoint(f"taken{os.getpid()}"), "--live", "--live-port",
             str(port), "--duration", "5"], cwd=ROOT, capture_output=True, text=True,
            timeout=60)
    assert proc.returncode != 0
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and str(port) in errors[0], proc.stderr


def test_run_live_needs_its_recorder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bench.cli import main

    code = main(["run", "--live", "--no-recorder", "--out", str(tmp_path / "r")])
    err = capsys.readouterr()
    assert code == 2
    assert "--live" in (err.out + err.err) and not (tmp_path / "r").exists()


def test_the_owner_check_reads_the_connecting_socket_s_uid() -> None:
    import socket

    from bench.telemetry.live import peer_uid

    for family, host in ((socket.AF_INET, "127.0.0.1"), (socket.AF_INET6, "::1")):
        try:
            server = socket.create_server((host, 0), family=family)
        except OSError:
            continue  # no IPv6 loopback here
        with server, socket.create_connection(server.getsockname()[:2]) as client:
            conn, _ = server.accept()
            with conn:
                assert peer_uid(conn.getsockname(), conn.getpeername()) == os.getuid()
                # Not a socket of this host: a remote peer, which is refused by default.
                assert peer_uid(conn.getsockname(), (host, 9)) is None
            assert client.getsockname()


def test_allow_others_without_live_is_refused(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    from bench.cli import main

    code = main(["record", "--out", str(tmp_path / "x.mcap"), "--live-allow-others"])
    err = capsys.readouterr()
    assert code == 2 and "--live-allow-others" in err.err
    assert not (tmp_path / "x.mcap").exists()
