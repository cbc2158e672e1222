"""Telemetry throughput and its cost to the lockstep loop.

Three measurements:

1. ``hot path``: what publishing adds to one control cycle in the loop's own
   thread -- the controller's per-cycle hook (``ControllerTelemetry.on_cycle``:
   law signals, ``controller/state`` tap, frame tap) and the drive's
   ``tap.poll()`` -- against the same loop without them, in one process, with
   the publisher thread live. CPU time of the loop thread per cycle.
2. ``end to end``: samples per second that a publisher (ColumnTap, the drive's
   13-field state record) and a ``hilbench record`` process sustain with
   nothing lost, for 1 and for 4 concurrent streams; measured from the first
   sample appended to the last one the recorder wrote, and checked against the
   recorder's counts (every sample received, zero gaps).
3. ``run``: ``hilbench run`` at 4 kHz lockstep for ``--duration`` simulated
   seconds (default 10, i.e. 40000 cycles), with the recording and with
   ``--no-telemetry``: the loop's rate (cycles/s), cycle interval percentiles,
   CPU per cycle of the loop threads and of the processes, and the recording's
   per-stream counts (which must equal the cycles exactly, zero lost).

Usage::

    python benchmarks/bench_telemetry.py [--duration 10] [--repeat 2] [--samples 400000]
    python benchmarks/bench_telemetry.py --only hot,e2e

Prints a table; ``--json FILE`` also writes the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, os.fspath(ROOT))

from bench.telemetry.config import PublishOptions, TelemetryConfig  # noqa: E402
from bench.telemetry.publisher import ColumnTap, Publisher  # noqa: E402

DRIVE_FIELDS = ("theta_m", "w_m", "theta_a", "w_a", "theta_l", "w_l", "tau_cmd_nm",
                "tau_applied_nm", "motor_counts", "arm_counts", "statusword", "state")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _recorder(out: Path, endpoint: str, stats: Path, root: Path = ROOT,
              extra: tuple[str, ...] = ()) -> subprocess.Popen[bytes]:
    """A ``hilbench record`` process; ``root``: the source tree it runs from (another
    commit's, for a before / after in one run: ``python -m`` imports from its cwd)."""
    ready = out.with_suffix(".ready")
    proc = subprocess.Popen([sys.executable, "-m", "bench.commands.record", "--out", str(out),
                             "--listen", endpoint, "--stats", str(stats), "--ready-file",
                             str(ready), "--quiet", "--linger", "10", *extra], cwd=root)
    while not ready.exists():
        if proc.poll() is not None:
            raise SystemExit("recorder failed to start")
        time.sleep(0.01)
    return proc


# -- 1. hot path ---------------------------------------------------------------------


def hot_path(cycles: int) -> dict[str, float]:
    """Loop-thread CPU per cycle (us) of the publishing hooks, and of the loop without."""
    from bench.controller.master import ControllerRecord
    from bench.telemetry.sources import ControllerTelemetry

    class Law:
        r_arm = 0.1
        w_ref = 0.2
        tau_ff = 0.3

    class Cfg:
        ts_s = 250e-6
        gear_ratio = 50.0
        arm_counts_per_rev = 2**20

    class FakeMaster:
        def __init__(self) -> None:
            self.record = ControllerRecord()
            self.law = Law()
            self.cfg = Cfg()
            self.units = Cfg()  # arm_counts_per_rev

    def loop(with_telemetry: bool) -> float:
        master = FakeMaster()
        rec = master.record
        drive_cols: dict[str, list[Any]] = {f: [] for f in DRIVE_FIELDS}
        drive_t: list[float] = []
        pub = None
        if with_telemetry:
            pub = Publisher(TelemetryConfig(listen=("tcp/127.0.0.1:0",)), PublishOptions("hot"))
            hook = ControllerTelemetry(pub, master, 1_000_000, 5_000_000, False, drain=True)  # type: ignore[arg-type]
            tap = ColumnTap(pub, "drive1", "state", "x/msg/Drive", drive_t, drive_cols,
                            drain=True)
        payload = bytes(8)
        start = time.thread_time()
        for k in range(cycles):
            # What the master and the drive node append anyway, every cycle.
            for name in ("time_s", "ref_deg", "ref_ff_deg", "w_m_rad_s", "tau_cmd_nm",
                         "tau_actual_nm"):
                getattr(rec, name).append(k * 1e-3)
            for name in ("motor_counts", "arm_counts", "statusword", "late"):
                getattr(rec, name).append(k)
            for fr in ((k, "tx", 0x201, payload[:4]), (k + 1, "tx", 0x080, b""),
                       (k + 1, "rx", 0x181, payload), (k + 1, "rx", 0x281, payload[:4])):
                rec.frames.append(fr)
            drive_t.append(k * 250e-6)
            for col in drive_cols.values():
                col.append(1.0)
            if not with_telemetry:
                # Without telemetry the lists would grow; drop them the same way.
                if len(drive_t) >= 64:
                    for lst in (drive_t, *drive_cols.values(), rec.frames,
                                *(getattr(rec, n) for n in ("time_s", "ref_deg", "ref_ff_deg",
                                                            "w_m_rad_s", "tau_cmd_nm",
                                                            "tau_actual_nm", "motor_counts",
                                                            "arm_counts", "statusword",
                                                            "late"))):
                        del lst[:]
                continue
            hook.on_cycle(k + 2)
            tap.poll()
        used = time.thread_time() - start
        if pub is not None:
            pub.close()
        return used * 1e6 / cycles

    base = min(loop(False) for _ in range(3))
    with_tel = min(loop(True) for _ in range(3))
    return {"loop_us": base, "loop_with_telemetry_us": with_tel,
            "publish_us_per_cycle": with_tel - base}


# -- 2. end to end -------------------------------------------------------------------


def end_to_end(samples: int, streams: int, batch: int, tmp: Path) -> dict[str, Any]:
    """Publish ``samples`` per stream as fast as possible; the recorder must get them all."""
    ep = f"tcp/127.0.0.1:{_port()}"
    out, stats_path = tmp / f"e2e{streams}.mcap", tmp / f"e2e{streams}.json"
    rec = _recorder(out, ep, stats_path)
    pub = Publisher(TelemetryConfig(connect=(ep,)),
                    PublishOptions("e2e", batch_cycles=batch, queue_batches=1 << 20, wait_s=10))
    taps = []
    for s in range(streams):
        t: list[float] = []
        cols: dict[str, list[Any]] = {f: [] for f in DRIVE_FIELDS}
        taps.append((t, cols, ColumnTap(pub, f"drive{s + 1}", "state", "x/msg/Drive", t, cols,
                                        drain=True)))
    start = time.time()
    for k in range(samples):
        tk = k * 250e-6
        for t, cols, tap in taps:
            t.append(tk)
            for col in cols.values():
                col.append(1.0 + k)
            tap.poll()
    produced = time.time()
    pub_stats = pub.close(timeout_s=120)
    rec.send_signal(signal.SIGINT)
    rec.wait(timeout=120)
    st = json.loads(stats_path.read_text())
    received = sum(v["received"] for v in st["streams"].values())
    total = samples * streams
    wall = st["last_packet_unix_s"] - start
    return {"streams": streams, "samples": total, "received": received,
            "lost": st["lost_samples"], "dropped_at_publisher": sum(pub_stats.dropped.values()),
            "produce_s": produced - start, "end_to_end_s": wall,
            "samples_per_s": total / wall, "per_stream_per_s": samples / wall}


# -- 2b. the pipeline beside raw Zenoh --------------------------------------------------


def _packets(streams: int, samples: int, batch: int) -> list[tuple[str, list[bytes]]]:
    """Pre-encoded batch packets of the drive's state record, per stream key."""
    from bench.telemetry.encoding import StreamSchema, encode_batch, encode_records, infer_field

    schema = StreamSchema.build("hilbench_msgs/msg/DriveState",
                                [infer_field(f, 1.0) for f in DRIVE_FIELDS])
    t = np.arange(samples) * 250e-6
    cols = {f: np.arange(samples, dtype=np.float64) for f in DRIVE_FIELDS}
    records = memoryview(encode_records(schema, 0, t, cols))
    size = schema.record_size
    out = []
    for s in range(streams):
        key = f"hilbench/pipe/drive{s + 1}/state"
        out.append((key, [encode_batch(schema, k, min(batch, samples - k),
                                       bytes(records[k * size:(k + batch) * size]))
                          for k in range(0, samples, batch)]))
    return out


def _put_all(ep: str, packets: list[tuple[str, list[bytes]]], samples: int,
             busy: Callable[[], bool]) -> float:
    """Put every packet (streams interleaved) with the telemetry QoS; start time (Unix s).

    The session stays open while ``busy()`` says the receiver is still at work (at
    most two minutes): closing it drops what Zenoh still queues for a slow receiver.
    """
    from bench.telemetry.encoding import encode_end
    from bench.telemetry.publisher import declare

    session = TelemetryConfig(connect=(ep,)).open("publisher")
    pubs = [(declare(session, key), pk) for key, pk in packets]
    for zp, _ in pubs:
        while not getattr(zp.matching_status, "matching", False):
            time.sleep(0.005)
    start = time.time()
    for i in range(len(packets[0][1])):
        for zp, pk in pubs:
            zp.put(pk[i])
    for zp, _ in pubs:
        zp.put(encode_end(samples))
    time.sleep(0.2)
    until = time.monotonic() + 120
    while busy() and time.monotonic() < until:
        time.sleep(0.05)
    session.close()
    return start


def _settling(pid: int, quiet_s: float = 0.3) -> Callable[[], bool]:
    """A ``busy`` test: true until the process ``pid`` used no CPU for ``quiet_s``."""
    last = [_cpu_s(pid), time.monotonic()]

    def busy() -> bool:
        cpu = _cpu_s(pid)
        if cpu > last[0]:
            last[:] = [cpu, time.monotonic()]
        return time.monotonic() - last[1] < quiet_s

    return busy


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system, every thread) of the running process ``pid``."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def raw_sink(ep: str, expect: int, out: Path) -> int:
    """A bare Zenoh subscriber (the baseline): count packets, note the last one's time."""
    import threading

    import zenoh

    session = TelemetryConfig(listen=(ep,)).open("recorder")
    state = {"n": 0, "bytes": 0, "last": 0.0, "cpu0": time.process_time()}
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        state["bytes"] += len(sample.payload.to_bytes())
        state["n"] += 1
        state["last"] = time.time()
        if state["n"] >= expect:
            done.set()

    sub = session.declare_subscriber("hilbench/**", on_sample)
    state["cpu0"] = time.process_time()
    out.with_suffix(".ready").write_text("1")
    done.wait(300)
    state["cpu"] = time.process_time() - state["cpu0"]
    sub.undeclare()
    session.close()
    out.write_text(json.dumps(state))
    return 0


