"""scan_file on its own: spans, short episodes, damaged logs, interrupted scans, stride."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import write_toy_log

from oodd_logs.detect.alarms import events_any_detector
from oodd_logs.model.artifact import Artifact
from oodd_logs.scan.core import ScanConfig, scan_file


@pytest.fixture(scope="module")
def fitted(tiny_model):
    return tiny_model.dir, Artifact.load(tiny_model.fitted)


def test_thesis_spans_union_touching_windows():
    starts = np.arange(10, 30)
    flagged = np.zeros(20, dtype=bool)
    flagged[[0, 1, 2, 10, 19]] = True  # windows 10-17,11-18,12-19 ; 20-27 touches 12-19 -> one span; 29-36 separate
    score = np.linspace(0, 1, 20)
    steps = np.arange(0, 40)
    times = steps * 10
    spans = events_any_detector(7, starts, flagged, score, 8, int(steps[0]), times)
    assert [(s.first_step, s.last_step, s.num_snippets) for s in spans] == [(10, 27, 4), (29, 36, 1)]
    assert spans[0].start_ns == 100 and spans[1].end_ns == 360
    assert spans[1].peak_score == pytest.approx(1.0)
    # detected where the first window of each span ends; no detectors named without verdicts
    assert [(s.detected_at, s.detected_at_ns) for s in spans] == [(17, 170), (36, 360)]
    assert spans[0].detectors == ()
    verdicts = np.zeros((20, 3), dtype=bool)
    verdicts[[0, 10], 2] = True
    verdicts[[1, 2, 19], 0] = True
    named = events_any_detector(7, starts, flagged, score, 8, int(steps[0]), times, verdicts, ["a", "b", "c"])
    assert [s.detectors for s in named] == [("a", "c"), ("a",)]


def test_thesis_spans_match_the_fixture_oracle():
    """The library's spans equal the independent merge of the synthetic fixture, field by field."""
    from oodd_logs.testing.scans import make_scan

    scan = make_scan()
    for ep in scan.episodes:
        got = events_any_detector(ep.episode_id, ep.snippet_start, ep.flagged, ep.score, scan.snippet_len,
                                  ep.first_step, ep.log_times_ns, ep.verdicts, scan.detector_names)
        # the fixture's spans also carry an attribution, which the alarm rule does not make
        assert got == [replace(sp, attribution=()) for sp in ep.spans]
    assert scan.spans


def test_scan_counts_and_spans_match_the_arrays(fitted, tmp_path):
    d, art = fitted
    write_toy_log(tmp_path / "t.mcap", episodes=2, steps=50, seed=3, onset=20)
    out = scan_file(tmp_path / "t.mcap", art, ScanConfig(keep_arrays=True))
    sc = out.scan
    delta = art.config.context_len + art.config.recon_len
    assert [e.num_snippets for e in sc.episodes] == [51 - delta + 1] * 2
    for ep, summ in zip(sc.episodes, out.summaries, strict=True):
        np.testing.assert_array_equal(ep.flagged, ep.verdicts.any(axis=1))
        np.testing.assert_allclose(ep.score, ep.scores.max(axis=1))
        assert summ.flagged == int(ep.flagged.sum())
        assert sum(s.num_snippets for s in ep.spans) == summ.flagged
        assert summ.onset_step == 20


def test_stride_subsamples_the_same_snippets(fitted, tmp_path):
    _d, art = fitted
    write_toy_log(tmp_path / "t.mcap", episodes=1, steps=50, seed=4)
    full = scan_file(tmp_path / "t.mcap", art, ScanConfig(keep_arrays=True)).scan.episodes[0]
    every3 = scan_file(tmp_path / "t.mcap", art, ScanConfig(keep_arrays=True, stride=3)).scan.episodes[0]
    np.testing.assert_array_equal(every3.snippet_start, full.snippet_start[::3])
    np.testing.assert_allclose(every3.errors, full.errors[::3], rtol=1e-4, atol=1e-6)


def test_short_episodes_are_reported_not_dropped(fitted, tmp_path):
    _d, art = fitted
    write_toy_log(tmp_path / "short.mcap", episodes=2, steps=4, seed=5)
    out = scan_file(tmp_path / "short.mcap", art, ScanConfig())
    assert out.summaries == []
    assert out.scan.unscanned == [(0, 5), (1, 5)]
    assert out.to_dict()["unscanned"] == [{"episode_id": 0, "observations": 5}, {"episode_id": 1, "observations": 5}]


def test_damaged_log_is_scanned_as_far_as_it_reads(fitted, tmp_path):
    _d, art = fitted
    p = tmp_path / "full.mcap"
    write_toy_log(p, episodes=6, steps=200, chunk_size=2000, seed=6)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    out = scan_file(cut, art, ScanConfig())
    assert out.scan.damaged
    assert 1 <= len(out.summaries) < 6
    assert any("recovered" in w for w in out.scan.warnings)


def test_interrupted_scan_leaves_no_sidecar(fitted, tmp_path):
    from oodd_logs.view.sidecar import SidecarWriter

    _d, art = fitted
    write_toy_log(tmp_path / "t.mcap", episodes=3, steps=50, seed=7)
    side = tmp_path / "t.oodd.mcap"

    calls = {"n": 0}

    def interrupt(_summary):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        scan_file(tmp_path / "t.mcap", art, ScanConfig(), sinks=[SidecarWriter(side)], on_episode=interrupt)
    assert not side.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
