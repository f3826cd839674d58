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
