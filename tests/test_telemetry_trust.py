"""Only the run's own processes reach its recording: the private transport, and the
recorder's refusal of what does not fit the run (the forged-packet attack)."""

from __future__ import annotations

import json
import os
import pwd
import shutil
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from bench.telemetry.config import TelemetryConfig, local_endpoint, socket_path
from bench.telemetry.encoding import (
    BUS_LOAD_SCHEMA,
    CAN_FRAME_SCHEMA,
    encode_batch,
    encode_config,
    encode_end,
    encode_records,
)
from bench.telemetry.recorder import Recorder, RecorderConfig

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def bus_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    # A private directory of the test's own (sun_path is short: keep it under /tmp).
    d = Path(f"/tmp/hb-trust-{os.getpid()}-{time.monotonic_ns() % 10**6}")
    monkeypatch.setenv("HILBENCH_BUS_DIR", str(d))
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _session(connect: str) -> zenoh.Session:
    return TelemetryConfig(connect=(connect,)).open("publisher")


def _load_batch(first: int, n: int) -> bytes:
    t = np.arange(first, first + n) * 250e-6
    return encode_batch(BUS_LOAD_SCHEMA, first, n, encode_records(
        BUS_LOAD_SCHEMA, first, t, {"cycle": np.arange(first, first + n)}))


