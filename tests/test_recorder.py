"""The recorder end to end: zero loss, read back independently, SIGKILL, SIGSTOP, disk full."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from bench.recording import read_columns, read_metadata, read_series
from bench.records import load_record
from bench.telemetry.config import PublishOptions, TelemetryConfig, close_bounded
from bench.telemetry.publisher import ColumnTap, Publisher

ROOT = Path(__file__).resolve().parents[1]


def hilbench(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """``hilbench ARGS`` in this process (saves a CLI start-up per call)."""
    from bench.cli import main

    code = main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_recorder(out: Path, endpoint: str, *extra: str) -> subprocess.Popen[bytes]:
    ready = out.with_suffix(".ready")
    proc = subprocess.Popen([sys.executable, "-m", "bench.commands.record", "--out", str(out),
                             "--listen", endpoint, "--ready-file", str(ready), *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 30
    while not ready.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "recorder did not get ready"
        time.sleep(0.02)
    return proc


def stop(proc: subprocess.Popen[bytes]) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    return proc.returncode, (out + err).decode()


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, dict[str, Any]]]:
    d = tmp_path_factory.mktemp("rec") / "zeroloss"
    proc = hilbench("run", "--out", str(d), "--duration", "1.0")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    yield d, json.loads((d / "metrics.json").read_text())


def npz(path: Path) -> dict[str, np.ndarray]:
    with load_record(path) as data:
        return {k: data[k] for k in data.files}


def test_a_lockstep_run_is_recorded_with_zero_loss(recorded_run: tuple[Path, dict]) -> None:
    d, m = recorded_run
    tel = m["telemetry"]
    assert tel["error"] is None and tel["lost_samples"] == 0 and tel["gaps"] == 0
    drive, ctrl = npz(d / "drive.rec"), npz(d / "controller.rec")
    expected = {"drive1/state": len(drive["time_s"]), "controller/state": m["cycles"],
                "controller/frames": len(ctrl["frame_id"]),
                # The bus tap's cycles: 0 (before SYNC 1) up to the last SYNC.
                "bus/load": int(ctrl["frame_cycle"].max()) + 1}
    streams = {k.split("/", 2)[2]: v for k, v in tel["streams"].items()}
    for name, count in expected.items():
        st = streams[name]
        assert st["received"] == st["published"] == count, name
        assert st["ended"] and st["missing"] == 0
    assert m["cycles"] == 4000
    # The file says the same as metrics.json.
    assert read_metadata(d / "recording.mcap")["telemetry"]["lost_samples"] == 0


def test_the_recording_equals_what_was_published(recorded_run: tuple[Path, dict]) -> None:
    d, _ = recorded_run
    drive, ctrl = npz(d / "drive.rec"), npz(d / "controller.rec")
    # 1. The mcap reader with the ROS 2 CDR decoder Foxglove's format is defined by;
    #    none of the writer's code is involved.
    got: dict[str, list[Any]] = {}
    with open(d / "recording.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages(log_time_order=False):
            got.setdefault(channel.topic.split("/", 2)[2], []).append(msg)
    ds = got["drive1/state"]
    assert [s.seq for s in ds] == list(range(len(drive["time_s"])))
    for field in ("time_s", "theta_m", "w_m", "theta_a", "w_a", "theta_l", "w_l", "tau_cmd_nm",
                  "tau_applied_nm", "motor_counts", "arm_counts", "statusword", "state"):
        values = [s.t if field == "time_s" else getattr(s, field) for s in ds]
        assert np.array_equal(values, drive[field]), field
    cs = got["controller/state"]
    for field in ("time_s", "ref_deg", "ref_ff_deg", "motor_counts", "arm_counts", "w_m_rad_s",
                  "tau_cmd_nm", "tau_actual_nm", "statusword", "late"):
        assert np.array_equal([getattr(s, field) for s in cs], ctrl[field]), field
    # Sample k of the controller is the drive's SYNC enable + k, on one time axis.
    enable = int(ctrl["enable_cycle"])
    assert cs[0].t == pytest.approx(ds[enable - 1].t)
    frames = got["controller/frames"]  # the master's own view; bus/frames: test_bustap
    assert [f.id for f in frames] == ctrl["frame_id"].tolist()
    assert [f.is_rx for f in frames] == (~ctrl["frame_tx"]).tolist()
    for f, data, n in zip(frames[:500], ctrl["frame_data"], ctrl["frame_len"], strict=False):
        assert f.dlc == n and bytes(f.data[:n]) == bytes(data[:n])
    # 2. python-can through the .mcap plugin (can.LogReader).
    msgs = list(can.LogReader(str(d / "recording.mcap")))
    bus = got["bus/frames"]
    assert [msg.arbitration_id for msg in msgs] == [f.id for f in bus]
    assert [bytes(msg.data) for msg in msgs[:500]] == [bytes(f.data[:f.dlc]) for f in bus[:500]]
    # Every frame the master sent or received is on the bus (its log has its own order).
    on_bus = Counter((f.id, bytes(f.data[:f.dlc])) for f in bus)
    assert not Counter((f.id, bytes(f.data[:f.dlc])) for f in frames) - on_bus
    assert bus[-1].cycle == ctrl["frame_cycle"][-1]
    assert 0 <= msgs[-1].timestamp - bus[-1].cycle * 250e-6 < 250e-6


def test_inspect_shows_counts_gaps_bus_load_and_config(recorded_run: tuple[Path, dict],
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    d, m = recorded_run
    code, out, err = cli(capsys, "inspect", str(d / "recording.mcap"), "--json")
    assert code == 0, err
    info = json.loads(out)
    counts = {c["topic"].split("/", 2)[2]: c["messages"] for c in info["channels"]}
    assert counts["controller/state"] == m["cycles"]
    assert all(c["encoding"] == "cdr" for c in info["channels"])
    assert info["lost_samples"] == 0 and all(g["gaps"] == 0 for g in info["gaps"].values())
    # RPDO1 + SYNC + TPDO1 each cycle, TPDO2 every 4th (EDS defaults).
    assert info["bus_load"]["frames_per_cycle"] == pytest.approx(3.25, abs=0.05)
    assert info["bus_load"]["mean_pct"] == pytest.approx(m["bus_load"]["mean_pct"], rel=0.05)
    assert info["metadata"]["scenario"]["load_kg"] == 15.0
    assert info["metadata"]["controller"]["name"] == "2dof-ppi"
    assert info["metadata"]["drive1"]["eds"] == "hilbench_drive.eds"
    assert set(info["attachments"]) == {"hilbench_drive.eds", "controller.json"}
    assert info["duration_s"] == pytest.approx(m["cycles"] * 250e-6, abs=0.01)
    _, text, _ = cli(capsys, "inspect", str(d / "recording.mcap"))
    assert "0 gaps, 0 missing" in text and "bus load:" in text


def test_plots_and_csv_come_from_the_recording_alone(recorded_run: tuple[Path, dict],
                                                    tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    d, m = recorded_run
    alone = tmp_path / "copy.mcap"
    shutil.copy(d / "recording.mcap", alone)
    code, _, err = cli(capsys, "inspect", str(alone), "--plot", str(tmp_path / "plots"),
                       "--export", "csv", "--out", str(tmp_path / "csv"))
    assert code == 0, err
    for name in ("run.png", "streams.png"):
        assert (tmp_path / "plots" / name).stat().st_size > 10_000
    lines = (tmp_path / "csv" / "drive1_state.csv").read_text().splitlines()
    assert lines[0].startswith("seq,t,") and "theta_l" in lines[0]
    frames = (tmp_path / "csv" / "bus_frames.csv").read_text().splitlines()
    header = frames[0].split(",")
    first_tpdo = next(r.split(",") for r in frames[1:] if r.split(",")[header.index("id")] == "385")
    assert len(first_tpdo[header.index("data")]) == 16  # 8 bytes, hex
    ctrl_rows = (tmp_path / "csv" / "controller_state.csv").read_text().splitlines()
    assert len(ctrl_rows) == m["cycles"] + 1
    assert "x_cv[0]" in ctrl_rows[0] and "e_pos_rad" in ctrl_rows[0]


def _publish_paced(endpoint: str, rate_hz: float, until: Any) -> tuple[Publisher, list[float]]:
    pub = Publisher(TelemetryConfig(connect=(endpoint,)),
                    PublishOptions("kill", batch_cycles=16, wait_s=10.0))
    t: list[float] = []
    x: list[float] = []
    tap = ColumnTap(pub, "src", "s", "test_msgs/msg/X", t, {"x": x}, drain=False)
    start = time.monotonic()
    k = 0
    while not until(k):
        due = start + k / rate_hz
        while time.monotonic() < due:
            time.sleep(0.0002)
        t.append(k * 250e-6)
        x.append(float(k))
        tap.poll()
        k += 1
    return pub, t


def test_sigkill_leaves_a_recoverable_file_losing_at_most_the_flush_interval(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "killed.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = start_recorder(out, ep, "--flush-ms", "100")
    rate = 4000.0
    killed: dict[str, int] = {}

    def until(k: int) -> bool:
        if k == 6000:  # 1.5 s in: kill the recorder mid-stream
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            killed["at"] = k
        return k >= 6400

    pub, _ = _publish_paced(ep, rate, until)
    pub.close(timeout_s=5.0)
    proc.communicate()
    code, _, err = cli(capsys, "inspect", str(out))
    assert code == 2 and "--recover" in err
    fixed = tmp_path / "fixed.mcap"
    code, text, err = cli(capsys, "inspect", "--recover", str(out), "--out", str(fixed))
    assert code == 0, err
    assert "was truncated" in text
    seqs = [s["seq"] for s in read_series(fixed, "/src/s")]
    assert seqs == list(range(len(seqs)))
    # The documented bound: what arrived in the last flush interval (0.1 s), plus a
    # batch (16 samples) and scheduling slack on a busy machine.
    lost = killed["at"] - len(seqs)
    assert 0 <= lost <= rate * (0.1 + 0.25) + 16, lost
    assert read_metadata(fixed)["recovery"]["complete"] is False


def test_the_recorder_writes_chunks_of_the_compression_asked_for(tmp_path: Path) -> None:
    compression = "none"  # the writer's own tests read zstd and lz4 chunks
    out = tmp_path / f"{compression}.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = start_recorder(out, ep, "--compression", compression, "--quiet")
    pub, t = _publish_paced(ep, 40_000.0, lambda k: k >= 4000)
    pub.close(timeout_s=10.0)
    code, text = stop(proc)
    assert code == 0, text
    with open(out, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert {c.compression for c in summary.chunk_indexes} == {
            "" if compression == "none" else compression}
        assert summary.statistics.message_count == len(t) == 4000
    assert [s["seq"] for s in read_series(out, "/src/s")] == list(range(4000))
    assert read_metadata(out)["recorder"]["compression"] == compression


def _pid_of_recorder(out: Path) -> int | None:
    needle = str(out / "recording.mcap").encode()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"bench.commands.record" in cmd and needle in cmd:
            return int(entry)
    return None


def test_a_stopped_recorder_never_stalls_the_loop_and_the_gap_is_counted(
        tmp_path: Path) -> None:
    # Small socket buffers, no shared memory and a short hand-off queue, so that a 1 s
    # stall is more than the path can hold and samples really are lost.
    zconf = tmp_path / "small.json5"
    zconf.write_text("{transport: {shared_memory: {enabled: false},"
                     " link: {tcp: {so_sndbuf: 65536, so_rcvbuf: 65536}}}}")
    out = tmp_path / "stall"
    run = subprocess.Popen(
        [sys.executable, "-m", "bench.cli", "run", "--out", str(out), "--duration", "3",
         "--zenoh-config", str(zconf), "--telemetry-queue", "4"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90
        while True:
            assert run.poll() is None, run.communicate()
            assert time.monotonic() < deadline
            pid = _pid_of_recorder(out)
            rec = out / "recording.mcap"
            if pid and rec.exists() and rec.stat().st_size > 50_000:
                break
            time.sleep(0.02)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(1.0)
        os.kill(pid, signal.SIGCONT)
        stdout, stderr = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    m = json.loads((out / "metrics.json").read_text())
    # The loop went on: no cycle took anywhere near the 1 s the recorder was stopped.
    assert m["loop_timing"]["max_us"] < 500_000, m["loop_timing"]
    assert m["cycles"] == 12000 and m["late_cycles"] == 0
    tel = m["telemetry"]
    # Whether the stop outlasts what the path holds depends on the transport's buffers
    # (the private Unix socket holds more than TCP's): either nothing was lost, and the
    # run says so and exits 0, or the loss is loud: exit 3, named, counted.
    if run.returncode == 0:
        assert tel["gaps"] == 0 and tel["lost_samples"] == 0, tel
        assert m["verdict"]["valid"], m["verdict"]
    else:
        assert run.returncode == 3, stdout + stderr
        assert b"samples lost" in stdout and b"--allow-loss" in stdout, stdout
        assert m["verdict"]["reasons"] == ["telemetry_incomplete"]
        assert tel["gaps"] > 0 and tel["lost_samples"] > 0
    for key, st in tel["streams"].items():
        assert st["received"] + st["missing"] == st["published"], key
    assert read_metadata(out / "recording.mcap")["telemetry"]["lost_samples"] == \
        tel["lost_samples"]
    seqs = read_columns(out / "recording.mcap", "/controller/state")["seq"]
    assert np.all(np.diff(seqs.astype(np.int64)) > 0)
    assert len(seqs) == tel["streams"][f"hilbench/{out.name}/controller/state"]["received"]


def test_an_unwritable_path_is_a_clear_error(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("")
    code, _, err = cli(capsys, "record", "--out", str(tmp_path / "file" / "x.mcap"),
                       "--listen", f"tcp/127.0.0.1:{free_port()}")
    # Refused before subscribing to anything, as a bad argument.
    assert code == 2
    assert err.startswith("error: recording") and "is not a directory" in err


def test_disk_full_fails_the_recording_and_keeps_the_other_outputs(tmp_path: Path) -> None:
    out = tmp_path / "full"
    proc = hilbench("run", "--out", str(out), "--duration", "0.15", "--recording", "/dev/full")
    assert proc.returncode == 1
    assert "error: recording failed" in proc.stdout and "No space left" in proc.stdout
    m = json.loads((out / "metrics.json").read_text())
    assert m["cycles"] == 600 and "No space left" in m["telemetry"]["error"]
    assert (out / "run.png").stat().st_size > 10_000


def test_a_zenoh_teardown_that_hangs_is_bounded_and_named(caplog: pytest.LogCaptureFixture) -> None:
    # A teardown step that never returns (a Zenoh close stuck on a half-gone peer)
    # must not hold the recorder: the helper gives up after its bound and says so;
    # steps that fail are named and the rest still run.
    never = threading.Event()
    ran: list[str] = []
    t0 = time.monotonic()
    with caplog.at_level("WARNING"):
        assert not close_bounded([never.wait], "test", timeout_s=0.3)
    assert time.monotonic() - t0 < 2.0
    assert "did not finish within" in caplog.text

    def fails() -> None:
        raise RuntimeError("undeclare refused")

    caplog.clear()
    with caplog.at_level("WARNING"):
        assert close_bounded([fails, lambda: ran.append("close")], "test", timeout_s=2.0)
    assert ran == ["close"] and "undeclare refused" in caplog.text
    never.set()


def test_an_orphaned_recorder_with_a_backlog_finishes_its_file_at_once(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    # A recorder whose orchestrator died (no one waits for it) with a long backlog
    # must not write for seconds: the bench promises children go within a second.
    # It writes what it can for a moment, finishes a readable file and names the rest.
    from bench.telemetry import recorder as rec
    from bench.telemetry.encoding import Field, StreamSchema, encode_batch, encode_records

    monkeypatch.setattr(rec, "ORPHAN_EXIT_S", 600.0)  # the hard exit would end pytest
    schema = StreamSchema("test_msgs/msg/X", (Field("seq", "uint64"), Field("t", "float64"),
                                              Field("x", "float64")))
    out = tmp_path / "orphan.mcap"
    # Not our parent: the recorder is orphaned from its first turn.
    r = rec.Recorder(rec.RecorderConfig(out=out, key="hilbench/o/**",
                                        net=TelemetryConfig(listen=(f"unixsock-stream/{tmp_path}/z.sock",)),
                                        parent_pid=os.getpid()))
    n, packets = 16, 300_000
    t = np.arange(n) * 250e-6
    x = {"x": np.zeros(n)}
    for k in range(packets):
        records = encode_records(schema, k * n, t, x)
        r._inbox.put(("hilbench/o/src/s", encode_batch(schema, k * n, n, records)))
    t0 = time.monotonic()
    with caplog.at_level("WARNING"):
        stats = r.run(threading.Event())
    took = time.monotonic() - t0
    assert took < 3.0, f"an orphaned recorder took {took:.1f} s to finish"
    assert stats["orphaned"] and stats["unwritten_packets"] > 0
    assert "left unwritten" in caplog.text
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert 0 < summary.statistics.message_count < packets * n


def test_batches_after_a_stream_s_first_are_counted_and_written_as_the_first(
        tmp_path: Path) -> None:
    # The recorder's loop without the network: a stream's later batches take the short
    # way (their header compared with the first one's), and gaps, duplicates, a
    # restart, a truncated batch and a changed schema are still told apart.
    from bench.telemetry.encoding import (
        BUS_LOAD_SCHEMA,
        CAN_FRAME_SCHEMA,
        encode_batch,
        encode_records,
    )
    from bench.telemetry.mcapwriter import BatchWriter
    from bench.telemetry.recorder import Recorder, RecorderConfig

    def batch(first: int, n: int) -> bytes:
        k = np.arange(first, first + n)
        return encode_batch(BUS_LOAD_SCHEMA, first, n, encode_records(
            BUS_LOAD_SCHEMA, first, k * 250e-6 + 1.0, {"cycle": k, "frames": k % 7}))

    out = tmp_path / "fast.mcap"
    key = "hilbench/r/bus/load"
    rec = Recorder(RecorderConfig(out=out))
    rec._writer = BatchWriter(out)
    for first in range(0, 640, 64):
        rec._process(key, batch(first, 64))
    rec._process(key, batch(576, 64))  # again: duplicates
    rec._process(key, batch(704, 64))  # 64 missing
    rec._process(key, batch(768, 64)[:-1])  # truncated
    rec._process(key, encode_batch(CAN_FRAME_SCHEMA, 768, 1,
                                   bytes(CAN_FRAME_SCHEMA.record_size)))
    rec._process(key, batch(0, 32))  # the publisher started over
    rec._writer.finish()
    st = rec.stats()
    s = st["streams"][key]
    assert (s["received"], s["duplicates"], s["gaps"], s["missing"], s["restarts"]) == (
        640 + 64 + 32, 64, 1, 64, 1)
    assert st["bad_packets"] == 1 and st["refused"] == {"schema_mismatch": 1}
    assert s["first_t"] == pytest.approx(1.0) and s["last_t"] == pytest.approx(1.0 + 31 * 250e-6)
    with open(out, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        rows = [(m.sequence, m.log_time, d.cycle, d.frames)
                for _, _, m, d in reader.iter_decoded_messages(log_time_order=False)]
    expected = [*range(640), *range(704, 768), *range(32)]
    assert [r[0] for r in rows] == expected
    assert [r[2] for r in rows] == expected and [r[3] for r in rows] == [k % 7 for k in expected]
    assert [r[1] for r in rows] == [round((k * 250e-6 + 1.0) * 1e9) for k in expected]
