"""Event metrics: false alarms per hour of nominal operation, detection and delay to detected_at."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oodd_logs.evaluation.events import event_report
from oodd_logs.scan.results import EpisodeScan, Span

D = 8
DT = 20_000_000  # 50 Hz


def _episode(eid: int, n_obs: int, onset: int | None, alarms: list[int]) -> EpisodeScan:
    """An episode of ``n_obs`` observations whose alarms are raised at the given steps."""
    t = 1_000 + np.arange(n_obs, dtype=np.int64) * DT
    pert = None if onset is False else np.zeros(n_obs, dtype=bool)
    if onset not in (None, False):
        pert[onset:] = True
    starts = np.arange(n_obs - D + 1)
    spans = [Span(eid, a - D + 1, a + 5, int(t[a - D + 1]), int(t[a + 5]), 3, 2.0, a, int(t[a])) for a in alarms]
    z = np.zeros(len(starts))
    return EpisodeScan(eid, 0, np.zeros((n_obs, 1)), None, t, starts, np.zeros((len(starts), 1)),
                       np.zeros((len(starts), 1), bool), np.zeros((len(starts), 1)), z.astype(bool), z, spans, pert)


def test_false_alarms_detection_and_delay():
    eps = [
        _episode(0, 500, None, [100, 300]),  # nominal, two false alarms (10 s of operation)
        _episode(1, 500, None, []),  # nominal, quiet
        _episode(2, 500, 200, [150, 210]),  # one false alarm before the onset, detected 10 steps after
        _episode(3, 500, 250, [290]),  # detected 40 steps after
        _episode(4, 500, 300, []),  # missed
    ]
    r = event_report(eps, D, "cusum")
    nominal_s = 2 * 500 * 0.02 + (200 + 250 + 300) * 0.02
    assert r.nominal_hours == pytest.approx(nominal_s / 3600)
    assert r.false_alarms == 3 and r.false_alarms_per_hour == pytest.approx(3 / (nominal_s / 3600))
    assert (r.num_nominal_episodes, r.nominal_episodes_alarmed) == (2, 1)
    assert (r.num_perturbed_episodes, r.num_detected) == (3, 2) and r.detected_share == pytest.approx(2 / 3)
    assert r.pre_onset_alarm_share == pytest.approx(1 / 3)
    assert r.delay_steps_median == pytest.approx(25.0)
    assert r.delay_s_median == pytest.approx(0.5)
    assert r.delay_steps_p90 == pytest.approx(np.percentile([10, 40], 90))
    d = r.to_dict()
    assert "episodes" not in d and d["rule"] == "cusum"


def test_an_alarm_raised_before_the_onset_is_no_detection_even_if_it_lasts():
    """The delay runs to an alarm raised at or after the onset, never to one raised before it."""
    r = event_report([_episode(0, 400, 200, [195])], D, "any-detector")
    assert r.num_detected == 0 and r.false_alarms == 1 and math.isnan(r.delay_steps_median)


def test_an_onset_after_the_last_snippet_is_not_scored():
    r = event_report([_episode(0, 100, 99 + 1 - 1, [])], D, "cusum")
    assert r.num_perturbed_episodes == 1  # the last snippet ends at step 99 = the onset
    r = event_report([_episode(0, 100, None, [])], D, "cusum")
    assert r.num_perturbed_episodes == 0 and math.isnan(r.detected_share)
