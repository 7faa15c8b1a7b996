"""The scan's outputs beside the source log: the Foxglove layout (shipped and written by scan)
and the Rerun recording read back with Rerun's own reader next to Rerun's own import of the log."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli, write_toy_log

from oodd_logs.io.fields import FieldRef, field_values
from oodd_logs.view import foxglove_layout as fl

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "cartpole-test-nominal.mcap"


def _topic_messages(path) -> dict[str, list]:
    """topic -> decoded JSON messages, read with mcap's own reader."""
    from mcap.reader import make_reader

    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(ch.topic, []).append(json.loads(msg.data))
    return out


def _plotted(layout) -> list[str]:
    """Every message path the layout's Plot and State Transitions panels draw."""
    return [p["value"] for cfg in layout["configById"].values() for p in cfg.get("paths", [])]


def _resolves(path: str, messages: dict[str, list]) -> bool:
    """A Foxglove message path (``/topic.field[i]``) names a number in some message of its topic."""
    topic = fl._topic_of(path)
    ref = FieldRef.parse(f"{topic}:{path[len(topic):].lstrip('.')}")
    for m in messages.get(topic, [])[:50]:
        vals = field_values(m, ref.tokens)
        if vals and len(vals) == 1 and not np.isnan(vals[0]):
            return True
    return False


