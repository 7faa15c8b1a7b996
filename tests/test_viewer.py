"""The Rerun stream: written to an .rrd with save:, read back, compared with the FileScan."""

from __future__ import annotations

import collections
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from oodd_logs.errors import ConfigError
from oodd_logs.scan.results import EpisodeScan
from oodd_logs.testing.scans import START_NS, make_episode, make_scan
from oodd_logs.view import viewer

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


def _visible_series(path: str) -> dict[tuple[str, str], list[bool]]:
    """(view name, entity) -> the view's ``visible_series`` override for that entity."""
    from rerun.chunk import RrdReader

    r = RrdReader(path)
    (store,) = r.blueprints()
    names, hidden = {}, {}
    for c in r.stream(store=store).to_chunks():
        b = c.to_record_batch()
        if "ViewBlueprint:display_name" in b.schema.names:
            names[c.entity_path] = b.column("ViewBlueprint:display_name").to_pylist()[0][0]
        if "SeriesLines:visible_series" in b.schema.names:
            view, _, rest = c.entity_path.partition("/ViewContents/overrides")
            hidden[(view, rest.rpartition("/visualizers/")[0])] = b.column("SeriesLines:visible_series").to_pylist()[0]
    return {(names[v], e): vis for (v, e), vis in hidden.items()}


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
    want = {f"{base}/summary"}
    want |= {f"{e0}/{k}" for k in ("observations", "actions", "score", "flagged", "errors", "bounds", "verdict/ood")}
    assert want <= set(chunks)
    # every detector lives in the shared entities: none of its own
    assert not [p for p in chunks if any(d in p for d in scan.detector_names)]
    e2 = f"{base}/episode_2"
    # ground truth only where the log has labels; detections only where something was flagged
    assert f"{e2}/verdict/ground_truth" in chunks and f"{e0}/verdict/ground_truth" not in chunks
    assert f"{e2}/detections" in chunks and f"{e0}/detections" not in chunks


def test_snippet_values_sit_at_the_last_step_on_both_timelines(chunks, scan):
    ep = scan.episodes[1]
    e = viewer.episode_entity(scan, ep.episode_id)
    last = ep.snippet_start + scan.snippet_len - 1
    times = ep.log_times_ns[last - ep.first_step]
    d = _temporal(chunks, f"{e}/errors")
    np.testing.assert_array_equal(d["step"], last)
    np.testing.assert_array_equal(d[viewer.LOG_TIME_TIMELINE], times)  # ns survive exactly
    errors = np.array(d["Scalars:scalars"])
    assert errors.shape == (ep.num_snippets, len(scan.detector_names))
    for j in range(len(scan.detector_names)):
        np.testing.assert_array_equal(errors[:, j], ep.errors[:, j])  # series j is detector j
    names = _static(chunks, f"{e}/errors")["SeriesLines:names"]
    assert names == [[f"{n} error" for n in scan.detector_names]]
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
    # mask0 intervals [0.5, 0.6] and [1.0, inf): three finite ends; mask1 (-inf, 0.01] and
    # [2, inf): two, the -inf end is not drawn; all five as constant lines of one entity
    d = _temporal(chunks, f"{e}/bounds")
    last = ep.snippet_start + scan.snippet_len - 1
    assert d["step"] == [last[0], last[-1]]  # a constant line spanning the error series
    np.testing.assert_array_equal(np.array(d["Scalars:scalars"]), np.tile([0.5, 0.6, 1.0, 0.01, 2.0], (2, 1)))
    names = _static(chunks, f"{e}/bounds")["SeriesLines:names"][0]
    assert len(names) == 5 and names[0].startswith("mask0") and names[3].startswith("mask1")
    assert "start" in names[0] and "end" in names[1] and "end" in names[3] and "start" in names[4]


def _replay(d: dict, at_steps: np.ndarray, lane: int, on: str) -> np.ndarray:
    """A lane's state at each of ``at_steps``: the latest change at or before it."""
    states = [row[lane] for row in d["StateChange:state"]]
    return np.array([states[np.searchsorted(d["step"], s, side="right") - 1] == on for s in at_steps])


