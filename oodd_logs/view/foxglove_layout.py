"""A Foxglove layout that opens a log and its sidecar with the panels a scan is read with.

The layout is the JSON Foxglove exports and imports ("Import from file..." in the layout menu):
``configById`` (one config per panel, keyed ``Type!id``), ``layout`` (the split tree of panel
ids), ``globalVariables``, ``userNodes``, ``playbackConfig``. Its panels:

* a Plot of ``/oodd/steps.score``, the combined OOD score at the step where its window ends
  (aligned with the log: ``/oodd/snippets`` messages sit at their window's first step);
* a Plot of the log's state (observation) fields and one of its actions;
* a State Transitions panel of ``/oodd/steps.in_span`` and ``/oodd/steps.flagged``;
* a Log panel of ``/oodd/events`` (``foxglove.Log``, one WARNING per alarm);
* a Raw Messages panel of ``/oodd/spans`` (the alarms with all their fields).

``oodd-logs scan`` writes the layout of each log beside its sidecar (:func:`layout_path`:
``run.oodd.layout.json``); the package ships the layout of the bundled CartPole sample
(:func:`shipped_layout`), which fits any episode log with a four-value observation.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Any

from oodd_logs.io.logformat import EPISODE_TOPIC

__all__ = [
    "LAYOUT_SUFFIX",
    "SHIPPED_LAYOUT",
    "layout_path",
    "foxglove_layout",
    "layout_for_scan",
    "layout_topics",
    "layout_json",
    "write_layout",
    "shipped_layout",
]

LAYOUT_SUFFIX = ".layout.json"
#: The shipped layout's file name inside this package.
SHIPPED_LAYOUT = "foxglove_layout.json"

_SCORE, _STATE, _ACTION = "Plot!oodd_score", "Plot!oodd_state", "Plot!oodd_action"
_FLAGS, _EVENTS, _SPANS = "StateTransitions!oodd_flags", "RosOut!oodd_events", "RawMessages!oodd_spans"


def layout_path(sidecar: str | os.PathLike[str]) -> str:
    """The layout written beside a sidecar: ``run.oodd.mcap`` -> ``run.oodd.layout.json``."""
    p = os.fspath(sidecar)
    base = p[: -len(".mcap")] if p.endswith(".mcap") else p
    return base + LAYOUT_SUFFIX


def _series(value: str, label: str) -> dict[str, Any]:
    # receiveTime is the message's MCAP log time: the clock the sidecar shares with the log
    return {"value": value, "enabled": True, "timestampMethod": "receiveTime", "label": label}


def _plot(title: str, series: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "foxglovePanelTitle": title,
        "paths": series,
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": False,
        "isSynced": True,
        "xAxisVal": "timestamp",
        "sidebarDimension": 240,
    }


def _field_path(name: str, prefix: str, index: int, native: str) -> tuple[str, str] | None:
    """``(message path, label)`` of one feature: a foreign log's ``TOPIC:PATH`` name becomes
    ``TOPIC.PATH``; an episode log's feature ``index`` is element ``index`` of its ``native`` field."""
    bare = name[len(prefix) + 1 :] if name.startswith(prefix + "/") else name
    if bare.startswith("/") and ":" in bare:
        topic, path = bare.rsplit(":", 1)
        if not path:
            return topic, bare
        return f"{topic}{'' if path.startswith('[') else '.'}{path}", bare
    return f"{EPISODE_TOPIC}.{native}[{index}]", f"{native}[{index}]" if bare.isdigit() else bare


def _features(names: Sequence[str], prefix: str, native: str) -> list[dict[str, Any]]:
    if list(names) == [prefix]:  # one discrete value: the field itself
        return [_series(f"{EPISODE_TOPIC}.{native}", native)]
    out = []
    for i, n in enumerate(names):
        got = _field_path(str(n), prefix, i, native)
        if got is not None:
            out.append(_series(*got))
    return out


def _split(ids: list[str], direction: str) -> Any:
    """A split tree showing ``ids`` in equal shares along ``direction``."""
    if len(ids) == 1:
        return ids[0]
    return {"first": ids[0], "second": _split(ids[1:], direction), "direction": direction,
            "splitPercentage": round(100 / len(ids), 2)}


