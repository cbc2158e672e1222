"""Per-cycle records on disk as the run goes (:mod:`bench.records`).

The drive's serve loop and the master run in this process on the embedded bus,
each with its record spilled to a record directory; numpy's own ``np.load``
reads the columns back.
"""

from __future__ import annotations

import os
import threading
import tracemalloc
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

import bench.controller.__main__ as controller_main
import drive_emulator.runner as drive_runner
from bench.controller.master import Master, MasterConfig
from bench.embedded_bus import BrokerConfig, BrokerProcess
from bench.records import PIECE_ROWS, RecordError, RecordWriter, load_record
from drive_emulator.axis import Axis
from drive_emulator.node import DriveNode
from drive_emulator.plant import arm_params

NODE = 1
DATA_BITRATE = 5_000_000
TS_S = 250e-6


def test_columns_written_in_chunks_read_back_whole(tmp_path: Path) -> None:
    w = RecordWriter(tmp_path / "r.rec")
    rng = np.random.default_rng(1)
    x = rng.normal(size=1000)
    b = rng.integers(0, 256, size=(1000, 8), dtype=np.uint8)
    for lo in range(0, 1000, 333):
        w.append({"x": x[lo:lo + 333].tolist(), "b": b[lo:lo + 333]})
    assert not (tmp_path / "r.rec").exists()  # invisible until complete
    w.close({"note": "hi"}, {"never": (np.int64, ())})
    assert not (tmp_path / "r.rec.part").exists()
    # numpy's reader, not ours.
    assert np.array_equal(np.load(tmp_path / "r.rec" / "x.npy"), x)
    assert np.array_equal(np.load(tmp_path / "r.rec" / "b.npy"), b)
    rec = load_record(tmp_path / "r.rec")
    assert rec["never"].shape == (0,) and rec["never"].dtype == np.int64
    assert str(rec["note"]) == "hi"
    assert set(rec.files) == {"x", "b", "never", "note"}


def test_a_deferred_writer_writes_what_an_immediate_one_does(tmp_path: Path) -> None:
    """Chunks handed over as lists (ints before floats in one column, bytes rows, frame
    columns built from logged rows) come out as an immediate writer writes them, read
    back by numpy's own reader; the deferred one builds them a piece at a time."""
    rng = np.random.default_rng(2)
    n = 3 * 2048 + 17
    x = [int(v) for v in rng.integers(-5, 5, size=300)] + rng.normal(size=n - 300).tolist()
    b = rng.integers(0, 256, size=(n, 8), dtype=np.uint8)
    logged = [(i, i % 3) for i in range(n)]
    made: list[int] = []

    def frames(rows: list[tuple[int, int]]) -> dict[str, np.ndarray]:
        made.append(len(rows))
        return {"f": np.array([r[0] for r in rows], dtype=np.int64),
                "g": np.array([r[1] for r in rows], dtype=np.uint8)}

    for name, deferred in (("now.rec", False), ("later.rec", True)):
        made.clear()
        w = RecordWriter(tmp_path / name, deferred=deferred)
        for lo in range(0, n, 2048):
            w.append({"x": x[lo:lo + 2048], "b": b[lo:lo + 2048]})
            w.append_rows(frames, logged[lo:lo + 2048])
            assert w.work() is deferred  # more is left after one piece
        w.close({})
        assert max(made) == (PIECE_ROWS if deferred else 2048)
    for col in ("x", "b", "f", "g"):
        now = np.load(tmp_path / "now.rec" / f"{col}.npy")
        later = np.load(tmp_path / "later.rec" / f"{col}.npy")
        assert now.dtype == later.dtype and np.array_equal(now, later), col
    assert np.load(tmp_path / "later.rec" / "x.npy").dtype == np.float64  # the chunk's dtype


def test_a_deferred_writer_that_fails_leaves_nothing(tmp_path: Path) -> None:
    w = RecordWriter(tmp_path / "r.rec", deferred=True)
    w.append({"x": [1.0, 2.0]})

    def broken(rows: list[int]) -> dict[str, list[float]]:
        raise OSError(28, "No space left on device")

    w.append_rows(broken, [1, 2, 3])
    with pytest.raises(RecordError, match="No space left"):
        w.close({})
    assert list(tmp_path.iterdir()) == []


def test_an_aborted_record_leaves_nothing(tmp_path: Path) -> None:
    w = RecordWriter(tmp_path / "r.rec")
    w.append({"x": [1.0, 2.0]})
    w.abort()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError, match="not a complete record"):
        load_record(tmp_path / "r.rec")


@pytest.fixture(scope="module")
def channel() -> Iterator[str]:
    name = f"records{os.getpid()}"
    with BrokerProcess(BrokerConfig(channel=name, data_bitrate=DATA_BITRATE)):
        yield name


class Hold:
    """A law that commands a small constant torque (so the plant moves)."""

    r_arm = 0.0

    def update(self, t_s: float, r: float, n_theta_a: float, w_m: float,
               n_acc_a: float = 0.0) -> float:
        return 0.05


