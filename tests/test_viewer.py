"""The Rerun stream: written to an .rrd with save:, read back, compared with the FileScan."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from _synthetic_scan import make_scan

from oodd_logs import viewer
from oodd_logs.errors import ConfigError
from oodd_logs.results import EpisodeScan

pytest.importorskip("rerun")


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    return make_scan(str(tmp_path_factory.mktemp("log") / "run 1.mcap"))


@pytest.fixture(scope="module")
def rrd(scan, tmp_path_factory):
    path = str(tmp_path_factory.mktemp("rrd") / "scan.rrd")
    with viewer.recording(f"save:{path}", recording_id=viewer.recording_id_for(scan)) as rec:
        viewer.log_scan(rec, scan)
    return path


def _read(path: str) -> dict[str, list[tuple[bool, dict]]]:
    """entity path -> list of (is_static, record batch as a python dict); timestamps as int ns."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out: dict[str, list[tuple[bool, dict]]] = {}
    for c in RrdReader(path).stream().filter(content="/oodd/**").to_chunks():
        b = c.to_record_batch()
        d = {}
        for name, col in zip(b.schema.names, b.columns, strict=True):
            # datetime objects hold only µs; the ns must come through as integers
            d[name] = col.cast(pa.int64()).to_pylist() if pa.types.is_timestamp(col.type) else col.to_pylist()
        out.setdefault(c.entity_path, []).append((c.is_static, d))
    return out


def _blueprint(path: str) -> tuple[set[str], set[tuple[str, str]]]:
    """(container names, (view name, view origin) pairs) of the file's blueprint."""
    from rerun.chunk import RrdReader

    r = RrdReader(path)
    (store,) = r.blueprints()
    containers, views = set(), set()
    for c in r.stream(store=store).to_chunks():
        b = c.to_record_batch()
        col = {n: b.column(n).to_pylist() for n in b.schema.names if n.endswith(("display_name", "space_origin"))}
        if "ContainerBlueprint:display_name" in col:
            containers.add(col["ContainerBlueprint:display_name"][0][0])
        if "ViewBlueprint:display_name" in col:
            views.add((col["ViewBlueprint:display_name"][0][0], col["ViewBlueprint:space_origin"][0][0]))
    return containers, views


@pytest.fixture(scope="module")
def chunks(rrd):
    return _read(rrd)


def _temporal(chunks, path: str) -> dict:
    """The one temporal chunk of an entity (send_columns sends a whole timeline at once)."""
    rows = [d for static, d in chunks[path] if not static]
    assert len(rows) == 1, f"{path}: {len(rows)} temporal chunks"
    return rows[0]


def _static(chunks, path: str) -> dict:
    rows = [d for static, d in chunks[path] if static]
    assert len(rows) == 1
    return rows[0]


def test_entity_paths_are_readable_and_complete(chunks, scan):
    base = viewer.file_entity(scan)
    assert base == "/oodd/run_1"  # the space is made path-safe
    e0 = f"{base}/episode_0"
    want = {f"{base}/summary", f"{e0}/observations", f"{e0}/actions", f"{e0}/score", f"{e0}/flagged"}
    want |= {f"{e0}/errors/{d}/{k}" for d in scan.detector_names for k in ("error", "bounds")}
    want |= {f"{e0}/verdict/{d}" for d in ["combined", *scan.detector_names]}
    assert want <= set(chunks)
    e2 = f"{base}/episode_2"
    # ground truth only where the log has labels; detections only where something was flagged
    assert f"{e2}/verdict/ground_truth" in chunks and f"{e0}/verdict/ground_truth" not in chunks
    assert f"{e2}/detections" in chunks and f"{e0}/detections" not in chunks


