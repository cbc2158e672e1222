"""The live view: a run's channels served to Foxglove while the bench runs.

``hilbench record --live`` (and ``hilbench run --live``, which passes it to its
recorder) starts a Foxglove WebSocket server (Foxglove's WebSocket protocol,
subprotocol ``foxglove.sdk.v1``, from the ``foxglove-sdk`` package) on
``127.0.0.1:8765`` by default -- reachable from this host only. Every stream
the recorder takes becomes a channel there with the same topic, schema
(``ros2msg``) and encoding (``cdr``) as in the MCAP file, so Foxglove's
*Open connection* -> *Foxglove WebSocket* -> ``ws://localhost:8765`` shows and
plots exactly what is being recorded, with the simulated time as each
message's time.

The view never slows the recording: the recorder hands whole batches to a
bounded queue, one thread of this module logs them to the server, and when
the queue is full (a slow viewer, more samples than a browser needs) batches
are left out of the view and counted (``live.dropped_batches`` in the stats);
the recording keeps them all. Only the recorder's own, checked samples are
served: what it refused never reaches the view either.
"""

from __future__ import annotations

import logging
import queue
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bench.recording import MESSAGE_ENCODING, SCHEMA_ENCODING
from bench.telemetry.encoding import CDR_LE_HEADER, StreamSchema
from protocols.errors import HilBenchError

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765


class LiveViewError(HilBenchError, OSError):
    """The live view's server could not be started (port taken, bad address)."""


@dataclass
class LiveStats:
    """What the view served."""

    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    channels: list[str] = field(default_factory=list)
    messages: int = 0
    dropped_batches: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return dict(self.__dict__)


class LiveView:
    """A Foxglove WebSocket server fed with the recorder's batches.

    Parameters
    ----------
    host, port : where to listen (port 0: any free port, see :attr:`port`)
    queue_batches : batches waiting for the server before new ones are left out

    Raises
    ------
    LiveViewError
        If the server cannot be started.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 queue_batches: int = 64) -> None:
        import foxglove

        self._fg = foxglove
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name="hilbench", host=host, port=port,
                                                 context=self._context)
        except Exception as err:  # the SDK raises its own error types
            raise LiveViewError(f"cannot serve the live view on {host}:{port}: {err}") from err
        self.stats = LiveStats(host, self._server.port)
        self._channels: dict[str, Any] = {}
        self._jobs: queue.Queue[tuple[str, StreamSchema, bytes, int] | None] = queue.Queue(
            maxsize=queue_batches)
        self._thread = threading.Thread(target=self._work, name="live-view", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return self.stats.port

    def offer(self, key: str, schema: StreamSchema, records: bytes | memoryview,
              count: int) -> None:
        """A checked batch of the stream ``key`` (recorder thread; never blocks)."""
        try:
            self._jobs.put_nowait((key, schema, bytes(records), count))
        except queue.Full:
            self.stats.dropped_batches += 1

    def _channel(self, key: str, schema: StreamSchema) -> Any:
        chan = self._channels.get(key)
        if chan is None:
            fg = self._fg
            chan = fg.Channel(key, message_encoding=MESSAGE_ENCODING,
                              schema=fg.Schema(name=schema.name, encoding=SCHEMA_ENCODING,
                                               data=schema.text().encode()),
                              context=self._context)
            self._channels[key] = chan
            self.stats.channels.append(key)
        return chan

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            key, schema, records, count = job
            try:
                chan = self._channel(key, schema)
                size = schema.record_size
                times = np.rint(np.frombuffer(records, dtype=schema.dtype, count=count)["t"]
                                * 1e9).clip(0).astype(np.int64).tolist()
                log_msg = chan.log
                for i, t in enumerate(times):
                    log_msg(CDR_LE_HEADER + records[i * size:(i + 1) * size], log_time=t)
                self.stats.messages += count
            except Exception as err:  # a viewer's trouble must not end the recording
                log.warning("live view: %s", err)

    def close(self) -> LiveStats:
        """Serve what is queued, then stop the server."""
        self._jobs.put(None)
        self._thread.join(10.0)
        self._server.stop()
        return self.stats