#: A recorder to measure: (label, source tree, extra ``hilbench record`` arguments).
Variant = tuple[str, Path, tuple[str, ...]]


def pipeline(samples: int, streams: int, batch: int, tmp: Path,
             variants: list[Variant] | None = None) -> dict[str, Any]:
    """Pre-encoded batches through raw Zenoh, then through ``hilbench record`` to disk
    (each of ``variants`` in turn, the same packets)."""
    packets = _packets(streams, samples, batch)
    n_packets = sum(len(p) + 1 for _, p in packets)
    total = samples * streams
    # Raw Zenoh: the same packets, QoS and peer mode on loopback, a subscriber that counts.
    ep = f"tcp/127.0.0.1:{_port()}"
    res = tmp / f"raw{streams}.json"
    sink = subprocess.Popen([sys.executable, __file__, "--raw-sink", ep, "--expect",
                             str(n_packets), "--raw-out", str(res)], cwd=ROOT)
    while not res.with_suffix(".ready").exists():
        if sink.poll() is not None:
            raise SystemExit("raw sink failed to start")
        time.sleep(0.01)
    start = _put_all(ep, packets, samples, lambda: sink.poll() is None)
    sink.wait(timeout=300)
    raw = json.loads(res.read_text())
    res.unlink()
    res.with_suffix(".ready").unlink()
    raw_rate = total / (raw["last"] - start)
    out: dict[str, Any] = {
        "streams": streams, "samples": total, "batch": batch,
        "raw_zenoh_samples_per_s": raw_rate, "raw_packets": raw["n"],
        # CPU of the whole process (every thread) per sample, from the first put
        # to the last packet: what a loaded machine changes less than the rates.
        "raw_cpu_ns_per_sample": raw["cpu"] / total * 1e9, "recorders": {}}
    for label, root, extra in variants or [("recorder", ROOT, ())]:
        ep = f"tcp/127.0.0.1:{_port()}"
        name = f"pipe{streams}-{label}"
        mcap, stats_path = tmp / f"{name}.mcap", tmp / f"{name}.json"
        rec = _recorder(mcap, ep, stats_path, root, extra)
        cpu0 = _cpu_s(rec.pid)
        start = _put_all(ep, packets, samples, _settling(rec.pid))
        rec_cpu = _cpu_s(rec.pid) - cpu0  # the recorder is idle once the last packet is in
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=300)
        st = json.loads(stats_path.read_text())
        rate = total / (st["last_packet_unix_s"] - start)
        out["recorders"][label] = {
            "received": sum(v["received"] for v in st["streams"].values()),
            "lost": st["lost_samples"], "samples_per_s": rate, "ratio": rate / raw_rate,
            "mcap_bytes": mcap.stat().st_size, "cpu_ns_per_sample": rec_cpu / total * 1e9}
        mcap.unlink()
    return out


