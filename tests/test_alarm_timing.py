"""An alarm is placed where the data could show it: the last step of its first flagged window.

A real scan of a log whose dynamics change at a known step, checked in the library result, the
sidecar read back, ``scan --json`` and the scan table.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from oodd_logs.cli.main import main
from oodd_logs.io.logformat import EpisodeWriter, LogHeader
from oodd_logs.io.spaces import SpaceSpec
from oodd_logs.view.sidecar import EVENT_TOPIC, SPAN_TOPIC, read_sidecar

ONSET = 24  #: first perturbed transition: observations from ONSET + 1 on are far off the training data
STEPS = 50


def write_change_log(path, *, episodes: int = 2, seed: int = 2) -> None:
    """Toy oscillator dynamics (as the model was trained on) until ``ONSET``, then states that
    jump around at 100x the training scale, labelled as perturbed."""
    rng = np.random.default_rng(seed)
    header = LogHeader("Toy-v0", SpaceSpec.box([-np.inf] * 2, [np.inf] * 2), SpaceSpec.discrete(3), 20_000_000, {})
    w = EpisodeWriter(path, header)
    for _ in range(episodes):
        w.begin_episode({"onset_step": str(ONSET)})
        x = rng.normal(size=2).astype(np.float32)
        for t in range(STEPS):
            a = int(rng.integers(3))
            w.add_step(x, a, 0.0, False, False, t >= ONSET)
            if t >= ONSET:
                x = rng.normal(scale=100.0, size=2).astype(np.float32)
            else:
                x = np.array([x[0] + 0.1 * x[1], x[1] - 0.1 * x[0] + 0.01 * (a - 1)], np.float32)
        w.end_episode(x, True)
    w.finish()


@pytest.fixture(scope="module")
def scanned(tmp_path_factory, tiny_model):
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.scan.core import ScanConfig, scan_file

    root = tmp_path_factory.mktemp("timing")
    model = tiny_model.fitted
    log = str(root / "change.mcap")
    write_change_log(log)
    outcome = scan_file(log, Artifact.load(model), ScanConfig(device="cpu", keep_arrays=True, alarm_rule="any-detector"))
    runner = CliRunner()
    res_json = runner.invoke(main, ["scan", log, "--model", model, "--rerun", "none", "--json", "--alarm-rule", "any-detector"])
    assert res_json.exit_code == 0, res_json.output
    # wide enough that no cell wraps
    res_table = runner.invoke(main, ["scan", log, "--model", model, "--rerun", "none", "--force", "--alarm-rule", "any-detector"], env={"COLUMNS": "200"})
    assert res_table.exit_code == 0, res_table.output
    return log, outcome, json.loads(res_json.stdout), res_table.stdout


def _expected(scan, ep):
    """Each span's (evidence start, detected at, detectors), worked out from the snippet arrays."""
    delta = scan.snippet_len
    out = []
    for sp in ep.spans:
        inside = ep.flagged & (ep.snippet_start >= sp.first_step) & (ep.snippet_start + delta - 1 <= sp.last_step)
        k = np.flatnonzero(inside)
        fired = ep.verdicts[k].any(axis=0)
        out.append((int(ep.snippet_start[k[0]]), int(ep.snippet_start[k[0]]) + delta - 1,
                    tuple(n for n, f in zip(scan.detector_names, fired, strict=True) if f)))
    return out


def test_library_spans_are_detected_at_the_end_of_their_first_window(scanned):
    _log, outcome, _doc, _table = scanned
    scan = outcome.scan
    assert all(ep.spans for ep in scan.episodes), "the change must be flagged in every episode"
    for ep, summ in zip(scan.episodes, outcome.summaries, strict=True):
        first_flagged = int(np.flatnonzero(ep.flagged)[0])
        first = ep.spans[0]
        # the first alarm: the last step of the first flagged window, after the change began
        assert first.detected_at == ep.snippet_start[first_flagged] + scan.snippet_len - 1
        assert first.evidence_start == ep.snippet_start[first_flagged] == first.first_step
        # the window that raised it starts before the change: its first step is no alarm time
        assert first.evidence_start < ONSET <= first.detected_at
        assert summ.first_detection_step == first.detected_at and summ.evidence_start == first.evidence_start
        assert summ.first_detection_ns == first.detected_at_ns == ep.log_times_ns[first.detected_at - ep.first_step]
        assert summ.onset_step == ONSET and summ.onset_delay == first.detected_at - ONSET
        assert [(s.evidence_start, s.detected_at, s.detectors) for s in ep.spans] == _expected(scan, ep)
        for s in ep.spans:
            assert s.evidence_start < s.detected_at <= s.last_step and s.rule == "any-detector"
            assert s.detectors and set(s.detectors) <= set(scan.detector_names)
            assert s.duration_steps == s.last_step - s.first_step + 1
            assert s.duration_s == pytest.approx((s.end_ns - s.start_ns) / 1e9)


