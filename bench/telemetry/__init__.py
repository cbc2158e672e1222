"""Telemetry over Zenoh: publishers in the drive and the controller, a recorder to MCAP.

::

    drive emulator ──┐  hilbench/<run>/drive<id>/state
                     │                                    ┌──> hilbench record ──> FILE.mcap
    controller ──────┼─ hilbench/<run>/controller/state ──┤
                     │  hilbench/<run>/bus/frames, load   └──> Foxglove, other subscribers
                     └─ hilbench/<run>/<source>/config

* :mod:`.config` -- Zenoh session set-up: peer mode, multicast scouting off,
  explicit endpoints (loopback by default), ``--connect`` / ``--listen``.
* :mod:`.encoding` -- samples as CDR records with ros2msg schemas, batched
  with sequence numbers on the wire; the same records go into the file.
* :mod:`.publisher` -- taps on the processes' records, one publisher thread,
  the QoS choices.
* :mod:`.sources` -- the streams of the drive, the controller and the bus.
* :mod:`.recorder` -- the recorder process: gap counting, chunked MCAP with a
  flush interval.

Errors: :class:`~bench.telemetry.config.TelemetryError` (session set-up) and
:class:`bench.recording.RecordingError` (the file), both under
:class:`protocols.errors.HilBenchError`.
"""

from bench.telemetry.config import (
    PublishOptions,
    TelemetryConfig,
    TelemetryError,
    local_endpoint,
)

__all__ = ["PublishOptions", "TelemetryConfig", "TelemetryError", "local_endpoint"]