def foxglove_writer(samples: int, batch: int, tmp: Path) -> dict[str, float] | None:
    """CPU per sample of ``foxglove-sdk``'s MCAP writer (Rust) fed the same messages, one
    ``Channel.log`` per message (its Python interface has no batch call), beside the batch
    writer in the same run; None if ``foxglove`` is not importable."""
    try:
        import foxglove
    except ImportError:
        return None
    from bench.telemetry.encoding import CDR_LE_HEADER, StreamSchema, decode_packet
    from bench.telemetry.mcapwriter import BatchWriter

    key, packets = _packets(1, samples, batch)[0]
    pkts = [decode_packet(p) for p in packets]
    schema = StreamSchema.parse(pkts[0].schema_name, pkts[0].schema_text)
    size = schema.record_size
    out: dict[str, float] = {}
    path = tmp / "fox.mcap"
    c0 = time.process_time()
    writer = foxglove.open_mcap(str(path), allow_overwrite=True)
    chan = foxglove.Channel(key, message_encoding="cdr", schema=foxglove.Schema(
        name=schema.name, encoding="ros2msg", data=schema.text().encode()))
    for pk in pkts:
        recs = pk.records
        times = np.rint(np.frombuffer(recs, dtype=schema.dtype)["t"] * 1e9).astype(np.int64)
        for i, t in enumerate(times.tolist()):
            chan.log(CDR_LE_HEADER + recs[i * size:(i + 1) * size], log_time=t)
    writer.close()
    out["foxglove_sdk_cpu_ns_per_sample"] = (time.process_time() - c0) / samples * 1e9
    out["foxglove_sdk_bytes"] = path.stat().st_size
    path = tmp / "batch.mcap"
    c0 = time.process_time()
    bw = BatchWriter(path)
    cid = bw.channel(key, schema)
    for pk in pkts:
        bw.write_batch(cid, schema, pk.first_seq, pk.count, pk.records)
    bw.finish()
    out["batch_writer_cpu_ns_per_sample"] = (time.process_time() - c0) / samples * 1e9
    out["batch_writer_bytes"] = path.stat().st_size
    return out


