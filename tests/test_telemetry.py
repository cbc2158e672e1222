"""Telemetry: the encoding, the Zenoh configuration, publishers, and gap accounting."""

from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic

from bench.recording import read_metadata, read_series
from bench.telemetry.config import (
    PublishOptions,
    Role,
    TelemetryConfig,
    add_publish_arguments,
    local_endpoint,
    publish_options_from_args,
    telemetry_from_args,
)
from bench.telemetry.encoding import (
    BUS_LOAD_SCHEMA,
    CAN_FRAME_SCHEMA,
    KIND_BATCH,
    KIND_CONFIG,
    KIND_END,
    Field,
    StreamSchema,
    batch_messages,
    decode_packet,
    decode_records,
    encode_batch,
    encode_config,
    encode_end,
    encode_records,
)
from bench.telemetry.publisher import ColumnTap, Publisher
from bench.telemetry.recorder import Recorder, RecorderConfig
from protocols.errors import ConfigError

MIXED = StreamSchema.build("test_msgs/msg/Mixed", (
    Field("flag", "bool"), Field("small", "int16"), Field("big", "float64", 3),
    Field("count", "uint32"), Field("tiny", "uint8"), Field("wide", "int64")))


def test_schema_text_round_trips_and_keeps_units() -> None:
    for schema in (MIXED, CAN_FRAME_SCHEMA, BUS_LOAD_SCHEMA):
        assert StreamSchema.parse(schema.name, schema.text()) == schema
    assert "# simulated time (s)" in CAN_FRAME_SCHEMA.text()
    assert CAN_FRAME_SCHEMA.text().startswith("uint64 seq")


def test_cdr_layout_is_what_the_foxglove_ros2_decoder_reads() -> None:
    # mcap-ros2-support decodes ros2msg + cdr the way Foxglove does; it shares no code
    # with the encoder.
    cols: dict[str, list[Any]] = {
        "flag": [True, False], "small": [-3, 7], "big": [[1.5, 2.5, 3.5], [0, 0, -1]],
        "count": [4_000_000_000, 1], "tiny": [255, 0], "wide": [-(2**40), 2**40]}
    records = encode_records(MIXED, 41, [0.25, 0.5], cols)
    messages, times = batch_messages(MIXED, records, 2)
    assert times == [250_000_000, 500_000_000]
    decode = generate_dynamic(MIXED.name, MIXED.text())[MIXED.name]
    for i, data in enumerate(messages):
        msg = decode(data)
        assert msg.seq == 41 + i and msg.t == [0.25, 0.5][i]
        for name, values in cols.items():
            assert np.array_equal(getattr(msg, name), values[i]), name


def test_alignment_pads_like_cdr() -> None:
    s = StreamSchema.build("x/msg/A", (Field("a", "uint8"), Field("b", "float64"),
                                       Field("c", "uint16"), Field("d", "uint32")))
    offsets = [s.dtype.fields[n][1] for n in s.names]  # type: ignore[index]
    assert offsets == [0, 8, 16, 24, 32, 36]
    assert s.record_size == 40
    (data,), _ = batch_messages(s, encode_records(s, 0, [2.0], {"a": [1], "b": [-2.5],
                                                                "c": [3], "d": [4]}), 1)
    msg = generate_dynamic(s.name, s.text())[s.name](data)
    assert (msg.a, msg.b, msg.c, msg.d) == (1, -2.5, 3, 4)


@pytest.mark.parametrize("text", ["string name", "float64[] dynamic", "Pose pose",
                                  "int32 X=3"])
def test_unsupported_schema_lines_are_refused(text: str) -> None:
    with pytest.raises(ConfigError):
        StreamSchema.parse("x/msg/B", "uint64 seq\nfloat64 t\n" + text)


def test_schemas_must_start_with_seq_and_t() -> None:
    with pytest.raises(ConfigError, match="seq and t"):
        StreamSchema("x/msg/C", (Field("t", "float64"),))
    with pytest.raises(ConfigError, match="valid ros2msg"):
        Field("Bad", "float64")


def test_packets_round_trip() -> None:
    records = encode_records(BUS_LOAD_SCHEMA, 10, [1.0, 1.25], {"cycle": [4, 5], "load": [0.5, 1]})
    pkt = decode_packet(encode_batch(BUS_LOAD_SCHEMA, 10, 2, records))
    assert (pkt.kind, pkt.first_seq, pkt.count) == (KIND_BATCH, 10, 2)
    arr = decode_records(StreamSchema.parse(pkt.schema_name, pkt.schema_text), pkt.records)
    assert arr["seq"].tolist() == [10, 11] and arr["load"].tolist() == [0.5, 1.0]
    end = decode_packet(encode_end(1234))
    assert (end.kind, end.first_seq) == (KIND_END, 1234)
    conf = decode_packet(encode_config({"source": "drive1", "metadata": {"a": 1}}))
    assert conf.kind == KIND_CONFIG and conf.config == {"source": "drive1", "metadata": {"a": 1}}
    with pytest.raises(ValueError):
        decode_packet(b"nonsense that is long enough to hold a header")
    with pytest.raises(ValueError, match="truncated"):
        decode_packet(encode_batch(BUS_LOAD_SCHEMA, 10, 2, records)[:-3])


# -- Zenoh configuration ---------------------------------------------------------------


def test_defaults_stay_on_loopback_with_multicast_off() -> None:
    net = TelemetryConfig()
    ep = local_endpoint()
    assert ep.startswith("unixsock-stream/") and ep.endswith("/zenoh-telemetry.sock")
    assert net.endpoints("publisher") == ((ep,), ())
    assert net.endpoints("recorder") == ((), (ep,))
    roles: tuple[Role, ...] = ("publisher", "recorder")
    for role in roles:
        conf = net.to_zenoh(role)
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
        assert json.loads(conf.get_json("mode")) == "peer"
    # Never Zenoh's own peer default of listening on every interface.
    assert json.loads(net.to_zenoh("publisher").get_json("listen/endpoints")) == []


