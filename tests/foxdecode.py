"""Decode Foxglove messages as a client does: protobuf through the schema the channel
carries (a FileDescriptorSet), JSON as JSON. Shared by the MCAP and live-view tests."""

from __future__ import annotations

import functools
import json


@functools.lru_cache(maxsize=None)
def _message_class(name: str, data: bytes):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def decode(schema_name: str, message_encoding: str, schema_data: bytes, data: bytes):
    """A protobuf message object, or the JSON message as a dict."""
    if message_encoding == "json":
        return json.loads(data)
    assert message_encoding == "protobuf", message_encoding
    return _message_class(schema_name, bytes(schema_data)).FromString(bytes(data))


def entity(update, ident: str):
    """The entity ``ident`` of a decoded SceneUpdate, or None."""
    return next((e for e in update.entities if e.id == ident), None)


# ------------------------------------------------------------ foxglove.websocket.v1 client
#: The protocol of the spec (github.com/foxglove/ws-protocol, docs/spec.md), under the name
#: the SDK's server (0.30) accepts, ``foxglove.sdk.v1`` (the same protocol renamed: it
#: refuses the old name with HTTP 400), and its old name.
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")


async def connect(url: str, timeout: float = 30.0):
    """A ``websockets`` client connection speaking the Foxglove WebSocket protocol, retried
    until the server listens (``timeout`` s)."""
    import asyncio
    import time

    import websockets

    end = time.monotonic() + timeout
    while True:
        try:
            return await websockets.connect(url, subprotocols=list(SUBPROTOCOLS), max_size=None)
        except OSError:
            if time.monotonic() > end:
                raise
            await asyncio.sleep(0.1)


async def receive(ws, topics, on_message, timeout: float = 60.0) -> dict:
    """Subscribe to ``topics`` as the server advertises them and call
    ``on_message(topic, log_time_ns, arrival_s, decoded)`` for every message data frame
    until the server closes the connection (or ``timeout`` s); returns the
    advertised channels by topic. Binary frames: opcode 1, uint32 subscription id,
    uint64 log time (ns), payload (the protocol's "Message Data")."""
    import asyncio
    import base64
    import math
    import struct
    import time

    import websockets

    channels: dict[str, dict] = {}
    subs: dict[int, dict] = {}
    pending: list[dict] = []
    due = math.inf
    end = time.monotonic() + timeout
    try:
        while True:
            # Subscriptions go out 50 ms after their advertisement: the SDK's server
            # (0.30) may refuse one to a channel it advertised a moment before
            # ("attempted to subscribe to unknown channel").
            if pending and time.monotonic() >= due:
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": pending}))
                pending, due = [], math.inf
            wait = min(due, end) - time.monotonic()
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.001, wait))
            except asyncio.TimeoutError:
                if pending:
                    continue
                raise
            now = time.monotonic()
            if isinstance(frame, bytes):
                if frame[0] != 1:
                    continue
                sid, log_time = struct.unpack_from("<IQ", frame, 1)
                ch = subs[sid]
                on_message(ch["topic"], log_time, now, decode(
                    ch["schemaName"], ch["encoding"], ch["_schema"], frame[13:]))
                continue
            msg = json.loads(frame)
            if msg.get("op") == "advertise":
                for ch in msg["channels"]:
                    enc = ch.get("schemaEncoding") or ""
                    ch["_schema"] = (base64.b64decode(ch["schema"]) if enc == "protobuf"
                                     else ch["schema"].encode())
                    channels[ch["topic"]] = ch
                    if ch["topic"] in topics:
                        sid = len(subs) + 1
                        subs[sid] = ch
                        pending.append({"id": sid, "channelId": ch["id"]})
                        due = min(due, time.monotonic() + 0.05)
    except (websockets.ConnectionClosed, asyncio.TimeoutError):
        pass
    return channels
