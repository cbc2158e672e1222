"""The recorder's batch MCAP writer, read back by readers it shares no code with."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from bench.recording import RecordingError, recover
from bench.telemetry.bustap import TAP_FRAME_SCHEMA
from bench.telemetry.encoding import BUS_LOAD_SCHEMA, StreamSchema, encode_records, infer_field
from bench.telemetry.mcapwriter import BatchWriter

ROOT = Path(__file__).resolve().parents[1]
#: Foxglove's own TypeScript reader, pinned; lz4js decompresses the chunks.
NPM_PACKAGES = ("@mcap/core@2.2.2", "lz4js@0.2.0")
STATE = StreamSchema.build("hilbench_msgs/msg/DriveState",
                           [infer_field(name, 1.0) for name in ("theta_l", "tau_applied_nm")])


def _state(first: int, n: int) -> bytes:
    k = np.arange(first, first + n)
    return encode_records(STATE, first, k * 250e-6, {"theta_l": k * 1e-3,
                                                     "tau_applied_nm": -0.5 * k})


def _load(first: int, n: int) -> bytes:
    k = np.arange(first, first + n)
    return encode_records(BUS_LOAD_SCHEMA, first, k * 250e-6, {
        "cycle": k, "frames": k % 5, "bits": 100 * k, "busy_s": k * 1e-6, "load": k * 4e-3})


def _frames(first: int, n: int) -> bytes:
    k = np.arange(first, first + n)
    data = np.zeros((n, 64), dtype=np.uint8)
    data[:, 0] = k % 256
    return encode_records(TAP_FRAME_SCHEMA, first, k * 1e-4, {
        "cycle": k // 3, "id": 0x181, "dlc": 8, "is_rx": True, "is_fd": True,
        "bitrate_switch": True, "data": data, "rx_time_s": 1e9 + k * 1e-4, "wire_s": 1e-4})


def write_sample(path: Path, chunk_size: int = 64 << 10, compression: str = "lz4",
                 workers: int = 2) -> dict[str, int]:
    """Three channels in interleaved batches, chunks closed by size and by flush,
    metadata and attachments between them; returns the message count per topic."""
    w = BatchWriter(path, chunk_size=chunk_size, compression=compression, workers=workers)
    chans = {"hilbench/t/drive1/state": (STATE, _state), "hilbench/t/bus/load":
             (BUS_LOAD_SCHEMA, _load), "hilbench/t/bus/frames": (TAP_FRAME_SCHEMA, _frames)}
    ids = {topic: w.channel(topic, schema) for topic, (schema, _) in chans.items()}
    w.metadata("scenario", {"load_kg": 15.0, "name": "t"})
    counts = dict.fromkeys(chans, 0)
    for b in range(40):
        for topic, (schema, make) in chans.items():
            n = 64 if topic != "hilbench/t/bus/frames" else 150
            first = counts[topic]
            w.write_batch(ids[topic], schema, first, n, make(first, n))
            counts[topic] += n
        if b % 10 == 9:
            w.flush()
    w.attach("controller.json", "application/json", b'{"name": "t"}')
    w.finish()
    return counts


@pytest.mark.parametrize(("compression", "workers"), [
    ("lz4", 2), ("lz4", 0), ("zstd", 2), ("none", 2)])
def test_the_mcap_library_reads_every_sample_back(tmp_path: Path, compression: str,
                                                   workers: int) -> None:
    path = tmp_path / "w.mcap"
    # Small chunks: many of them in flight in the build pool at once.
    counts = write_sample(path, 16 << 10, compression, workers)
    got: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == sum(counts.values())
        assert len(summary.chunk_indexes) > 4
        assert {c.compression for c in summary.chunk_indexes} == {
            "" if compression == "none" else compression}
        # The chunks lie in the file in the order they were closed, whichever thread of
        # the pool built them: read in file order, every channel's sequence ascends.
        for _, channel, message, msg in reader.iter_decoded_messages(log_time_order=False):
            got.setdefault(channel.topic, []).append((message, msg))
        assert [m.name for m in reader.iter_metadata()] == ["scenario"]
        assert [a.name for a in reader.iter_attachments()] == ["controller.json"]
    assert {t: len(v) for t, v in got.items()} == counts
    for topic, rows in got.items():
        assert [m.sequence for m, _ in rows] == list(range(counts[topic]))
        assert all(m.log_time == m.publish_time == round(s.t * 1e9) for m, s in rows)
    state = [s for _, s in got["hilbench/t/drive1/state"]]
    assert [s.theta_l for s in state[:3]] == pytest.approx([0.0, 1e-3, 2e-3])
    frames = [s for _, s in got["hilbench/t/bus/frames"]]
    assert [f.data[0] for f in frames[250:253]] == [250, 251, 252]


def test_a_chunk_that_cannot_be_built_fails_the_write_loudly(tmp_path: Path) -> None:
    # A compressor that fails in the build pool: the error reaches the caller as a
    # RecordingError (no thread left hanging, no file that looks complete).
    w = BatchWriter(tmp_path / "w.mcap", chunk_size=1 << 10)

    def broken(data: object) -> bytes:
        raise MemoryError("no memory for the chunk")

    w._compress = broken
    cid = w.channel("hilbench/t/drive1/state", STATE)
    with pytest.raises(RecordingError, match="no memory for the chunk"):
        for k in range(0, 6400, 64):
            w.write_batch(cid, STATE, k, 64, _state(k, 64))
        w.flush()
    w.abandon()


def test_a_recording_cut_after_a_flush_is_recovered_up_to_it(tmp_path: Path) -> None:
    path = tmp_path / "w.mcap"
    w = BatchWriter(path)
    cid = w.channel("hilbench/t/drive1/state", STATE)
    w.write_batch(cid, STATE, 0, 640, _state(0, 640))
    w.flush()
    cut = tmp_path / "cut.mcap"
    shutil.copy(path, cut)  # as a SIGKILL after this flush leaves it
    w.write_batch(cid, STATE, 640, 64, _state(640, 64))
    w.finish()
    report = recover(cut, tmp_path / "rec.mcap")
    assert not report.complete
    assert report.messages == {"hilbench/t/drive1/state": 640}


@pytest.fixture(scope="module")
def mcap_js(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Foxglove's ``@mcap/core`` reader from the npm registry (cached in .tools/)."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node and npm are not installed (the CI machines have them: "
                    "this check runs there)")
    prefix = ROOT / ".tools" / "mcap-js"
    if not (prefix / "node_modules" / "@mcap" / "core").exists():
        prefix.mkdir(parents=True, exist_ok=True)
        try:
            subprocess.run([npm, "install", "--prefix", str(prefix), "--no-audit", "--no-fund",
                            "--no-save", "--silent", *NPM_PACKAGES], check=True, timeout=300,
                           capture_output=True)
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as err:
            pytest.skip(f"cannot install {' '.join(NPM_PACKAGES)} from the npm registry "
                        f"({err}); CI, which reaches it, runs this check")
    script = prefix / "mcap_check.js"
    shutil.copy(ROOT / "tests" / "data" / "mcap_check.js", script)
    return script


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_foxglove_s_typescript_reader_validates_the_file(tmp_path: Path, mcap_js: Path,
                                                         compression: str) -> None:
    path = tmp_path / "w.mcap"
    counts = write_sample(path, compression=compression)
    out = subprocess.run(["node", str(mcap_js), str(path)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    # Read twice: record by record with every CRC checked, and through the summary's
    # chunk and message indexes in log-time order.
    assert got["stream"] == counts and got["indexed"] == counts
    assert got["ordered"] and got["footer"]
    assert got["statistics"] == sum(counts.values())
    assert got["metadata"] == 1 and got["attachments"] == 1
