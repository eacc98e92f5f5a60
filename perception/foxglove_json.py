"""Decoding JSON-encoded ``foxglove.PointCloud`` MCAP messages (message encoding ``json``, schema ``jsonschema``).

Foxglove's JSON encoding of a point cloud is the protobuf message's fields as a JSON object, with the time as
``{"sec", "nsec"}`` and the packed ``data`` bytes in base64. Each message is turned into the
``foxglove_schemas_protobuf`` ``PointCloud`` so the protobuf path (``pointfields.decode_foxglove_pointcloud``) unpacks
both encodings the same way. The factory has the ``decoder_for`` interface of the mcap support packages' factories.
"""

from __future__ import annotations

import base64
import binascii
import json
from collections.abc import Callable
from typing import Any

from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

SCHEMA_NAME = "foxglove.PointCloud"
MESSAGE_ENCODING = "json"


class FoxgloveJsonDecoderFactory:
    """Decoders for JSON ``foxglove.PointCloud`` channels; ``None`` for any other channel."""

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable[[bytes], PointCloud] | None:
        if message_encoding != MESSAGE_ENCODING or schema is None or schema.name != SCHEMA_NAME:
            return None
        return decode_json_pointcloud


def decode_json_pointcloud(data: bytes) -> PointCloud:
    """One JSON ``foxglove.PointCloud`` as the protobuf message. Raises ``ValueError`` on a malformed message
    (not JSON, a field of the wrong type, ``data`` not base64)."""
    try:
        obj = json.loads(data)
        if not isinstance(obj, dict):
            raise ValueError("a foxglove.PointCloud JSON message must be an object")
        message = PointCloud(frame_id=str(obj.get("frame_id", "")), point_stride=int(obj["point_stride"]))
        stamp = obj.get("timestamp") or {}
        message.timestamp.seconds = int(stamp.get("sec", 0))
        message.timestamp.nanos = int(stamp.get("nsec", 0))
        if (pose := obj.get("pose")) is not None:
            for part in ("position", "orientation"):
                for axis, value in (pose.get(part) or {}).items():
                    setattr(getattr(message.pose, part), axis, float(value))
        for field in obj.get("fields", []):
            message.fields.add(name=str(field["name"]), offset=int(field["offset"]), type=int(field["type"]))
        message.data = base64.b64decode(obj.get("data", ""), validate=True)
    except (KeyError, TypeError, AttributeError, binascii.Error, json.JSONDecodeError) as exc:
        raise ValueError(f"not a JSON foxglove.PointCloud: {exc}") from exc
    return message