def test_sidecar_spans_and_events_are_stamped_at_the_alarm(scanned):
    from mcap.reader import make_reader

    log, outcome, _doc, _table = scanned
    spans = outcome.scan.spans
    side = log[: -len(".mcap")] + ".oodd.mcap"  # written by the CLI runs
    assert read_sidecar(side).spans == spans
    stamps = {SPAN_TOPIC: [], EVENT_TOPIC: []}
    with open(side, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages(topics=list(stamps)):
            doc = json.loads(msg.data)
            stamps[ch.topic].append((msg.log_time, doc))
    assert [t for t, _ in stamps[SPAN_TOPIC]] == [s.detected_at_ns for s in spans]
    assert [(d["detected_at"], d["evidence_start"], d["detectors"]) for _, d in stamps[SPAN_TOPIC]] == [
        (s.detected_at, s.evidence_start, list(s.detectors)) for s in spans
    ]
    for (t, ev), s in zip(stamps[EVENT_TOPIC], spans, strict=True):
        assert t == s.detected_at_ns == ev["timestamp"]["sec"] * 10**9 + ev["timestamp"]["nsec"]
        assert ev["message"].startswith(f"OOD alarm at step {s.detected_at} ")
        assert f"evidence from step {s.evidence_start}, peak {s.peak_score:.4g}, detectors {', '.join(s.detectors)}" in ev["message"]


def test_scan_json_and_table_show_the_alarm_not_the_window_start(scanned):
    _log, outcome, doc, table = scanned
    (per_file,) = doc["files"]
    rows = per_file["per_episode"]
    for row, summ in zip(rows, outcome.summaries, strict=True):
        first = summ.spans[0]
        assert row["first_detection_step"] == first.detected_at and row["first_detection_ns"] == first.detected_at_ns
        assert row["evidence_start"] == first.evidence_start and row["onset_step"] == ONSET
        assert row["onset_delay"] == row["first_alarm_offset"] == first.detected_at - ONSET
        assert row["spans"] == [s.to_dict() for s in summ.spans]
        assert set(row["spans"][0]) >= {"detected_at", "detected_at_ns", "evidence_start", "last_step", "end_ns",
                                        "peak_score", "length", "duration_s", "detectors"}
        secs = (first.detected_at_ns - summ.start_ns) / 1e9
        assert f"alarm at step {first.detected_at} (t+{secs:.2f} s)" in table
        assert f"+{first.detected_at - ONSET} after onset" in table
        assert f"step {first.evidence_start} " not in table.replace(f"step {ONSET}", "")  # no earlier step is shown


def test_table_says_when_an_alarm_came_before_the_onset():
    from oodd_logs.cli.scan import _first_alarm, _versus_onset
    from oodd_logs.scan.core import EpisodeSummary
    from oodd_logs.scan.results import Span

    def span(first, at):
        return Span(0, first, at + 3, first * 10, (at + 3) * 10, 1, 2.0, at, at * 10)

    def summary(spans, onset, delay):
        first = spans[0] if spans else None
        return EpisodeSummary(0, 0, 100, 93, len(spans), first and first.detected_at, first and first.detected_at_ns,
                              4, spans, onset_step=onset, start_ns=0, evidence_start=first and first.first_step,
                              onset_delay=delay)

    early = summary([span(5, 12), span(40, 47)], onset=24, delay=23)
    assert _first_alarm(early) == "alarm at step 12 (t+0.00 s)"
    assert _versus_onset(early) == "12 before onset: pre-onset alarm; next alarm +23 after"
    assert early.first_alarm_offset == -12 and early.to_dict()["onset_delay"] == 23
    assert _versus_onset(summary([span(5, 12)], onset=24, delay=None)) == (
        "12 before onset: pre-onset alarm; no alarm after onset"
    )
    assert _versus_onset(summary([span(20, 28)], onset=24, delay=4)) == "+4 after onset"
    assert _versus_onset(summary([], 24, None)) == "no alarm" and _versus_onset(summary([], None, None)) == "-"
