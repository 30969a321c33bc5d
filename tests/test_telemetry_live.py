"""The live view (nnctl hil --live): a real WebSocket client reads a record from the
foxglove-sdk server of :class:`firmware_py.telemetry_live.LiveSink`."""
from __future__ import annotations

import asyncio
import json
import struct

import numpy as np
import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")

from firmware_py.errors import ConfigError  # noqa: E402
from firmware_py.telemetry import columns  # noqa: E402
from firmware_py.telemetry_live import LiveSink  # noqa: E402

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


async def _read_one(url: str, sink: LiveSink, row: np.ndarray, topic: str = "/telemetry"):
    """Connect, wait for the channel's advertisement, subscribe, then have the sink write
    ``row`` until a message arrives; returns (advertised channel, timestamp, decoded message)."""
    async with websockets.connect(url, subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
        channel = None
        while channel is None:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if msg.get("op") == "advertise":
                channel = next((c for c in msg["channels"] if c["topic"] == topic), None)
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))
        for _ in range(200):              # the subscription lands asynchronously: keep writing
            sink.write(row)
            try:
                data = await asyncio.wait_for(ws.recv(), 0.05)
            except asyncio.TimeoutError:
                continue
            if isinstance(data, bytes) and data[0] == 0x01:
                sub, ts = struct.unpack_from("<IQ", data, 1)
                assert sub == 7
                return channel, ts, json.loads(data[13:])
        raise AssertionError("no message data from the live server")


def test_a_websocket_client_reads_a_record():
    cols = columns(2)
    row = np.arange(len(cols), dtype=float)[None, :].copy()
    row[0, 0] = 1.25                                  # t
    row[0, cols.index("q_2")] = -0.5
    sink = LiveSink(cols, port=0, epoch_ns=10**18)
    try:
        assert sink.port > 0 and sink.url == f"ws://127.0.0.1:{sink.port}"
        channel, ts, msg = asyncio.run(_read_one(sink.url, sink, row))
    finally:
        sink.close()
    assert channel["encoding"] == "json"
    assert json.loads(channel["schema"])["properties"]["q"]["description"] == "rad"
    assert channel["metadata"]["unit.q"] == "rad" and channel["metadata"]["unit.tau"] == "N m"
    assert msg["t"] == 1.25 and msg["q"][1] == -0.5 and len(msg["nn"]) == 2
    assert msg["cycle"] == int(row[0, 1])
    assert ts == 10**18 + 1_250_000_000               # log time = epoch + t


def test_live_view_only_on_loopback():
    with pytest.raises(ConfigError) as e:
        LiveSink(columns(0), port=0, host="0.0.0.0")
    assert e.value.field == "live host"