def recorder_cpu(samples: int, batch: int, tmp: Path) -> dict[str, float]:
    """CPU per sample of the recorder's own work (decode, check, write to the file), in
    this process, without the network: the batch writer against the ``mcap`` library's
    writer one message at a time (what the recorder used before), same packets."""
    from bench.recording import RecordingWriter
    from bench.telemetry.mcapwriter import BatchWriter
    from bench.telemetry.recorder import Recorder, RecorderConfig

    key, packets = _packets(1, samples, batch)[0]
    out: dict[str, float] = {}
    for name, make in (("mcap_library", RecordingWriter), ("batch_writer", BatchWriter)):
        path = tmp / f"cpu-{name}.mcap"
        rec = Recorder(RecorderConfig(out=path))
        rec._writer = make(path)  # type: ignore[assignment]
        c0, w0 = time.process_time(), time.perf_counter()
        for p in packets:
            rec._process(key, p)
        rec._writer.finish()
        out[f"{name}_cpu_ns_per_sample"] = (time.process_time() - c0) / samples * 1e9
        out[f"{name}_wall_samples_per_s"] = samples / (time.perf_counter() - w0)
    out["cpu_speedup"] = out["mcap_library_cpu_ns_per_sample"] / \
        out["batch_writer_cpu_ns_per_sample"]
    return out


# -- 3. a real run ---------------------------------------------------------------------