def test_state_lanes_change_exactly_where_the_verdicts_do(chunks, scan):
    ep = scan.episodes[1]
    e = viewer.episode_entity(scan, ep.episode_id)
    last = ep.snippet_start + scan.snippet_len - 1
    d = _temporal(chunks, f"{e}/verdict/ood")
    m = len(scan.detector_names)
    assert viewer.verdict_lane_names(scan) == ["combined", *scan.detector_names]
    assert all(len(row) == m + 1 for row in d["StateChange:state"])  # one lane per instance
    # replaying lane 0 gives the combined verdict at every snippet, lane 1 + j detector j's
    np.testing.assert_array_equal(_replay(d, last, 0, "combined: OOD"), ep.flagged)
    for j, name in enumerate(scan.detector_names):
        np.testing.assert_array_equal(_replay(d, last, 1 + j, f"{name}: OOD"), ep.verdicts[:, j])
    rows = [tuple(r) for r in d["StateChange:state"]]
    assert all(a != b for a, b in zip(rows[:-1], rows[1:], strict=True))  # only changes are sent
    config = _static(chunks, f"{e}/verdict/ood")["StateConfiguration:values"][0]
    assert set(config) == {f"{n}: {s}" for n in viewer.verdict_lane_names(scan) for s in ("ID", "OOD")}
    truth = _temporal(chunks, f"{e}/verdict/ground_truth")
    assert [s[0] for s in truth["StateChange:state"]] == ["normal", "perturbed"]
    assert truth["step"][1] == 30  # the fixture's onset


def test_alarm_text_at_detected_at_and_lane_over_the_evidence(chunks, scan):
    ep = scan.episodes[1]
    e = viewer.episode_entity(scan, ep.episode_id)
    d = _temporal(chunks, f"{e}/detections")
    assert ep.spans and d["step"] == [s.detected_at for s in ep.spans]
    # the alarm sits where the first flagged window ends, on both timelines
    first = int(np.flatnonzero(ep.flagged)[0])
    assert d["step"][0] == ep.snippet_start[first] + scan.snippet_len - 1
    assert d[viewer.LOG_TIME_TIMELINE] == [s.detected_at_ns for s in ep.spans]
    assert all(lvl == ["WARN"] for lvl in d["TextLog:level"])
    s0 = ep.spans[0]
    assert f"alarm at step {s0.detected_at}" in d["TextLog:text"][0][0]
    assert f"evidence from step {s0.first_step}" in d["TextLog:text"][0][0]
    lane = _temporal(chunks, f"{e}/verdict/alarm")
    changes = [(step, state[0]) for step, state in zip(lane["step"], lane["StateChange:state"], strict=True)]
    want = []
    for s in ep.spans:
        want += [(s.first_step, "alarm: evidence (not yet known)"), (s.detected_at, "alarm: raised")]
        if s.last_step + 1 < ep.first_step + len(ep.log_times_ns):
            want.append((s.last_step + 1, "alarm: none"))
    assert changes == want
    assert f"{viewer.episode_entity(scan, 0)}/verdict/alarm" not in chunks  # nothing flagged there


def _scan_with(num_detectors: int, path: str, episodes: int = 3):
    """The fixture's scan with ``num_detectors`` detectors (each one OOD interval) and
    ``episodes`` episodes, every other one perturbed."""
    rng = np.random.default_rng(num_detectors)
    thr = tuple(float(t) for t in rng.uniform(0.5, 2.0, num_detectors))
    scan = make_scan(path)
    scan.detector_names = [f"mask{j}" for j in range(num_detectors)]
    scan.masks = rng.random((num_detectors, scan.snippet_len)) < 0.5
    scan.intervals = [[(-float("inf"), 0.01), (t, float("inf"))] for t in thr]
    scan.thresholds = list(thr)
    scan.episodes = [
        make_episode(rng, i, 30, thresholds=thr, onset=15 if i % 2 else None, t0_ns=START_NS + i * 10**9)
        for i in range(episodes)
    ]
    return scan


def test_chunks_per_episode_do_not_grow_with_the_number_of_detectors(tmp_path):
    """The .rrd footer keeps a row per chunk until the file closes: an episode must cost the
    same few chunks whether the artifact has 2 detectors or 6."""
    from rerun.chunk import RrdReader

    per_episode = {}
    for m in (2, 6):
        scan = _scan_with(m, str(tmp_path / f"m{m}.mcap"))
        path = str(tmp_path / f"m{m}.rrd")
        with viewer.recording(f"save:{path}") as rec:
            viewer.log_scan(rec, scan, blueprint=False)
        counts = collections.Counter()
        for c in RrdReader(path).stream().filter(content="/oodd/**").to_chunks():
            if "/episode_" in c.entity_path:
                counts[c.entity_path.split("/")[3]] += 1
        assert sorted(counts) == [f"episode_{i}" for i in range(3)]
        per_episode[m] = [counts[f"episode_{i}"] for i in range(3)]
        d = _temporal(_read(path), f"{viewer.episode_entity(scan, 1)}/errors")
        np.testing.assert_array_equal(np.array(d["Scalars:scalars"]), scan.episodes[1].errors)  # (S, M)
    assert per_episode[2] == per_episode[6]
    # 7 entities x (style + data), plus ground truth (2), the alarm lane (2), the detections (1)
    # and the per-variable errors (2) when perturbed
    assert per_episode[2] == [14, 21, 14]


