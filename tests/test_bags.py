"""ROS 1 and ROS 2 bags, written by rosbags' own writers, through every command of the CLI.

The robot of tests/test_foreign_end_to_end.py (``/odom`` at 50 Hz, ``/cmd_vel`` at 10 Hz, its
stiffness changing half-way through the test log) is written as bags: training data in a ROS 1
``.bag``, validation and test data in ROS 2 bag folders (SQLite storage), the test bag with a
``/perturbed`` ground-truth topic. The bags must read exactly as the same messages in a JSON MCAP
log do, their sidecars must lie beside them on their own clock, and a bag is never written into.
"""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np
import pytest
from conftest import run_cli

from oodd_logs.testing.bags import STATE_SPEC, write_bag
from oodd_logs.testing.foreign import T0, odometry, write_json_log

SECOND = 10**9
TEST_START = T0 + 200 * SECOND
CHANGE_S = 8.0


def _tree(folder) -> dict[str, str]:
    """Every file under ``folder`` with the hash of its bytes."""
    out = {}
    for root, _dirs, names in os.walk(folder):
        for n in names:
            p = os.path.join(root, n)
            out[os.path.relpath(p, folder)] = hashlib.sha256(open(p, "rb").read()).hexdigest()
    return out


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("bags")
    train_msgs = odometry(14.0, seed=1)
    write_bag(d / "train.bag", train_msgs, ros=1)
    write_json_log(d / "train.mcap", train_msgs)  # the same messages, as JSON: the bag must read alike
    write_bag(d / "val", odometry(8.0, seed=2, start_ns=T0 + 100 * SECOND), ros=2)
    test_msgs = odometry(16.0, seed=3, change_at=CHANGE_S, start_ns=TEST_START)
    write_bag(d / "test", test_msgs, ros=2, truth_from_ns=TEST_START + int(CHANGE_S * SECOND))
    before = _tree(d / "test")
    train = run_cli(["train", d / "train.bag", "--val", d / "val", "-o", d / "m.pt", *STATE_SPEC, "--preset", "tiny",
                     "--actions", "--stride", "2", "--val-stride", "2", "--batch-size", "16", "--seed", "0",
                     "--num-threads", "1", "-q", "--json"])
    run_cli(["fit", d / "m.pt", d / "val" / "val.db3", "-o", d / "m.fitted.pt", "--num-threads", "1", "--json"])
    scan = run_cli(["scan", d / "test", "--model", d / "m.fitted.pt", "--rerun", "none", "--json"])
    state_times = np.array([t for topic, t, _m in test_msgs if topic == "/odom"])
    return d, json.loads(train.stdout), json.loads(scan.stdout), state_times, before


def test_topics_lists_the_fields_of_ros1_and_ros2_bags(bags):
    d = bags[0]
    for path, encoding in ((d / "train.bag", "ros1"), (d / "val", "cdr"), (d / "val" / "val.db3", "cdr")):
        doc = json.loads(run_cli(["topics", path, "--json"]).stdout)
        by_topic = {t["topic"]: t for t in doc["topics"]}
        assert set(by_topic) == {"/state", "/cmd_vel"}
        state = by_topic["/state"]
        assert state["message_encoding"] == encoding and state["schema_name"].endswith("Float64MultiArray")
        assert state["rate_hz"] == pytest.approx(50.0) and state["messages"] == (700 if path.name == "train.bag" else 400)
        assert {"path": "data", "kind": "array", "length": 2, "spec": "/state:data"} in state["fields"]
        assert "/cmd_vel:linear.x" in [f["spec"] for f in by_topic["/cmd_vel"]["fields"]]