def foxglove_layout(
    observation_names: Sequence[str],
    action_names: Sequence[str] = (),
    *,
    steps: bool = True,
) -> dict[str, Any]:
    """The layout for a log whose scan named its features ``obs/...`` and ``action/...`` (as
    :class:`~oodd_logs.scan.results.FileScan` does), for a sidecar with or without ``/oodd/steps``."""
    config: dict[str, Any] = {}
    if steps:
        config[_SCORE] = _plot("OOD score, at the step where its window ends",
                               [_series("/oodd/steps.score", "combined score (max over detectors)")])
    else:
        config[_SCORE] = _plot("OOD score, at each window's first step (scan without /oodd/steps)",
                               [_series("/oodd/snippets.score", "combined score (max over detectors)")])
    config[_STATE] = _plot("state (the log's observations)", _features(observation_names, "obs", "observation"))
    left = [_SCORE, _STATE]
    actions = _features(action_names, "action", "action") if action_names else []
    if actions:
        config[_ACTION] = _plot("actions", actions)
        left.append(_ACTION)
    right = []
    if steps:
        config[_FLAGS] = {
            "foxglovePanelTitle": "alarm span and flagged windows",
            "paths": [
                {"value": "/oodd/steps.in_span", "timestampMethod": "receiveTime", "label": "inside an alarm span"},
                {"value": "/oodd/steps.flagged", "timestampMethod": "receiveTime", "label": "window ending here flagged"},
            ],
            "isSynced": True,
        }
        right.append(_FLAGS)
    config[_EVENTS] = {"foxglovePanelTitle": "OOD alarms", "searchTerms": [], "minLogLevel": 1,
                       "topicToRender": "/oodd/events"}
    config[_SPANS] = {"foxglovePanelTitle": "alarm spans", "topicPath": "/oodd/spans", "diffEnabled": False,
                      "diffMethod": "custom", "diffTopicPath": "", "showFullMessageForDiff": False}
    right += [_EVENTS, _SPANS]
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {"first": _split(left, "column"), "second": _split(right, "column"), "direction": "row",
                   "splitPercentage": 62},
    }


def layout_for_scan(scan: Any, *, steps: bool = True) -> dict[str, Any]:
    """:func:`foxglove_layout` of a :class:`~oodd_logs.scan.results.FileScan`'s feature names."""
    return foxglove_layout(list(scan.observation_names), list(scan.action_names), steps=steps)


def layout_topics(layout: dict[str, Any]) -> set[str]:
    """Every topic the layout's panels read (the part of each message path before the field)."""
    out: set[str] = set()
    for cfg in layout.get("configById", {}).values():
        paths = [p.get("value", "") for p in cfg.get("paths", [])]
        paths += [cfg.get("topicToRender", ""), cfg.get("topicPath", "")]
        for p in paths:
            if p:
                out.add(_topic_of(p))
    return out


def _topic_of(path: str) -> str:
    """``/odom.pose.x`` -> ``/odom``; ``/imu.data[2]`` -> ``/imu``; a bare topic stays."""
    ends = [i for i in (path.find("."), path.find("[")) if i > 0]
    return path[: min(ends)] if ends else path


def layout_json(layout: dict[str, Any]) -> str:
    """The layout as the text of a layout file (indented, keys in a fixed order)."""
    return json.dumps(layout, indent=2) + "\n"


def write_layout(layout: dict[str, Any], path: str | os.PathLike[str]) -> str:
    """Write a layout file under a temporary name beside ``path``, then rename it into place."""
    from oodd_logs.io.fileio import temp_beside

    p = os.fspath(path)
    fd, tmp = temp_beside(p, hidden=True)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(layout_json(layout))
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return p


def shipped_layout() -> dict[str, Any]:
    """The layout file shipped in the package (the bundled CartPole sample's)."""
    from importlib.resources import files

    return json.loads(files("oodd_logs.view").joinpath(SHIPPED_LAYOUT).read_text(encoding="utf-8"))
