"""An owned broker (started by :class:`BrokerProcess`, as ``hilbench run`` does) leaves a
terminal's Ctrl-C to its owner: the SIGINT that reaches the whole foreground process
group must not end the bus before the owner has stopped its clients in order. A broker
started by hand still stops on Ctrl-C."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can

from bench.embedded_bus import BrokerConfig, BrokerProcess
from bench.lifeline import child_env


def test_an_owned_broker_outlives_a_sigint_and_stops_on_its_owner_s_sigterm(
        tmp_path: Path) -> None:
    rt = str(tmp_path)
    broker = BrokerProcess(BrokerConfig(channel="own", runtime_dir=rt)).start()
    try:
        with can.Bus(interface="hilbench", channel="own", runtime_dir=rt) as a, \
                can.Bus(interface="hilbench", channel="own", runtime_dir=rt) as b:
            os.kill(broker.pid, signal.SIGINT)
            time.sleep(0.3)
            assert broker.exit_code() is None
            a.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
            got = b.recv(timeout=2.0)
            assert got is not None and got.arbitration_id == 0x181  # the bus still works
    finally:
        t0 = time.monotonic()
        code = broker.stop()
    assert code == 0 and time.monotonic() - t0 < 2.0


def test_a_broker_started_by_hand_stops_on_ctrl_c(tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "bench.embedded_bus", "--channel", "hand",
                             "--dir", str(tmp_path), "--ready"],
                            env=child_env(), stdout=subprocess.PIPE, stdin=subprocess.DEVNULL)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().startswith(b"ready")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
