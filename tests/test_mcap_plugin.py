"""The .mcap reader / writer plugin of python-can (entry points), API and command line."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from bench.mcap_can import McapReader, McapWriter
from bench.recording import channels

ROOT = Path(__file__).resolve().parents[1]


def frames() -> list[can.Message]:
    return [
        can.Message(timestamp=1.0, arbitration_id=0x080, data=b"", is_extended_id=False),
        can.Message(timestamp=1.00025, arbitration_id=0x181, data=bytes(range(8)),
                    is_extended_id=False, is_rx=False),
        can.Message(timestamp=1.0005, arbitration_id=0x1ABCDE0, data=b"\x01\x02",
                    is_extended_id=True),
        can.Message(timestamp=1.00075, arbitration_id=0x201, is_remote_frame=True, dlc=4,
                    is_extended_id=False),
        can.Message(timestamp=1.001, arbitration_id=0x281, data=bytes(range(64)), is_fd=True,
                    bitrate_switch=True, error_state_indicator=True, is_extended_id=False),
        can.Message(timestamp=1.00125, is_error_frame=True, arbitration_id=0, data=b""),
    ]


def same(a: can.Message, b: can.Message) -> bool:
    return a.equals(b, timestamp_delta=1e-9, check_channel=False, check_direction=True)


def test_logger_and_logreader_pick_the_plugin_by_suffix(tmp_path: Path) -> None:
    path = tmp_path / "bus.mcap"
    writer = can.Logger(str(path))
    assert isinstance(writer, McapWriter)
    sent = frames()
    for msg in sent:
        writer(msg)
    writer.stop()
    reader = can.LogReader(str(path))
    assert isinstance(reader, McapReader)
    got = list(reader)
    assert len(got) == len(sent)
    for a, b in zip(got, sent, strict=True):
        assert same(a, b), (a, b)
    remote = next(m for m in got if m.is_remote_frame)
    assert (remote.dlc, remote.data) == (4, bytearray())  # the requested length is kept
    assert [c.topic for c in channels(path)] == ["hilbench/bus/bus/frames"]


def test_frames_convert_to_and_from_python_cans_asc_unchanged(tmp_path: Path) -> None:
    # python-can's own ASC writer and reader on the other side of the plugin.
    mcap_path, asc_path = tmp_path / "bus.mcap", tmp_path / "bus.asc"
    writer = can.Logger(str(mcap_path))
    for msg in frames():
        writer(msg)
    writer.stop()
    with can.Logger(str(asc_path)) as asc:
        for msg in can.LogReader(str(mcap_path)):
            asc(msg)
    back = [m for m in can.LogReader(str(asc_path)) if not m.is_error_frame]
    sent = [m for m in frames() if not m.is_error_frame]
    assert [(m.arbitration_id, m.is_remote_frame, m.dlc, bytes(m.data), m.is_fd)
            for m in back] == [(m.arbitration_id, m.is_remote_frame, m.dlc, bytes(m.data),
                                m.is_fd) for m in sent]


def test_the_reader_reads_a_log_cut_short(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    writer = McapWriter(path, flush_every=10)
    for i in range(35):
        writer(can.Message(timestamp=i * 1e-3, arbitration_id=0x100 + i, data=bytes([i])))
        if i == 29:
            flushed = path.stat().st_size  # 30 frames are on disk
    writer.stop()
    path.write_bytes(path.read_bytes()[:flushed + 40])  # the next chunk is torn
    got = list(can.LogReader(str(path)))
    assert [m.arbitration_id for m in got] == [0x100 + i for i in range(30)]


@pytest.fixture
def embedded_bus(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    from bench.embedded_bus import BrokerConfig, BrokerProcess

    monkeypatch.setenv("HILBENCH_BUS_DIR", str(tmp_path / "bus"))
    (tmp_path / "bus").mkdir()
    channel = f"plugin{os.getpid()}"
    with BrokerProcess(BrokerConfig(channel=channel, runtime_dir=str(tmp_path / "bus"))):
        yield channel


def test_can_logger_and_can_player_work_on_mcap(tmp_path: Path, embedded_bus: str) -> None:
    path = tmp_path / "logged.mcap"
    bus_args = ["-i", "hilbench", "-c", embedded_bus]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", *bus_args, "-f", str(path)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    sent = [can.Message(arbitration_id=0x180 + i, data=bytes([i, 2 * i]), is_extended_id=False)
            for i in range(20)]
    with can.Bus(interface="hilbench", channel=embedded_bus) as bus:
        time.sleep(1.5)  # the logger's bus joins the broker
        for msg in sent:
            bus.send(msg)
        time.sleep(0.5)
        logger.send_signal(signal.SIGINT)
        out, err = logger.communicate(timeout=30)
        assert logger.returncode == 0, (out + err).decode()
        logged = list(can.LogReader(str(path)))
        assert [(m.arbitration_id, bytes(m.data)) for m in logged] == \
            [(m.arbitration_id, bytes(m.data)) for m in sent]
        player = subprocess.run([sys.executable, "-m", "can.player", *bus_args,
                                 "--ignore-timestamps", str(path)], env=env,
                                capture_output=True, timeout=60)
        assert player.returncode == 0, player.stderr.decode()
        played = []
        while (got := bus.recv(timeout=1.0)) is not None:
            played.append((got.arbitration_id, bytes(got.data)))
    assert played == [(m.arbitration_id, bytes(m.data)) for m in sent]


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".log"])
def test_inspect_summarizes_any_trace_python_can_reads(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"trace{suffix}"
    with can.Logger(str(path)) as log:  # python-can's own writer for the format
        for msg in frames():
            log(msg)
    out = subprocess.run([sys.executable, "-m", "bench.cli", "inspect", str(path), "--json"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info["frames"] == len(frames())
    assert info["error_frames"] == 1 and info["remote_frames"] == 1
    assert sum(info["ids"].values()) == len(frames()) - 1
    assert info["duration_s"] == pytest.approx(0.00125, abs=1e-5)


def test_inspect_names_the_formats_it_reads(tmp_path: Path) -> None:
    path = tmp_path / "trace.xyz"
    path.write_text("not a trace\n")
    out = subprocess.run([sys.executable, "-m", "bench.cli", "inspect", str(path)],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode != 0
    assert "not an MCAP file, nor a CAN trace" in out.stderr and ".blf" in out.stderr
    assert "Traceback" not in out.stderr