def test_blueprint_and_recording_id(rrd, scan):
    from rerun.chunk import RrdReader

    r = RrdReader(rrd)
    (store,) = r.recordings()
    assert store.application_id == "oodd-logs" and store.recording_id == viewer.recording_id_for(scan)
    assert len(r.blueprints()) == 1
    # the id is a function of the log's bytes, nothing else: not its path, not the model
    other = make_scan("elsewhere/copy.mcap", seed=5)
    other.artifact_sha256 = "c" * 64
    assert viewer.recording_id_for(other) == viewer.recording_id_for(scan)
    other.input_sha256 = "d" * 64
    assert viewer.recording_id_for(other) != viewer.recording_id_for(scan)
    # the timeline of log times is named as Rerun's MCAP importer names it
    assert viewer.LOG_TIME_TIMELINE == "message_log_time"


def test_default_blueprint_lays_out_each_episode(rrd, scan):
    containers, views = _blueprint(rrd)
    assert {"run 1: overview", "episode 0", "episode 2 (1 OOD span)", "detector errors"} <= containers
    e = viewer.episode_entity(scan, 2)
    assert ("OOD verdicts: combined, per detector, ground truth", f"{e}/verdict") in views
    assert ("errors of all detectors", f"{e}/errors") in views
    assert ("mask1: error vs its OOD interval bounds", e) in views
    # that view shows mask1's error and its two bounds (of five) out of the shared entities
    vis = _visible_series(rrd)
    assert vis[("mask1: error vs its OOD interval bounds", f"{e}/errors")] == [False, True]
    assert vis[("mask1: error vs its OOD interval bounds", f"{e}/bounds")] == [False, False, False, True, True]
    assert vis[("mask0: error vs its OOD interval bounds", f"{e}/bounds")] == [True, True, True, False, False]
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
    for path_ in (f"{e}/errors", f"{e}/verdict/ood", f"{e}/observations"):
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


# ------------------------------------------------------------------------------ episode budget
# 12 episodes, cap 6: 4 logged whatever they hold, then 2 more only if flagged, then none.
_FLAGGED = {1, 5, 7, 9, 10}
_LOGGED = {0, 1, 2, 3, 5, 7}


def _budget_scan(path: str):
    scan = _scan_with(2, path, episodes=0)
    rng = np.random.default_rng(3)
    thr = tuple(scan.thresholds)
    eps = [
        make_episode(rng, i, 30, thresholds=thr, onset=15 if i in _FLAGGED else None, t0_ns=START_NS + i * 10**9)
        for i in range(12)
    ]
    # the fixture flags exactly the perturbed episodes (normal scores stay below 0.8 x threshold)
    assert {e.episode_id for e in eps if e.flagged.any()} == _FLAGGED
    return scan, eps


@pytest.fixture(scope="module")
def budget_rrd(tmp_path_factory):
    folder = tmp_path_factory.mktemp("budget")
    scan, eps = _budget_scan(str(folder / "long.mcap"))
    path = str(folder / "long.rrd")
    with viewer.recording(f"save:{path}") as rec:
        sink = viewer.RerunSink(rec, max_detailed_episodes=6, sidecar="long.oodd.mcap")
        sink.begin_file(scan)
        for ep in eps:  # as the scan streams: the sink sees one episode at a time
            sink.add_episode(scan, ep)
            scan.episodes.append(ep)
        sink.finish_file(scan)
    return scan, path, sink.warnings


def test_budget_logs_early_episodes_then_only_flagged_then_none(budget_rrd):
    scan, path, _ = budget_rrd
    got = _read(path)
    logged = {int(p.split("/")[3][len("episode_") :]) for p in got if "/episode_" in p}
    assert logged == _LOGGED
    # a logged episode is logged whole, detections included
    assert f"{viewer.episode_entity(scan, 7)}/detections" in got
    # the default layout has tabs only for what is in the file
    containers, _ = _blueprint(path)
    tabs = {int(c.split()[1]) for c in containers if c.startswith("episode ")}
    assert tabs == _LOGGED


