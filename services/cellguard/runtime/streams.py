"""The bus graph in one place: stream names, key expressions, message types, encodings.

Key expressions are ``cellguard/@v1/<cell>/<robot>/<stream>``. Each stream has exactly one
message type; its Zenoh encoding is ``application/protobuf;cellguard.v1.<Type>`` and the MCAP
schema name is ``cellguard.v1.<Type>``.
"""

from __future__ import annotations

from cellguard.v1 import messages_pb2 as pb

KEY_PREFIX = "cellguard/@v1"
ENCODING_PREFIX = "application/protobuf;"

# stream name -> message class. A stream ending in "/" is a family (stream + "<service>").
STREAM_TYPES = {
    "human": pb.HumanPose,
    "joints/raw": pb.JointSample,
    "controller_status": pb.ControllerStatus,
    "robot_state": pb.RobotState,
    "separation": pb.Separation,
    "speed_cmd": pb.SpeedCommand,
    "actuation": pb.Actuation,
    "health/": pb.Health,
    "config/": pb.ServiceConfig,
    "governor/reset": pb.ResetReply,   # queryable: an operator reset of a latched fault (cellguard reset)
}

# Which service publishes which stream (the graph test checks subscribers against this).
PUBLISHERS = {
    "human": "mocap",
    "joints/raw": "abb-gateway",
    "controller_status": "abb-gateway",
    "robot_state": "joints",
    "separation": "distance",
    "speed_cmd": "governor",
    "actuation": "abb-gateway",
}


class UnknownStream(KeyError):
    """A stream name that is not in STREAM_TYPES."""

    def __init__(self, stream: str):
        super().__init__(f"unknown stream {stream!r}; valid streams: {sorted(STREAM_TYPES)}")
        self.stream = stream


def message_type(stream: str):
    """The protobuf message class of a stream (families like ``health/mocap`` included)."""
    if stream in STREAM_TYPES:
        return STREAM_TYPES[stream]
    for name, cls in STREAM_TYPES.items():
        if name.endswith("/") and stream.startswith(name) and len(stream) > len(name):
            return cls
    raise UnknownStream(stream)


def full_name(cls) -> str:
    """Versioned type name, e.g. ``cellguard.v1.Separation``."""
    return cls.DESCRIPTOR.full_name


def encoding_for(cls) -> str:
    return ENCODING_PREFIX + full_name(cls)


def key(cell: str, robot: str, stream: str) -> str:
    """Key expression of a stream of one robot of one cell."""
    message_type(stream)
    return f"{KEY_PREFIX}/{cell}/{robot}/{stream}"


def split_key(key_expr: str) -> tuple[str, str, str]:
    """(cell, robot, stream) of a key expression; raises ValueError if it is not ours."""
    prefix = KEY_PREFIX + "/"
    if not key_expr.startswith(prefix):
        raise ValueError(f"key {key_expr!r} is not under {KEY_PREFIX}")
    parts = key_expr[len(prefix):].split("/", 2)
    if len(parts) != 3:
        raise ValueError(f"key {key_expr!r} has no <cell>/<robot>/<stream>")
    return parts[0], parts[1], parts[2]