def one_run(duration: float, telemetry: bool, out: Path) -> dict[str, Any]:
    args = [sys.executable, "-m", "bench.cli", "run", "--out", str(out), "--duration",
            str(duration)]
    if not telemetry:
        args.append("--no-telemetry")
    w0 = time.perf_counter()
    proc = subprocess.run(args, cwd=ROOT, capture_output=True, text=True)
    run_wall = time.perf_counter() - w0
    if proc.returncode != 0:
        raise SystemExit(f"run failed: {proc.stdout}{proc.stderr}")
    m = json.loads((out / "metrics.json").read_text())
    timing, drive = m["loop_timing"], m["drive_cpu"]
    res: dict[str, Any] = {
        "cycles": m["cycles"], "cycles_per_s": m["cycles"] / m["loop_wall_s"],
        "loop_wall_s": m["loop_wall_s"], "run_wall_s": run_wall,
        "p50_us": timing["p50_us"], "p99_us": timing["p99_us"], "max_us": timing["max_us"],
        "ctrl_loop_cpu_us": timing["loop_thread_cpu_us"],
        "ctrl_process_cpu_us": timing["process_cpu_us"],
        "drive_loop_cpu_us": drive.get("loop_thread_cpu_us", math.nan),
        "drive_process_cpu_us": drive.get("process_cpu_us", math.nan)}
    if telemetry:
        tel = m["telemetry"]
        res["lost"] = tel["lost_samples"]
        res["streams"] = {k.split("/", 2)[2]: v["received"] for k, v in tel["streams"].items()}
        res["samples_recorded"] = sum(res["streams"].values())
        res["samples_per_s_during_loop"] = res["samples_recorded"] / m["loop_wall_s"]
    return res


def runs(duration: float, repeat: int, tmp: Path) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {"telemetry": [], "no_telemetry": []}
    for i in range(repeat):
        out["no_telemetry"].append(one_run(duration, False, tmp / f"plain{i}"))
        out["telemetry"].append(one_run(duration, True, tmp / f"tel{i}"))
    return out


