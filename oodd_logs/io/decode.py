"""Message payloads to Python values, by the channel's encoding: JSON, protobuf, ROS 2 CDR."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from oodd_logs.errors import LogFormatError, OoddError

__all__ = ["JSON", "PROTOBUF", "CDR", "SUPPORTED_ENCODINGS", "make_decoder"]

#: Message encodings oodd-logs decodes (the MCAP registry's names).
JSON = "json"
PROTOBUF = "protobuf"
CDR = "cdr"
SUPPORTED_ENCODINGS = (JSON, PROTOBUF, CDR)
_ROS2_SCHEMA = "ros2msg"


def make_decoder(message_encoding: str, schema: Any, topic: str, path: str) -> Callable[[bytes], Any]:
    """The function that turns one message's bytes into a Python value, for a channel's encoding.

    JSON gives dicts and lists; protobuf gives message objects; ROS 2 CDR gives objects whose
    attributes are the msgdef's fields. Raises :class:`LogFormatError` for an encoding (or schema
    encoding) oodd-logs cannot decode, or a schema that does not parse.
    """
    schema_enc = getattr(schema, "encoding", "") if schema is not None else ""
    schema_name = getattr(schema, "name", "") if schema is not None else ""
    if message_encoding == JSON:
        return json.loads
    if message_encoding == PROTOBUF:
        if schema is None or schema_enc != PROTOBUF:
            raise LogFormatError(f"{path}: topic {topic!r} is protobuf but its schema encoding is {schema_enc!r}, not 'protobuf'")
        try:
            from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
        except ImportError:
            raise OoddError(f"{path}: reading protobuf topics needs the mcap-protobuf-support package") from None
        try:
            decoder = ProtobufDecoders().decoder_for(PROTOBUF, _mcap_schema(schema))
        except Exception as exc:  # noqa: BLE001 - descriptor parsing raises protobuf's and mcap's errors
            raise LogFormatError(f"{path}: topic {topic!r}: protobuf schema {schema_name!r} does not load ({exc})") from None
        assert decoder is not None
        return decoder
    if message_encoding == CDR:
        if schema is None or schema_enc != _ROS2_SCHEMA:
            raise LogFormatError(
                f"{path}: topic {topic!r} is ROS 2 CDR with schema encoding {schema_enc!r}; oodd-logs reads "
                f"{_ROS2_SCHEMA!r} message definitions (not IDL)"
            )
        try:
            from mcap_ros2.decoder import DecoderFactory as Ros2Decoders
        except ImportError:
            raise OoddError(f"{path}: reading ROS 2 topics needs the mcap-ros2-support package") from None
        try:
            decoder = Ros2Decoders().decoder_for(CDR, _mcap_schema(schema))
        except Exception as exc:  # noqa: BLE001 - msgdef parsing raises several types
            raise LogFormatError(f"{path}: topic {topic!r}: ROS 2 message definition {schema_name!r} does not parse ({exc})") from None
        assert decoder is not None
        return decoder
    raise LogFormatError(
        f"{path}: topic {topic!r} has message encoding {message_encoding!r}"
        + (f" (schema {schema_name!r})" if schema_name else "")
        + f", which oodd-logs cannot decode; it reads {', '.join(SUPPORTED_ENCODINGS)} (cdr = ROS 2)"
    )


def _mcap_schema(schema: Any) -> Any:
    """``schema`` (a walked :class:`~oodd_logs.io.mcapread.SchemaRecord`) as the
    ``mcap.records.Schema`` the decoder factories take."""
    from mcap.records import Schema

    if isinstance(schema, Schema):
        return schema
    return Schema(id=schema.id, name=schema.name, encoding=schema.encoding, data=schema.data)
