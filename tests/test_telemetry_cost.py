"""What keeps telemetry cheap for the loop: a paced bus tap and a recorder started
beside the run's processes, without losing a frame, a sample or their order."""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from bench.config import BusConfig
from bench.embedded_bus import BrokerConfig, BrokerProcess
from bench.telemetry.bustap import TAP_FRAME_SCHEMA, BusTap
from bench.telemetry.config import PublishOptions, TelemetryConfig
from bench.telemetry.encoding import KIND_BATCH, decode_packet, decode_records

TS_S = 250e-6


class _Stream:
    def __init__(self) -> None:
        self.published = 0
        self.dropped = 0
        self.payloads: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.payloads.append(payload)


class _Collector:
    """Stands in for the process's publisher (not what is tested here): runs each job at
    once and keeps every payload per stream."""

    def __init__(self, batch_cycles: int) -> None:
        self.options = PublishOptions("pace", batch_cycles=batch_cycles)
        self.streams: dict[str, _Stream] = {}

    def stream(self, source: str, name: str) -> _Stream:
        return self.streams.setdefault(f"{source}/{name}", _Stream())

    def submit(self, job: Callable[[], None], *counts: Any) -> bool:
        job()
        return True


def _frames(stream: _Stream) -> np.ndarray:
    parts = []
    for payload in stream.payloads:
        p = decode_packet(payload)
        assert p.kind == KIND_BATCH
        parts.append(decode_records(TAP_FRAME_SCHEMA, p.records))
    return np.concatenate(parts)


def test_a_paced_tap_keeps_every_frame_in_bus_order_with_its_own_time() -> None:
    bus = BusConfig(channel=f"pace{secrets.token_hex(3)}", fd=False)
    with BrokerProcess(BrokerConfig(channel=bus.channel, bitrate=bus.bitrate)):
        tap_bus, sender, listener = bus.open(), bus.open(), bus.open()
        heard: list[can.Message] = []
        stop = threading.Event()

        def listen() -> None:  # an unpaced reader beside the tap: the reference
            while True:
                msg = listener.recv(0.05)
                if msg is not None:
                    heard.append(msg)
                elif stop.is_set():
                    return

        thread = threading.Thread(target=listen)
        thread.start()
        pub = _Collector(batch_cycles=16)
        tap = BusTap(tap_bus, pub, TS_S, 1_000_000, 0, batch_cycles=16,  # type: ignore[arg-type]
                     pace_s=0.02).start()
        cycles = 0
        t0 = time.monotonic()
        try:
            for burst in range(10):
                for _ in range(30):  # a cycle a millisecond: unpaced, a wake-up each
                    cycles += 1
                    sender.send(can.Message(arbitration_id=0x080, is_extended_id=False))
                    sender.send(can.Message(arbitration_id=0x201, is_extended_id=False,
                                            data=cycles.to_bytes(4, "little")))
                    sender.send(can.Message(arbitration_id=0x181, is_extended_id=False,
                                            data=bytes([burst]) * 8))
                    time.sleep(0.001)
            elapsed = time.monotonic() - t0
            stats = tap.stop()
        finally:
            stop.set()
            thread.join(10)
            for b in (tap_bus, sender, listener):
                b.shutdown()
    assert tap.error is None
    assert len(heard) == 3 * cycles
    assert stats.frames == len(heard) and stats.syncs == cycles
    frames = _frames(pub.streams["bus/frames"])
    assert frames["seq"].tolist() == list(range(len(heard)))
    assert [(int(f["id"]), bytes(f["data"][:f["dlc"]])) for f in frames] == \
        [(m.arbitration_id, bytes(m.data)) for m in heard]
    assert frames["rx_time_s"].tolist() == [m.timestamp for m in heard]
    syncs = frames[frames["id"] == 0x080]
    assert syncs["cycle"].tolist() == list(range(1, cycles + 1))
    assert syncs["t"] == pytest.approx(syncs["cycle"] * TS_S)
    # The pace is what it is for: a wake-up per pace, not one per cycle.
    assert tap.wakeups <= elapsed / 0.02 + 5, (tap.wakeups, elapsed)


