"""The sidecar MCAP: what Foxglove needs from it, exact round trips, atomic writes, damage."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
from click.testing import CliRunner

import oodd_logs.view.sidecar as ann  # not "from oodd_logs import annotations": __future__ shadows it
from oodd_logs.cli.main import main
from oodd_logs.errors import ConfigError, LogFormatError
from oodd_logs.io.logformat import EpisodeWriter, LogHeader
from oodd_logs.io.spaces import SpaceSpec
from oodd_logs.scan.results import EpisodeScan
from oodd_logs.testing.scans import make_scan


def _messages(path: str) -> dict[str, list[tuple[int, int, dict]]]:
    """topic -> [(log_time, publish_time, decoded)] read with mcap's own reader."""
    from mcap.reader import make_reader

    out: dict[str, list[tuple[int, int, dict]]] = {}
    with open(path, "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((msg.log_time, msg.publish_time, json.loads(msg.data)))
    return out


@pytest.fixture
def scan(tmp_path):
    return make_scan(str(tmp_path / "run.mcap"))


@pytest.fixture
def sidecar(scan, tmp_path):
    return ann.write_sidecar(scan, str(tmp_path / "run.oodd.mcap"), metadata={"artifact_path": "model.oodd"})


def test_sidecar_path():
    assert ann.sidecar_path("logs/run.mcap") == "logs/run.oodd.mcap"
    assert ann.sidecar_path("run") == "run.oodd.mcap"


def test_schemas_channels_and_metadata_are_what_foxglove_reads(sidecar, scan):
    from mcap.reader import make_reader

    with open(sidecar, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        records = [(m.name, m.metadata) for m in reader.iter_metadata()]
    # one record, so generic tools (the mcap CLI, Foxglove's metadata view) show one
    assert [name for name, _ in records] == [ann.SIDECAR_METADATA]
    md = dict(records)
    topics = {c.topic: (c.message_encoding, summary.schemas[c.schema_id]) for c in summary.channels.values()}
    assert set(topics) == {ann.SNIPPET_TOPIC, ann.SPAN_TOPIC, ann.EVENT_TOPIC, ann.STEP_TOPIC}
    for enc, schema in topics.values():
        assert enc == "json" and schema.encoding == "jsonschema"
        assert json.loads(schema.data)["title"] == schema.name
    assert topics[ann.EVENT_TOPIC][1].name == "foxglove.Log"
    assert topics[ann.SNIPPET_TOPIC][1].name == "oodd_logs.SnippetAnnotation"

    rec = md[ann.SIDECAR_METADATA]
    assert all(isinstance(v, str) for v in rec.values())
    assert rec["input_file"] == "run.mcap" and rec["input_sha256"] == scan.input_sha256
    assert rec["artifact_sha256"] == scan.artifact_sha256 and rec["artifact_path"] == "model.oodd"
    assert json.loads(rec["detectors"]) == ["mask0", "mask1"]
    assert rec["snippet_len"] == "8" and rec["context_len"] == "3" and rec["threshold_method"] == "intervals"
    # +/-inf interval ends are JSON null (JSON has no Infinity)
    assert json.loads(rec["intervals"]) == [[[0.5, 0.6], [1.0, None]], [[None, 0.01], [2.0, None]]]
    assert json.loads(rec["masks"])[0] == "00010111"
    assert json.loads(rec["unscanned"]) == [{"episode_id": 1, "num_observations": 5}]
    assert rec["complete"] == "true" and rec["num_snippets"] == str(sum(e.num_snippets for e in scan.episodes))
    # the snippet channel repeats what identifies the scan (a cut file has only that)
    snip = next(c for c in summary.channels.values() if c.topic == ann.SNIPPET_TOPIC)
    assert snip.metadata == {k: rec[k] for k in ann.CHANNEL_METADATA_KEYS}


def test_events_follow_foxglove_log_schema(sidecar):
    """Every /oodd/events message has exactly the published foxglove.Log fields, with Foxglove's
    JSON encodings: a time as {sec, nsec}, the level as the enum's integer."""
    schema = ann.LOG_SCHEMA
    assert schema["title"] == "foxglove.Log"
    assert set(schema["properties"]) == {"timestamp", "level", "message", "name", "file", "line"}
    levels = {c["title"]: c["const"] for c in schema["properties"]["level"]["oneOf"]}
    assert levels == {"UNKNOWN": 0, "DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "FATAL": 5}
    assert levels["WARNING"] == ann.LOG_LEVEL_WARNING
    events = _messages(sidecar)[ann.EVENT_TOPIC]
    assert events
    for _t, _p, ev in events:
        assert set(ev) == set(schema["required"])
        assert set(ev["timestamp"]) == {"sec", "nsec"} and 0 <= ev["timestamp"]["nsec"] <= 999_999_999
        assert type(ev["level"]) is int and ev["level"] in levels.values()
        assert isinstance(ev["message"], str) and type(ev["line"]) is int and ev["line"] >= 0


def test_every_schema_field_is_described(sidecar):
    from mcap.reader import make_reader

    with open(sidecar, "rb") as f:
        summary = make_reader(f).get_summary()
    for schema in summary.schemas.values():
        doc = json.loads(schema.data)
        assert doc.get("description"), schema.name
        for name, prop in doc["properties"].items():
            assert prop.get("description"), (schema.name, name)


def test_messages_are_time_ordered_and_placed_at_the_right_times(sidecar, scan):
    msgs = _messages(sidecar)
    for topic, rows in msgs.items():
        times = [t for t, _, _ in rows]
        assert times == sorted(times), topic
        assert all(t == p for t, p, _ in rows), topic  # publish_time = log_time

    snippets = msgs[ann.SNIPPET_TOPIC]
    assert len(snippets) == sum(e.num_snippets for e in scan.episodes)
    by_key = {(m["episode_id"], m["first_step"]): (t, m) for t, _, m in snippets}
    for ep in scan.episodes:
        for k, s in enumerate(ep.snippet_start):
            t, m = by_key[(ep.episode_id, int(s))]
            assert t == ep.log_times_ns[s - ep.first_step] == m["first_log_time_ns"]  # snippet's first step
            assert m["last_step"] == s + scan.snippet_len - 1
            assert m["last_log_time_ns"] == ep.log_times_ns[s + scan.snippet_len - 1 - ep.first_step]
            assert m["errors"] == ep.errors[k].tolist() and m["verdicts"] == ep.verdicts[k].tolist()
            assert m["flagged"] == bool(ep.flagged[k]) and m["score"] == ep.score[k]

    spans = scan.spans
    assert spans, "fixture must contain a flagged span"
    # stamped at the alarm (the last step of the first flagged window), never at the evidence start
    assert [(t, m["detected_at"], m["evidence_start"], m["first_step"], m["last_step"], m["length"])
            for t, _, m in msgs[ann.SPAN_TOPIC]] == [
        (s.detected_at_ns, s.detected_at, s.first_step, s.first_step, s.last_step, s.length) for s in spans
    ]
    for t, _, m in msgs[ann.SPAN_TOPIC]:
        assert m["detected_at"] == m["evidence_start"] + scan.snippet_len - 1 and t == m["detected_at_ns"] > m["start_ns"]
    events = msgs[ann.EVENT_TOPIC]
    assert len(events) == len(spans)
    for (t, _, ev), s in zip(events, spans, strict=True):
        assert t == s.detected_at_ns
        assert ev["timestamp"]["sec"] * 1_000_000_000 + ev["timestamp"]["nsec"] == s.detected_at_ns
        assert ev["level"] == ann.LOG_LEVEL_WARNING and ev["name"] == "oodd-logs" and ev["file"] == "run.mcap"
        assert f"alarm at step {s.detected_at}" in ev["message"]
        assert f"evidence from step {s.first_step}" in ev["message"]
        assert f"detectors {', '.join(s.detectors)}" in ev["message"] and f"peak {s.peak_score:.4g}" in ev["message"]


def test_step_trace_scores_the_snippet_that_ends_there(sidecar, scan):
    steps = {(m["episode_id"], m["step"]): m for _, _, m in _messages(sidecar)[ann.STEP_TOPIC]}
    assert len(steps) == sum(len(e.observations) for e in scan.episodes)
    ep = scan.episodes[1]
    for k, s in enumerate(ep.snippet_start):
        m = steps[(ep.episode_id, int(s) + scan.snippet_len - 1)]
        assert m["score"] == ep.score[k] and m["flagged"] == bool(ep.flagged[k])
    # before the first snippet ends nothing is known yet
    assert steps[(ep.episode_id, ep.first_step)]["score"] is None
    sp = ep.spans[0]
    assert steps[(ep.episode_id, sp.first_step)]["in_span"] and not steps[(ep.episode_id, sp.first_step - 1)]["in_span"]


def test_round_trip_is_exact(sidecar, scan):
    sc = ann.read_sidecar(sidecar)
    assert not sc.damaged and sc.warnings == []
    assert sc.detector_names == scan.detector_names
    cat = {
        k: np.concatenate([getattr(e, k) for e in scan.episodes])
        for k in ("errors", "verdicts", "scores", "flagged", "score")
    }
    np.testing.assert_array_equal(sc.errors, cat["errors"])  # floats survive JSON exactly (repr round-trips)
    np.testing.assert_array_equal(sc.verdicts, cat["verdicts"])
    np.testing.assert_array_equal(sc.scores, cat["scores"])
    np.testing.assert_array_equal(sc.flagged, cat["flagged"])
    np.testing.assert_array_equal(sc.score, cat["score"])
    np.testing.assert_array_equal(sc.first_step, np.concatenate([e.snippet_start for e in scan.episodes]))
    assert sc.spans == scan.spans  # attribution included
    assert sc.spans[0].attribution and sc.spans[0].attribution[0][0] == "v"
    assert sc.feature_names == scan.feature_names == ["x", "v", "t", "action"]
    feats = np.concatenate([e.feature_errors for e in scan.episodes])
    np.testing.assert_array_equal(sc.feature_errors, feats)  # NaN (the action) reads back as NaN
    assert np.isnan(sc.feature_errors[:, 3]).all() and np.isfinite(sc.feature_errors[:, :3]).all()
    assert sc.span_detectors[0] == ["mask0", "mask1"]
    assert sc.num_events == len(scan.spans)
    assert sc.intervals == scan.intervals and sc.thresholds == scan.thresholds
    assert sc.unscanned == scan.unscanned


def test_non_finite_values_become_null_and_read_back_as_nan(scan, tmp_path):
    scan.episodes[0].errors[2, 1] = math.nan
    scan.episodes[0].score[3] = math.inf
    p = ann.write_sidecar(scan, str(tmp_path / "x.oodd.mcap"))
    msgs = [m for _, _, m in _messages(p)[ann.SNIPPET_TOPIC] if m["episode_id"] == 0]
    assert msgs[2]["errors"][1] is None and msgs[3]["score"] is None
    sc = ann.read_sidecar(p)
    assert math.isnan(sc.errors[2, 1]) and math.isnan(sc.score[3])


def test_writes_are_deterministic(scan, tmp_path):
    a = ann.write_sidecar(scan, str(tmp_path / "a.oodd.mcap"))
    b = ann.write_sidecar(scan, str(tmp_path / "b.oodd.mcap"))
    assert open(a, "rb").read() == open(b, "rb").read()
    small = ann.write_sidecar(scan, str(tmp_path / "c.oodd.mcap"), steps=False)
    assert ann.STEP_TOPIC not in _messages(small) and os.path.getsize(small) < os.path.getsize(a)


def test_streaming_writer_gives_the_same_file_as_the_batch_one(scan, sidecar, tmp_path):
    """As a scan sink: episodes one at a time, the FileScan keeping only their spans."""
    light = make_scan(scan.path)
    light.episodes, light.unscanned = [], []
    w = ann.SidecarWriter(str(tmp_path / "stream.oodd.mcap"), metadata={"artifact_path": "model.oodd"})
    w.begin_file(light)
    for ep in scan.episodes:
        w.add_episode(light, ep)
        light.episodes.append(EpisodeScan(ep.episode_id, ep.first_step, *[np.zeros(0)] * 9, spans=ep.spans))
    light.unscanned = list(scan.unscanned)  # known only once the file has been read
    out = w.finish_file(light)
    assert open(out, "rb").read() == open(sidecar, "rb").read()
    md = ann.read_sidecar(out).metadata
    assert md["complete"] == "true" and md["num_snippets"] == str(sum(e.num_snippets for e in scan.episodes))


def test_aborted_stream_leaves_nothing(scan, tmp_path):
    w = ann.SidecarWriter(str(tmp_path / "x.oodd.mcap"))
    w.begin_file(scan)
    w.add_episode(scan, scan.episodes[0])
    assert len(os.listdir(tmp_path)) == 1  # the temporary file
    w.abort()
    assert os.listdir(tmp_path) == []


def test_failed_write_leaves_nothing_and_never_touches_the_log(scan, tmp_path):
    out = tmp_path / "bad.oodd.mcap"
    scan.episodes[1].errors = scan.episodes[1].errors[:, :1]  # wrong shape: a bug upstream
    with pytest.raises(ValueError, match="errors has shape"):
        ann.write_sidecar(scan, str(out))
    assert sorted(os.listdir(tmp_path)) == []
    log = tmp_path / "run.mcap"
    log.write_bytes(b"original")
    with pytest.raises(ConfigError, match="scanned log itself"):
        ann.write_sidecar(scan, str(log))
    assert log.read_bytes() == b"original"


def test_truncated_sidecar_salvages_what_came_before(scan, tmp_path):
    p = ann.write_sidecar(scan, str(tmp_path / "big.oodd.mcap"), chunk_size=2048)
    data = open(p, "rb").read()
    cut = tmp_path / "cut.oodd.mcap"
    cut.write_bytes(data[: len(data) // 2])
    sc = ann.read_sidecar(str(cut))
    assert sc.damaged and any("salvaged" in w for w in sc.warnings)
    # the record is written at the end and lost; the snippet channel still says what the file is
    assert sc.metadata["complete"] == "false" and sc.detector_names == scan.detector_names
    assert sc.metadata["input_sha256"] == scan.input_sha256 and "num_snippets" not in sc.metadata
    from oodd_logs.io.fileio import identify_file

    assert identify_file(str(cut)).kind == "sidecar"
    full = ann.read_sidecar(p)
    assert 0 < sc.num_snippets < full.num_snippets
    k = sc.num_snippets
    np.testing.assert_array_equal(sc.errors, full.errors[:k])


@pytest.mark.parametrize(
    "content, match",
    [
        (b"", "empty"),
        (b"not an mcap at all", "not an MCAP file"),
        (b"\x89MCAP0\r\n\x01\x02", "not an oodd-logs sidecar"),
    ],
)
def test_bad_files_raise_one_clear_error(tmp_path, content, match):
    p = tmp_path / "x.oodd.mcap"
    p.write_bytes(content)
    with pytest.raises(LogFormatError, match=match) as exc:
        ann.read_sidecar(str(p))
    assert str(p) in str(exc.value)


def test_episode_log_given_as_sidecar_is_named_as_such(tmp_path):
    header = LogHeader(
        "Toy-v0",
        SpaceSpec.from_dict({"type": "box", "shape": [2], "dtype": "float32", "low": [-1, -1], "high": [1, 1]}),
        None,
        10_000_000,
        {},
    )
    path = str(tmp_path / "run.mcap")
    with EpisodeWriter(path, header) as w:
        w.begin_episode()
        w.add_step([0.0, 0.0], None, 0.0, False, False, False)
        w.end_episode([0.1, 0.1])
    with pytest.raises(LogFormatError, match="looks like an episode log"):
        ann.read_sidecar(path)


def test_cli_lists_spans_as_table_and_json(sidecar, scan, tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["annotations", sidecar, "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    f = doc["files"][0]
    assert doc["failed"] == [] and f["snippets"] == sum(e.num_snippets for e in scan.episodes)
    assert f["spans"] == [s.to_dict() for s in scan.spans]
    for d, s in zip(f["spans"], scan.spans, strict=True):
        assert (d["detected_at"], d["detected_at_ns"], d["evidence_start"]) == (s.detected_at, s.detected_at_ns, s.first_step)
        assert d["detectors"] == list(s.detectors) and d["duration_s"] == pytest.approx((s.end_ns - s.start_ns) / 1e9)
    res = runner.invoke(main, ["annotations", sidecar])
    assert res.exit_code == 0
    s = scan.spans[0]
    assert f"{s.first_step}-{s.last_step}" in res.stdout and "run.mcap" in res.stdout
    # the table's time is the alarm's, never the evidence start's
    from datetime import datetime, timezone

    def clock(ns):
        return f"{datetime.fromtimestamp(ns // 10**9, tz=timezone.utc):%H:%M:%S}.{ns % 10**9 // 10**6:03d}"

    row = next(line for line in res.stdout.splitlines() if f"{s.first_step}-{s.last_step}" in line)
    assert f"{s.detected_at} at {clock(s.detected_at_ns)}" in row and clock(s.start_ns) not in row
    assert s.driven_by(1) in row  # the feature that leads the span's attribution, with its share

    bad = tmp_path / "bad.oodd.mcap"
    bad.write_bytes(b"garbage")
    res = runner.invoke(main, ["annotations", str(bad)])
    assert res.exit_code == 1 and res.stdout == ""
    assert res.stderr.strip().count("\n") == 0 and "not an MCAP file" in res.stderr
    res = runner.invoke(main, ["annotations", sidecar, str(bad), "--json"])
    assert res.exit_code == 1 and json.loads(res.stdout)["failed"][0]["file"] == str(bad)


def test_payloads_are_canonical_json_with_the_documented_key_order(scan, tmp_path):
    """The template-built payloads equal json.dumps of their own content (compact separators,
    float repr, null for non-finite values), keys in the documented order."""
    from mcap.reader import make_reader

    scan.episodes[0].errors[1, 0] = -math.inf
    scan.episodes[0].scores[4, 1] = -0.0
    scan.episodes[1].score[0] = 1e-300
    p = ann.write_sidecar(scan, str(tmp_path / "c.oodd.mcap"))
    keys = {
        ann.SNIPPET_TOPIC: ["episode_id", "first_step", "last_step", "first_log_time_ns", "last_log_time_ns",
                            "errors", "verdicts", "scores", "flagged", "score", "feature_errors"],
        ann.STEP_TOPIC: ["episode_id", "step", "score", "flagged", "in_span"],
        ann.SPAN_TOPIC: ["episode_id", "rule", "detected_at", "detected_at_ns", "evidence_start", "first_step",
                         "last_step", "start_ns", "end_ns", "length", "duration_s", "num_snippets", "peak_score",
                         "detectors", "attribution"],
    }
    seen = dict.fromkeys(keys, 0)
    with open(p, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages(log_time_order=False):
            doc = json.loads(msg.data)
            assert msg.data == json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
            if ch.topic in keys:
                assert list(doc) == keys[ch.topic]
                seen[ch.topic] += 1
    assert seen[ann.SNIPPET_TOPIC] == sum(e.num_snippets for e in scan.episodes)
    assert seen[ann.STEP_TOPIC] == sum(len(e.log_times_ns) for e in scan.episodes)
    assert seen[ann.SPAN_TOPIC] == len(scan.spans)
    first = [m for _, _, m in _messages(p)[ann.SNIPPET_TOPIC] if m["episode_id"] == scan.episodes[0].episode_id]
    assert first[1]["errors"][0] is None and math.copysign(1, first[4]["scores"][1]) == -1