def test_snippet_values_sit_at_the_last_step_on_both_timelines(chunks, scan):
    ep = scan.episodes[1]
    e = viewer.episode_entity(scan, ep.episode_id)
    last = ep.snippet_start + scan.snippet_len - 1
    times = ep.log_times_ns[last - ep.first_step]
    for j, name in enumerate(scan.detector_names):
        d = _temporal(chunks, f"{e}/errors/{name}/error")
        np.testing.assert_array_equal(d["step"], last)
        np.testing.assert_array_equal(d["log_time"], times)  # ns survive exactly
        np.testing.assert_array_equal(np.concatenate(d["Scalars:scalars"]), ep.errors[:, j])
    d = _temporal(chunks, f"{e}/score")
    np.testing.assert_array_equal(np.concatenate(d["Scalars:scalars"]), ep.score)
    d = _temporal(chunks, f"{e}/flagged")
    np.testing.assert_array_equal(np.concatenate(d["Scalars:scalars"]), ep.flagged.astype(float))
    import rerun as rr

    step_after = rr.components.InterpolationMode.StepAfter.value
    assert _static(chunks, f"{e}/flagged")["SeriesLines:interpolation_mode"] == [[step_after]]


def test_observations_actions_and_interval_bounds(chunks, scan):
    ep = scan.episodes[1]
    e = viewer.episode_entity(scan, ep.episode_id)
    d = _temporal(chunks, f"{e}/observations")
    np.testing.assert_array_equal(d["step"], ep.steps)
    np.testing.assert_array_equal(np.array(d["Scalars:scalars"]), ep.observations)
    assert _static(chunks, f"{e}/observations")["SeriesLines:names"] == [scan.observation_names]
    d = _temporal(chunks, f"{e}/actions")
    np.testing.assert_array_equal(d["step"], ep.steps[:-1])
    np.testing.assert_array_equal(np.array(d["Scalars:scalars"]), ep.actions)
    # mask0 intervals [0.5, 0.6] and [1.0, inf): three finite ends drawn as constant lines
    d = _temporal(chunks, f"{e}/errors/mask0/bounds")
    last = ep.snippet_start + scan.snippet_len - 1
    assert d["step"] == [last[0], last[-1]]  # a constant line spanning the error series
    np.testing.assert_array_equal(np.array(d["Scalars:scalars"]), np.tile([0.5, 0.6, 1.0], (2, 1)))
    names = _static(chunks, f"{e}/errors/mask0/bounds")["SeriesLines:names"][0]
    assert len(names) == 3 and "start" in names[0] and "end" in names[1]
    # mask1 (-inf, 0.01] and [2, inf): the -inf end is not drawn
    d = _temporal(chunks, f"{e}/errors/mask1/bounds")
    np.testing.assert_array_equal(np.array(d["Scalars:scalars"])[0], [0.01, 2.0])


def test_state_lanes_change_exactly_where_the_verdict_does(chunks, scan):
    ep = scan.episodes[1]
    e = viewer.episode_entity(scan, ep.episode_id)
    last = ep.snippet_start + scan.snippet_len - 1
    d = _temporal(chunks, f"{e}/verdict/combined")
    states = [s[0] for s in d["StateChange:state"]]
    # replaying the lane gives the verdict at every snippet
    replay = np.array([states[np.searchsorted(d["step"], s, side="right") - 1] == "OOD" for s in last])
    np.testing.assert_array_equal(replay, ep.flagged)
    assert all(a != b for a, b in zip(states[:-1], states[1:], strict=True))  # only changes are sent
    truth = _temporal(chunks, f"{e}/verdict/ground_truth")
    assert [s[0] for s in truth["StateChange:state"]] == ["normal", "perturbed"]
    assert truth["step"][1] == 30  # the fixture's onset


def test_text_log_at_each_span_start(chunks, scan):
    ep = scan.episodes[1]
    d = _temporal(chunks, f"{viewer.episode_entity(scan, ep.episode_id)}/detections")
    assert d["step"] == [s.first_step for s in ep.spans]
    assert all(lvl == ["WARN"] for lvl in d["TextLog:level"])
    assert f"steps {ep.spans[0].first_step}-{ep.spans[0].last_step}" in d["TextLog:text"][0][0]


