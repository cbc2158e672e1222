"""The recorder's MCAP writer: whole batches of fixed-size records at numpy speed.

A telemetry batch is ``count`` CDR records of one fixed size
(:mod:`bench.telemetry.encoding`), so its MCAP Message records have one fixed
layout too: opcode, length, channel id, sequence, log time, publish time, the
CDR encapsulation header and the record. :meth:`BatchWriter.write_batch`
builds all of them with one structured numpy array, and their Message Index
entries with two ``arange``; the per-message Python work of a general MCAP
writer (a call, a ``struct.pack``, an index append per message) is gone.

The file follows the MCAP specification (https://mcap.dev/spec), as written
by the ``mcap`` library's writer: header; Schema and Channel records as they
are first used; chunks (lz4) each followed by its Message Index records;
Metadata and Attachment records; Data End; a summary with the schemas,
channels, Statistics, Chunk / Attachment / Metadata indexes and Summary
Offsets; footer. Every chunk carries the CRC-32 of its records, the data and
summary sections theirs. Readers that did not write it check it in the tests
(the ``mcap`` library's reader, python-can's through the plugin, and the
Rust ``mcap`` crate where cargo is at hand).

Threads: the caller only collects batches; a closed chunk is built (the
Message records, the lz4 or zstd compression, the CRC, the Message Indexes) by
one of a small pool of threads, which run side by side on a multi-core machine
while lz4, zstd and zlib's CRC work (they release the GIL on buffers of this
size); one writer thread puts the built chunks into the file in the order
they were closed, with everything else (schemas, channels, metadata,
attachments, flushes) between them in call order.

Durability is the recorder's: :meth:`flush` closes the open chunk and hands
everything to the OS, so a recorder killed later loses only the chunk it was
filling (:func:`bench.recording.recover` rewrites the rest as a whole file).
"""

from __future__ import annotations

import contextlib
import json
import queue
import struct
import threading
import zlib
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import IO, Any

import lz4.frame
import numpy as np

from bench.recording import LIBRARY, MESSAGE_ENCODING, SCHEMA_ENCODING, RecordingError
from bench.telemetry.encoding import CDR_LE_HEADER, StreamSchema

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX = 7, 8, 9, 10
OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 11, 12, 13, 14, 15

#: Chunk compressions: ``lz4`` (the default), ``zstd`` (level 1), ``none``.
COMPRESSIONS = ("lz4", "zstd", "none")
#: Threads that build and compress closed chunks beside the writer thread (lz4, zstd
#: and zlib's CRC release the GIL on these sizes); 0: the writer thread does it all.
BUILD_WORKERS = 2

_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_OPLEN = struct.Struct("<BQ")
_MSG_HEAD = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel, sequence, log and publish time


def _str(s: str) -> bytes:
    b = s.encode()
    return _U32.pack(len(b)) + b


def _map(d: Mapping[str, str]) -> bytes:
    body = b"".join(_str(k) + _str(v) for k, v in sorted(d.items()))
    return _U32.pack(len(body)) + body


def _record(op: int, body: bytes) -> bytes:
    return _OPLEN.pack(op, len(body)) + body


