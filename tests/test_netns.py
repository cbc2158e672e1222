"""Spanning hosts: a recorder in one network namespace records a run in another,
with Zenoh's user-password authentication, and keeps out publishers without the
right credentials.

The test makes two namespaces joined by a veth pair with link-local addresses
(169.254.0.0/16, never routed); neither end exists outside the namespaces,
so nothing reaches this machine's own network. It needs root (CAP_SYS_ADMIN)
and the ``ip`` tool, and is skipped with the reason otherwise.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from bench.recording import channels, read_metadata

ROOT = Path(__file__).resolve().parents[1]


def ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@pytest.fixture
def namespaces() -> Iterator[tuple[str, str, str, str]]:
    if shutil.which("ip") is None:
        pytest.skip("no `ip` tool (iproute2)")
    tag = f"hb{os.getpid() % 100000}"
    a, b = f"{tag}a", f"{tag}b"
    made = ip("netns", "add", a)
    if made.returncode != 0:
        pytest.skip(f"cannot create network namespaces here: {made.stderr.strip()}")
    try:
        n = os.getpid() % 250 + 1
        addr_a, addr_b = f"169.254.{n}.1", f"169.254.{n}.2"
        steps = [
            ("netns", "add", b),
            ("link", "add", f"{tag}x", "netns", a, "type", "veth", "peer", "name", f"{tag}y",
             "netns", b),
            ("-n", a, "addr", "add", f"{addr_a}/30", "dev", f"{tag}x"),
            ("-n", b, "addr", "add", f"{addr_b}/30", "dev", f"{tag}y"),
            ("-n", a, "link", "set", f"{tag}x", "up"),
            ("-n", b, "link", "set", f"{tag}y", "up"),
            ("-n", a, "link", "set", "lo", "up"),
            ("-n", b, "link", "set", "lo", "up"),
        ]
        for step in steps:
            done = ip(*step)
            if done.returncode != 0:
                pytest.skip(f"cannot set up the veth pair: ip {' '.join(step)}: "
                            f"{done.stderr.strip()}")
        yield a, b, addr_a, addr_b
    finally:
        ip("netns", "del", a)
        ip("netns", "del", b)


# A publisher on the other host that reaches the recorder's port but holds no (or
# wrong) credentials: it tries to add a source, forge an end marker and feed a
# stream of the run, for two seconds.
INTRUDER = """
import sys, time
import numpy as np
from pathlib import Path
from bench.telemetry.config import TelemetryConfig
from bench.telemetry.encoding import BUS_LOAD_SCHEMA, encode_batch, encode_end, encode_records
endpoint, name, conf = sys.argv[1], sys.argv[2], sys.argv[3]
net = TelemetryConfig(connect=(endpoint,), zenoh_config=Path(conf) if conf else None)
session = net.open("publisher")
n = 64
t = np.arange(n) * 250e-6
batch = encode_batch(BUS_LOAD_SCHEMA, 0, n, encode_records(
    BUS_LOAD_SCHEMA, 0, t, {"cycle": np.arange(n)}))
end = time.monotonic() + 2.0
puts = 0
while time.monotonic() < end:
    session.put(f"hilbench/netns/{name}/state", batch)
    session.put("hilbench/netns/bus/load", batch)
    session.put("hilbench/netns/controller/state", encode_end(1))
    puts += 3
    time.sleep(0.01)
session.close()
print(puts)
"""


def test_a_recorder_in_one_namespace_records_a_run_in_another(
        namespaces: tuple[str, str, str, str], tmp_path: Path) -> None:
    ns_a, ns_b, addr_a, _ = namespaces
    endpoint = f"tcp/{addr_a}:7447"
    # The documented two-host set-up: every process of the run and the recorder
    # share one user-password dictionary; as between two hosts, no shared-memory
    # shortcut, so every byte crosses the veth pair.
    (tmp_path / "users.txt").write_text("bench:s3cret\n")
    zconf = tmp_path / "auth.json5"
    zconf.write_text(json.dumps({"transport": {
        "shared_memory": {"enabled": False},
        "auth": {"usrpwd": {"user": "bench", "password": "s3cret",
                            "dictionary_file": str(tmp_path / "users.txt")}}}}))
    wrong = tmp_path / "wrong.json5"
    wrong.write_text(json.dumps({"transport": {
        "shared_memory": {"enabled": False},
        "auth": {"usrpwd": {"user": "bench", "password": "guess"}}}}))
    out = tmp_path / "netns.mcap"
    ready = tmp_path / "ready"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    recorder = subprocess.Popen(
        ["ip", "netns", "exec", ns_a, sys.executable, "-m", "bench.commands.record",
         "--out", str(out), "--listen", endpoint, "--key", "hilbench/netns/**",
         "--zenoh-config", str(zconf),
         "--ready-file", str(ready), "--stats", str(tmp_path / "stats.json")],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    intruders: list[subprocess.Popen[str]] = []
    try:
        deadline = time.monotonic() + 30
        while not ready.exists():
            assert recorder.poll() is None, recorder.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.02)
        intruders = [subprocess.Popen(
            ["ip", "netns", "exec", ns_b, sys.executable, "-c", INTRUDER, endpoint, name, conf],
            env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for name, conf in (("nocreds", ""), ("wrongpw", str(wrong)))]
        run_dir = tmp_path / "netns"
        run = subprocess.run(
            ["ip", "netns", "exec", ns_b, sys.executable, "-m", "bench.cli", "run",
             "--out", str(run_dir), "--duration", "0.3", "--no-recorder", "--connect",
             endpoint, "--zenoh-config", str(zconf)],
            env=env, cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stdout + run.stderr
        for proc in intruders:
            i_out, i_err = proc.communicate(timeout=60)
            # They did try: the sessions opened and every put was made.
            assert proc.returncode == 0 and int(i_out) > 0, i_out + i_err
    finally:
        for proc in intruders:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        if recorder.poll() is None:
            recorder.send_signal(signal.SIGINT)
        try:
            rec_out, rec_err = recorder.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            recorder.kill()
            rec_out, rec_err = recorder.communicate()
            pytest.fail("the recorder did not stop within 60 s of SIGINT:\n"
                        + (rec_out + rec_err).decode(errors="replace"))
    assert recorder.returncode == 0, (rec_out + rec_err).decode()
    m = json.loads((run_dir / "metrics.json").read_text())
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert stats["lost_samples"] == 0
    counts = {c.topic: c.messages for c in channels(out)}
    assert counts["hilbench/netns/controller/state"] == m["cycles"] == 1200
    assert counts["hilbench/netns/drive1/state"] >= m["cycles"]
    for key, st in stats["streams"].items():
        assert st["received"] == st["published"], key
    meta = read_metadata(out)
    assert meta["drive1"]["load_kg"] == 15.0 and meta["controller"]["name"] == "2dof-ppi"
    # Nothing of the intruders' arrived: no channel of theirs, no packet for the
    # recorder to refuse, the real streams' counts exactly the run's.
    assert not any(("nocreds" in t or "wrongpw" in t) for t in counts), sorted(counts)
    assert not stats.get("refused") and not stats.get("refused_samples")
    assert counts["hilbench/netns/bus/load"] == stats["streams"]["hilbench/netns/bus/load"][
        "published"]
