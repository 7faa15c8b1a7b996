"""Reading speed of foreign logs: JSON, protobuf and ROS 2 (CDR) through ``oodd_logs.io.foreign``.

Writes one synthetic robot log per encoding (``/odom`` at 50 Hz with 6 numeric fields read out of
13, ``/cmd_vel`` at 10 Hz with 1 read), then times, median of several repeats:
(a) mcap's own reader touching every message, and (b) that plus decoding every payload with the
encoding's decoder (the least any reader must do), against (c) ``ForeignLog`` decoding, extracting
the fields and cutting aligned episodes. Reports messages/s.

    python -m benchmarks.speed.sources_speed --seconds 600 --repeats 3 --out "$WORK/sources_speed.md"

``--smoke`` reads a log of a few seconds once.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

from benchmarks.common import command_line, emit
from oodd_logs.io.decode import make_decoder
from oodd_logs.io.foreign import ForeignLog
from oodd_logs.io.logspec import LogSpec
from oodd_logs.testing.foreign import TWIST_MSGDEF, odometry, protobuf_classes, write_json_log

ODOM_MSGDEF = """geometry_msgs/Point position
geometry_msgs/Point velocity
float64[] covariance
int32 status
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
"""


def write_all(folder: str, seconds: float) -> dict[str, tuple[str, LogSpec, int]]:
    msgs = odometry(seconds, seed=0)
    out = {}
    path = os.path.join(folder, "json.mcap")
    write_json_log(path, msgs)
    out["json"] = (path, LogSpec(state=("/odom:pose.pose.position.x", "/odom:twist.twist.linear.x"),
                                 action=("/cmd_vel:linear.x",)), len(msgs))

    from mcap_protobuf.writer import Writer as PbWriter
    from mcap_ros2.writer import Writer as Ros2Writer

    _V, Odom = protobuf_classes()
    path = os.path.join(folder, "protobuf.mcap")
    with open(path, "wb") as f:
        w = PbWriter(f)
        for topic, t, m in msgs:
            o = Odom(status=1)
            if topic == "/odom":
                o.position.x, o.velocity.x = m["pose"]["pose"]["position"]["x"], m["twist"]["twist"]["linear"]["x"]
            else:
                o.position.x = m["linear"]["x"]
            o.covariance.extend([0.0] * 6)
            w.write_message(topic, o, log_time=t, publish_time=t)
        w.finish()
    out["protobuf"] = (path, LogSpec(state=("/odom:position.x", "/odom:velocity.x"), action=("/cmd_vel:position.x",)), len(msgs))

    path = os.path.join(folder, "ros2.mcap")
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        odom = w.register_msgdef("robot_msgs/Odom", ODOM_MSGDEF)
        twist = w.register_msgdef("geometry_msgs/Twist", TWIST_MSGDEF)
        for topic, t, m in msgs:
            if topic == "/odom":
                w.write_message(topic, odom, {"position": m["pose"]["pose"]["position"],
                                              "velocity": m["twist"]["twist"]["linear"], "covariance": [0.0] * 6,
                                              "status": 1}, log_time=t, publish_time=t)
            else:
                w.write_message(topic, twist, m, log_time=t, publish_time=t)
        w.finish()
    out["ros2"] = (path, LogSpec(state=("/odom:position.x", "/odom:velocity.x"), action=("/cmd_vel:linear.x",)), len(msgs))
    return out


def raw(path: str, decode: bool) -> int:
    from mcap.reader import make_reader

    decoders: dict[int, object] = {}
    n = 0
    with open(path, "rb") as f:
        for s, c, m in make_reader(f).iter_messages(log_time_order=False):
            if decode:
                d = decoders.get(c.id)
                if d is None:
                    d = decoders[c.id] = make_decoder(c.message_encoding, s, c.topic, path)
                d(m.data)
            n += 1
    return n


def ours(path: str, spec: LogSpec) -> int:
    return sum(e.num_observations for e in ForeignLog(path, spec).iter_episodes())


def timed(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0, help="log length, s (50 Hz + 10 Hz topics)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", help="write the markdown table to this file too")
    ap.add_argument("--smoke", action="store_true", help="a 5-second log, one repeat: checks the script runs")
    args = ap.parse_args()
    if args.smoke:
        args.seconds, args.repeats = 5.0, 1
    lines: list[str] = []
    with tempfile.TemporaryDirectory() as d:
        logs = write_all(d, args.seconds)
        lines.append("| encoding | messages | file MB | mcap iterate (msg/s) | + decode (msg/s) | ForeignLog episodes (msg/s) | steps |")
        lines.append("|---|---:|---:|---:|---:|---:|---:|")
        for name, (path, spec, n) in logs.items():
            t_raw = timed(lambda p=path: raw(p, False), args.repeats)
            t_dec = timed(lambda p=path: raw(p, True), args.repeats)
            steps = ours(path, spec)
            t_ours = timed(lambda p=path, s=spec: ours(p, s), args.repeats)
            mb = os.path.getsize(path) / 1e6
            lines.append(f"| {name} | {n} | {mb:.1f} | {n / t_raw:,.0f} | {n / t_dec:,.0f} | {n / t_ours:,.0f} | {steps} |")
    lines += ["", f"Median of {args.repeats} repeats. Command: `{command_line('benchmarks.speed.sources_speed')}`"]
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
