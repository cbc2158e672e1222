"""The recorder: Zenoh telemetry in, one MCAP file out (``hilbench record``).

Threads: Zenoh's receive thread only copies each sample into an in-memory
inbox (so the network is drained at the speed of a memcpy, whatever the
disk does); the recorder's own loop decodes batches, counts sequence gaps
and writes MCAP messages, a whole batch at a time
(:class:`bench.telemetry.mcapwriter.BatchWriter`).

Durability: every ``flush_interval_s`` (default 0.1 s of wall time) the open
chunk is closed and handed to the OS, so a recorder killed with SIGKILL
leaves a file whose every chunk but the unfinished last one is intact.
The loss is bounded by what the recorder had received in the last flush
interval plus its inbox backlog (zero unless the disk is slower than the
data); :func:`bench.recording.recover` (``hilbench inspect --recover``)
rewrites the intact part as a complete file. Neither process nor OS buffering
survive a power cut: that bound would need an ``fsync`` per flush, which a
lab bench does not need.

Gaps: per stream, the next expected ``seq`` is tracked; a batch that starts
later counts one gap and its missing samples, an end-of-stream marker whose
count is higher than what arrived counts the lost tail. The counts go into
the file's metadata record ``telemetry`` and into the stats JSON that
``hilbench run`` merges into ``metrics.json``.

What gets in: the transport keeps other users out (a private Unix socket by
default, see :mod:`bench.telemetry.config`); the recorder then takes only
what fits the run. A sample must sit at ``hilbench/<run>/<source>/<stream>``,
from one of the expected sources (when the recorder was told them, as
``hilbench run`` does); a stream keeps the schema of its first
batch; a source's metadata and an attachment's content are written once and
never replaced; an end-of-stream marker only counts the lost tail, it never
makes later samples look like duplicates. Everything else is refused and
counted by reason (``refused`` in the stats and the ``telemetry`` metadata).

Stopping: on a stop request the recorder keeps receiving until every stream
it knows has ended and the network has been quiet for a moment (or for
``linger_s`` when some stream never ended), so data in flight when the run
finished still lands in the file.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import struct
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from bench.recording import RecordingError
from bench.telemetry.config import TelemetryConfig, TelemetryError, close_bounded
from bench.telemetry.encoding import (
    KIND_BATCH,
    KIND_CONFIG,
    KIND_END,
    StreamSchema,
    decode_packet,
)
from bench.telemetry.live import LiveAddress, LiveView, LiveViewError
from bench.telemetry.mcapwriter import BatchWriter

log = logging.getLogger(__name__)

#: GIL switch interval while recording (s): how long Zenoh's receive thread waits at
#: most for the interpreter while the recorder's own threads run.
SWITCH_INTERVAL_S = 250e-6
#: Packets the loop takes from its inbox per turn at most (then flushes and checks).
_TURN_PACKETS = 512
#: An orphaned recorder (its orchestrator is gone) writes what it can of its backlog
#: for this long, finishes the file and exits: the bench promises that children go
#: within a second of their parent. What it could not write is counted and named.
ORPHAN_DRAIN_S = 0.3
#: ... and if its way out hangs anyway (a teardown, a disk), it exits hard after this.
ORPHAN_EXIT_S = 3.0
#: Uncompressed bytes after which the recorder closes a chunk before its flush
#: interval (which closes it anyway: this only matters when more than this arrives in
#: one interval). Each chunk has a fixed cost per channel in it (a few dozen numpy
#: calls): with four streams, 256 kB chunks cost about 5 % more CPU per sample than
#: 1 MB ones. They stay at 256 kB: a recording cut short (a full disk, a file size
#: limit, a kill) loses at most the chunk in flight, and keeps whole chunks before it
#: (``tests/test_error_paths.py``: with a 200 kB limit, 1 MB chunks left nothing to
#: recover). A chunk in flight is held in memory (a few of them at most, see
#: :class:`bench.telemetry.mcapwriter.BatchWriter`).
CHUNK_BYTES = 1 << 18


@dataclass(frozen=True)
class RecorderConfig:
    """What and where to record.

    Attributes
    ----------
    out : the MCAP file
    key : Zenoh key expression to subscribe to
    net : Zenoh endpoints (by default the recorder listens on the private Unix socket
        of :func:`bench.telemetry.config.local_endpoint`)
    flush_interval_s : wall time between chunk flushes; bounds the loss on SIGKILL
    linger_s : after a stop request, quiet time after which to stop when some
        stream never sent its end marker
    max_linger_s : longest the recorder goes on after a stop request
    metadata : extra metadata records (name -> JSON-ready values)
    stats_path : write the per-stream counts here as JSON when done
    ready_path : create this file once subscribed (for orchestrators)
    duration_s : stop by itself after this many seconds (None: on SIGINT / SIGTERM)
    parent_pid : stop when this process is gone (an orchestrator that was killed)
    sources : the sources (``drive1``, ``controller``, ``bus``) whose samples are
        taken; empty: any source under ``key``
    live : where to serve the recorded channels to Foxglove while recording, and to
        whom (:mod:`bench.telemetry.live`); None: no live view
    on_ready : called with what goes into ``ready_path`` (the live view's real
        port as ``live_port``) once subscribed
    compression : chunk compression, ``lz4``, ``zstd`` or ``none``
        (:class:`bench.telemetry.mcapwriter.BatchWriter`)
    """

    out: Path
    key: str = "hilbench/**"
    net: TelemetryConfig = field(default_factory=TelemetryConfig)
    flush_interval_s: float = 0.1
    linger_s: float = 1.0
    max_linger_s: float = 15.0
    metadata: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    stats_path: Path | None = None
    ready_path: Path | None = None
    duration_s: float | None = None
    parent_pid: int | None = None
    sources: tuple[str, ...] = ()
    live: LiveAddress | None = None
    on_ready: Callable[[dict[str, Any]], None] | None = None
    compression: str = "lz4"


@dataclass
class StreamStats:
    """Counts of one stream (one key)."""

    schema: str = ""
    received: int = 0
    gaps: int = 0
    missing: int = 0
    duplicates: int = 0
    restarts: int = 0
    published: int | None = None
    ended: bool = False
    first_t: float | None = None
    last_t: float | None = None
    next_seq: int = 0


class Recorder:
    """Records telemetry into one MCAP file.

    Parameters
    ----------
    config : RecorderConfig
    """

    def __init__(self, config: RecorderConfig) -> None:
        self.config = config
        self.streams: dict[str, StreamStats] = {}
        self.bad_packets = 0
        self.refused: dict[str, int] = {}
        self.refused_samples = 0
        self._stream_schema: dict[str, tuple[str, str]] = {}
        self._config_seen: dict[str, str] = {}
        self.flushes = 0
        self.max_backlog = 0
        self.session_closed = True
        self.first_packet_unix_s: float | None = None
        self.last_packet_unix_s: float | None = None
        self.error: str | None = None
        self._inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self._put = self._inbox.put
        #: Set once the orchestrator is found gone: the way out is bounded.
        self.orphaned = False
        #: Packets of the backlog an orphaned recorder left unwritten.
        self.unwritten_packets = 0
        self._hard_exit: threading.Timer | None = None
        self._schemas: dict[tuple[str, str], StreamSchema] = {}
        self._channels: dict[str, tuple[int, StreamSchema]] = {}
        #: Per stream taken: what its next batches are checked and written with.
        self._fast: dict[str, tuple[bytes, bytes, int, int, int, StreamSchema,
                                    StreamStats]] = {}
        self._attached: dict[str, bytes] = {}
        self._writer: BatchWriter | None = None
        self._live: LiveView | None = None

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Zenoh's thread: copy and go, never block the network.
        self._put((str(sample.key_expr), sample.payload.to_bytes()))

    def run(self, stop: threading.Event) -> dict[str, Any]:
        """Record until ``stop`` is set (or the duration is over); returns the stats.

        Raises
        ------
        RecordingError
            If the file cannot be written (the stats, with the error, are still
            written to ``stats_path``).
        TelemetryError
            If the Zenoh session cannot be opened.
        """
        cfg = self.config
        started = time.time()
        try:
            self._writer = BatchWriter(cfg.out, chunk_size=CHUNK_BYTES,
                                       compression=cfg.compression)
            self._writer.metadata("recorder", {
                "key": cfg.key, "compression": cfg.compression,
                "connect": list(cfg.net.endpoints("recorder")[0]),
                "listen": list(cfg.net.endpoints("recorder")[1]),
                "flush_interval_s": cfg.flush_interval_s, "started_unix_s": started})
            for name, values in cfg.metadata.items():
                self._writer.metadata(name, values)
            self._writer.flush()
        except RecordingError as err:
            self.error = str(err)
            self._write_stats()
            raise
        try:
            if cfg.live is not None:
                self._live = LiveView(*cfg.live)
            session = cfg.net.open("recorder")
        except (TelemetryError, LiveViewError) as err:
            self.error = str(err)
            if self._live is not None:
                self._live.close()
                self._live = None
            self._writer.abandon()
            self._write_stats()
            raise
        steps: list[Any] = []
        try:
            sub = session.declare_subscriber(cfg.key, self._on_sample)
            ready: dict[str, Any] = {"pid": os.getpid()}
            if self._live is not None:
                ready["live_port"] = self._live.port
            if cfg.ready_path is not None:
                cfg.ready_path.write_text(json.dumps(ready))
            if cfg.on_ready is not None:
                cfg.on_ready(ready)
            # Zenoh's receive thread needs the GIL for every packet it hands over: it must
            # not wait Python's default 5 ms while the loop or the writer's threads run.
            switch = sys.getswitchinterval()
            sys.setswitchinterval(min(switch, SWITCH_INTERVAL_S))
            try:
                self._loop(stop, started)
            finally:
                sys.setswitchinterval(switch)
                steps = [sub.undeclare]
        except RecordingError as err:
            self.error = str(err)
        finally:
            # Bounded: what has arrived is in the inbox and goes into the file below
            # even if Zenoh's teardown hangs.
            self.session_closed = close_bounded([*steps, session.close], "recorder",
                                                0.5 if self.orphaned else 5.0)
        try:
            self._close()
        finally:
            if self._live is not None:
                self._live.close()
            if self._hard_exit is not None:  # out in time
                self._hard_exit.cancel()
        return self.stats()

    def _loop(self, stop: threading.Event, started: float) -> None:
        cfg = self.config
        last_flush = last_packet = time.monotonic()
        stop_at: float | None = None
        dirty = False
        while True:
            now = time.monotonic()
            orphaned = self._check_orphaned()
            if stop_at is None and (stop.is_set() or orphaned or (
                    cfg.duration_s is not None and time.time() - started >= cfg.duration_s)):
                stop_at = now
            if stop_at is not None:
                quiet = now - last_packet
                ended = bool(self.streams) and all(s.ended for s in self.streams.values())
                # Orphaned, the run's publishers died with our parent: finish the
                # file at once rather than wait for streams that will never end.
                linger, longest = (0.1, 0.5) if orphaned else (cfg.linger_s, cfg.max_linger_s)
                if (ended and quiet > 0.2) or quiet > linger or now - stop_at > longest:
                    return
            inbox = self._inbox
            try:
                key, payload = inbox.get(timeout=min(0.05, cfg.flush_interval_s))
            except queue.Empty:
                pass
            else:
                # What else has arrived is taken in the same turn: the loop's own
                # bookkeeping (clocks, flush, stop checks) is paid once per turn, not
                # once per packet.
                self.max_backlog = max(self.max_backlog, inbox.qsize())
                process = self._process
                process(key, payload)
                for _ in range(min(inbox.qsize(), _TURN_PACKETS)):
                    key, payload = inbox.get_nowait()
                    process(key, payload)
                last_packet = time.monotonic()
                self.last_packet_unix_s = time.time()
                if self.first_packet_unix_s is None:
                    self.first_packet_unix_s = self.last_packet_unix_s
                dirty = True
            if dirty and time.monotonic() - last_flush >= cfg.flush_interval_s:
                self._flush()
                last_flush = time.monotonic()
                dirty = False

    def _check_orphaned(self) -> bool:
        cfg = self.config
        if not self.orphaned and cfg.parent_pid is not None and os.getppid() != cfg.parent_pid:
            self.orphaned = True
            log.warning("the orchestrator (pid %d) is gone: finishing the file and exiting",
                        cfg.parent_pid)
            # Whatever hangs on the way out, the process goes: the file is then
            # unfinished but recoverable (``hilbench inspect --recover``).
            self._hard_exit = threading.Timer(ORPHAN_EXIT_S, self._exit_hard)
            self._hard_exit.daemon = True
            self._hard_exit.start()
        return self.orphaned

    def _exit_hard(self) -> None:
        log.error("orphaned recorder still not done after %.0f s: exiting without "
                  "finishing %s", ORPHAN_EXIT_S, self.config.out)
        self._write_stats()
        os._exit(3)

    def _flush(self) -> None:
        assert self._writer is not None
        # Not waiting for the writer thread: the loop goes on receiving while it
        # builds and writes the chunk.
        self._writer.flush(wait=False)
        self.flushes += 1

    def _refuse(self, reason: str, key: str, samples: int = 0) -> None:
        if reason not in self.refused:
            log.warning("refused telemetry on %s: %s", key, reason)
        self.refused[reason] = self.refused.get(reason, 0) + 1
        self.refused_samples += samples

    def _source(self, key: str) -> str | None:
        """The ``<source>`` of ``hilbench/<run>/<source>/<stream>``, None if ``key`` is not one."""
        parts = key.split("/")
        if len(parts) != 4 or parts[0] != "hilbench" or not all(parts):
            return None
        return parts[2]

    def _process(self, key: str, payload: bytes) -> None:
        fast = self._fast.get(key)
        if fast is not None:
            # A batch of a stream already taken, the same schema (its header's fixed
            # bytes, the name and the text, are equal): the checks of the first batch
            # hold, only the sequence numbers and the length are new.
            head, tail, end, size, chan, schema, st = fast
            if payload[:12] == head and payload[24:end] == tail:
                first, count = _SEQ_COUNT.unpack_from(payload, 12)
                records = memoryview(payload)[end:]
                if count and len(records) == count * size:
                    self._take(key, st, first, count, chan, schema, records)
                    return
        try:
            pkt = decode_packet(payload)
        except (ValueError, UnicodeDecodeError):
            self.bad_packets += 1
            return
        samples = pkt.count if pkt.kind == KIND_BATCH else 0
        source = self._source(key)
        if source is None:
            self._refuse("bad_key", key, samples)
            return
        if self.config.sources and source not in self.config.sources:
            self._refuse("unknown_source", key, samples)
            return
        if pkt.kind == KIND_BATCH:
            if self._batch(key, pkt.first_seq, pkt.count, pkt.schema_name, pkt.schema_text,
                           pkt.records):
                end = len(payload) - len(pkt.records)
                chan, schema = self._channels[key]
                self._fast[key] = (bytes(payload[:12]), bytes(payload[24:end]), end,
                                   schema.record_size, chan, schema, self.streams[key])
        elif pkt.kind == KIND_END:
            self._end(key, pkt.first_seq)
        elif pkt.kind == KIND_CONFIG and pkt.config is not None:
            self._config(key, source, pkt.config)
        else:
            self.bad_packets += 1

    def _end(self, key: str, published: int) -> None:
        st = self.streams.get(key)
        if st is None:
            if published:  # samples this recorder never saw
                self._refuse("end_of_unknown_stream", key)
            # else a stream that ended before its first sample (a drive never
            # SYNCed): nothing was published, nothing is missing.
            return
        if published < st.next_seq:
            self._refuse("end_before_received", key)
            return
        # The tail is counted at the end (``stats``), next_seq stays: a marker
        # that claims more than was sent must not turn the samples still to
        # come into duplicates.
        st.published = published
        st.ended = True

    def _batch(self, key: str, first: int, count: int, name: str, text: str,
               records: memoryview) -> bool:
        """A batch decoded in full; True if it was taken."""
        assert self._writer is not None
        schema = self._schemas.get((name, text))
        if schema is None:
            try:
                schema = StreamSchema.parse(name, text)
            except ValueError:
                self.bad_packets += 1
                return False
            self._schemas[(name, text)] = schema
        if count == 0 or len(records) != count * schema.record_size:
            self.bad_packets += count != 0
            return False
        pinned = self._stream_schema.setdefault(key, (name, text))
        if pinned != (name, text):
            self._refuse("schema_mismatch", key, count)
            return False
        st = self.streams.setdefault(key, StreamStats())
        st.schema = name
        chan = self._channels.get(key)
        if chan is None:
            chan = (self._writer.channel(key, schema), schema)
            self._channels[key] = chan
        self._take(key, st, first, count, chan[0], schema, records)
        return True

    def _take(self, key: str, st: StreamStats, first: int, count: int, chan: int,
              schema: StreamSchema, records: memoryview) -> None:
        """A batch that passed the checks: count its sequence numbers, write it."""
        if first < st.next_seq:
            if first != 0:
                st.duplicates += count
                return
            st.restarts += 1  # the publisher started over (a new process)
            if st.published is not None and st.published > st.next_seq:
                st.gaps += 1  # the old run's lost tail
                st.missing += st.published - st.next_seq
            st.published, st.ended = None, False
        elif first > st.next_seq:
            st.gaps += 1
            st.missing += first - st.next_seq
        st.next_seq = first + count
        st.received += count
        if st.published is not None and st.next_seq > st.published:
            st.published = None
            st.ended = False
        assert self._writer is not None
        self._writer.write_batch(chan, schema, first, count, records)
        if self._live is not None:
            self._live.offer(key, schema, records, count)
        size = schema.record_size
        if st.first_t is None:
            st.first_t = _T.unpack_from(records, 8)[0]
        st.last_t = _T.unpack_from(records, (count - 1) * size + 8)[0]

    def _config(self, key: str, source: str, config: dict[str, Any]) -> None:
        assert self._writer is not None
        if config.get("source") != source:
            self._refuse("config_source_mismatch", key)
            return
        metadata = config.get("metadata", {})
        attachments = config.get("attachments", [])
        if not isinstance(metadata, dict) or not isinstance(attachments, list) or not all(
                isinstance(a, list) and len(a) == 3 for a in attachments):
            self._refuse("bad_config", key)
            return
        text = json.dumps(metadata, sort_keys=True)
        seen = self._config_seen.setdefault(source, text)
        if seen != text:
            self._refuse("config_conflict", key)
            return
        if seen is text:  # first time for this source
            self._writer.metadata(source, metadata)
        for name, media_type, body in attachments:
            data = str(body).encode()
            known = self._attached.get(str(name))
            if known is None:
                self._attached[str(name)] = data
                self._writer.attach(str(name), str(media_type), data)
            elif known != data:
                self._refuse("attachment_conflict", key)

    def stats(self) -> dict[str, Any]:
        """Per-stream counts and totals (JSON-ready)."""
        streams = {}
        for key, st in sorted(self.streams.items()):
            d = asdict(st)
            d.pop("next_seq")
            tail = (st.published - st.next_seq if st.published is not None else 0)
            if tail > 0:
                d["gaps"] += 1
                d["missing"] += tail
            streams[key] = d
        return {
            "file": str(self.config.out),
            "streams": streams,
            "lost_samples": sum(d["missing"] for d in streams.values()),
            "gaps": sum(d["gaps"] for d in streams.values()),
            "bad_packets": self.bad_packets,
            "refused": dict(sorted(self.refused.items())),
            "refused_samples": self.refused_samples,
            "flushes": self.flushes,
            "max_backlog_packets": self.max_backlog,
            "orphaned": self.orphaned,
            "unwritten_packets": self.unwritten_packets,
            "first_packet_unix_s": self.first_packet_unix_s,
            "last_packet_unix_s": self.last_packet_unix_s,
            "error": self.error,
            "zenoh_closed": self.session_closed,
            **({"live": self._live.stats.to_dict()} if self._live is not None else {}),
        }

    def _close(self) -> None:
        writer = self._writer
        if writer is None:
            return
        try:
            # What arrived before the subscriber was undeclared; after a write error
            # (disk full) nothing more goes into the file. Orphaned, only for a
            # moment: the rest is counted and named.
            until = time.monotonic() + ORPHAN_DRAIN_S
            while self.error is None:
                if self._check_orphaned() and time.monotonic() > until:
                    self.unwritten_packets = self._inbox.qsize()
                    log.warning("orphaned: %d packets of the backlog left unwritten",
                                self.unwritten_packets)
                    break
                key, payload = self._inbox.get_nowait()
                self._process(key, payload)
        except queue.Empty:
            pass
        except RecordingError as err:
            self.error = self.error or str(err)
        self._writer = None
        try:
            if self.error is None:
                writer.metadata("telemetry", {k: v for k, v in self.stats().items()
                                              if k != "file"})
                writer.finish()
            else:
                writer.abandon()
        except RecordingError as err:
            self.error = self.error or str(err)
            writer.abandon()
        self._write_stats()
        if self.error is not None:
            raise RecordingError(self.error)

    def _write_stats(self) -> None:
        path = self.config.stats_path
        if path is not None:
            # Through a temporary file: on a full disk no half-written stats are left.
            tmp = path.with_name(f".{path.name}.tmp")
            try:
                tmp.write_text(json.dumps(self.stats(), indent=1))
                tmp.replace(path)
            except OSError as err:
                tmp.unlink(missing_ok=True)
                log.error("cannot write %s: %s", path, err)


#: A record's ``t`` (the second field of every schema, at byte 8).
_T = struct.Struct("<d")
#: A batch header's ``first_seq`` and ``count`` (at byte 12, see :mod:`bench.telemetry.encoding`).
_SEQ_COUNT = struct.Struct("<QI")