def run_loop(channel: str, out: Path, cycles: int) -> int:
    """Drive and master in this process, both recording; returns tracemalloc's peak growth."""
    def bus() -> can.BusABC:
        return can.Bus(interface="hilbench", channel=channel, fd=True,
                       data_bitrate=DATA_BITRATE)

    node = DriveNode(NODE, Axis(arm_params()))
    drive_bus, master_bus = bus(), bus()
    stop = threading.Event()
    thread = threading.Thread(target=drive_runner.serve, args=(drive_bus, node, out / "drive.rec"),
                              kwargs={"stop": stop, "fd": True}, name="drive node")
    master = Master(master_bus, Hold(), lambda t: 0.0,
                    MasterConfig(node_id=NODE, fd=True, boot_timeout_s=10.0), log_frames=True)
    spool = controller_main.RecordSpool(out / "controller.rec", master.record, None)
    master.on_cycle = spool.on_cycle
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    thread.start()
    try:
        master.run(cycles * TS_S)
        spool.close({})
    finally:
        stop.set()
        thread.join(timeout=10.0)
        master_bus.shutdown()
        peak = tracemalloc.get_traced_memory()[1] - base
        tracemalloc.stop()
    assert not thread.is_alive()
    return peak


def columns(path: Path) -> dict[str, np.ndarray]:
    with load_record(path) as rec:
        return {k: np.asarray(rec[k]) for k in rec.files
                if k not in ("stats_json", "meta_json", "loop_wall_s")}


def test_spilled_records_are_whole_and_memory_does_not_grow(
        channel: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Reference: one short run that never spills.
    (tmp_path / "ref").mkdir()
    run_loop(channel, tmp_path / "ref", 400)
    monkeypatch.setattr(drive_runner, "SPILL_ROWS", 100)
    monkeypatch.setattr(controller_main, "SPILL_ROWS", 100)
    peaks = {}
    for n in (400, 1600):
        (tmp_path / str(n)).mkdir()
        peaks[n] = run_loop(channel, tmp_path / str(n), n)
    # The same lockstep run spilled every 100 cycles: not a row lost, doubled or moved.
    ref, got = (columns(tmp_path / d / "controller.rec") for d in ("ref", "400"))
    assert ref.keys() == got.keys()
    for k in ref:
        assert np.array_equal(ref[k], got[k]), k
    long = columns(tmp_path / "1600" / "controller.rec")
    assert len(long["time_s"]) == 1600
    assert np.all(np.diff(long["frame_cycle"]) >= 0)
    drive = columns(tmp_path / "1600" / "drive.rec")
    assert np.all(np.diff(drive["time_s"]) > 0)
    # The drive's record at each SYNC equals the short run's as far as that goes.
    short = columns(tmp_path / "400" / "drive.rec")
    n = len(short["time_s"]) - 1
    assert np.array_equal(drive["theta_m"][:n], short["theta_m"][:n])
    # Four times the cycles, the same peak: kept in lists, the records add about
    # 450 B per cycle (frames included), 0.55 MB for the 1200 extra cycles.
    grow = peaks[1600] - peaks[400]
    assert grow < 100_000, peaks


def test_sync_periods_in_constant_memory_match_the_exact_figures() -> None:
    ts = 250e-6
    rng = np.random.default_rng(7)
    arrivals = np.cumsum(ts + rng.normal(0, 20e-6, size=20_000))
    exact = drive_runner.sync_period(arrivals.tolist(), ts)
    acc = drive_runner.SyncPeriods(ts)
    for t in arrivals:
        acc.arrival(float(t))
    got = acc.summary()
    assert got["count"] == exact["count"]
    assert got["max_us"] == pytest.approx(exact["max_us"], abs=1e-9)
    for k in ("p50_us", "p99_us"):
        assert abs(got[k] - exact[k]) <= 0.1, k  # the histogram's bin
    assert drive_runner.SyncPeriods(ts).summary()["count"] == 0


@pytest.mark.parametrize("fd", [False, True])
def test_bus_load_in_chunks_equals_the_wire_time_of_every_frame(
        fd: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    from bench.config import BusConfig
    from bench.embedded_bus.wire import frame_bits
    from bench.runner import bus_load

    rng = np.random.default_rng(3)
    n = 5000
    lengths = rng.integers(0, 9, size=n)
    data = rng.integers(0, 4, size=(n, 8), dtype=np.uint8)  # repeats, as real traffic has
    for i, k in enumerate(lengths):
        data[i, k:] = 0
    ctrl = {"frame_cycle": np.sort(rng.integers(0, 1200, size=n)),
            "frame_id": rng.choice([0x080, 0x181, 0x201, 0x281], size=n),
            "frame_len": lengths, "frame_data": data, "enable_cycle": np.asarray(3)}
    bus = BusConfig(channel="x", fd=fd)
    monkeypatch.setattr("bench.runner._LOAD_CHUNK", 777)  # chunks that split cycles
    got = bus_load(ctrl, bus, TS_S)
    seconds = [frame_bits(int(i), bytes(d[:k]), fd=fd, brs=fd).duration_s(
        bus.bitrate, bus.data_bitrate)
        for i, d, k in zip(ctrl["frame_id"], data, lengths, strict=True)]
    load = np.bincount(ctrl["frame_cycle"], weights=seconds)[3:] / TS_S
    assert got["mean_pct"] == pytest.approx(100 * load.mean(), rel=1e-12)
    assert got["max_pct"] == pytest.approx(100 * load.max(), rel=1e-12)
    assert got["overloaded_cycles"] == int(np.count_nonzero(load > 1.0))
