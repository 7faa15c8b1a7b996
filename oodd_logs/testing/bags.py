"""Tiny ROS 1 and ROS 2 bags written with rosbags' own writers, for tests and examples.

:func:`write_bag` turns the robot messages of :func:`oodd_logs.testing.foreign.odometry` into a
``/state`` topic (``std_msgs/Float64MultiArray``, ``data = [x, v]``) and a ``/cmd_vel`` topic
(``geometry_msgs/Twist``), each message at its log time on the bag's clock, and optionally a
``/perturbed`` ground-truth topic (``std_msgs/Bool``, 10 Hz).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

__all__ = ["write_bag", "STATE_SPEC"]

#: The log-spec options that read a bag written by :func:`write_bag`.
STATE_SPEC = ["--state", "/state:data", "--action", "/cmd_vel:linear.x"]


def write_bag(path: str | os.PathLike[str], messages: Iterable[tuple[str, int, dict]], *, ros: int = 2,
              storage: str = "sqlite3", truth_from_ns: int | None = None) -> str:
    """Write ``messages`` (``(topic, log_time_ns, dict)`` as :func:`~oodd_logs.testing.foreign.odometry`
    gives) as a ROS 1 ``.bag`` (``ros=1``) or a ROS 2 bag folder (``ros=2``, ``sqlite3`` or ``mcap``
    storage); returns the path. ``truth_from_ns``: also write ``/perturbed``, true from that log time on."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
    # rosbags names types ROS 2 style (pkg/msg/Name) in every store, ROS 1 ones included
    array_t, twist_t, bool_t = "std_msgs/msg/Float64MultiArray", "geometry_msgs/msg/Twist", "std_msgs/msg/Bool"
    Array, Layout, Twist, Vector3, Bool = (store.types[array_t], store.types["std_msgs/msg/MultiArrayLayout"],
                                           store.types[twist_t], store.types["geometry_msgs/msg/Vector3"], store.types[bool_t])
    messages = list(messages)

    def encode(topic: str, msg: dict) -> tuple[str, bytes]:
        if topic == "/perturbed":
            obj, typ = Bool(data=bool(msg["data"])), bool_t
        elif topic == "/odom":
            data = np.array([msg["pose"]["pose"]["position"]["x"], msg["twist"]["twist"]["linear"]["x"]], dtype=np.float64)
            obj, typ = Array(layout=Layout(dim=[], data_offset=0), data=data), array_t
        else:
            lin, ang = msg["linear"], msg["angular"]
            obj, typ = Twist(linear=Vector3(**lin), angular=Vector3(**ang)), twist_t
        raw = store.serialize_ros1(obj, typ) if ros == 1 else store.serialize_cdr(obj, typ)
        return typ, bytes(raw)

    names = {"/odom": ("/state", array_t), "/cmd_vel": ("/cmd_vel", twist_t)}
    if truth_from_ns is not None:
        names["/perturbed"] = ("/perturbed", bool_t)
        messages += [("/perturbed", t, {"data": t >= truth_from_ns}) for topic, t, _m in messages if topic == "/cmd_vel"]
    if ros == 1:
        from rosbags.rosbag1 import Writer

        writer = Writer(Path(path))
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(Path(path), version=9, storage_plugin=plugin)
    with writer:
        conns = {}
        for topic, (name, typ) in names.items():
            conns[topic] = writer.add_connection(name, typ, typestore=store)
        for topic, t, msg in sorted(messages, key=lambda m: m[1]):
            _typ, raw = encode(topic, msg)
            writer.write(conns[topic], int(t), raw)
    return os.fspath(path)
