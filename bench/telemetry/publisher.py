"""Publishers: per-cycle samples out of a process, off its control loop.

The control loop only appends to the lists it keeps anyway (the drive's
``CycleRecord``, the master's ``ControllerRecord`` and frame log). A *tap*
watches such lists; every ``batch_cycles`` new rows it slices them and hands
the slice to the process's one publisher thread, which encodes the batch
(:mod:`bench.telemetry.encoding`) and puts it on Zenoh. The loop's cost is a
``len()`` per cycle and a few list slices per batch; it never waits for the
network.

QoS, chosen per stream (all the same, see :func:`declare`):

* **congestion control BLOCK**, in the publisher thread only. Zenoh's own
  transmit queue is small (two 64 KiB batches per priority); with DROP, a
  recorder that is descheduled for a few milliseconds would already lose
  samples. BLOCK makes the thread wait instead (Zenoh releases the GIL while
  it waits, so the loop runs on), and the bounded hand-off queue in front of
  the thread is where loss happens if the recorder stays away: when it is
  full, new batches are dropped and counted, and their sequence numbers
  stay unused, so the recorder counts the gap.
* **priority DATA_LOW**: telemetry is bulk data; anything interactive on the
  same session (commands, queries) goes first.
* **express off**: latency does not matter to a recorder, throughput does;
  Zenoh may pack puts of several streams into one transport batch.
* **reliable** (Zenoh's default): nothing is lost on the link itself.

While a publisher runs, the process's GIL switch interval is 0.25 ms instead
of Python's 5 ms, so the loop never waits longer than that for the publisher
thread (whose work is pure Python and numpy, with no blocking call to hand
the GIL back); the thread does not yield on its own, which on a busy machine
would cost it a scheduler time slice per yield.
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np
import zenoh

from bench.telemetry.config import PublishOptions, TelemetryConfig, check_chunk
from bench.telemetry.encoding import (
    BUS_LOAD_SCHEMA,
    CAN_FRAME_SCHEMA,
    StreamSchema,
    encode_batch,
    encode_config,
    encode_end,
    encode_records,
    infer_field,
)

log = logging.getLogger(__name__)

#: GIL switch interval while a publisher thread runs (s), see :class:`Publisher`.
SWITCH_INTERVAL_S = 250e-6

#: The master's own frame log when a bus tap records ``bus/frames``: the CAN frame
#: record under another name, so that readers of the bus (the ``.mcap`` plugin,
#: replay) never mistake the master's view for the bus.
LOGGED_FRAME_SCHEMA = StreamSchema("hilbench_msgs/msg/LoggedCanFrame", CAN_FRAME_SCHEMA.fields)

#: One frame of the master's log: (SYNC cycle, "rx" / "tx", COB-ID, payload).
LoggedFrame = tuple[int, str, int, bytes]


def declare(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A Zenoh publisher with the telemetry QoS (see the module docstring)."""
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.DATA_LOW,
        express=False,
    )


class Stream:
    """One key ``hilbench/<run>/<source>/<stream>``; its puts run in the publisher thread."""

    def __init__(self, owner: Publisher, source: str, name: str) -> None:
        self.source = check_chunk(source, "source")
        self.name = check_chunk(name, "stream")
        self.key = f"hilbench/{owner.run}/{source}/{name}"
        self.published = 0  # samples given seq numbers (main thread)
        self.dropped = 0  # of those, dropped before the network (main thread)
        self._owner = owner
        self._zpub = declare(owner.session, self.key)
        self._matched = False

    def put(self, payload: bytes) -> None:
        """Put one packet (publisher thread)."""
        if not self._matched:
            self._matched = self._owner.wait_for_subscriber(self._zpub)
        self._zpub.put(payload)


@dataclass
class PublisherStats:
    """What a publisher did, per stream key."""

    published: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    put_errors: int = 0
    undelivered_jobs: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"published": self.published, "dropped": self.dropped,
                "put_errors": self.put_errors, "undelivered_jobs": self.undelivered_jobs}