class BatchWriter:
    """Writes a recording; the interface of :class:`bench.recording.RecordingWriter`.

    Parameters
    ----------
    path : output file
    chunk_size : uncompressed bytes after which a chunk is closed even before
        :meth:`flush`
    compression : ``lz4`` (default: about 4:1 on these records at several times the
        speed of zstd's fastest level), ``zstd`` (smaller files, more CPU) or ``none``
        (no compression: the least CPU, files about four times larger)
    workers : threads that build and compress closed chunks (:data:`BUILD_WORKERS`);
        the chunks are written in the order they were closed whatever thread built them

    Raises
    ------
    RecordingError
        If the file cannot be created or written.
    """

    def __init__(self, path: Path, chunk_size: int = 4 << 20, compression: str = "lz4",
                 workers: int = BUILD_WORKERS) -> None:
        self.path = Path(path)
        self._chunk_size = chunk_size
        self._compress: Callable[[bytes | memoryview], bytes] | None
        if compression == "lz4":
            self._compress = lz4.frame.compress
        elif compression == "zstd":
            import zstandard

            # A compressor object is not to be shared between threads: one per chunk.
            self._compress = lambda data: zstandard.ZstdCompressor(level=1).compress(data)
        elif compression == "none":
            self._compress = None
        else:
            raise ValueError(f"chunk compression must be one of {', '.join(COMPRESSIONS)}, "
                             f"not {compression!r}")
        if workers < 0:
            raise ValueError(f"build workers must be >= 0, not {workers}")
        # The chunk's compression as MCAP names it (uncompressed: the empty string).
        self._compression = "" if compression == "none" else compression
        self._pos = 0
        self._data_crc = 0
        self._schemas: dict[tuple[str, str], int] = {}
        self._schema_records: list[bytes] = []
        self._channels: dict[str, int] = {}
        self._channel_records: list[bytes] = []
        self._rows: dict[int, tuple[np.dtype[Any], np.void, np.dtype[Any]]] = {}
        self._schemas_of: dict[int, StreamSchema] = {}
        self._counts: dict[int, int] = {}
        self._start: int | None = None
        self._end = 0
        self._chunk_indexes: list[bytes] = []
        self._attachment_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._new_chunk()
        try:
            self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in finish()
            self._write(MAGIC, crc=True)
            self._write(_record(OP_HEADER, _str("") + _str(LIBRARY)), crc=True)
            self._file.flush()
        except OSError as err:
            raise RecordingError(f"cannot write recording {self.path}: {err}") from err
        # Building and compressing chunks runs in the pool, writing in a thread of its own,
        # so that the recorder's loop keeps receiving meanwhile. Every write goes through
        # the writer thread, in order; a few chunks may wait (bounded memory).
        self._error: Exception | None = None
        self._jobs: queue.Queue[Callable[[], None] | None] = queue.Queue(maxsize=4 + workers)
        self._pool = (ThreadPoolExecutor(workers, thread_name_prefix="mcap-chunk")
                      if workers else None)
        self._thread = threading.Thread(target=self._work, name="mcap-writer", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                if job is None:
                    return
                if self._error is None:
                    job()
            except Exception as err:  # reported by the next call (_check)
                self._error = err
            finally:
                self._jobs.task_done()

    def _submit(self, job: Callable[[], None]) -> None:
        self._check()
        self._jobs.put(job)

    def _check(self) -> None:
        err = self._error
        if err is not None:
            what = err.strerror if isinstance(err, OSError) and err.strerror else err
            raise self._guard(str(what)) from err

    def _stop_thread(self, timeout_s: float | None = None) -> None:
        if self._thread.is_alive():
            self._jobs.put(None)
            self._thread.join(timeout_s)
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)

    def _guard(self, what: str) -> RecordingError:
        return RecordingError(f"writing recording {self.path} failed ({what})")

    def _write(self, data: bytes | memoryview, crc: bool = True) -> None:
        self._file.write(data)
        self._pos += len(data)
        if crc:
            self._data_crc = zlib.crc32(data, self._data_crc)

    def _new_chunk(self) -> None:
        self._pending: dict[int, list[tuple[int, int, bytes | memoryview]]] = {}
        self._chunk_len = 0

    # -- the recorder's interface -----------------------------------------------------------
    def channel(self, topic: str, schema: StreamSchema) -> int:
        """The channel id of ``topic`` (registered on first use)."""
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        text = schema.text()
        sid = self._schemas.get((schema.name, text))
        if sid is None:
            sid = self._schemas[(schema.name, text)] = len(self._schemas) + 1
            rec = _record(OP_SCHEMA, _U16.pack(sid) + _str(schema.name)
                          + _str(SCHEMA_ENCODING) + _U32.pack(len(text.encode()))
                          + text.encode())
            self._schema_records.append(rec)
            self._submit(partial(self._write, rec))
        cid = self._channels[topic] = len(self._channels)
        rec = _record(OP_CHANNEL, _U16.pack(cid) + _U16.pack(sid) + _str(topic)
                      + _str(MESSAGE_ENCODING) + _map({}))
        self._channel_records.append(rec)
        self._submit(partial(self._write, rec))
        size = schema.record_size
        head = _OPLEN.pack(OP_MESSAGE, _MSG_HEAD - 9 + 4 + size) + _U16.pack(cid) + bytes(20)
        fields = schema.dtype.fields
        assert fields is not None  # a record's dtype is a structured one
        # A Message record as two opaque parts (the fixed head with the CDR header,
        # the record), and the same bytes as the typed columns written per batch.
        self._rows[cid] = (np.dtype([("head", f"V{_MSG_HEAD + 4}"), ("body", f"V{size}")]),
                           np.void(head + CDR_LE_HEADER),
                           np.dtype({"names": ["seq", "log", "pub", "t"],
                                     "formats": ["<u4", "<u8", "<u8", "<f8"],
                                     "offsets": [11, 15, 23, _MSG_HEAD + 4 + fields["t"][1]],
                                     "itemsize": _MSG_HEAD + 4 + size}))
        self._schemas_of[cid] = schema
        self._counts[cid] = 0
        return cid

    def write_batch(self, channel_id: int, schema: StreamSchema, first_seq: int, count: int,
                    records: bytes | memoryview) -> None:
        """``count`` consecutive samples, one message each (seq = ``first_seq`` + i).

        The batch is kept as it came until its chunk closes; then all batches of a
        channel in the chunk become Message records in one go.
        """
        if count <= 0:
            return
        step = _MSG_HEAD + 4 + schema.record_size
        self._pending.setdefault(channel_id, []).append((first_seq, count, records))
        self._chunk_len += count * step
        self._counts[channel_id] += count
        if self._chunk_len >= self._chunk_size:
            self._close_chunk()

    def _messages(self, cid: int, pending: list[tuple[int, int, bytes | memoryview]],
                  base: int) -> tuple[memoryview, np.ndarray, np.ndarray]:
        """Message records of a channel's batches; their log times and chunk offsets.

        One array of ``n`` rows of the record's layout: the fixed head (opcode,
        length, channel, CDR header) broadcast, each batch's records copied into
        their rows as whole items, then sequence and times written as typed
        columns of the same memory; no other copy.
        """
        rows_dtype, head, columns = self._rows[cid]
        counts = np.fromiter((p[1] for p in pending), dtype=np.int64, count=len(pending))
        firsts = np.fromiter((p[0] for p in pending), dtype=np.int64, count=len(pending))
        n = int(counts.sum())
        rows = np.empty(n, dtype=rows_dtype)
        rows["head"] = head
        body = rows["body"]
        pos = 0
        for _, count, records in pending:
            body[pos:pos + count] = np.frombuffer(records, dtype=body.dtype, count=count)
            pos += count
        cols = rows.view(columns)
        starts = np.cumsum(counts) - counts
        cols["seq"] = (np.arange(n, dtype=np.int64) + np.repeat(firsts - starts, counts)
                       ) & 0xFFFFFFFF
        log_ns = np.rint(cols["t"] * 1e9).clip(0).astype("<u8")
        cols["log"] = log_ns
        cols["pub"] = log_ns
        offsets = base + np.arange(n, dtype=np.uint64) * np.uint64(rows_dtype.itemsize)
        return rows.view(np.uint8).data, log_ns, offsets

    def metadata(self, name: str, values: Mapping[str, Any]) -> None:
        """A metadata record; values that are not strings are stored as JSON."""
        body = _str(name) + _map({k: v if isinstance(v, str) else json.dumps(v)
                                  for k, v in values.items()})
        rec = _record(OP_METADATA, body)

        def write() -> None:
            offset = self._pos
            self._write(rec)
            self._metadata_indexes.append(_record(OP_METADATA_INDEX, _U64.pack(offset)
                                                  + _U64.pack(len(rec)) + _str(name)))

        self._close_chunk()
        self._submit(write)

    def attach(self, name: str, media_type: str, data: bytes, log_time_ns: int = 0) -> None:
        """An attachment (EDS, controller file, ...)."""
        head = (_U64.pack(log_time_ns) + _U64.pack(0) + _str(name) + _str(media_type)
                + _U64.pack(len(data)))
        crc = zlib.crc32(data, zlib.crc32(head))
        rec = _record(OP_ATTACHMENT, head + data + _U32.pack(crc))

        def write() -> None:
            offset = self._pos
            self._write(rec)
            self._attachment_indexes.append(_record(
                OP_ATTACHMENT_INDEX, _U64.pack(offset) + _U64.pack(len(rec))
                + _U64.pack(log_time_ns) + _U64.pack(0) + _U64.pack(len(data)) + _str(name)
                + _str(media_type)))

        self._close_chunk()
        self._submit(write)

    def flush(self, wait: bool = True) -> None:
        """Close the open chunk and hand everything to the OS (survives SIGKILL).

        ``wait=False`` queues the flush behind the chunks the writer thread still
        builds and returns at once (the recorder's periodic flush: its loop keeps
        receiving meanwhile); the queue is short (a few jobs), so what has not
        reached the OS yet is bounded too.
        """
        self._close_chunk()
        self._submit(self._file.flush)
        if wait:
            self._jobs.join()
        self._check()

    def finish(self) -> None:
        """Write the summary (statistics, indexes) and close the file."""
        self._close_chunk()
        self._stop_thread()
        self._check()
        try:
            self._write(_record(OP_DATA_END, _U32.pack(self._data_crc)), crc=False)
            summary_start = self._pos
            groups: list[tuple[int, list[bytes]]] = [
                (OP_SCHEMA, self._schema_records), (OP_CHANNEL, self._channel_records),
                (OP_STATISTICS, [self._statistics()]), (OP_CHUNK_INDEX, self._chunk_indexes),
                (OP_ATTACHMENT_INDEX, self._attachment_indexes),
                (OP_METADATA_INDEX, self._metadata_indexes)]
            summary = bytearray()
            offsets = bytearray()
            for op, recs in groups:
                if not recs:
                    continue
                start = summary_start + len(summary)
                body = b"".join(recs)
                summary += body
                offsets += _record(OP_SUMMARY_OFFSET, bytes([op]) + _U64.pack(start)
                                   + _U64.pack(len(body)))
            offset_start = summary_start + len(summary)
            summary += offsets
            # The summary CRC covers the summary, the offsets and the footer up to the CRC.
            footer_head = _OPLEN.pack(OP_FOOTER, 20) + _U64.pack(summary_start) + \
                _U64.pack(offset_start)
            crc = zlib.crc32(footer_head, zlib.crc32(bytes(summary)))
            self._write(bytes(summary) + footer_head + _U32.pack(crc) + MAGIC, crc=False)
            self._file.close()
        except OSError as err:
            raise self._guard(str(err)) from err

    def abandon(self) -> None:
        """Close the file without a summary (after a write error)."""
        self._stop_thread(5.0)
        with contextlib.suppress(OSError):  # the error that brought us here was reported
            self._file.close()

    # -- internals -----------------------------------------------------------------------
    def _statistics(self) -> bytes:
        counts = b"".join(_U16.pack(c) + _U64.pack(n) for c, n in sorted(self._counts.items()))
        return _record(OP_STATISTICS, _U64.pack(sum(self._counts.values()))
                       + _U16.pack(len(self._schemas)) + _U32.pack(len(self._channels))
                       + _U32.pack(len(self._attachment_indexes))
                       + _U32.pack(len(self._metadata_indexes))
                       + _U32.pack(len(self._chunk_indexes))
                       + _U64.pack(self._start or 0) + _U64.pack(self._end)
                       + _U32.pack(len(counts)) + counts)

    def _close_chunk(self) -> None:
        if not self._pending:
            return
        pending = self._pending
        self._new_chunk()
        if self._pool is None:
            self._submit(partial(self._write_built, partial(self._build_chunk, pending)))
            return
        # Built and compressed in the pool, written by the writer thread in the order the
        # chunks were closed (its queue is that order); both queues are bounded.
        self._check()
        future = self._pool.submit(self._build_chunk, pending)
        self._submit(partial(self._write_built, future.result))

    def _build_chunk(self, pending: dict[int, list[tuple[int, int, bytes | memoryview]]]
                     ) -> _Chunk:
        """Message records, compression, CRC and message indexes of one chunk: everything
        that does not depend on where the chunk lands in the file (a pool thread)."""
        parts: list[memoryview] = []
        index: list[tuple[int, np.ndarray, np.ndarray]] = []
        base = 0
        for cid, batches in sorted(pending.items()):
            blob, log_ns, offsets = self._messages(cid, batches, base)
            parts.append(blob)
            index.append((cid, log_ns, offsets))
            base += len(blob)
        records: bytes | memoryview = parts[0] if len(parts) == 1 else b"".join(parts)
        start = min(int(x[1].min()) for x in index)
        end = max(int(x[1].max()) for x in index)
        compressed = self._compress(records) if self._compress is not None else records
        body = (_U64.pack(start) + _U64.pack(end) + _U64.pack(len(records))
                + _U32.pack(zlib.crc32(records)) + _str(self._compression)
                + _U64.pack(len(compressed)))
        indexes: list[tuple[int, bytes]] = []
        for cid, times, offs in index:
            if len(times) > 1 and bool(np.any(times[1:] < times[:-1])):
                order = np.argsort(times, kind="stable")
                times, offs = times[order], offs[order]
            pairs = np.empty((len(times), 2), dtype="<u8")
            pairs[:, 0] = times
            pairs[:, 1] = offs
            entries = pairs.tobytes()
            indexes.append((cid, _record(OP_MESSAGE_INDEX, _U16.pack(cid)
                                         + _U32.pack(len(entries)) + entries)))
        return _Chunk(start, end, len(records), body, compressed, indexes)

    def _write_built(self, build: Callable[[], _Chunk]) -> None:
        """Write one built chunk, its message indexes and its chunk index (writer thread)."""
        chunk = build()
        chunk_offset = self._pos
        self._write(_OPLEN.pack(OP_CHUNK, len(chunk.body) + len(chunk.compressed)) + chunk.body)
        self._write(chunk.compressed)
        chunk_length = self._pos - chunk_offset
        index_offsets: list[tuple[int, int]] = []
        index_start = self._pos
        for cid, rec in chunk.indexes:
            index_offsets.append((cid, self._pos))
            self._write(rec)
        index_length = self._pos - index_start
        offsets_map = b"".join(_U16.pack(c) + _U64.pack(o) for c, o in index_offsets)
        self._chunk_indexes.append(_record(
            OP_CHUNK_INDEX, _U64.pack(chunk.start) + _U64.pack(chunk.end)
            + _U64.pack(chunk_offset) + _U64.pack(chunk_length) + _U32.pack(len(offsets_map))
            + offsets_map + _U64.pack(index_length) + _str(self._compression)
            + _U64.pack(len(chunk.compressed)) + _U64.pack(chunk.size)))
        self._start = chunk.start if self._start is None else min(self._start, chunk.start)
        self._end = max(self._end, chunk.end)


@dataclass(frozen=True)
class _Chunk:
    """A chunk built and compressed, not yet placed in the file."""

    start: int
    end: int
    size: int
    body: bytes
    compressed: bytes | memoryview
    indexes: list[tuple[int, bytes]]