@pytest.fixture
def recorder(bus_dir: Path, tmp_path: Path) -> Iterator[tuple[str, Recorder, threading.Event]]:
    endpoint = local_endpoint("trust")
    rec = Recorder(RecorderConfig(
        out=tmp_path / "rec.mcap", key="hilbench/r/**",
        net=TelemetryConfig(listen=(endpoint,)), ready_path=tmp_path / "ready",
        sources=("drive1", "controller", "bus"), linger_s=0.5))
    stop = threading.Event()
    result: dict[str, object] = {}
    thread = threading.Thread(target=lambda: result.update(rec.run(stop)), daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not (tmp_path / "ready").exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert (tmp_path / "ready").exists(), "recorder did not come up"
    yield endpoint, rec, stop
    stop.set()
    thread.join(30)
    assert not thread.is_alive()


def test_the_default_endpoint_is_a_private_unix_socket(recorder: tuple[str, Recorder,
                                                                       threading.Event],
                                                       bus_dir: Path) -> None:
    endpoint, _, _ = recorder
    path = socket_path(endpoint)
    assert path is not None and path.parent == bus_dir
    assert stat.S_ISSOCK(path.stat().st_mode)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(bus_dir.stat().st_mode) == 0o700
    assert bus_dir.stat().st_uid == os.getuid()


def _listening_inet_sockets(pid: int) -> list[str]:
    """The TCP/UDP sockets in LISTEN (TCP) or bound (UDP) state that ``pid`` holds."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for table in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            cols = line.split()
            listening = cols[3] == "0A" if table.startswith("tcp") else cols[3] == "07"
            if cols[9] in inodes and listening:
                found.append(f"{table} {cols[1]}")
    return found


def test_a_standalone_recorder_opens_no_network_port(bus_dir: Path, tmp_path: Path) -> None:
    ready = tmp_path / "ready"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    log = tmp_path / "recorder.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "bench.commands.record", "--out",
                                 str(tmp_path / "x.mcap"), "--ready-file", str(ready),
                                 "--quiet", "--duration", "30"], env=env, stdout=out,
                                stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 30
        while not ready.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert ready.exists(), log.read_text()
        assert _listening_inet_sockets(proc.pid) == []
        assert (bus_dir / "zenoh-telemetry.sock").exists()
    finally:
        proc.terminate()
        proc.wait(30)
    assert proc.returncode == 0


@pytest.mark.skipif(os.geteuid() != 0, reason="switching to another user needs root")
def test_another_user_cannot_connect(recorder: tuple[str, Recorder, threading.Event]) -> None:
    endpoint, rec, _ = recorder
    try:
        pwd.getpwnam("nobody")
    except KeyError:
        pytest.skip("no user 'nobody' on this machine")
    path = socket_path(endpoint)
    assert path is not None
    # What a hostile local user would do first: connect to the socket. The
    # system python, not ours: the other user cannot read our virtualenv.
    probe = ("import socket, sys\n"
             "s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)\n"
             "try:\n    s.connect(sys.argv[1])\nexcept OSError as e:\n"
             "    print(e.errno); sys.exit(0)\nprint('connected'); sys.exit(1)\n")
    out = subprocess.run(["su", "nobody", "-s", "/bin/sh", "-c",
                          f"/usr/bin/python3 -c \"$0\" {path}", probe],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stdout + out.stderr
    assert int(out.stdout.strip()) == 13  # EACCES
    assert rec.stats()["streams"] == {}


def test_forged_packets_leave_the_recording_unchanged(
        recorder: tuple[str, Recorder, threading.Event], tmp_path: Path) -> None:
    # The attack of a peer that got onto the transport (e.g. a misconfigured
    # router across hosts): a forged end-of-stream marker, a record of the
    # wrong layout, a new source, forged metadata and a forged attachment.
    endpoint, rec, stop = recorder
    real, evil = _session(endpoint), _session(endpoint)
    try:
        key = "hilbench/r/bus/load"
        real.put("hilbench/r/drive1/config", encode_config(
            {"source": "drive1", "metadata": {"load_kg": 15.0},
             "attachments": [["controller.json", "application/json", "{}"]]}))
        for first in range(0, 256, 64):
            real.put(key, _load_batch(first, 64))
        time.sleep(0.3)
        evil.put(key, encode_end(1_000_000))
        evil.put(key, encode_batch(CAN_FRAME_SCHEMA, 256, 1, bytes(CAN_FRAME_SCHEMA.record_size)))
        evil.put("hilbench/r/evil/state", _load_batch(0, 64))
        evil.put("hilbench/r/drive1/config", encode_config(
            {"source": "drive1", "metadata": {"load_kg": 99.0}, "attachments": []}))
        evil.put("hilbench/r/controller/config", encode_config(
            {"source": "drive1", "metadata": {"load_kg": 99.0}, "attachments": []}))
        evil.put("hilbench/r/bus/config", encode_config(
            {"source": "bus", "metadata": {},
             "attachments": [["controller.json", "application/json", '{"forged": 1}']]}))
        time.sleep(0.3)
        for first in range(256, 512, 64):
            real.put(key, _load_batch(first, 64))
        real.put(key, encode_end(512))
        time.sleep(0.5)
    finally:
        real.close()
        evil.close()
    stop.set()
    deadline = time.monotonic() + 20
    while rec._writer is not None and time.monotonic() < deadline:
        time.sleep(0.05)
    stats = rec.stats()
    assert stats["streams"][key]["received"] == 512
    assert stats["streams"][key]["duplicates"] == 0
    assert stats["lost_samples"] == 0
    assert list(stats["streams"]) == [key]
    assert stats["refused"] == {"attachment_conflict": 1, "config_conflict": 1,
                                "config_source_mismatch": 1, "schema_mismatch": 1,
                                "unknown_source": 1}
    # Read back with the mcap library's own reader.
    with open(tmp_path / "rec.mcap", "rb") as f:
        reader = make_reader(f)
        topics = {c.topic for c in reader.get_summary().channels.values()}
        assert topics == {key}
        count = sum(1 for _ in reader.iter_messages())
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    assert count == 512
    assert json.loads(meta["drive1"]["load_kg"]) == 15.0
    assert attachments == {"controller.json": b"{}"}
    telemetry = {k: json.loads(v) for k, v in meta["telemetry"].items()}
    assert telemetry["refused_samples"] == 65


def test_across_hosts_user_password_authentication_keeps_strangers_out(
        tmp_path: Path) -> None:
    # The documented two-host set-up on loopback TCP: the recorder and the
    # publishers share a user-password dictionary through --zenoh-config.
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    (tmp_path / "users.txt").write_text("bench:s3cret\n")
    conf = tmp_path / "auth.json5"
    conf.write_text(json.dumps({"transport": {"auth": {"usrpwd": {
        "user": "bench", "password": "s3cret",
        "dictionary_file": str(tmp_path / "users.txt")}}}}))
    conf.chmod(0o600)
    endpoint = f"tcp/127.0.0.1:{port}"
    rec = Recorder(RecorderConfig(
        out=tmp_path / "auth.mcap", key="hilbench/r/**", ready_path=tmp_path / "ready",
        net=TelemetryConfig(listen=(endpoint,), zenoh_config=conf), linger_s=0.3))
    stop = threading.Event()
    thread = threading.Thread(target=rec.run, args=(stop,), daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not (tmp_path / "ready").exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    key = "hilbench/r/bus/load"
    stranger = TelemetryConfig(connect=(endpoint,)).open("publisher")
    friend = TelemetryConfig(connect=(endpoint,), zenoh_config=conf).open("publisher")
    try:
        time.sleep(0.5)
        stranger.put(key, _load_batch(0, 64))
        friend.put(key, _load_batch(0, 32))
        friend.put(key, encode_end(32))
        time.sleep(0.5)
    finally:
        stranger.close()
        friend.close()
        stop.set()
        thread.join(30)
    stats = rec.stats()
    assert stats["streams"][key]["received"] == 32
    assert stats["lost_samples"] == 0 and stats["streams"][key]["duplicates"] == 0


def test_lost_or_refused_samples_make_the_run_not_valid_unless_allowed() -> None:
    from bench.runner import _judge_telemetry

    def fresh() -> dict[str, Any]:
        return {"valid": True, "reasons": [], "notes": [], "explanations": {}}

    clean = fresh()
    _judge_telemetry(clean, {"lost_samples": 0, "refused_samples": 0, "refused": {}}, False)
    assert clean == fresh()
    lossy = fresh()
    _judge_telemetry(lossy, {"lost_samples": 1000, "refused": {}}, False)
    assert not lossy["valid"] and lossy["reasons"] == ["telemetry_incomplete"]
    assert "1000 samples lost" in lossy["explanations"]["telemetry_incomplete"]
    forged = fresh()
    _judge_telemetry(forged, {"lost_samples": 0, "refused_samples": 64,
                              "refused": {"unknown_source": 1}}, False)
    assert not forged["valid"] and "refused" in forged["explanations"]["telemetry_incomplete"]
    allowed = fresh()
    _judge_telemetry(allowed, {"lost_samples": 5, "refused": {}}, True)
    assert allowed["valid"] and allowed["notes"] == ["telemetry_incomplete"]
