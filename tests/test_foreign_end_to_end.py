"""A robot's odometry log that oodd-logs did not record: train -> fit -> scan through the CLI.

``/odom`` (50 Hz, nav_msgs-shaped JSON) follows a damped oscillator driven by ``/cmd_vel``
(10 Hz); in the test log its stiffness changes half-way. Train and fit name the fields once; the
spec travels in the model, so fit and scan need no spec options; the scan must flag clearly more
after the change, and its sidecar and Rerun recording must carry the log's own times.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import run_cli

from oodd_logs.testing.foreign import T0, odometry, write_json_log

SECOND = 10**9
TEST_START = T0 + 200 * SECOND
CHANGE_S = 8.0
SPEC = ["--state", "/odom:pose.pose.position.x", "--state", "/odom:twist.twist.linear.x",
        "--action", "/cmd_vel:linear.x", "--episode-gap", "1s"]


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    d = tmp_path_factory.mktemp("robot")
    # two driving sessions with 3 s of silence between them -> two training episodes
    write_json_log(d / "train.mcap", odometry(27.0, seed=1, gaps=[(12.0, 15.0)]))
    write_json_log(d / "val.mcap", odometry(8.0, seed=2, start_ns=T0 + 100 * SECOND))
    test_msgs = odometry(16.0, seed=3, change_at=CHANGE_S, start_ns=TEST_START)
    write_json_log(d / "test.mcap", test_msgs)
    # one thread: comparable run times wherever the suite runs, and no threads waiting on each other
    train = run_cli(["train", str(d / "train.mcap"), "--val", str(d / "val.mcap"), "-o", str(d / "m.pt"), *SPEC,
                  "--preset", "tiny", "--actions", "--stride", "2", "--val-stride", "2", "--batch-size", "16",
                  "--seed", "0", "--num-threads", "1", "-q", "--json"])
    run_cli(["fit", str(d / "m.pt"), str(d / "val.mcap"), "-o", str(d / "m.fitted.pt"), "--num-threads", "1", "--json"])
    scan = run_cli(["scan", str(d / "test.mcap"), "--model", str(d / "m.fitted.pt"), "--out-dir", str(d), "--json"])
    odom_times = np.array([t for topic, t, _m in test_msgs if topic == "/odom"])
    return d, json.loads(train.stdout), json.loads(scan.stdout), odom_times


def test_train_stores_the_spec_with_the_rate_it_found(robot):
    from oodd_logs.model.artifact import Artifact

    d, train, _scan, _t = robot
    spec = Artifact.load(d / "m.fitted.pt").log_spec
    assert spec == train["log_spec"]
    assert spec["state"] == ["/odom:pose.pose.position.x", "/odom:twist.twist.linear.x"]
    assert spec["action"] == ["/cmd_vel:linear.x"] and spec["rate"] == pytest.approx(50.0) and spec["episode_gap"] == 1.0
    # 27 s with a 3 s gap: two sessions of 600 /odom steps, each losing its first 2 steps to the
    # wait for the first /cmd_vel; Δ = 8 (tiny), stride 2
    assert train["summary"]["train_snippets"] == 2 * ((598 - 8) // 2 + 1)


def test_scan_flags_clearly_more_after_the_change(robot):
    from oodd_logs.view.sidecar import read_sidecar

    d, _train, scan, _t = robot
    (f,) = scan["files"]
    assert f["error"] is None and f["episodes"] == 1
    side = read_sidecar(d / "test.oodd.mcap")
    change = TEST_START + int(CHANGE_S * SECOND)
    before = side.last_log_time_ns < change
    after = side.first_log_time_ns >= change
    assert before.sum() > 300 and after.sum() > 300
    assert side.flagged[after].mean() > 0.4
    assert side.flagged[after].mean() > 4 * side.flagged[before].mean()
    assert np.median(side.score[after]) > 3 * np.median(side.score[before])


def test_sidecar_and_rerun_carry_the_logs_own_times(robot):
    import pyarrow as pa
    from rerun.chunk import RrdReader

    from oodd_logs.view.sidecar import read_sidecar

    d, _train, scan, odom_times = robot
    side = read_sidecar(d / "test.oodd.mcap")
    # every snippet starts and ends on an /odom message's own log time (the grid is anchored there)
    assert np.isin(side.first_log_time_ns, odom_times).all() and np.isin(side.last_log_time_ns, odom_times).all()
    assert side.first_log_time_ns.min() >= TEST_START
    # step 0 has no /cmd_vel yet (first command 40 ms later): the grid starts at the first step with every field
    assert side.first_log_time_ns.min() == TEST_START + 40_000_000 and side.first_step.min() == 2
    rrd = scan["files"][0]["rerun"][len("save:"):]
    stamps = []
    for c in RrdReader(rrd).stream().filter(content="/oodd/**").to_chunks():
        b = c.to_record_batch()
        if "message_log_time" in b.schema.names and pa.types.is_timestamp(b.schema.field("message_log_time").type):
            stamps.append(b.column("message_log_time").cast(pa.int64()).to_numpy())
    stamps = np.concatenate(stamps)
    assert stamps.size and np.isin(stamps, odom_times).all()


def test_info_and_topics_describe_the_foreign_log(robot):
    d, _train, _scan, _t = robot
    r = run_cli(["info", str(d / "test.mcap"), *SPEC, "--json"])
    (doc,) = json.loads(r.stdout)["files"]
    assert doc["source"] == "mcap" and doc["observation_space"]["shape"] == [2]
    assert doc["time_range_ns"][0] == TEST_START + 40_000_000
    r = run_cli(["topics", str(d / "test.mcap")])
    assert "/odom:pose.pose.position.x" in r.stdout and "50 Hz" in r.stdout


def test_evaluate_warns_on_a_log_without_ground_truth_and_strict_refuses(robot):
    d, _train, _scan, _t = robot
    r = run_cli(["evaluate", str(d / "test.mcap"), "-m", str(d / "m.fitted.pt")])
    assert f"{d / 'test.mcap'}: no ground truth" in r.output and "alarms (events)" in r.output
    r = run_cli(["evaluate", str(d / "test.mcap"), "-m", str(d / "m.fitted.pt"), "--strict"], code=1)
    assert "no ground truth" in r.output and "Traceback" not in r.output


def test_report_reads_the_foreign_log_through_the_spec_the_scan_recorded(robot, tmp_path):
    from test_report import _images, _parse

    from oodd_logs.view.sidecar import read_sidecar

    d, _train, _scan, _t = robot
    side = read_sidecar(d / "test.oodd.mcap")
    spec = json.loads(side.metadata["log_spec"])
    assert spec["state"] == ["/odom:pose.pose.position.x", "/odom:twist.twist.linear.x"]
    assert side.spans, "the change raises an alarm"
    out = tmp_path / "robot.html"
    run_cli(["report", str(d / "test.oodd.mcap"), "-o", str(out), "--max-alarms", "1"])  # no spec options
    page = _parse(out)
    kv = {row[0]: row[1] for row in page.table("kv")}
    assert kv["source log"].startswith("read ") and "state /odom:pose.pose.position.x" in kv["read as"]
    assert [alt for alt, _img in _images(page) if alt.startswith("State of episode")]


def test_field_paths_name_the_features_and_there_is_no_ground_truth_lane(robot):
    """The spec's field paths, as written, name the features in the model, the sidecar, the spans
    and the Rerun series; a log without ground truth gets no ground-truth lane or column."""
    from rerun.chunk import RrdReader

    from oodd_logs.model.artifact import Artifact
    from oodd_logs.view.sidecar import read_sidecar

    d, _train, scan, _t = robot
    state, action = SPEC[1:4:2], [SPEC[5]]
    assert Artifact.load(d / "m.fitted.pt").feature_names == state + action
    side = read_sidecar(d / "test.oodd.mcap")
    assert side.feature_names == state + action
    assert np.isnan(side.feature_errors[:, 2]).all() and np.isfinite(side.feature_errors[:, :2]).all()
    spans = [sp for ep in scan["files"][0]["per_episode"] for sp in ep["spans"]]
    assert spans and all({a["name"] for a in sp["attribution"]} == set(state + action) for sp in spans)
    assert all(a["share"] == 0.0 for sp in spans for a in sp["attribution"] if a["name"] in action)
    rrd = scan["files"][0]["rerun"][len("save:"):]
    names, paths = {}, set()
    for c in RrdReader(rrd).stream().filter(content="/oodd/**").to_chunks():
        paths.add(c.entity_path)
        b = c.to_record_batch()
        for col in b.schema.names:
            if col.endswith("SeriesLines:names"):
                names[c.entity_path.rsplit("/", 1)[-1]] = b.column(col).to_pylist()[0]
    assert names["observations"] == state and names["actions"] == action
    assert names["feature_errors"] == [f"{n} (error / nominal)" for n in state]
    assert not any("ground_truth" in p for p in paths)
    table = run_cli(["scan", str(d / "test.mcap"), "--model", str(d / "m.fitted.pt"), "--out-dir", str(d / "again"),
                     "--rerun", "none"]).stdout
    assert "driven by" in table and "/odom:" in table and "onset" not in table
