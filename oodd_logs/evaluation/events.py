"""Event metrics: what a person reading alarms cares about, per decision rule.

A false alarm is an alarm raised while the dynamics were still nominal: in an unperturbed
episode, or in a perturbed one before its onset (``detected_at`` before the first perturbed
step). A perturbed episode is detected when an alarm is raised at or after its onset; the delay
runs from the onset to that alarm's ``detected_at``, in steps and in seconds of log time. Rates
are per hour of nominal operation: every step of an unperturbed episode and the steps before the
onset of a perturbed one, at the log's own step times.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from oodd_logs.detect.alarms import step_seconds
from oodd_logs.scan.results import EpisodeScan, Span

__all__ = ["EpisodeEvents", "EventReport", "episode_events", "event_report"]


@dataclass
class EpisodeEvents:
    """The alarms of one episode against its ground truth.

    Attributes:
        episode_id: id within its file.
        onset: recorded-episode step of the first perturbed observation, or None.
        nominal_s: seconds of nominal operation the episode holds.
        false_alarms: alarms raised before the onset (all of them for an unperturbed episode).
        scorable: perturbed, and some snippet ends at or after the onset.
        delay_steps, delay_s: onset to the first alarm at or after it; None if none.
    """

    episode_id: int
    onset: int | None
    nominal_s: float
    false_alarms: int
    scorable: bool
    delay_steps: int | None
    delay_s: float | None


def episode_events(es: EpisodeScan, spans: Sequence[Span], snippet_len: int) -> EpisodeEvents:
    """Judge one episode's alarms ``spans`` against its ground truth (``observation_perturbed``)."""
    n_obs = len(es.log_times_ns)
    dt = step_seconds(es.log_times_ns)
    pert = es.observation_perturbed
    hit = np.flatnonzero(pert) if pert is not None else np.zeros(0, dtype=np.int64)
    onset = int(hit[0]) + es.first_step if hit.size else None
    at = sorted(s.detected_at for s in spans)
    if onset is None:
        return EpisodeEvents(es.episode_id, None, n_obs * dt, len(at), False, None, None)
    last_end = int(es.snippet_start[-1]) + snippet_len - 1 if es.num_snippets else -1
    after = [a for a in at if a >= onset]
    delay = after[0] - onset if after else None
    delay_s = None
    if delay is not None:
        t = es.log_times_ns
        delay_s = float(t[after[0] - es.first_step] - t[onset - es.first_step]) / 1e9
    return EpisodeEvents(
        episode_id=es.episode_id,
        onset=onset,
        nominal_s=(onset - es.first_step) * dt,
        false_alarms=sum(1 for a in at if a < onset),
        scorable=last_end >= onset,
        delay_steps=delay,
        delay_s=delay_s,
    )


def _q(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


@dataclass
class EventReport:
    """Event metrics of one decision rule over a set of episodes (files pooled).

    Attributes:
        rule: the decision rule judged.
        nominal_hours: hours of nominal operation.
        false_alarms: alarms raised during nominal operation.
        false_alarms_per_hour: ``false_alarms / nominal_hours`` (NaN without nominal time).
        num_nominal_episodes: unperturbed episodes; ``nominal_episodes_alarmed`` of them alarmed.
        num_perturbed_episodes: scorable perturbed episodes; ``num_detected`` of them detected.
        detected_share: ``num_detected / num_perturbed_episodes``.
        pre_onset_alarm_share: share of scorable perturbed episodes with an alarm before the onset.
        delay_steps_median, delay_steps_p90, delay_s_median, delay_s_p90: over detected episodes.
        episodes: one :class:`EpisodeEvents` per episode.
    """

    rule: str
    nominal_hours: float
    false_alarms: int
    false_alarms_per_hour: float
    num_nominal_episodes: int
    nominal_episodes_alarmed: int
    num_perturbed_episodes: int
    num_detected: int
    detected_share: float
    pre_onset_alarm_share: float
    delay_steps_median: float
    delay_steps_p90: float
    delay_s_median: float
    delay_s_p90: float
    episodes: list[EpisodeEvents] = field(default_factory=list)

    def to_dict(self, episodes: bool = False) -> dict[str, Any]:
        """JSON-ready (NaN -> None); ``episodes=True`` adds the per-episode rows."""
        d = asdict(self)
        if not episodes:
            d.pop("episodes")
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}


def event_report(
    episodes: Sequence[EpisodeScan],
    snippet_len: int,
    rule: str,
    spans_of: Callable[[EpisodeScan], Sequence[Span]] | None = None,
) -> EventReport:
    """Event metrics of ``rule`` over scanned episodes (with their arrays and ground truth).

    Args:
        episodes: scanned episodes; each needs ``log_times_ns`` and ``observation_perturbed``.
        snippet_len: Δ.
        rule: the rule's name, for the report.
        spans_of: the rule's alarms of an episode; default its ``spans``.
    """
    rows = [episode_events(es, (spans_of or (lambda e: e.spans))(es), snippet_len) for es in episodes]
    nominal_s = sum(r.nominal_s for r in rows)
    false = sum(r.false_alarms for r in rows)
    pert = [r for r in rows if r.scorable]
    clean = [r for r in rows if r.onset is None]
    det = [r for r in pert if r.delay_steps is not None]
    hours = nominal_s / 3600
    return EventReport(
        rule=rule,
        nominal_hours=hours,
        false_alarms=false,
        false_alarms_per_hour=false / hours if hours > 0 else math.nan,
        num_nominal_episodes=len(clean),
        nominal_episodes_alarmed=sum(1 for r in clean if r.false_alarms),
        num_perturbed_episodes=len(pert),
        num_detected=len(det),
        detected_share=len(det) / len(pert) if pert else math.nan,
        pre_onset_alarm_share=sum(1 for r in pert if r.false_alarms) / len(pert) if pert else math.nan,
        delay_steps_median=_q([r.delay_steps for r in det], 50),
        delay_steps_p90=_q([r.delay_steps for r in det], 90),
        delay_s_median=_q([r.delay_s for r in det], 50),
        delay_s_p90=_q([r.delay_s for r in det], 90),
        episodes=rows,
    )