def test_blueprint_and_recording_id(rrd, scan):
    from rerun.chunk import RrdReader

    r = RrdReader(rrd)
    (store,) = r.recordings()
    assert store.application_id == "oodd-logs" and store.recording_id == viewer.recording_id_for(scan)
    assert len(r.blueprints()) == 1
    # the id is a function of the input and the artifact, nothing else
    other = make_scan(scan.path, seed=5)
    assert viewer.recording_id_for(other) == viewer.recording_id_for(scan)
    other.artifact_sha256 = "c" * 64
    assert viewer.recording_id_for(other) != viewer.recording_id_for(scan)


def test_default_blueprint_lays_out_each_episode(rrd, scan):
    containers, views = _blueprint(rrd)
    assert {"run 1: overview", "episode 0", "episode 2 (1 OOD span)", "detector errors"} <= containers
    e = viewer.episode_entity(scan, 2)
    assert ("OOD verdicts: combined, per detector, ground truth", f"{e}/verdict") in views
    assert ("mask1: error vs its OOD interval bounds", f"{e}/errors/mask1") in views
    assert ("actions", f"{e}/actions") in views and ("observations", f"{e}/observations") in views
    assert ("run 1: combined OOD score of every episode", viewer.file_entity(scan)) in views


def test_streaming_sink_sends_the_same_data(scan, chunks, tmp_path):
    """The scan hands episodes over one at a time and keeps only their spans; same result."""
    path = str(tmp_path / "stream.rrd")
    light = make_scan(scan.path)
    light.episodes = []
    with viewer.recording(f"save:{path}", recording_id=viewer.recording_id_for(scan)) as rec:
        sink = viewer.RerunSink(rec, max_episode_tabs=1)
        sink.begin_file(light)
        for ep in scan.episodes:
            sink.add_episode(light, ep)
            light.episodes.append(
                EpisodeScan(ep.episode_id, ep.first_step, np.zeros(0), None, *[np.zeros(0)] * 7, spans=ep.spans)
            )
        sink.finish_file(light)
    got = _read(path)
    assert set(got) == set(chunks)
    e = viewer.episode_entity(scan, 2)
    for path_ in (f"{e}/errors/mask0/error", f"{e}/verdict/combined", f"{e}/observations"):
        a, b = _temporal(got, path_), _temporal(chunks, path_)
        assert {k: v for k, v in a.items() if k != "rerun.controls.RowId"} == {
            k: v for k, v in b.items() if k != "rerun.controls.RowId"
        }
    containers, views = _blueprint(path)
    # one episode tab allowed: the flagged one wins; its actions view survives the light episodes
    assert "episode 2 (1 OOD span)" in containers and "episode 0" not in containers
    assert ("actions", f"{e}/actions") in views


def test_rrd_verifies_with_the_rerun_cli(rrd):
    exe = shutil.which("rerun") or os.path.join(os.path.dirname(sys.executable), "rerun")
    if not os.path.exists(exe):
        pytest.skip("rerun binary not on PATH")
    res = subprocess.run([exe, "rrd", "verify", rrd], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr


def test_targets_are_parsed_and_bad_ones_refused(tmp_path):
    assert viewer.open_recording("none") is None
    for bad in ("save:", "spawn:now", "file:x.rrd", ""):
        with pytest.raises(ConfigError, match="viewer target"):
            viewer.open_recording(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        viewer.open_recording(f"save:{tmp_path}/missing/x.rrd")


def test_failed_logging_leaves_no_partial_rrd(scan, tmp_path):
    path = tmp_path / "x.rrd"
    with pytest.raises(RuntimeError, match="boom"):
        with viewer.recording(f"save:{path}") as rec:
            viewer.log_scan(rec, scan, blueprint=False)
            raise RuntimeError("boom")
    assert os.listdir(tmp_path) == []
