"""Logs that other tools could have written (plain-mcap JSON, protobuf, ROS 2 definitions), for the
sources tests and the foreign-log benchmarks; built with the plain mcap writer, not oodd-logs' own."""

from __future__ import annotations

import json
from collections.abc import Iterable

import numpy as np

#: a plausible wall-clock start (2025-11-14), far from oodd-logs' own default start
T0 = 1_763_100_000_000_000_000
MS = 1_000_000


def write_json_log(path, messages: Iterable[tuple[str, int, object]], *, schema: bool = True, chunk_size: int = 1 << 20,
                   encodings: dict[str, str] | None = None) -> None:
    """Write ``(topic, log_time_ns, message)`` tuples with the plain mcap writer, in the given order.

    JSON messages get a ``jsonschema`` schema when ``schema`` (as Foxglove's tools write them) or
    none at all. ``encodings`` gives some topics another message encoding (their message is
    then written as raw bytes).
    """
    from mcap.writer import Writer

    encodings = encodings or {}
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        w.start(profile="", library="some-robot-logger 2.1")
        channels: dict[str, int] = {}
        for seq, (topic, t, msg) in enumerate(messages):
            if topic not in channels:
                enc = encodings.get(topic, "json")
                sid = 0
                if schema and enc == "json":
                    sid = w.register_schema(name=f"robot.{topic.strip('/')}", encoding="jsonschema",
                                            data=b'{"type":"object"}')
                elif enc != "json":
                    sid = w.register_schema(name="robot.Blob", encoding="", data=b"")
                channels[topic] = w.register_channel(topic=topic, message_encoding=enc, schema_id=sid)
            data = msg if isinstance(msg, bytes) else json.dumps(msg).encode()
            w.add_message(channel_id=channels[topic], log_time=int(t), data=data, publish_time=int(t), sequence=seq)
        w.finish()


def protobuf_classes():
    """``(Vector3, Odom)`` protobuf classes built from a descriptor (no generated code needed).

    ``Odom`` has ``position`` (Vector3), ``velocity`` (Vector3), ``covariance`` (repeated double)
    and ``status`` (int32).
    """
    from google.protobuf import descriptor_pb2, descriptor_pool
    from google.protobuf.message_factory import GetMessageClass

    F = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(name="robot/odom.proto", package="robot", syntax="proto3")
    v = fdp.message_type.add(name="Vector3")
    for i, n in enumerate("xyz"):
        v.field.add(name=n, number=i + 1, type=F.TYPE_DOUBLE, label=F.LABEL_OPTIONAL)
    o = fdp.message_type.add(name="Odom")
    o.field.add(name="position", number=1, type=F.TYPE_MESSAGE, type_name=".robot.Vector3", label=F.LABEL_OPTIONAL)
    o.field.add(name="velocity", number=2, type=F.TYPE_MESSAGE, type_name=".robot.Vector3", label=F.LABEL_OPTIONAL)
    o.field.add(name="covariance", number=3, type=F.TYPE_DOUBLE, label=F.LABEL_REPEATED)
    o.field.add(name="status", number=4, type=F.TYPE_INT32, label=F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return (GetMessageClass(pool.FindMessageTypeByName("robot.Vector3")),
            GetMessageClass(pool.FindMessageTypeByName("robot.Odom")))


TWIST_MSGDEF = """geometry_msgs/Vector3 linear
geometry_msgs/Vector3 angular
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""


def odometry(seconds: float, *, seed: int, change_at: float | None = None, start_ns: int = T0,
             gaps: Iterable[tuple[float, float]] = ()) -> list[tuple[str, int, dict]]:
    """A robot's ``/odom`` (50 Hz) and ``/cmd_vel`` (10 Hz), as nav_msgs/geometry_msgs-shaped JSON.

    The position follows a damped oscillator driven by the commanded velocity,
    ``x'' = -w^2 x - 2 zeta w x' + w^2 u``, with ``w = 2 pi 0.5`` rad/s; after ``change_at`` seconds
    it stiffens to ``w = 2 pi 1.2`` (the "injected change"). The command is a new random level
    every second, published at 10 Hz. ``gaps``: ``(from_s, to_s)`` spans where nothing is logged.
    """
    rng = np.random.default_rng(seed)
    dt = 0.02
    x, v, u = 0.0, 0.0, 0.0
    out: list[tuple[str, int, dict]] = []
    gaps = list(gaps)
    for k in range(int(round(seconds / dt))):
        t = k * dt
        if k % 50 == 0:
            u = float(rng.uniform(-1.0, 1.0))
        w = 2 * np.pi * (1.2 if change_at is not None and t >= change_at else 0.5)
        acc = -w * w * x - 2 * 0.15 * w * v + w * w * u
        v += dt * acc
        x += dt * v
        if any(a <= t < b for a, b in gaps):
            continue
        ns = start_ns + int(round(t * 1e9))
        out.append(("/odom", ns, {
            "header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "odom"},
            "pose": {"pose": {"position": {"x": x + float(rng.normal(0, 1e-3)), "y": 0.0, "z": 0.0}},
                     "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": {"x": v + float(rng.normal(0, 1e-3)), "y": 0.0, "z": 0.0}}},
        }))
        if k % 5 == 2:  # 10 Hz, 40 ms out of phase with /odom
            out.append(("/cmd_vel", ns, {"linear": {"x": u, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}}))
    return out