def _median(rows: list[dict[str, Any]], key: str) -> float:
    return statistics.median(r[key] for r in rows)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=10.0, help="simulated s per run")
    p.add_argument("--repeat", type=int, default=2, help="runs with and without telemetry")
    p.add_argument("--samples", type=int, default=400_000, help="samples per stream (e2e)")
    p.add_argument("--batch", default="64",
                   help="samples per put (e2e, cpu, pipe: comma-separated for several)")
    p.add_argument("--compression", default="lz4",
                   help="the recorder's chunk compressions to measure (pipe; comma-separated "
                   "of lz4, zstd, none)")
    p.add_argument("--before", type=Path, metavar="TREE",
                   help="also measure the recorder of this source tree (pipe: another "
                   "commit checked out, e.g. with git archive)")
    p.add_argument("--cycles", type=int, default=200_000, help="cycles (hot path)")
    p.add_argument("--only", default="hot,e2e,cpu,pipe,run",
                   help="which parts, comma-separated (also: fox, foxglove-sdk's writer)")
    p.add_argument("--json", type=Path, help="also write the figures here")
    p.add_argument("--raw-sink", help=argparse.SUPPRESS)
    p.add_argument("--expect", type=int, help=argparse.SUPPRESS)
    p.add_argument("--raw-out", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.raw_sink:
        return raw_sink(args.raw_sink, args.expect, args.raw_out)
    parts = set(args.only.split(","))
    figures: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-telemetry-") as tmp_dir:
        tmp = Path(tmp_dir)
        if "hot" in parts:
            h = figures["hot_path"] = hot_path(args.cycles)
            print(f"hot path: loop thread {h['loop_us']:.2f} us/cycle without telemetry, "
                  f"{h['loop_with_telemetry_us']:.2f} with: publishing costs "
                  f"{h['publish_us_per_cycle']:.2f} us per cycle in the loop's thread")
        if "e2e" in parts:
            figures["end_to_end"] = []
            for streams in (1, 4):
                e = end_to_end(args.samples, streams, int(args.batch.split(",")[0]), tmp)
                figures["end_to_end"].append(e)
                print(f"end to end, {streams} stream(s): {e['samples']} samples, "
                      f"{e['received']} recorded, {e['lost']} lost; "
                      f"{e['samples_per_s']:,.0f} samples/s ({e['per_stream_per_s']:,.0f} per "
                      f"stream = {e['per_stream_per_s'] / 4000:.1f}x the 4 kHz rate)")
        if "cpu" in parts:
            c = figures["recorder_cpu"] = recorder_cpu(args.samples, int(args.batch.split(",")[0]),
                                                       tmp)
            print(f"recorder CPU per sample ({args.batch.split(',')[0]} per put, no network): "
                  f"mcap library "
                  f"writer {c['mcap_library_cpu_ns_per_sample']:.0f} ns, batch writer "
                  f"{c['batch_writer_cpu_ns_per_sample']:.0f} ns: {c['cpu_speedup']:.1f}x "
                  f"(= {1e9 / c['batch_writer_cpu_ns_per_sample']:,.0f} samples per CPU "
                  f"second)")
        if "pipe" in parts:
            figures["pipeline"] = []
            variants: list[Variant] = [(f"recorder {c}", ROOT, ("--compression", c))
                                       for c in args.compression.split(",")]
            if args.before is not None:
                variants.insert(0, ("before", args.before.resolve(), ()))
            for batch in (int(b) for b in args.batch.split(",")):
                for streams in (1, 4):
                    e = pipeline(args.samples, streams, batch, tmp, variants)
                    figures["pipeline"].append(e)
                    print(f"pipeline, {streams} stream(s), {batch} samples per put: raw "
                          f"Zenoh {e['raw_zenoh_samples_per_s']:,.0f} samples/s (process "
                          f"CPU {e['raw_cpu_ns_per_sample']:.0f} ns per sample)")
                    for label, r in e["recorders"].items():
                        print(f"  {label} to MCAP: {r['samples_per_s']:,.0f} samples/s "
                              f"({r['received']} of {e['samples']} recorded, {r['lost']} "
                              f"lost); / raw Zenoh = {r['ratio']:.2f}; process CPU "
                              f"{r['cpu_ns_per_sample']:.0f} ns per sample; "
                              f"{r['mcap_bytes'] / e['samples']:.0f} bytes per sample")
        if "fox" in parts:
            f = foxglove_writer(args.samples, int(args.batch.split(",")[0]), tmp)
            if f is None:
                print("foxglove-sdk writer: not measured (foxglove-sdk is not installed)")
            else:
                figures["foxglove_writer"] = f
                print(f"foxglove-sdk MCAP writer, one Channel.log per message: "
                      f"{f['foxglove_sdk_cpu_ns_per_sample']:.0f} ns CPU per sample "
                      f"({f['foxglove_sdk_bytes']:,} bytes); batch writer, same messages: "
                      f"{f['batch_writer_cpu_ns_per_sample']:.0f} ns "
                      f"({f['batch_writer_bytes']:,} bytes)")
        if "run" in parts:
            r = figures["runs"] = runs(args.duration, args.repeat, tmp)
            tel, plain = r["telemetry"], r["no_telemetry"]
            for name, rows in (("no telemetry", plain), ("telemetry", tel)):
                print(f"run {args.duration:g} s sim, {name}: "
                      f"{_median(rows, 'cycles_per_s'):,.0f} cycles/s (median of "
                      f"{len(rows)}; each: "
                      + ", ".join(f"{x['cycles_per_s']:,.0f}" for x in rows) + "); "
                      f"interval p50 {_median(rows, 'p50_us'):.0f} us, p99 "
                      f"{_median(rows, 'p99_us'):.0f} us; CPU/cycle controller loop "
                      f"{_median(rows, 'ctrl_loop_cpu_us'):.1f} us (process "
                      f"{_median(rows, 'ctrl_process_cpu_us'):.1f}), drive loop "
                      f"{_median(rows, 'drive_loop_cpu_us'):.1f} us (process "
                      f"{_median(rows, 'drive_process_cpu_us'):.1f})")
            for x in tel:
                print(f"  recorded: {x['streams']} lost {x['lost']}; "
                      f"{x['samples_per_s_during_loop']:,.0f} samples/s during the loop")
            # Runs alternate (without, with): each pair ran under about the same load,
            # so the ratio within a pair says more than the medians on a busy machine.
            for what in ("loop_wall_s", "run_wall_s"):
                ratios = [t[what] / p[what] for t, p in zip(tel, plain, strict=True)]
                r[f"pair_ratio_{what}"] = ratios  # type: ignore[assignment]
                print(f"wall time with / without telemetry ({what}), per pair: "
                      + ", ".join(f"{x:.2f}" for x in ratios)
                      + f"; median {statistics.median(ratios):.2f}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