def _panel_ids(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _panel_ids(node["first"]) + _panel_ids(node["second"])


@pytest.fixture(scope="module")
def scanned(tiny_model, tmp_path_factory):
    """One toy log scanned through the CLI: sidecar, layout and .rrd with the log's own topics."""
    d = tmp_path_factory.mktemp("aligned")
    log = d / "run.mcap"
    written = write_toy_log(log, episodes=2, steps=30, seed=4, onset=15)
    r = run_cli(["scan", str(log), "--model", tiny_model.fitted, "--rerun", "save", "--rerun-source-topics",
                 "--json"])
    (doc,) = json.loads(r.stdout)["files"]
    return d, log, written, doc


def test_shipped_layout_is_the_samples_and_reads_only_its_topics():
    from oodd_logs.io.mcapread import file_topics

    shipped = fl.shipped_layout()  # valid JSON, found as package data
    assert shipped == fl.foxglove_layout([f"obs/{i}" for i in range(4)], ["action"])
    ids = _panel_ids(shipped["layout"])
    assert sorted(ids) == sorted(shipped["configById"]) and len(set(ids)) == len(ids)
    sidecar_topics = {"/oodd/snippets", "/oodd/spans", "/oodd/events", "/oodd/steps"}
    log_topics = {t.topic for t in file_topics(str(SAMPLE))}
    assert fl.layout_topics(shipped) <= log_topics | sidecar_topics
    assert "/oodd/steps.score" in _plotted(shipped)  # the aligned series, not /oodd/snippets.score
    msgs = _topic_messages(SAMPLE)
    assert all(_resolves(p, msgs) for p in _plotted(shipped) if not p.startswith("/oodd/"))


def test_scan_writes_a_layout_of_existing_fields_beside_the_sidecar(scanned):
    d, log, _written, doc = scanned
    assert doc["layout"] == str(d / "run.oodd.layout.json") and os.path.exists(doc["layout"])
    layout = json.loads(Path(doc["layout"]).read_text())
    from oodd_logs.io.mcapread import file_topics

    channels = {t.topic for path in (log, doc["sidecar"]) for t in file_topics(str(path))}
    assert fl.layout_topics(layout) <= channels  # channels, with or without messages (alarms)
    msgs = {**_topic_messages(log), **_topic_messages(doc["sidecar"])}
    plotted = _plotted(layout)
    assert plotted[0] == "/oodd/steps.score"
    # every plotted path names a number in that topic's messages: two observations, the action
    assert {"/episode.observation[0]", "/episode.observation[1]", "/episode.action"} <= set(plotted)
    assert all(_resolves(p, msgs) for p in plotted), [p for p in plotted if not _resolves(p, msgs)]
    cfg = layout["configById"]
    assert cfg[fl._EVENTS]["topicToRender"] == "/oodd/events" and cfg[fl._SPANS]["topicPath"] == "/oodd/spans"
    assert ".oodd.layout.json" not in "".join(os.listdir(d)).replace("run.oodd.layout.json", "")  # no temp left


def test_layout_of_a_foreign_log_reads_its_own_topics():
    layout = fl.foxglove_layout(["obs//odom:pose.pose.position.x", "obs//imu:data[2]"], ["action//cmd_vel:linear.x"],
                                steps=False)
    plotted = _plotted(layout)
    assert plotted == ["/oodd/snippets.score", "/odom.pose.pose.position.x", "/imu.data[2]", "/cmd_vel.linear.x"]
    assert fl.layout_topics(layout) == {"/oodd/snippets", "/odom", "/imu", "/cmd_vel", "/oodd/events", "/oodd/spans"}


def test_scan_prints_the_recording_id_and_it_comes_from_the_log(scanned, tiny_model, tmp_path):
    from oodd_logs.io.fileio import sha256_file
    from oodd_logs.view.viewer import recording_id

    _d, log, _w, doc = scanned
    assert doc["recording_id"] == recording_id(sha256_file(log))
    # a copy elsewhere is the same log: the same recording; --recording-id overrides
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(log.read_bytes())
    r = run_cli(["scan", str(copy), "--model", tiny_model.fitted, "--rerun", "save", "--recording-id", "my-run"])
    assert "recording:   my-run" in r.stdout and "--recording-id my-run" in r.stdout
    from rerun.chunk import RrdReader

    (store,) = RrdReader(tmp_path / "copy.oodd.rrd").recordings()
    assert store.recording_id == "my-run"
    r = run_cli(["scan", str(copy), "--model", tiny_model.fitted, "--rerun", "none", "--force", "--json"])
    assert json.loads(r.stdout)["files"][0]["recording_id"] is None  # no recording, no id


def _temporal(rrd, entity_glob: str) -> dict[str, dict[str, list]]:
    """entity -> column -> values of its temporal chunks, read with rerun's own reader."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list]] = {}
    for c in RrdReader(rrd).stream().filter(content=entity_glob).to_chunks():
        if c.is_static:
            continue
        b = c.to_record_batch()
        cols = out.setdefault(c.entity_path, {})
        for name in b.schema.names:
            cols.setdefault(name, []).extend(b.column(name).to_pylist())
    return out


def test_rrd_lines_up_with_rerun_s_own_import_of_the_log(scanned, tmp_path):
    import pyarrow as pa
    import rerun_cli
    from rerun.chunk import RrdReader

    from oodd_logs.view import viewer

    _d, log, written, doc = scanned
    rrd = doc["rerun"][len("save:"):]
    imported = tmp_path / "log.rrd"
    # Rerun's MCAP importer, given the id scan printed and our application id
    subprocess.run([str(Path(rerun_cli.__file__).parent / "rerun"), "mcap", "convert", str(log), "-o", str(imported),
                    "--application-id", viewer.APPLICATION_ID, "--recording-id", doc["recording_id"]],
                   check=True, capture_output=True)
    (ours,) = RrdReader(rrd).recordings()
    (theirs,) = RrdReader(imported).recordings()
    assert (ours.application_id, ours.recording_id) == (theirs.application_id, theirs.recording_id)

    # both carry the log's times on one timeline of one name and type
    def log_time_columns(path):
        found = {}
        for c in RrdReader(path).stream().to_chunks():
            b = c.to_record_batch()
            if viewer.LOG_TIME_TIMELINE in b.schema.names:
                found[c.entity_path] = b.schema.field(viewer.LOG_TIME_TIMELINE).type
        return found

    theirs_cols, ours_cols = log_time_columns(imported), log_time_columns(rrd)
    assert theirs_cols.get("/episode") == pa.timestamp("ns")
    assert ours_cols and set(ours_cols.values()) == {pa.timestamp("ns")}
    their_times = np.asarray(_temporal(imported, "/episode")["/episode"][viewer.LOG_TIME_TIMELINE], "datetime64[ns]")

    # the log's own numeric fields, sent with --rerun-source-topics, at the log's message times
    src = _temporal(rrd, "/episode/**")
    obs = src["/episode/observation"]
    times = np.asarray(obs[viewer.LOG_TIME_TIMELINE], "datetime64[ns]")
    np.testing.assert_array_equal(np.sort(times), np.sort(their_times))
    order = np.argsort(times, kind="stable")
    values = np.asarray(obs["Scalars:scalars"], dtype=np.float64)[order]
    np.testing.assert_array_equal(values, np.concatenate(written["obs"]).astype(np.float64))
    act = src["/episode/action"]
    a_vals = np.asarray(act["Scalars:scalars"], dtype=np.float64).ravel()
    assert np.isnan(a_vals).sum() == 2  # the final step of each episode has action null
    np.testing.assert_array_equal(a_vals[~np.isnan(a_vals)], np.concatenate(written["act"]).astype(np.float64))
    # and the scan's own per-episode series sit on the same clock: each of its times is a log message's
    scan_obs = _temporal(rrd, "/oodd/**")
    stamps = [t for cols in scan_obs.values() for t in cols.get(viewer.LOG_TIME_TIMELINE, [])]
    assert stamps and np.isin(np.asarray(stamps, "datetime64[ns]"), their_times).all()
