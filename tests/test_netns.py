"""Spanning hosts: a recorder in one network namespace records a run in another.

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


def test_a_recorder_in_one_namespace_records_a_run_in_another(
        namespaces: tuple[str, str, str, str], tmp_path: Path) -> None:
    ns_a, ns_b, addr_a, _ = namespaces
    endpoint = f"tcp/{addr_a}:7447"
    # As between two hosts: no shared-memory shortcut, every byte crosses the veth pair.
    zconf = tmp_path / "no-shm.json5"
    zconf.write_text("{transport: {shared_memory: {enabled: false}}}")
    out = tmp_path / "netns.mcap"
    ready = tmp_path / "ready"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    recorder = subprocess.Popen(
        ["ip", "netns", "exec", ns_a, sys.executable, "-m", "bench.commands.record",
         "--out", str(out), "--listen", endpoint, "--key", "hilbench/netns/**",
         "--zenoh-config", str(zconf),
         "--ready-file", str(ready), "--stats", str(tmp_path / "stats.json")],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 30
        while not ready.exists():
            assert recorder.poll() is None, recorder.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.02)
        run_dir = tmp_path / "netns"
        run = subprocess.run(
            ["ip", "netns", "exec", ns_b, sys.executable, "-m", "bench.cli", "run",
             "--out", str(run_dir), "--duration", "0.3", "--no-recorder", "--connect",
             endpoint, "--zenoh-config", str(zconf)],
            env=env, cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stdout + run.stderr
    finally:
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