class Publisher:
    """The telemetry of one process: a Zenoh session and one publisher thread.

    Parameters
    ----------
    net : how to join the Zenoh network
    options : run name, batch and queue sizes, wait for a subscriber

    Raises
    ------
    TelemetryError
        If the session cannot be opened.
    """

    def __init__(self, net: TelemetryConfig, options: PublishOptions) -> None:
        self.options = options
        self.run = options.run
        self.session = net.open("publisher")
        self._streams: dict[str, Stream] = {}
        self._taps: list[ColumnTap | FrameTap] = []
        self._jobs: queue.SimpleQueue[Callable[[], None] | None] = queue.SimpleQueue()
        self._put_errors = 0
        self._deadline = time.monotonic() + options.wait_s
        self._closed = False
        # The control loop, woken by its bus, must not wait long for the GIL while this
        # thread encodes (pure Python and numpy, no blocking call): with Python's default
        # of 5 ms it could; a quarter millisecond bounds that wait to one 4 kHz cycle.
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch_interval, SWITCH_INTERVAL_S))
        self._thread = threading.Thread(target=self._work, name="telemetry-publisher",
                                        daemon=True)
        self._thread.start()

    # -- set-up (main thread) ------------------------------------------------------------
    def stream(self, source: str, name: str) -> Stream:
        """The stream ``hilbench/<run>/<source>/<name>`` (declared once)."""
        key = f"{source}/{name}"
        if key not in self._streams:
            self._streams[key] = Stream(self, source, name)
        return self._streams[key]

    def add_tap(self, tap: ColumnTap | FrameTap) -> None:
        """Flush ``tap`` on :meth:`close`."""
        self._taps.append(tap)

    def config(self, source: str, metadata: Mapping[str, Any],
               attachments: Sequence[tuple[str, str, str]] = ()) -> None:
        """Publish a source's configuration once: metadata and text attachments.

        Parameters
        ----------
        source : e.g. ``drive1``, ``controller``
        metadata : JSON-ready values, stored as MCAP metadata named ``source``
        attachments : (name, media type, text) each, stored as MCAP attachments
        """
        stream = self.stream(source, "config")
        payload = encode_config({"source": source, "metadata": dict(metadata),
                                 "attachments": [list(a) for a in attachments]})
        self._jobs.put(partial(stream.put, payload))

    # -- hot path (main thread) ------------------------------------------------------------
    def submit(self, job: Callable[[], None], *counts: tuple[Stream, int]) -> bool:
        """Queue a batch job; drop it if the queue is full, counting (stream, samples)."""
        if self._jobs.qsize() >= self.options.queue_batches:
            for stream, n in counts:
                stream.dropped += n
            return False
        self._jobs.put(job)
        return True

    # -- publisher thread ------------------------------------------------------------------
    def wait_for_subscriber(self, zpub: zenoh.Publisher) -> bool:
        """Wait (until the start-up deadline) for a matching subscriber; True once matched."""
        while True:
            # The stub says bool; zenoh 1.x returns a MatchingStatus with .matching.
            status = zpub.matching_status
            if getattr(status, "matching", status):
                return True
            if time.monotonic() >= self._deadline:
                return False
            time.sleep(0.005)

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                job()
            except Exception as err:  # one bad batch must not end the telemetry
                self._put_errors += 1
                if self._put_errors == 1:
                    log.warning("telemetry batch failed: %s", err)

    # -- end -------------------------------------------------------------------------------
    def close(self, timeout_s: float = 10.0) -> PublisherStats:
        """Flush the taps, end every stream, wait (bounded) for the thread, close the session.

        Returns
        -------
        PublisherStats
        """
        stats = PublisherStats()
        if self._closed:
            return stats
        self._closed = True
        for tap in self._taps:
            tap.flush()
        for s in self._streams.values():
            if s.name != "config":
                self._jobs.put(partial(s.put, encode_end(s.published)))
        self._jobs.put(None)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            stats.undelivered_jobs = self._jobs.qsize()
            log.warning("telemetry: %d batches not delivered within %.0f s (recorder stalled?)",
                        stats.undelivered_jobs, timeout_s)
        for s in self._streams.values():
            if s.name != "config":
                stats.published[s.key] = s.published
                stats.dropped[s.key] = s.dropped
        stats.put_errors = self._put_errors
        self.session.close()
        sys.setswitchinterval(self._switch_interval)
        return stats