def test_a_paced_tap_stops_promptly_and_takes_what_came_last() -> None:
    bus = BusConfig(channel=f"pace{secrets.token_hex(3)}", fd=False)
    with BrokerProcess(BrokerConfig(channel=bus.channel, bitrate=bus.bitrate)):
        tap_bus, sender = bus.open(), bus.open()
        pub = _Collector(batch_cycles=64)
        tap = BusTap(tap_bus, pub, TS_S, 1_000_000, 0, pace_s=5.0).start()  # type: ignore[arg-type]
        try:
            sender.send(can.Message(arbitration_id=0x080, is_extended_id=False))
            time.sleep(0.2)  # the tap took the SYNC and sleeps its (long) pace
            sender.send(can.Message(arbitration_id=0x701, is_extended_id=False, data=b"\x05"))
            t0 = time.monotonic()
            tap.stop(quiet_s=0.1)
            took = time.monotonic() - t0
        finally:
            tap_bus.shutdown()
            sender.shutdown()
    assert took < 2.0  # the stop wakes the pace's sleep
    assert _frames(pub.streams["bus/frames"])["id"].tolist() == [0x080, 0x701]


def test_a_negative_pace_is_refused() -> None:
    with pytest.raises(ValueError, match="pace"):
        BusTap(None, _Collector(8), TS_S, 1_000_000, 0, pace_s=-1.0)  # type: ignore[arg-type]


def test_publishers_retry_a_recorder_that_is_not_listening_yet_quickly(tmp_path: Path) -> None:
    # A run starts its recorder beside the publishing processes: the publisher's
    # connect retry must be short, the recorder's own config untouched, a user's kept.
    net = TelemetryConfig(connect=("tcp/127.0.0.1:7447",))
    import json

    retry = json.loads(net.to_zenoh("publisher").get_json("connect/retry"))
    assert retry["period_init_ms"] <= 50 and retry["period_max_ms"] <= 500
    assert json.loads(net.to_zenoh("recorder").get_json("connect/retry")) is None
    own = tmp_path / "z.json5"
    own.write_text('{connect: {retry: {period_init_ms: 3000, period_max_ms: 9000,'
                   ' period_increase_factor: 1}}}')
    mine = TelemetryConfig(connect=("tcp/127.0.0.1:7447",), zenoh_config=own)
    assert json.loads(mine.to_zenoh("publisher").get_json("connect/retry"))[
        "period_init_ms"] == 3000


def test_a_runs_recording_has_every_stream_from_its_first_sample(
        tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from bench.runner import RecordingPlan, Scenario, execute

    bus = BusConfig(channel=f"par{secrets.token_hex(3)}")
    with BrokerProcess(BrokerConfig(channel=bus.channel, bitrate=bus.bitrate,
                                    data_bitrate=bus.data_bitrate)):
        outcome = execute(Scenario(duration_s=0.05, move_time_s=0.02), bus, tmp_path / "run",
                          recording=RecordingPlan())
    assert outcome.error is None, outcome.error
    seqs: dict[str, list[int]] = {}
    with open(tmp_path / "run" / "recording.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages(log_time_order=False):
            seqs.setdefault(channel.topic.split("/", 2)[2], []).append(msg.seq)
    assert {"drive1/state", "controller/state", "bus/frames", "bus/load"} <= set(seqs)
    for name, got in seqs.items():
        assert got == list(range(len(got))), name  # from seq 0, none missing, in order
    streams = {k.split("/", 2)[2]: v for k, v in outcome.stats["streams"].items()}
    for name, st in streams.items():
        assert st["missing"] == 0 and st["received"] == len(seqs[name]), (name, st)
    assert outcome.stats["lost_samples"] == 0
