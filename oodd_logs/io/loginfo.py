"""What a log holds, for ``oodd-logs info``: environment, spaces, episodes, times, labels, damage."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from oodd_logs.io.foreign import ForeignLog, open_log

__all__ = ["describe_log"]


def describe_log(path: str | os.PathLike[str], spec: Any = None) -> dict[str, Any]:
    """Summarise one episode log as a JSON-ready dict.

    Streams the file (one episode in memory at a time). ``spec`` (log-spec fields, see
    :mod:`oodd_logs.io.foreign`) describes a log another tool recorded as the spec reads it. Raises
    :class:`~oodd_logs.errors.LogFormatError` for files that cannot be read at all.
    """
    from oodd_logs.io.logspec import resolve_spec

    log = open_log(path, resolve_spec(spec))
    header = log.header
    lengths: list[int] = []
    ids: set[int] = set()
    onsets: list[int] = []
    perturbed_ids: set[int] = set()
    t_min, t_max = None, None
    for ep in log.iter_episodes():
        lengths.append(ep.num_steps)
        ids.add(ep.episode_id)
        if ep.onset_step is not None and ep.episode_id not in perturbed_ids:
            perturbed_ids.add(ep.episode_id)
            onsets.append(ep.onset_step)
        t0, t1 = int(ep.log_times_ns[0]), int(ep.log_times_ns[-1])
        t_min = t0 if t_min is None else min(t_min, t0)
        t_max = t1 if t_max is None else max(t_max, t1)
    rep = log.report
    ln = np.asarray(lengths) if lengths else np.zeros(0, dtype=int)
    md = header.metadata
    return {
        "file": log.path,
        "env_id": header.env_id,
        "observation_space": header.observation_space.to_dict(),
        "action_space": header.action_space.to_dict() if header.action_space else None,
        "dt_ns": header.dt_ns,
        "episodes": len(ids),
        "segments": len(lengths),
        "steps": int(ln.sum()),
        "steps_per_episode": {
            "min": int(ln.min()) if ln.size else 0,
            "median": float(np.median(ln)) if ln.size else 0.0,
            "max": int(ln.max()) if ln.size else 0,
        },
        "time_range_ns": [t_min, t_max],
        "duration_s": (t_max - t_min) / 1e9 if t_min is not None else 0.0,
        "perturbed_episodes": len(perturbed_ids),
        "onset_range": [min(onsets), max(onsets)] if onsets else None,
        "recorder": {k: v for k, v in md.items() if k not in ("observation_space", "action_space")},
        "damaged": rep.damaged,
        **rep.integrity(),
        "damage": rep.summary() or None,
        "warnings": rep.warnings,
        "topics": rep.topics,
        "source": header.metadata.get("source", "mcap") if isinstance(log, ForeignLog) else "oodd-logs",
        "log_spec": log.resolved_spec.to_dict() if isinstance(log, ForeignLog) else None,
        "fields": {"state": log.state_names, "action": log.action_names} if isinstance(log, ForeignLog) else None,
        "names": dict(zip(("observation", "action"), header.component_names, strict=True)),
    }