class ColumnTap:
    """Publishes the rows a record appends to its per-field lists.

    Parameters
    ----------
    publisher : the process's publisher
    source, stream : the key's ``<source>/<stream>``
    schema_name : ``package/msg/Type`` of the records
    time_s : the list of each row's simulated time (s), the sample's ``t``
    columns : field name -> the list holding that field, one entry per row;
        the field types follow from the first row (float64, int64, bool, or a
        fixed float64 array)
    docs : field name -> unit and meaning, for the schema's comments
    drain : delete rows from the lists once handed over (when nothing else
        needs the record; keeps memory flat)
    """

    def __init__(self, publisher: Publisher, source: str, stream: str, schema_name: str,
                 time_s: list[float], columns: Mapping[str, list[Any]],
                 docs: Mapping[str, str] | None = None, drain: bool = False) -> None:
        self._pub = publisher
        self._stream = publisher.stream(source, stream)
        self._schema_name = schema_name
        self._time = time_s
        self._columns = dict(columns)
        self._docs = dict(docs or {})
        self._drain = drain
        self._batch = publisher.options.batch_cycles
        self._done = 0
        self._schema: StreamSchema | None = None
        publisher.add_tap(self)

    @property
    def schema(self) -> StreamSchema | None:
        """The stream's schema, known from the first row on."""
        return self._schema

    def poll(self) -> None:
        """Hand over complete batches; call once per cycle (cheap)."""
        if len(self._time) - self._done >= self._batch:
            self._handoff(self._batch)

    def flush(self) -> None:
        """Hand over whatever rows there are."""
        n = min([len(self._time), *(len(c) for c in self._columns.values())]) - self._done
        if n > 0:
            self._handoff(n)

    def release(self) -> None:
        """Hand over every complete row, then drop them from the lists (the record's
        owner has saved them elsewhere and is about to empty the lists)."""
        self.flush()
        for lst in (self._time, *self._columns.values()):
            del lst[:self._done]
        self._done = 0

    def _handoff(self, n: int) -> None:
        lo = self._done
        # Rows are complete once every column has them (a record may append in steps).
        n = min(n, min(len(c) for c in (self._time, *self._columns.values())) - lo)
        if n <= 0:
            return
        hi = lo + n
        if self._schema is None:
            self._schema = StreamSchema.build(self._schema_name, [
                infer_field(name, col[lo], self._docs.get(name, ""))
                for name, col in self._columns.items()])
        t = self._time[lo:hi]
        cols = {name: col[lo:hi] for name, col in self._columns.items()}
        stream = self._stream
        first = stream.published
        stream.published += n
        if self._drain:
            for lst in (self._time, *self._columns.values()):
                del lst[:hi]
            self._done = 0
        else:
            self._done = hi
        self._pub.submit(partial(self._send, self._schema, first, t, cols), (stream, n))

    def _send(self, schema: StreamSchema, first: int, t: list[float],
              cols: dict[str, list[Any]]) -> None:
        records = encode_records(schema, first, t, cols)
        self._stream.put(encode_batch(schema, first, len(t), records))