def test_budget_summary_and_warnings_say_what_was_left_out(budget_rrd):
    scan, path, warnings = budget_rrd
    got = _read(path)
    text = _static(got, f"{viewer.file_entity(scan)}/summary")["TextDocument:text"][0][0]
    assert "6 of 12 scanned episodes are logged here" in text
    assert "episodes 0-3: all 4 logged in full" in text
    assert (
        "episodes 4-7: only flagged episodes logged: 2 flagged episodes logged, 2 unflagged episodes not logged" in text
    )
    assert "episodes 8-11: the budget was full: 4 episodes not logged (2 flagged, 2 unflagged)" in text
    assert "flagged episodes not logged: 9, 10" in text
    assert "`long.oodd.mcap`" in text
    # one TextLog where each rule first leaves an episode out: episode 4 (unflagged), episode 8 (full)
    rows = [d for static, d in got[f"{viewer.file_entity(scan)}/recording_budget"] if not static]
    assert sorted(r["step"][0] for r in rows) == [0, 0]
    by_time = sorted((r[viewer.LOG_TIME_TIMELINE][0], r["TextLog:text"][0][0], r["TextLog:level"][0][0]) for r in rows)
    assert [t for t, _, _ in by_time] == [scan.episodes[4].log_times_ns[0], scan.episodes[8].log_times_ns[0]]
    assert by_time[0][1].startswith("episode 4: 4 episodes logged in full; from here on only")
    assert by_time[1][1].startswith("episode 8: the recording holds max_detailed_episodes = 6")
    assert {lvl for _, _, lvl in by_time} == {"WARN"}
    (line,) = warnings
    assert line.startswith(f"{scan.path}: the Rerun recording holds 6 of 12 scanned episodes")
    assert "4 unflagged and 2 flagged episodes not logged" in line and "long.oodd.mcap" in line


def test_no_budget_note_when_everything_fits(chunks, scan, tmp_path):
    text = _static(chunks, f"{viewer.file_entity(scan)}/summary")["TextDocument:text"][0][0]
    assert "Not every episode" not in text
    assert not [p for p in chunks if p.endswith("/recording_budget")]
    long, eps = _budget_scan(str(tmp_path / "long.mcap"))
    long.episodes = eps
    with viewer.recording(f"save:{tmp_path / 'all.rrd'}") as rec:
        assert viewer.log_scan(rec, long, blueprint=False, max_detailed_episodes=None) == []
        assert viewer.log_scan(rec, long, blueprint=False, max_detailed_episodes=18) == []
    with pytest.raises(ConfigError, match="max_detailed_episodes"):
        viewer.RerunSink(None, max_detailed_episodes=-1)


def test_budget_warning_reaches_the_scan_result(tmp_path, monkeypatch, tiny_model):
    """End to end: a scan whose .rrd cannot hold every episode says so in its result (and --json)."""
    from _scanjob_data import write_wild_log

    from oodd_logs.scan.core import ScanConfig
    from oodd_logs.scan.job import ScanJob, run_scan

    model = tiny_model.fitted
    log = str(tmp_path / "wild.mcap")
    write_wild_log(log, episodes=5, steps=20)  # every episode flagged
    # the scan job builds its own sink: give it a cap of 3 (2 in full, 1 more if flagged)
    monkeypatch.setitem(viewer.RerunSink.__init__.__kwdefaults__, "max_detailed_episodes", 3)
    job = ScanJob(model=model, config=ScanConfig(device="cpu"), rerun="save", out_dir=str(tmp_path / "out"))
    (r,) = run_scan([log], job).files
    assert r.counts["episodes"] == 5 and r.counts["flagged"] > 0
    want = f"{log}: the Rerun recording holds 3 of 5 scanned episodes"
    assert [w for w in r.outcome.scan.warnings if w.startswith(want)]
    assert any(w.startswith(want) for w in r.to_dict()["warnings"])
    assert r.sidecar in r.outcome.scan.warnings[-1]
    got = _read(r.rerun[len("save:") :])
    assert {p.split("/")[3] for p in got if "/episode_" in p} == {"episode_0", "episode_1", "episode_2"}
