"""``oodd-logs topics``: topics, encodings, counts, rates and numeric fields of any MCAP log."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from oodd_logs.cli.main import main
from oodd_logs.errors import LogFormatError
from oodd_logs.io.topics import list_topics
from oodd_logs.testing.foreign import MS, T0, TWIST_MSGDEF, odometry, protobuf_classes, write_json_log


@pytest.fixture
def robot_log(tmp_path):
    msgs = odometry(4.0, seed=0) + [("/lidar", T0 + 5 * MS, b"\xa1\x61x\x01")]
    msgs.sort(key=lambda m: m[1])
    path = tmp_path / "robot.mcap"
    write_json_log(path, msgs, encodings={"/lidar": "cbor"})
    return path


def test_lists_counts_rates_and_nested_numeric_fields(robot_log):
    listing = list_topics(robot_log)
    by = {t.topic: t for t in listing.topics}
    assert sorted(by) == ["/cmd_vel", "/lidar", "/odom"] and not listing.damaged and not listing.episode_log
    odom = by["/odom"]
    assert (odom.messages, odom.message_encoding, odom.schema_encoding) == (200, "json", "jsonschema")
    assert odom.rate_hz == pytest.approx(50.0) and by["/cmd_vel"].rate_hz == pytest.approx(10.0)
    assert odom.first_ns == T0 and odom.last_ns == T0 + 199 * 20 * MS
    fields = {f.path: f for f in odom.fields}
    assert fields["pose.pose.position.x"].kind == "number"
    assert fields["pose.covariance"].kind == "array" and fields["pose.covariance"].length == 36
    assert "header.stamp.sec" in fields and "header.frame_id" not in fields  # strings are not features
    assert "/odom:twist.twist.linear.x" in odom.spec_fields()
    assert by["/lidar"].fields == [] and "cbor" in by["/lidar"].note


def test_protobuf_and_ros2_fields_are_listed(tmp_path):
    from mcap_protobuf.writer import Writer as PbWriter
    from mcap_ros2.writer import Writer as Ros2Writer

    _V, Odom = protobuf_classes()
    with open(tmp_path / "pb.mcap", "wb") as f:
        w = PbWriter(f)
        for i in range(3):
            m = Odom(status=2)
            m.covariance.extend([1.0, 2.0])
            w.write_message("/odom", m, log_time=T0 + i * MS, publish_time=T0 + i * MS)
        w.finish()
    (pb,) = list_topics(tmp_path / "pb.mcap").topics
    assert pb.schema_name == "robot.Odom" and pb.message_encoding == "protobuf"
    assert [f.describe() for f in pb.fields] == [
        "position.x", "position.y", "position.z", "velocity.x", "velocity.y", "velocity.z", "covariance (2 values)", "status"]
    with open(tmp_path / "ros2.mcap", "wb") as f:
        w = Ros2Writer(f)
        twist = w.register_msgdef("geometry_msgs/Twist", TWIST_MSGDEF)
        w.write_message("/cmd_vel", twist, {"linear": {"x": 1.0}}, log_time=T0, publish_time=T0)
        w.finish()
    (ros,) = list_topics(tmp_path / "ros2.mcap").topics
    assert ros.message_encoding == "cdr" and ros.schema_name == "geometry_msgs/Twist"
    assert [f.path for f in ros.fields] == ["linear.x", "linear.y", "linear.z", "angular.x", "angular.y", "angular.z"]


def test_cli_json_is_one_document_and_the_table_names_spec_fields(robot_log):
    r = CliRunner().invoke(main, ["topics", str(robot_log), "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc == json.loads(json.dumps(list_topics(robot_log).to_dict()))
    odom = next(t for t in doc["topics"] if t["topic"] == "/odom")
    assert {"path": "pose.pose.position.x", "kind": "number", "length": 1, "spec": "/odom:pose.pose.position.x"} in odom["fields"]
    r = CliRunner().invoke(main, ["topics", str(robot_log)])
    assert r.exit_code == 0
    assert "/odom:pose.pose.position.x" in r.stdout and "/cmd_vel:linear.x" in r.stdout and "36 values" in r.stdout


def test_our_own_logs_and_damaged_files(tmp_path):
    from conftest import write_toy_log

    write_toy_log(tmp_path / "toy.mcap", episodes=2, steps=10)
    listing = list_topics(tmp_path / "toy.mcap")
    assert listing.episode_log
    (ep,) = listing.topics
    assert ep.topic == "/episode" and ep.messages == 22
    assert {"observation", "action", "step"} <= {f.path for f in ep.fields}

    msgs = [("/a", T0 + i * 20 * MS, {"x": float(i), "pad": "y" * 50}) for i in range(300)]
    write_json_log(tmp_path / "full.mcap", msgs, chunk_size=2048)
    raw = (tmp_path / "full.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(raw[: int(len(raw) * 0.6)])
    cut = list_topics(tmp_path / "cut.mcap")
    assert cut.damaged and cut.warnings and 0 < cut.topics[0].messages < 300
    r = CliRunner().invoke(main, ["topics", str(tmp_path / "cut.mcap")])
    assert r.exit_code == 0 and "warning" in r.stderr
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    with pytest.raises(LogFormatError, match="junk.mcap"):
        list_topics(tmp_path / "junk.mcap")
    r = CliRunner().invoke(main, ["topics", str(tmp_path / "junk.mcap")])
    assert r.exit_code == 1 and "not an MCAP file" in r.stderr