class FrameTap:
    """Publishes the bus: every logged frame, and the bus load of every SYNC cycle.

    Streams ``bus/frames`` (one sample per frame) and ``bus/load`` (one sample
    per cycle, ``seq`` = cycle number). A frame's ``t`` is the simulated time of
    the SYNC cycle it belongs to; lockstep has no other meaningful clock, and
    so the recording stays deterministic.

    Parameters
    ----------
    publisher : the process's publisher
    frames : the master's frame log (appended by the master)
    ts_s : cycle time (s)
    bitrate, data_bitrate : nominal and CAN FD data bit rates (bit/s)
    fd : frames are CAN FD with bit rate switch
    drain : delete frames from the log once handed over
    source : ``bus``: the log stands for the bus (``bus/frames`` and ``bus/load``);
        ``controller``: a bus tap (:mod:`bench.telemetry.bustap`) records the bus,
        and the log is published as the master's own view, ``controller/frames``
        (schema :data:`LOGGED_FRAME_SCHEMA`), without a load stream
    """

    def __init__(self, publisher: Publisher, frames: list[LoggedFrame], ts_s: float,
                 bitrate: int, data_bitrate: int, fd: bool, drain: bool = False,
                 source: str = "bus") -> None:
        if source not in ("bus", "controller"):
            raise ValueError(f"frame log source must be 'bus' or 'controller', not {source!r}")
        self._pub = publisher
        self._schema = CAN_FRAME_SCHEMA if source == "bus" else LOGGED_FRAME_SCHEMA
        self._frames_stream = publisher.stream(source, "frames")
        self._load_stream = publisher.stream("bus", "load") if source == "bus" else None
        self._frames = frames
        self._ts_s = ts_s
        self._bitrate, self._data_bitrate, self._fd = bitrate, data_bitrate, fd
        self._drain = drain
        self._batch = publisher.options.batch_cycles
        self._done = 0
        self._next_cycle = 0
        self._wire_cache: dict[tuple[int, bytes], tuple[int, float]] = {}
        publisher.add_tap(self)

    def poll(self, cycle: int) -> None:
        """Hand over the frames of cycles before ``cycle`` once a batch of cycles is complete."""
        if cycle - self._next_cycle >= self._batch:
            self._handoff(cycle)

    def flush(self) -> None:
        """Hand over every frame logged so far."""
        if len(self._frames) > self._done:
            self._handoff(self._frames[-1][0] + 1)

    def release(self, cycle: int) -> None:
        """Hand over the frames of cycles before ``cycle``, then drop them from the log
        (its owner has saved them elsewhere)."""
        if cycle > self._next_cycle:
            self._handoff(cycle)
        del self._frames[:self._done]
        self._done = 0

    def _handoff(self, upto: int) -> None:
        frames, hi = self._frames, len(self._frames)
        while hi > self._done and frames[hi - 1][0] >= upto:
            hi -= 1
        chunk = frames[self._done:hi]
        if self._drain:
            del frames[:hi]
            self._done = 0
        else:
            self._done = hi
        c0, self._next_cycle = self._next_cycle, upto
        fs, ls = self._frames_stream, self._load_stream
        first_frame = fs.published
        fs.published += len(chunk)
        if ls is None:
            self._pub.submit(partial(self._send, chunk, first_frame, c0, upto, 0),
                             (fs, len(chunk)))
            return
        first_cycle = ls.published
        ls.published += upto - c0
        self._pub.submit(partial(self._send, chunk, first_frame, c0, upto, first_cycle),
                         (fs, len(chunk)), (ls, upto - c0))

    def _wire(self, cob_id: int, data: bytes) -> tuple[int, float]:
        """(bits, seconds) a frame occupies the bus."""
        key = (cob_id, data)
        hit = self._wire_cache.get(key)
        if hit is None:
            from bench.embedded_bus.wire import frame_bits

            bits = frame_bits(cob_id, data, fd=self._fd, brs=self._fd)
            hit = (bits.bits, bits.duration_s(self._bitrate,
                                              self._data_bitrate if self._fd else None))
            if len(self._wire_cache) > 4096:
                self._wire_cache.clear()
            self._wire_cache[key] = hit
        return hit

    def _send(self, chunk: list[LoggedFrame], first_frame: int, c0: int, upto: int,
              first_cycle: int) -> None:
        n = len(chunk)
        ts = self._ts_s
        cycles = np.fromiter((f[0] for f in chunk), dtype=np.int64, count=n)
        if n:
            data = np.frombuffer(b"".join(f[3][:64].ljust(64, b"\0") for f in chunk),
                                 dtype=np.uint8).reshape(n, 64)
            lengths = [min(len(f[3]), 64) for f in chunk]
            cols: dict[str, Any] = {
                "cycle": cycles, "id": [f[2] for f in chunk], "dlc": lengths,
                "is_rx": [f[1] == "rx" for f in chunk], "is_fd": self._fd,
                "bitrate_switch": self._fd, "data": data}
            records = encode_records(self._schema, first_frame, cycles * ts, cols)
            self._frames_stream.put(encode_batch(self._schema, first_frame, n, records))
        if self._load_stream is None:
            return
        bits = np.zeros(upto - c0, dtype=np.int64)
        busy = np.zeros(upto - c0, dtype=np.float64)
        count = np.zeros(upto - c0, dtype=np.int64)
        for f in chunk:
            b, s = self._wire(f[2], f[3])
            k = f[0] - c0
            bits[k] += b
            busy[k] += s
            count[k] += 1
        cyc = np.arange(c0, upto, dtype=np.int64)
        load_cols = {"cycle": cyc, "frames": count, "bits": bits, "busy_s": busy,
                     "load": busy / ts}
        records = encode_records(BUS_LOAD_SCHEMA, first_cycle, cyc * ts, load_cols)
        self._load_stream.put(encode_batch(BUS_LOAD_SCHEMA, first_cycle, upto - c0, records))