def test_a_zenoh_config_file_keeps_multicast_off_unless_it_says_otherwise(
        tmp_path: Path) -> None:
    quiet, loud = tmp_path / "quiet.json5", tmp_path / "loud.json5"
    quiet.write_text("{transport: {shared_memory: {enabled: false}}}")
    loud.write_text("{scouting: {multicast: {enabled: true}}}")
    conf = TelemetryConfig(zenoh_config=quiet).to_zenoh("recorder")
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False
    conf = TelemetryConfig(zenoh_config=loud).to_zenoh("recorder")
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is True


def test_explicit_endpoints_replace_the_defaults() -> None:
    net = TelemetryConfig("client", connect=("tcp/192.0.2.7:7447",))
    assert net.endpoints("recorder") == (("tcp/192.0.2.7:7447",), ())
    conf = net.to_zenoh("recorder")
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/192.0.2.7:7447"]
    assert json.loads(conf.get_json("mode")) == "client"
    with pytest.raises(ConfigError, match="endpoint"):
        TelemetryConfig(connect=("127.0.0.1:7447",))


def test_flags_round_trip_through_to_args(tmp_path: Path) -> None:
    net = TelemetryConfig("peer", ("tcp/127.0.0.1:1",), ("tcp/127.0.0.1:2",),
                          tmp_path / "z.json5")
    opts = PublishOptions("run7", 16, 8, 2.5)
    parser = argparse.ArgumentParser()
    add_publish_arguments(parser)
    args = parser.parse_args([*net.to_args(), *opts.to_args()])
    assert telemetry_from_args(args) == net
    assert publish_options_from_args(args) == opts
    with pytest.raises(ConfigError, match="Zenoh key"):
        PublishOptions("a/b")


# -- publisher and recorder, without a network -----------------------------------------


def _recorder(tmp_path: Path) -> Recorder:
    rec = Recorder(RecorderConfig(out=tmp_path / "gaps.mcap"))
    from bench.recording import RecordingWriter

    rec._writer = RecordingWriter(rec.config.out)
    return rec


def _batch(first: int, n: int) -> bytes:
    t = np.arange(first, first + n) * 250e-6
    cycle = np.arange(first, first + n)
    return encode_batch(BUS_LOAD_SCHEMA, first, n,
                        encode_records(BUS_LOAD_SCHEMA, first, t, {"cycle": cycle}))


def test_recorder_counts_gaps_lost_tails_and_restarts(tmp_path: Path) -> None:
    rec = _recorder(tmp_path)
    key = "hilbench/r/bus/load"
    for first in (0, 64, 192, 256):  # 128..191 lost
        rec._process(key, _batch(first, 64))
    rec._process(key, _batch(256, 64))  # a duplicate is not written twice
    rec._process(key, encode_end(400))  # 320..399 lost at the end
    rec._process("hilbench/r/other/x", b"garbage")
    st = rec.streams[key]
    counted = rec.stats()["streams"][key]
    assert (counted["received"], counted["gaps"], counted["missing"],
            counted["duplicates"]) == (256, 2, 144, 64)
    assert st.ended and st.published == 400
    rec._process(key, _batch(0, 8))  # the publisher started over
    assert st.restarts == 1
    assert rec.stats()["streams"][key]["missing"] == 144  # the old tail stays counted
    rec._close()
    stats = read_metadata(tmp_path / "gaps.mcap")["telemetry"]
    assert stats["streams"][key]["missing"] == 144 and stats["lost_samples"] == 144
    assert stats["bad_packets"] == 1
    seqs = [m["seq"] for m in read_series(tmp_path / "gaps.mcap", "/bus/load")]
    assert seqs == [*range(128), *range(192, 320), *range(8)]


def test_a_full_queue_drops_batches_and_never_blocks_the_loop() -> None:
    # No subscriber and a jammed publisher thread: the tap must drop (and count) instead
    # of waiting; the dropped samples keep their sequence numbers so a recorder sees a gap.
    net = TelemetryConfig(listen=("tcp/127.0.0.1:0",))
    pub = Publisher(net, PublishOptions("drop", batch_cycles=4, queue_batches=2))
    gate = threading.Event()

    def jam() -> None:
        gate.wait()

    pub.submit(jam)
    t: list[float] = []
    x: list[float] = []
    tap = ColumnTap(pub, "src", "s", "test_msgs/msg/X", t, {"x": x})
    for k in range(40):
        t.append(k * 1e-3)
        x.append(float(k))
        tap.poll()
    stream = pub.stream("src", "s")
    assert stream.published == 40
    assert stream.dropped >= 40 - 4 * 3
    gate.set()
    stats = pub.close(timeout_s=5.0)
    assert stats.published["hilbench/drop/src/s"] == 40
    assert stats.dropped["hilbench/drop/src/s"] == stream.dropped


def test_drained_taps_keep_memory_flat() -> None:
    pub = Publisher(TelemetryConfig(listen=("tcp/127.0.0.1:0",)),
                    PublishOptions("drain", batch_cycles=8))
    t: list[float] = []
    x: list[int] = []
    tap = ColumnTap(pub, "src", "s", "test_msgs/msg/X", t, {"x": x}, drain=True)
    for k in range(100):
        t.append(k * 1e-3)
        x.append(k)
        tap.poll()
        assert len(t) < 8 and len(t) == len(x)
    assert tap.schema is not None and tap.schema.names == ["seq", "t", "x"]
    assert pub.close().published["hilbench/drain/src/s"] == 100
