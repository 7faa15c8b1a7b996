"""Foreign logs: the spec, the decoders (JSON, protobuf, ROS 2), alignment onto the step grid, errors, damage."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from oodd_logs.errors import ConfigError, LogFormatError
from oodd_logs.io.align import align_latest, split_episodes
from oodd_logs.io.fields import FieldRef
from oodd_logs.io.foreign import ForeignLog, open_log, read_any
from oodd_logs.io.logspec import LogSpec, parse_duration, resolve_spec, spec_from_options
from oodd_logs.io.reader import EpisodeLog
from oodd_logs.testing.foreign import MS, T0, TWIST_MSGDEF, protobuf_classes, write_json_log

# ------------------------------------------------------------------------------------- spec


def test_parse_duration_units_and_errors():
    assert parse_duration("2s") == 2.0
    assert parse_duration("500ms") == pytest.approx(0.5)
    assert parse_duration("1.5min") == pytest.approx(90.0)
    assert parse_duration("250us") == pytest.approx(250e-6)
    assert parse_duration("3") == 3.0 and parse_duration(0.25) == 0.25
    for bad in ("2 parsecs", "-1s", "0", "", "s"):
        with pytest.raises(ConfigError):
            parse_duration(bad)


def test_field_refs_parse_nested_paths_indices_and_topics_with_colons():
    r = FieldRef.parse("/odom:pose.pose.position.x")
    assert (r.topic, r.path, r.tokens) == ("/odom", "pose.pose.position.x", ("pose", "pose", "position", "x"))
    assert FieldRef.parse("/imu:linear_acceleration[0]").tokens == ("linear_acceleration", 0)
    assert FieldRef.parse("/tf:transforms[1].transform.translation.z").tokens == (
        "transforms", 1, "transform", "translation", "z")
    assert FieldRef.parse("/a:b[2][3]").tokens == ("b", 2, 3)
    r = FieldRef.parse("robot:front/odom:data[2]")
    assert (r.topic, r.tokens) == ("robot:front/odom", ("data", 2))
    with pytest.raises(ConfigError, match="TOPIC:FIELD"):
        FieldRef.parse("/odom")


def test_spec_round_trips_through_dict_and_toml(tmp_path):
    spec = LogSpec(state=("/odom:pose.pose.position.x", "/imu:data"), action=("/cmd_vel:linear.x",), rate_hz=25.0,
                   episode_gap_s=2.0, episode_topic="/reset", ground_truth="/truth:perturbed", dtype="float32")
    assert LogSpec.from_dict(spec.to_dict()) == spec
    toml = tmp_path / "robot.toml"
    toml.write_text(
        'state = ["/odom:pose.pose.position.x", "/imu:data"]\naction = ["/cmd_vel:linear.x"]\n'
        'rate = "25 Hz"\nepisode_gap = "2s"\nepisode_topic = "/reset"\nground_truth = "/truth:perturbed"\ndtype = "float32"\n'
    )
    assert LogSpec.from_toml(toml) == spec
    (tmp_path / "nested.toml").write_text('[spec]\nstate = "/odom:twist.twist.linear.x"\n')
    assert LogSpec.from_toml(tmp_path / "nested.toml").state == ("/odom:twist.twist.linear.x",)
    (tmp_path / "typo.toml").write_text('state = ["/a:x"]\nrates = 10\n')
    with pytest.raises(ConfigError, match=r"typo\.toml.*rates"):
        LogSpec.from_toml(tmp_path / "typo.toml")
    (tmp_path / "broken.toml").write_text('state = ["/a:x"\n')
    with pytest.raises(ConfigError, match=r"broken\.toml"):
        LogSpec.from_toml(tmp_path / "broken.toml")
    with pytest.raises(ConfigError, match="at least one state field"):
        LogSpec(state=())


def test_options_override_the_spec_file_and_the_stored_spec(tmp_path):
    toml = tmp_path / "s.toml"
    toml.write_text('state = ["/a:x"]\nrate = 10\nepisode_gap = "1s"\n')
    given = spec_from_options(spec_file=toml, state=("/b:y",), rate=None, episode_gap="500ms")
    assert given == {"state": ["/b:y"], "rate": 10, "episode_gap": 0.5}
    assert spec_from_options() is None
    stored = LogSpec(state=("/a:x",), action=("/u:v",), rate_hz=50.0).to_dict()
    spec = resolve_spec({"rate": 25.0}, stored)
    assert spec.state == ("/a:x",) and spec.action == ("/u:v",) and spec.rate_hz == 25.0
    assert resolve_spec(None, None) is None
    with pytest.raises(ConfigError, match="no state fields"):
        resolve_spec({"rate": 25.0}, None)


# ------------------------------------------------------------------------------------- alignment


def _two_rate_log(path, out_of_order: bool = False):
    """/a at 50 Hz (t = 0, 20, ..., 180 ms, value i), /b at 5 ms and exactly 100 ms (values 100, 101)."""
    msgs = [("/a", T0 + i * 20 * MS, {"pos": {"x": float(i)}, "arr": [i, -i]}) for i in range(10)]
    msgs += [("/b", T0 + 5 * MS, {"u": 100.0}), ("/b", T0 + 100 * MS, {"u": 101.0})]
    msgs.sort(key=lambda m: m[1])
    if out_of_order:  # a logger that wrote some messages late: the reader must sort by log time
        msgs = msgs[::-1]
    write_json_log(path, msgs)


@pytest.mark.parametrize("out_of_order", [False, True])
def test_alignment_of_two_rates_matches_a_hand_computation(tmp_path, out_of_order):
    _two_rate_log(tmp_path / "two.mcap", out_of_order)
    log = ForeignLog(tmp_path / "two.mcap", LogSpec(state=("/a:pos.x", "/a:arr"), action=("/b:u",)))
    (ep,) = list(log.iter_episodes())
    # grid: /a's times (its median rate, 50 Hz); step 0 (t=0) has no /b value yet -> dropped.
    # /b's value at step t is the latest at or before t: 100 for t in 20..80 ms, 101 from t=100 ms
    # (at-or-before includes the message at exactly 100 ms; none is taken from the future).
    assert log.header.dt_ns == 20 * MS
    assert ep.first_step == 1
    np.testing.assert_array_equal((ep.log_times_ns - T0) // MS, [20, 40, 60, 80, 100, 120, 140, 160, 180])
    np.testing.assert_array_equal(ep.observations, [[i, i, -i] for i in range(1, 10)])
    np.testing.assert_array_equal(ep.actions[:, 0], [100, 100, 100, 100, 101, 101, 101, 101])  # n = 8 transitions
    assert log.state_names == ["/a:pos.x", "/a:arr[0]", "/a:arr[1]"] and log.action_names == ["/b:u"]
    assert log.header.observation_space.shape == (3,) and log.header.action_space.shape == (1,)
    assert not ep.perturbed.any() and ep.perturbed.shape == (8,)


def test_a_given_rate_samples_the_latest_value_on_its_own_grid(tmp_path):
    _two_rate_log(tmp_path / "two.mcap")
    (ep,) = list(ForeignLog(tmp_path / "two.mcap", LogSpec(state=("/a:pos.x",), action=("/b:u",), rate_hz=25.0))
                 .iter_episodes())
    # grid 0, 40, 80, ... ms; 0 dropped (no /b yet); a at 40 ms is message 2, and so on
    np.testing.assert_array_equal((ep.log_times_ns - T0) // MS, [40, 80, 120, 160])
    np.testing.assert_array_equal(ep.observations[:, 0], [2, 4, 6, 8])
    np.testing.assert_array_equal(ep.actions[:, 0], [100, 100, 101])
    # a rate between message times: 30 Hz -> steps at 0, 33.3, 66.7 ... ms take the message before
    (ep,) = list(ForeignLog(tmp_path / "two.mcap", LogSpec(state=("/a:pos.x",), rate_hz=30.0)).iter_episodes())
    expected = np.floor(np.arange(len(ep.observations)) * 33_333_333 / (20 * MS))
    np.testing.assert_array_equal(ep.observations[:, 0], expected)


def test_align_latest_never_takes_a_future_value():
    rng = np.random.default_rng(3)
    times = np.sort(rng.integers(0, 10_000, size=200))
    values = rng.normal(size=(200, 2))
    grid = np.sort(rng.integers(-100, 10_100, size=300))
    got, valid = align_latest(grid, times, values)
    for k, g in enumerate(grid):
        past = np.flatnonzero(times <= g)
        assert valid[k] == bool(past.size)
        if past.size:
            np.testing.assert_array_equal(got[k], values[past[-1]])


def test_split_episodes_at_gaps_and_markers():
    t = np.array([0, 10, 20, 30, 100, 110, 120, 200, 210])
    assert split_episodes(t) == [(0, 211)]
    assert split_episodes(t, gap_ns=50) == [(0, 100), (100, 200), (200, 211)]
    assert split_episodes(t, markers_ns=np.array([-5, 15, 110])) == [(0, 15), (15, 110), (110, 211)]


def test_episode_gap_and_marker_topic_split_a_log(tmp_path):
    msgs = [("/a", T0 + i * 20 * MS, {"x": float(i)}) for i in range(100) if not 40 <= i < 60]  # 400 ms gap
    msgs += [("/reset", T0 + 1500 * MS, {"reason": "operator"})]
    write_json_log(tmp_path / "g.mcap", sorted(msgs, key=lambda m: m[1]))
    eps = list(ForeignLog(tmp_path / "g.mcap", LogSpec(state=("/a:x",), episode_gap_s=0.1)).iter_episodes())
    assert [len(e.observations) for e in eps] == [40, 40]
    assert eps[1].log_times_ns[0] == T0 + 60 * 20 * MS
    eps = list(ForeignLog(tmp_path / "g.mcap", LogSpec(state=("/a:x",), episode_gap_s=0.1, episode_topic="/reset"))
               .iter_episodes())
    assert [len(e.observations) for e in eps] == [40, 15, 25] and [e.episode_id for e in eps] == [0, 1, 2]
    assert eps[2].log_times_ns[0] == T0 + 1500 * MS
    # without a gap rule the silence is inside one episode: its steps are lost (they would only
    # repeat a stale value) and the episode is split there, with a warning naming them
    log = ForeignLog(tmp_path / "g.mcap", LogSpec(state=("/a:x",)))
    runs = list(log.iter_episodes())
    assert [(e.episode_id, e.first_step, e.num_observations) for e in runs] == [(0, 0, 40), (0, 60, 40)]
    assert log.report.lost_steps == 20 and log.report.damaged
    assert any("episode 0: topic '/a' is silent" in w and "step(s) 40-59 (20 step(s) lost)" in w for w in log.report.warnings)


def test_ground_truth_field_marks_the_perturbed_transitions(tmp_path):
    msgs = [("/a", T0 + i * 20 * MS, {"x": float(i)}) for i in range(10)]
    msgs += [("/truth", T0 + 110 * MS, {"perturbed": True})]  # sent once, at the onset
    write_json_log(tmp_path / "t.mcap", sorted(msgs, key=lambda m: m[1]))
    (ep,) = list(ForeignLog(tmp_path / "t.mcap", LogSpec(state=("/a:x",), ground_truth="/truth:perturbed")).iter_episodes())
    # no truth before 110 ms means unperturbed; the first observation after it is at 120 ms (step 6),
    # so transition 5 -> 6 is the first perturbed one
    assert len(ep.observations) == 10 and ep.onset_step == 5
    np.testing.assert_array_equal(ep.perturbed, [False] * 5 + [True] * 4)


def test_a_truth_topic_without_messages_means_never_perturbed(tmp_path):
    from mcap.writer import Writer

    with open(tmp_path / "quiet.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        a = w.register_channel(topic="/a", message_encoding="json", schema_id=0)
        w.register_channel(topic="/truth", message_encoding="json", schema_id=0)  # declared, never sent
        for i in range(6):
            w.add_message(channel_id=a, log_time=T0 + i * 20 * MS, data=b'{"x": 1.5}', publish_time=T0 + i * 20 * MS)
        w.finish()
    (ep,) = list(ForeignLog(tmp_path / "quiet.mcap", LogSpec(state=("/a:x",), ground_truth="/truth:on")).iter_episodes())
    assert len(ep.observations) == 6 and not ep.perturbed.any() and ep.onset_step is None
    with pytest.raises(LogFormatError, match="'/truthy'"):
        _ = ForeignLog(tmp_path / "quiet.mcap", LogSpec(state=("/a:x",), ground_truth="/truthy:on")).header


def test_non_finite_values_split_the_episode_with_a_warning(tmp_path):
    msgs = [("/a", T0 + i * 20 * MS, {"x": None if i == 4 else float(i)}) for i in range(10)]
    write_json_log(tmp_path / "n.mcap", msgs)
    log = ForeignLog(tmp_path / "n.mcap", LogSpec(state=("/a:x",)))
    eps = list(log.iter_episodes())
    assert [(e.first_step, len(e.observations)) for e in eps] == [(0, 4), (5, 5)]
    assert any("non-finite" in w for w in log.report.warnings)


# ------------------------------------------------------------------------------------- decoders


def test_protobuf_nested_fields_repeated_fields_and_elements(tmp_path):
    from mcap_protobuf.writer import Writer

    _Vector3, Odom = protobuf_classes()
    with open(tmp_path / "pb.mcap", "wb") as f:
        w = Writer(f)
        for i in range(20):
            m = Odom(status=i % 3)
            m.position.x, m.position.y = 0.5 * i, -float(i)
            m.velocity.x = 2.0
            m.covariance.extend([float(i), 10.0 + i, 20.0 + i])
            w.write_message("/odom", m, log_time=T0 + i * 10 * MS, publish_time=T0 + i * 10 * MS)
        w.finish()
    spec = LogSpec(state=("/odom:position.x", "/odom:covariance", "/odom:velocity.x"), action=("/odom:covariance[2]",),
                   dtype="float32")
    log = ForeignLog(tmp_path / "pb.mcap", spec)
    (ep,) = list(log.iter_episodes())
    assert log.header.dt_ns == 10 * MS and ep.observations.dtype == np.float32
    assert log.state_names == ["/odom:position.x", "/odom:covariance[0]", "/odom:covariance[1]", "/odom:covariance[2]",
                               "/odom:velocity.x"]
    i = np.arange(20, dtype=np.float32)
    np.testing.assert_array_equal(ep.observations, np.stack([0.5 * i, i, 10 + i, 20 + i, np.full(20, 2.0)], axis=1))
    np.testing.assert_array_equal(ep.actions[:, 0], 20 + i[:-1])


def test_ros2_messages_with_nested_msgdefs(tmp_path):
    from mcap_ros2.writer import Writer

    with open(tmp_path / "ros2.mcap", "wb") as f:
        w = Writer(f)
        pose = w.register_msgdef("robot_msgs/Pose2D", "float64 x\nfloat64 y")
        twist = w.register_msgdef("geometry_msgs/Twist", TWIST_MSGDEF)
        for i in range(30):
            t = T0 + i * 20 * MS
            w.write_message("/pose", pose, {"x": float(i), "y": 1.0 - i}, log_time=t, publish_time=t)
            if i % 3 == 0:
                w.write_message("/cmd_vel", twist, {"linear": {"x": i / 10}, "angular": {"z": -1.0}}, log_time=t, publish_time=t)
        w.finish()
    log = ForeignLog(tmp_path / "ros2.mcap", LogSpec(state=("/pose:x", "/pose:y"), action=("/cmd_vel:linear.x", "/cmd_vel:angular.z")))
    (ep,) = list(log.iter_episodes())
    np.testing.assert_array_equal(ep.observations, [[i, 1.0 - i] for i in range(30)])
    np.testing.assert_allclose(ep.actions[:, 0], [(i // 3) * 3 / 10 for i in range(29)])  # held between commands
    np.testing.assert_array_equal(ep.actions[:, 1], -1.0)
    assert log.report.topics == {"/pose": 30, "/cmd_vel": 10}


# ------------------------------------------------------------------------------------- errors


def test_missing_field_lists_the_numeric_fields_that_exist(tmp_path):
    _two_rate_log(tmp_path / "two.mcap")
    with pytest.raises(LogFormatError) as e:
        _ = ForeignLog(tmp_path / "two.mcap", LogSpec(state=("/a:pos.z",))).header
    msg = str(e.value)
    assert "two.mcap" in msg and "/a:pos.z" in msg and "pos.x" in msg and "arr (2 values)" in msg

    from mcap_protobuf.writer import Writer

    _V, Odom = protobuf_classes()
    with open(tmp_path / "pb.mcap", "wb") as f:
        w = Writer(f)
        w.write_message("/odom", Odom(status=1), log_time=T0, publish_time=T0)
        w.finish()
    with pytest.raises(LogFormatError) as e:
        _ = ForeignLog(tmp_path / "pb.mcap", LogSpec(state=("/odom:pose.x",))).header
    msg = str(e.value)
    # proto3 fields at their default value are still listed: the schema says they exist
    for name in ("position.x", "position.z", "velocity.y", "status"):
        assert name in msg, msg
    with pytest.raises(LogFormatError, match="not a number"):
        _ = ForeignLog(tmp_path / "pb.mcap", LogSpec(state=("/odom:position",))).header


def test_missing_topic_and_unknown_encoding_list_topics_and_encodings(tmp_path):
    msgs = [("/a", T0 + i * 20 * MS, {"x": float(i)}) for i in range(5)] + [("/lidar", T0, b"\xa1\x61x\x01")]
    write_json_log(tmp_path / "m.mcap", msgs, encodings={"/lidar": "cbor"})
    with pytest.raises(LogFormatError) as e:
        _ = ForeignLog(tmp_path / "m.mcap", LogSpec(state=("/odom:x",))).header
    assert "'/odom'" in str(e.value) and "/a (json" in str(e.value) and "/lidar (cbor" in str(e.value)
    with pytest.raises(LogFormatError) as e:
        _ = ForeignLog(tmp_path / "m.mcap", LogSpec(state=("/a:x", "/lidar:x"))).header
    msg = str(e.value)
    assert "'cbor'" in msg and "json, protobuf, cdr" in msg and "/a (json" in msg and "5 msgs" in msg


def test_open_log_picks_the_format_and_reads_our_logs_through_a_spec(tmp_path):
    from conftest import write_toy_log

    written = write_toy_log(tmp_path / "toy.mcap", episodes=2, steps=15)
    assert isinstance(open_log(tmp_path / "toy.mcap"), EpisodeLog)
    # our own log through a spec: one episode of everything on the /episode topic, same values
    data = read_any(tmp_path / "toy.mcap", LogSpec(state=("/episode:observation",), dtype="float32"))
    (ep,) = data.episodes
    np.testing.assert_array_equal(ep.observations, np.concatenate(written["obs"]))
    assert data.header.dt_ns == written["header"].dt_ns
    _two_rate_log(tmp_path / "two.mcap")
    with pytest.raises(LogFormatError, match=r"not an oodd-logs episode log.*--state TOPIC:FIELD.*oodd-logs topics"):
        open_log(tmp_path / "two.mcap")


def test_a_cut_foreign_log_salvages_its_complete_chunks(tmp_path):
    msgs = [("/a", T0 + i * 20 * MS, {"x": float(i), "pad": "x" * 40}) for i in range(400)]
    write_json_log(tmp_path / "full.mcap", msgs, chunk_size=2048)
    raw = (tmp_path / "full.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(raw[: len(raw) // 2])
    log = ForeignLog(tmp_path / "cut.mcap", LogSpec(state=("/a:x",)))
    (ep,) = list(log.iter_episodes())
    assert log.report.truncated and log.report.damaged
    assert 50 < len(ep.observations) < 400
    np.testing.assert_array_equal(ep.observations[:, 0], np.arange(len(ep.observations)))
    assert any("footer" in w for w in log.report.warnings)
    (tmp_path / "stub.mcap").write_bytes(raw[:40])
    with pytest.raises(LogFormatError, match="stub.mcap"):
        _ = ForeignLog(tmp_path / "stub.mcap", LogSpec(state=("/a:x",))).header


def test_bad_spec_options_are_usage_errors(tmp_path):
    from oodd_logs.cli.main import main

    _two_rate_log(tmp_path / "two.mcap")
    r = CliRunner().invoke(main, ["info", str(tmp_path / "two.mcap"), "--state", "/a:pos.x", "--episode-gap", "2 parsecs"])
    assert r.exit_code == 2 and "duration" in r.output
    r = CliRunner().invoke(main, ["info", str(tmp_path / "two.mcap"), "--state", "pos.x"])
    assert r.exit_code == 1 and "TOPIC:FIELD" in r.stderr and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["info", str(tmp_path / "two.mcap"), "--state", "/a:pos.x", "--action", "/b:u", "--json"])
    assert r.exit_code == 0, r.output
    import json

    (doc,) = json.loads(r.stdout)["files"]
    assert doc["source"] == "mcap" and doc["fields"] == {"state": ["/a:pos.x"], "action": ["/b:u"]}
    assert doc["dt_ns"] == 20 * MS and doc["steps"] == 8 and doc["log_spec"]["rate"] == 50.0
