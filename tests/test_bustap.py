"""``bus/frames`` is the bus: the tap's recording against an independent listener."""

from __future__ import annotations

import itertools
import secrets
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from bench.config import BusConfig
from bench.embedded_bus import BrokerConfig, BrokerProcess
from bench.runner import RecordingPlan, Scenario, execute
from tests.vcan_support import CANFD_MTU, interface_mtu, needs_socketcan

TS_S = 250e-6


class Listener:
    """A plain python-can bus on the run's channel, receiving everything in a thread."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.frames: list[can.Message] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="listener")
        self._thread.start()

    def _run(self) -> None:
        while True:
            msg = self.bus.recv(0.05)
            if msg is not None:
                self.frames.append(msg)
            elif self._stop.is_set():
                return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10)
        self.bus.shutdown()


def _decoded(path: Path) -> dict[str, list[Any]]:
    """Messages per ``<source>/<stream>``, decoded by the mcap library's ROS 2 decoder."""
    got: dict[str, list[Any]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages(log_time_order=False):
            got.setdefault(channel.topic.split("/", 2)[2], []).append(msg)
    return got


@pytest.fixture(scope="module")
def tapped_run(tmp_path_factory: pytest.TempPathFactory
               ) -> Iterator[tuple[Path, list[can.Message], Any]]:
    out = tmp_path_factory.mktemp("tap") / "tapped"
    bus = BusConfig(channel=f"tap{secrets.token_hex(3)}")
    broker = BrokerConfig(channel=bus.channel, bitrate=bus.bitrate,
                          data_bitrate=bus.data_bitrate)
    with BrokerProcess(broker):
        listener = Listener(bus.open())
        try:
            outcome = execute(Scenario(duration_s=0.05, move_time_s=0.02), bus, out,
                              recording=RecordingPlan())
        finally:
            listener.close()
    assert outcome.error is None, outcome.error
    yield out / "recording.mcap", listener.frames, outcome


def test_the_bus_channel_has_every_frame_in_bus_order(
        tapped_run: tuple[Path, list[can.Message], Any]) -> None:
    path, heard, outcome = tapped_run
    frames = _decoded(path)["bus/frames"]
    assert len(heard) > 200
    assert len(frames) == len(heard)
    assert [s.seq for s in frames] == list(range(len(frames)))
    assert [(f.id, bytes(f.data[:f.dlc])) for f in frames] == \
        [(m.arbitration_id, bytes(m.data)) for m in heard]
    # The bus's own timestamp of each frame, as the listener got it.
    assert [f.rx_time_s for f in frames] == [m.timestamp for m in heard]
    streams = {k.split("/", 2)[2]: v for k, v in outcome.stats["streams"].items()}
    assert streams["bus/frames"]["received"] == len(heard)
    assert streams["bus/frames"]["missing"] == 0


def test_the_drive_boot_up_is_recorded_before_the_first_sync(
        tapped_run: tuple[Path, list[can.Message], Any]) -> None:
    path, _, _ = tapped_run
    frames = _decoded(path)["bus/frames"]
    first_sync = next(i for i, f in enumerate(frames) if f.id == 0x080)
    boot = [f for f in frames[:first_sync] if f.id == 0x701 and f.dlc == 1 and f.data[0] == 0]
    assert boot, "no boot-up (0x701 [00]) before the first SYNC"
    assert all(f.cycle == 0 for f in frames[:first_sync])


def test_each_frame_has_its_own_time_on_the_bus_clock(
        tapped_run: tuple[Path, list[can.Message], Any]) -> None:
    path, _, _ = tapped_run
    frames = _decoded(path)["bus/frames"]
    syncs = [f for f in frames if f.id == 0x080]
    assert [f.cycle for f in syncs] == list(range(1, len(syncs) + 1))
    assert all(f.t == pytest.approx(f.cycle * TS_S) for f in syncs)
    by_cycle: dict[int, list[Any]] = {}
    for f in frames:
        by_cycle.setdefault(f.cycle, []).append(f)
    for cycle, group in by_cycle.items():
        # Back to back on the wire: each frame starts where the one before ended.
        for a, b in itertools.pairwise(group):
            assert a.wire_s > 0
            assert b.t == pytest.approx(a.t + a.wire_s), cycle
    # The load stream counts the same frames, one sample per cycle.
    load = _decoded(path)["bus/load"]
    assert [s.cycle for s in load] == sorted(by_cycle)
    assert sum(s.frames for s in load) == len(frames)


def test_readers_of_the_bus_do_not_mix_in_the_masters_view(
        tapped_run: tuple[Path, list[can.Message], Any]) -> None:
    path, heard, _ = tapped_run
    got = _decoded(path)
    # The master's own log is its own channel, under another schema.
    view = got["controller/frames"]
    assert 0 < len(view) <= len(heard)
    # python-can through the .mcap plugin reads the bus channel only.
    msgs = list(can.LogReader(str(path)))
    assert [m.arbitration_id for m in msgs] == [m.arbitration_id for m in heard]


@needs_socketcan("vcan0")
def test_on_socketcan_the_tap_records_the_kernel_s_order_and_timestamps(tmp_path: Path) -> None:
    bus = BusConfig(interface="socketcan", channel="vcan0",
                    fd=interface_mtu("vcan0") >= CANFD_MTU)
    listener = Listener(bus.open())
    try:
        outcome = execute(Scenario(duration_s=0.05, move_time_s=0.02), bus, tmp_path / "v",
                          recording=RecordingPlan())
    finally:
        listener.close()
    assert outcome.error is None, outcome.error
    frames = _decoded(tmp_path / "v" / "recording.mcap")["bus/frames"]
    assert [(f.id, bytes(f.data[:f.dlc])) for f in frames] == \
        [(m.arbitration_id, bytes(m.data)) for m in listener.frames]
    assert frames[0].id == 0x701  # the boot-up, before anything else
    # Kernel receive timestamps: in bus order, and a frame's own, not its cycle's.
    rx = [f.rx_time_s for f in frames]
    assert all(b >= a for a, b in itertools.pairwise(rx))
    assert len(set(rx)) > len(rx) // 2
