"""The live view publishes the simulated time (the ``time`` capability), never
going backwards, so Foxglove's plots of a live run have the run's time axis."""

from __future__ import annotations

import asyncio
import json
import struct

import numpy as np
import websockets

from bench.telemetry.encoding import BUS_LOAD_SCHEMA, StreamSchema, encode_records
from bench.telemetry.live import OP_MESSAGE_DATA, OP_TIME, TIME_STEP_NS, LiveView

DRIVE = StreamSchema.build("hilbench_msgs/msg/Probe", ())


def _batch(schema: StreamSchema, first: int, n: int, ts: float) -> bytes:
    t = (np.arange(first, first + n) * ts).tolist()
    cols = {name: np.zeros(n) for name in schema.dtype.names if name not in ("seq", "t")}
    return encode_records(schema, first, t, cols)


async def _watch(port: int, topics: set[str], want: int) -> tuple[dict, list[tuple]]:
    """Subscribe to ``topics``; ``(op, sub, stamp)`` of each binary frame until ``want``
    messages came."""
    async with websockets.connect(f"ws://127.0.0.1:{port}",
                                  subprotocols=["foxglove.sdk.v1"]) as ws:
        info = json.loads(await ws.recv())
        assert info["op"] == "serverInfo"
        ids: dict[int, str] = {}
        while len(ids) < len(topics):
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if msg["op"] == "advertise":
                ids.update({c["id"]: c["topic"] for c in msg["channels"]
                            if c["topic"] in topics})
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": 100 + cid, "channelId": cid} for cid in ids]}))
        frames: list[tuple] = []
        while sum(f[0] == OP_MESSAGE_DATA for f in frames) < want:
            frame = await asyncio.wait_for(ws.recv(), 10)
            assert isinstance(frame, bytes)
            if frame[0] == OP_TIME:
                frames.append((OP_TIME, None, struct.unpack_from("<Q", frame, 1)[0]))
            elif frame[0] == OP_MESSAGE_DATA:
                frames.append((OP_MESSAGE_DATA, *struct.unpack_from("<IQ", frame, 1)))
        return info, frames


def test_the_app_clock_follows_the_simulated_time_and_never_goes_back() -> None:
    view = LiveView(port=0)
    ts, n, batches = 250e-6, 64, 6
    a, b = "hilbench/x/drive1/state", "hilbench/x/bus/load"
    try:
        # Advertise both channels, then feed them the way the recorder does: one
        # stream's batch, then the other's for the same cycles (it lags a batch).
        view.offer(a, BUS_LOAD_SCHEMA, _batch(BUS_LOAD_SCHEMA, 0, 1, ts), 1)
        view.offer(b, BUS_LOAD_SCHEMA, _batch(BUS_LOAD_SCHEMA, 0, 1, ts), 1)

        async def run() -> tuple[dict, list[tuple]]:
            watcher = asyncio.ensure_future(_watch(view.port, {a, b}, 2 * n * batches))
            while not any(c.subs for c in list(view._clients)):
                await asyncio.sleep(0.02)
            for k in range(batches):
                for key in (a, b):
                    view.offer(key, BUS_LOAD_SCHEMA, _batch(BUS_LOAD_SCHEMA, k * n, n, ts), n)
            return await watcher

        info, frames = asyncio.run(asyncio.wait_for(run(), 30))
    finally:
        view.close()
    assert "time" in info["capabilities"]
    assert frames[0][0] == OP_TIME  # the app's clock is set before the first message
    clocks = [f[2] for f in frames if f[0] == OP_TIME]
    assert clocks == sorted(set(clocks))  # strictly forward: no seek in the app
    lead_lag: list[int] = []
    clock = -1
    for op, sub, stamp in frames:
        if op == OP_TIME:
            clock = stamp
            continue
        # What the app stamps the message with is the last time sent.
        assert stamp - TIME_STEP_NS < clock  # never more than a step behind
        if sub == 101:  # the leading stream: within a step of its own time
            lead_lag.append(stamp - clock)
        else:  # the lagging one: at most a batch late
            assert clock - stamp <= n * ts * 1e9
    assert lead_lag and max(lead_lag) < TIME_STEP_NS and min(lead_lag) >= 0
    # Far fewer time ops than messages, but a clock for every millisecond of the run.
    assert len(clocks) >= n * batches * ts * 1e9 / TIME_STEP_NS - 1
    assert len(clocks) < len(frames) / 2
