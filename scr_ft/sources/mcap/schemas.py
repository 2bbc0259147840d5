"""Which MCAP channels hold images, and the decoders for their messages (ROS 2 CDR, protobuf, JSON)."""

from __future__ import annotations

import json
from typing import Any

from ...errors import ClipError

# (schema encoding, message encoding, schema name) -> "compressed" | "raw"
IMAGE_SCHEMAS = {
    ("ros2msg", "cdr", "sensor_msgs/msg/CompressedImage"): "compressed",
    ("ros2msg", "cdr", "sensor_msgs/msg/Image"): "raw",
    ("protobuf", "protobuf", "foxglove.CompressedImage"): "compressed",
    ("protobuf", "protobuf", "foxglove.RawImage"): "raw",
    ("jsonschema", "json", "foxglove.CompressedImage"): "compressed",
    ("jsonschema", "json", "foxglove.RawImage"): "raw",
}
SUPPORTED = "sensor_msgs/msg/CompressedImage, sensor_msgs/msg/Image (CDR); foxglove.CompressedImage, foxglove.RawImage (protobuf or JSON)"


# The standard ROS 2 definitions (concatenated with their dependencies, as rosbag2 writes them),
# for recorders that leave a schema record's text empty.
_ROS2_TIME = "builtin_interfaces/Time stamp\nstring frame_id\n" + "=" * 80 + \
    "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_ROS2_HEADER = "=" * 80 + "\nMSG: std_msgs/Header\n" + _ROS2_TIME
ROS2_BUILTIN_DEFINITIONS = {
    "sensor_msgs/msg/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n" + _ROS2_HEADER,
    "sensor_msgs/msg/Image": "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
                             "uint8 is_bigendian\nuint32 step\nuint8[] data\n" + _ROS2_HEADER,
    "std_msgs/msg/String": "string data\n",
}


def with_builtin_definition(schema, channel):
    """The schema, or for a ROS 2 schema with an empty definition, one holding the built-in text."""
    if schema is None or schema.encoding != "ros2msg" or schema.data.strip():
        return schema
    name = schema_key(schema, channel)[2]
    if name not in ROS2_BUILTIN_DEFINITIONS:
        raise ClipError("unsupported_encoding", f"schema {schema.name!r} has an empty definition and is not one of "
                                                f"the built-in ROS 2 types ({', '.join(ROS2_BUILTIN_DEFINITIONS)})")
    from mcap.records import Schema

    return Schema(id=schema.id, name=name, encoding=schema.encoding, data=ROS2_BUILTIN_DEFINITIONS[name].encode())


def require_mcap() -> None:
    try:
        import mcap.reader  # noqa: F401
        import mcap_protobuf.decoder  # noqa: F401
        import mcap_ros2.decoder  # noqa: F401
    except ImportError as e:
        raise ImportError(
            f"the mcap source needs the MCAP readers ({e.name} is missing): pip install 'scr-ft[mcap]'"
        ) from e


def schema_key(schema, channel) -> tuple[str, str, str]:
    if schema is None:
        return ("", channel.message_encoding, "")
    name = schema.name
    if schema.encoding == "ros2msg" and "/msg/" not in name and name.count("/") == 1:
        name = name.replace("/", "/msg/")  # sensor_msgs/Image is the same type
    encoding = schema.encoding or ("jsonschema" if channel.message_encoding == "json" else "")
    return (encoding, channel.message_encoding, name)


def describe(key: tuple[str, str, str]) -> str:
    return f"{key[2] or '<no schema>'} ({key[0] or '-'}/{key[1]})"


class Decoders:
    """Message decoders for one file (schema ids are per file)."""

    def __init__(self):
        from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
        from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

        self._factories = (Ros2Decoders(), ProtobufDecoders())
        self._cache: dict[int, Any] = {}

    def decode(self, schema, channel, data: bytes) -> Any:
        if channel.message_encoding == "json":
            return json.loads(data)
        fn = self._cache.get(channel.id)
        if fn is None:
            schema = with_builtin_definition(schema, channel)
            for factory in self._factories:
                try:
                    fn = factory.decoder_for(channel.message_encoding, schema)
                except Exception as e:  # a definition the decoder cannot parse: say so, not a traceback
                    raise ClipError("unsupported_encoding", f"schema {describe(schema_key(schema, channel))}: "
                                                            f"its definition does not parse ({type(e).__name__}: {e})") from e
                if fn is not None:
                    break
            if fn is None:
                raise ClipError("unsupported_encoding", f"no decoder for {describe(schema_key(schema, channel))}")
            self._cache[channel.id] = fn
        return fn(data)