def test_a_bag_reads_exactly_as_the_same_messages_in_an_mcap_log(bags):
    from oodd_logs.io.foreign import read_any

    d = bags[0]
    from_bag = read_any(d / "train.bag", {"state": ["/state:data"], "action": ["/cmd_vel:linear.x"]})
    from_mcap = read_any(d / "train.mcap", {"state": ["/odom:pose.pose.position.x", "/odom:twist.twist.linear.x"],
                                            "action": ["/cmd_vel:linear.x"]})
    assert from_bag.header.metadata["source"] == "ros1" and len(from_bag.episodes) == len(from_mcap.episodes) == 1
    a, b = from_bag.episodes[0], from_mcap.episodes[0]
    assert a.num_steps == b.num_steps == 697  # 700 /odom messages, less 2 before the first /cmd_vel, as transitions
    np.testing.assert_array_equal(a.log_times_ns, b.log_times_ns)
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.actions, b.actions)


def test_info_describes_a_bag_through_the_spec_and_asks_for_one_without(bags):
    d, _train, _scan, state_times, _before = bags
    (doc,) = json.loads(run_cli(["info", d / "test", *STATE_SPEC, "--ground-truth", "/perturbed:data", "--json"]).stdout)["files"]
    assert doc["source"] == "ros2" and doc["observation_space"]["shape"] == [2]
    assert doc["fields"] == {"state": ["/state:data[0]", "/state:data[1]"], "action": ["/cmd_vel:linear.x"]}
    # the bag's own clock: the grid starts at the first /state message that has a /cmd_vel before it
    assert doc["time_range_ns"] == [int(state_times[2]), int(state_times[-1])]
    assert doc["perturbed_episodes"] == 1
    r = run_cli(["info", d / "train.bag"], code=1)
    assert r.stderr.count("\n") == 1 and "is a ROS 1 bag" in r.stderr and "--state TOPIC:FIELD" in r.stderr


def test_train_stores_the_spec_and_the_rate_of_the_bag(bags):
    d, train, _scan, _t, _b = bags
    spec = train["log_spec"]
    assert spec["state"] == ["/state:data"] and spec["action"] == ["/cmd_vel:linear.x"]
    assert spec["rate"] == pytest.approx(50.0)
    assert train["summary"]["train_snippets"] == (697 + 1 - 8) // 2 + 1  # Δ = 8 (tiny), stride 2


def test_scan_writes_the_sidecar_beside_the_bag_on_its_clock_and_flags_the_change(bags):
    from oodd_logs.view.sidecar import read_sidecar

    d, _train, scan, state_times, before = bags
    (f,) = scan["files"]
    assert f["error"] is None and f["status"] == "scanned"
    assert f["sidecar"] == str(d / "test.oodd.mcap")  # beside the bag folder, never inside it
    assert _tree(d / "test") == before  # the bag is untouched: same files, same bytes
    side = read_sidecar(d / "test.oodd.mcap")
    assert np.isin(side.first_log_time_ns, state_times).all() and np.isin(side.last_log_time_ns, state_times).all()
    change = TEST_START + int(CHANGE_S * SECOND)
    before_change, after = side.last_log_time_ns < change, side.first_log_time_ns >= change
    assert before_change.sum() > 300 and after.sum() > 300
    assert side.flagged[after].mean() > 2 * side.flagged[before_change].mean()


def test_a_second_scan_of_an_unchanged_bag_is_skipped(bags):
    d = bags[0]
    doc = json.loads(run_cli(["scan", d / "test", "--model", d / "m.fitted.pt", "--rerun", "none", "--json"]).stdout)
    assert doc["files"][0]["status"] == "skipped"


def test_evaluate_reads_a_bags_ground_truth_through_the_spec_options(bags):
    d = bags[0]
    r = run_cli(["evaluate", d / "test", "-m", d / "m.fitted.pt", "--ground-truth", "/perturbed:data", "--json"])
    doc = json.loads(r.stdout)
    rep = doc["methods"]["intervals"]
    assert rep["num_perturbed_episodes"] == 1 and "no ground truth" not in r.stderr
    # the truth turns at the change, half-way: about as many OOD snippets after it as ID ones before
    assert rep["num_ood"] > 300 and rep["num_id"] > 300 and rep["num_mixed"] < 10
    r = run_cli(["evaluate", d / "test", "-m", d / "m.fitted.pt", "--json"])
    assert "no ground truth" in r.stderr  # without the option the stored spec names none


def test_damaged_and_unreadable_inputs_are_one_line_errors(bags, tmp_path):
    d = bags[0]
    data = (d / "train.bag").read_bytes()
    (tmp_path / "cut.bag").write_bytes(data[: len(data) // 3])
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metadata.yaml").write_bytes((d / "val" / "metadata.yaml").read_bytes())
    (broken / "val.db3").write_bytes((d / "val" / "val.db3").read_bytes()[:3000])
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "empty_folder").mkdir()
    cases = [
        (tmp_path / "cut.bag", "cannot read this ROS bag"),
        (broken, "cannot read this ROS bag"),
        (tmp_path / "notes.txt", "ROS 1 bags (.bag) and ROS 2 bags"),
        (tmp_path / "empty_folder", "without metadata.yaml"),
        (tmp_path / "gone.bag", "no such file"),
    ]
    for path, text in cases:
        for command in (["topics", path], ["info", path, *STATE_SPEC]):
            r = run_cli(command, code=1)
            assert r.stderr.count("\n") == 1 and str(path) in r.stderr and text in r.stderr, r.stderr
            assert "Traceback" not in r.output


def test_bag_outputs_go_beside_the_bag(tmp_path):
    from oodd_logs.io.bags import bag_sidecar_base
    from oodd_logs.scan.onefile import output_paths

    write_bag(tmp_path / "run", odometry(1.0, seed=0), ros=2, storage="mcap")
    write_bag(tmp_path / "drive.bag", odometry(1.0, seed=0), ros=1)
    assert output_paths(str(tmp_path / "drive.bag"), None, None) == (str(tmp_path / "drive.oodd.mcap"), str(tmp_path / "drive.oodd.rrd"))
    assert output_paths(str(tmp_path / "run") + "/", None, None)[0] == str(tmp_path / "run.oodd.mcap")
    # a bag's own file: beside the folder it lies in, named after the file
    assert output_paths(str(tmp_path / "run" / "run.mcap"), None, None)[0] == str(tmp_path / "run.oodd.mcap")
    assert output_paths(str(tmp_path / "run"), None, str(tmp_path / "out"))[0] == str(tmp_path / "out" / "run.oodd.mcap")
    assert bag_sidecar_base(str(tmp_path / "plain.mcap")) is None


def test_a_folder_of_logs_lists_each_bag_once(tmp_path):
    from oodd_logs.scan.parallel import expand_inputs

    fleet = tmp_path / "fleet"
    (fleet / "day1").mkdir(parents=True)
    write_bag(fleet / "day1" / "a.bag", odometry(1.0, seed=0), ros=1)
    write_bag(fleet / "day1" / "b", odometry(1.0, seed=0), ros=2)
    write_json_log(fleet / "c.mcap", odometry(1.0, seed=0))
    (fleet / "c.oodd.mcap").write_bytes(b"")  # a sidecar, not an input
    found = expand_inputs([str(fleet)])
    assert found == [str(fleet / "c.mcap"), str(fleet / "day1" / "a.bag"), str(fleet / "day1" / "b")]
    assert expand_inputs([str(fleet / "day1" / "b")]) == [str(fleet / "day1" / "b")]


def test_a_log_with_a_ros2_mcap_bag_reads_the_same_as_its_sqlite_twin(tmp_path):
    from oodd_logs.io.foreign import read_any

    msgs = odometry(3.0, seed=4)
    write_bag(tmp_path / "lite", msgs, ros=2)
    write_bag(tmp_path / "mc", msgs, ros=2, storage="mcap")
    spec = {"state": ["/state:data"], "action": ["/cmd_vel:linear.x"]}
    a = read_any(tmp_path / "lite", spec).episodes[0]
    for path in (tmp_path / "mc", tmp_path / "mc" / "mc.mcap"):  # through rosbags, and as a plain MCAP file
        b = read_any(path, spec).episodes[0]
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.log_times_ns, b.log_times_ns)
