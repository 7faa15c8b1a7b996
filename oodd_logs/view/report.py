"""An incident report of one or more scans: one self-contained HTML file (or Markdown with PNGs).

:func:`write_report` reads each sidecar and, where it can, the log it annotates, and writes what
was scanned, a per-file and per-episode table, and for each alarm (most severe first) the log's
state around it, the detectors' errors against their OOD intervals, the attribution and the delay
from a labelled onset. The plots are drawn with matplotlib's Agg renderer, never a display.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

import numpy as np

from oodd_logs.errors import ConfigError, OoddError
from oodd_logs.io.fileio import REPORT, REPORT_MARKER, check_output, sha256_file, temp_beside
from oodd_logs.scan.results import Span

__all__ = ["REPORT_FORMATS", "ReportResult", "default_report_path", "write_report"]

REPORT_FORMATS = ("html", "md")
_MARKER = REPORT_MARKER.decode()
#: Steps shown before the evidence start and after the span's end in the per-alarm plots.
_PAD_STEPS = 40
#: At most this many state variables are plotted per alarm (a log with more says so).
_MAX_STATE_PANELS = 12
_DPI = 80


@dataclass
class ReportResult:
    """What :func:`write_report` wrote: the report, its PNG files (Markdown only), the alarms
    found and shown, each file's source-log status, and warnings."""

    path: str
    images: list[str]
    alarms: int
    shown: int
    source_logs: list[dict[str, Any]]
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"report": self.path, "images": self.images, "alarms": self.alarms, "shown": self.shown,
                "source_logs": self.source_logs, "warnings": self.warnings}


def default_report_path(sidecar: str, fmt: str = "html") -> str:
    """``run.oodd.mcap`` -> ``run.report.html`` (or ``.md``), beside the sidecar."""
    base = sidecar[: -len(".mcap")] if sidecar.endswith(".mcap") else sidecar
    if base.endswith(".oodd"):
        base = base[: -len(".oodd")]
    return f"{base}.report.{fmt}"


# ------------------------------------------------------------------------------------ reading
@dataclass
class _Source:
    """The log a sidecar annotates, as found (or why not)."""

    path: str | None
    status: str
    episodes: dict[int, list[Any]] = field(default_factory=dict)
    spec: str = ""
    read: bool = False


@dataclass
class _File:
    """One sidecar read back, with the optional per-feature fields and its source log."""

    path: str
    data: Any
    feature_names: list[str] | None
    attribution: dict[tuple[int, int, int], list[tuple[str, float]] | None]
    source: _Source
    warnings: list[str]


def _attribution_of(m: Any) -> list[tuple[str, float]] | None:
    """A span message's ``attribution`` as (name, share) pairs, largest share first; None when
    absent or malformed."""
    att = m.get("attribution") if isinstance(m, dict) else None
    if not isinstance(att, list) or not att:
        return None
    out: list[tuple[str, float]] = []
    for a in att:
        if not isinstance(a, dict):
            return None
        name, share = a.get("name"), a.get("share")
        if not isinstance(name, str) or isinstance(share, bool) or not isinstance(share, (int, float)):
            return None
        if not math.isfinite(float(share)):
            return None
        out.append((name, float(share)))
    out.sort(key=lambda p: -p[1])
    return out


def _span_extras(path: str) -> dict[tuple[int, int, int], list[tuple[str, float]] | None]:
    """Per span (episode, first step, detected at), the attribution its raw message carries."""
    from oodd_logs.io.mcapread import Damage, walk
    from oodd_logs.view.sidecar import SPAN_TOPIC

    topic_of: dict[int, str] = {}
    out: dict[tuple[int, int, int], list[tuple[str, float]] | None] = {}
    for kind, rec in walk(path, Damage(path)):
        if kind == "channel":
            topic_of[rec.id] = rec.topic
        elif kind == "message" and topic_of.get(rec[0]) == SPAN_TOPIC:
            try:
                m = json.loads(rec[2])
                key = (int(m["episode_id"]), int(m["first_step"]), int(m["detected_at"]))
            except (ValueError, KeyError, TypeError, RecursionError):
                continue
            out[key] = _attribution_of(m)
    return out


def _feature_names(md: Mapping[str, str]) -> list[str] | None:
    raw = md.get("feature_names")
    if raw is None:
        return None
    try:
        names = json.loads(raw)
    except ValueError:
        return None
    return names if isinstance(names, list) and all(isinstance(n, str) for n in names) else None


def _candidates(md: Mapping[str, str], sidecar: str) -> list[str]:
    """Where the scanned log may be: where the scan found it, then beside the sidecar."""
    folder = os.path.dirname(os.path.abspath(sidecar))
    path, name = md.get("input_path", ""), md.get("input_file", "")
    out = []
    if path:
        out.append(path)
        if not os.path.isabs(path):
            out.append(os.path.join(folder, path))
    if name:
        out.append(os.path.join(folder, name))
    return list(dict.fromkeys(out))


def _log_spec(md: Mapping[str, str], given: Mapping[str, Any] | None) -> Any:
    """The spec to read the source log with: the one the scan recorded (or the scan's options),
    with the fields given here overriding it; None for oodd-logs' own format."""
    from oodd_logs.io.logspec import resolve_spec

    stored = None
    for key in ("log_spec", "scan_options"):
        try:
            doc = json.loads(md.get(key, "null"))
        except ValueError:
            continue
        if key == "scan_options":
            doc = doc.get("log_spec") if isinstance(doc, dict) else None
        if isinstance(doc, dict) and doc:
            stored = doc
            break
    return resolve_spec(given, stored)


def _find_source(md: Mapping[str, str], sidecar: str, log: str | None, given_spec: Mapping[str, Any] | None) -> _Source:
    from oodd_logs.io.foreign import read_any

    if log is not None:
        if not os.path.isfile(log):
            return _Source(None, f"the log {log} given with --log does not exist; state plots left out")
        found = log
    else:
        found = next((c for c in _candidates(md, sidecar) if os.path.isfile(c)), None)
        if found is None:
            where = " or ".join(_candidates(md, sidecar)) or "(the sidecar names none)"
            return _Source(None, f"source log not found (looked for {where}); state plots left out; "
                                 "name it with --log")
    want = md.get("input_sha256", "")
    try:
        have = sha256_file(found)
    except OSError as exc:
        return _Source(None, f"source log {found} cannot be read ({exc.strerror or exc}); state plots left out")
    if want and have != want:
        return _Source(None, f"{found} is not the log that was scanned (sha256 {have[:12]}, the scan read "
                             f"{want[:12]}); state plots left out")
    try:
        spec = _log_spec(md, given_spec)
        data = read_any(found, spec)
    except OoddError as exc:
        return _Source(None, f"source log {found} could not be read ({exc}); state plots left out")
    episodes: dict[int, list[Any]] = {}
    for ep in data.episodes:
        episodes.setdefault(int(ep.episode_id), []).append(ep)
    how = spec.describe() if spec is not None else "oodd-logs episode log"
    return _Source(found, f"read {found} (sha256 matches the scan)", episodes, how, read=True)


def _read_file(path: str, log: str | None, spec: Mapping[str, Any] | None) -> _File:
    from oodd_logs.view.sidecar import read_sidecar

    data = read_sidecar(path)
    extras = _span_extras(path)
    source = _find_source(data.metadata, path, log, spec)
    return _File(path, data, _feature_names(data.metadata), extras, source, list(data.warnings))


# ------------------------------------------------------------------------------- the document
@dataclass
class _Block:
    """One piece of the report: heading, paragraph, note, key/value list, table or image."""

    kind: str
    text: str = ""
    level: int = 2
    rows: list[list[str]] = field(default_factory=list)
    header: list[str] = field(default_factory=list)
    name: str = ""
    png: bytes = b""
    cls: str = ""


def _fmt(x: float, spec: str = ".4g") -> str:
    return "-" if x is None or not math.isfinite(float(x)) else format(float(x), spec)


def _utc(ns: int) -> str:
    t = datetime.fromtimestamp(ns // 1_000_000_000, tz=timezone.utc)
    return f"{t:%Y-%m-%d %H:%M:%S}.{(ns % 1_000_000_000) // 1_000_000:03d} UTC"


def _onset(src: _Source, eid: int) -> int | None:
    for ep in src.episodes.get(eid, []):
        if ep.onset_step is not None:
            return int(ep.onset_step)
    return None


def _delay_text(sp: Span, src: _Source) -> str:
    if not src.read:
        return "unknown (source log not read)"
    if sp.episode_id not in src.episodes:
        return "unknown (episode not in the source log)"
    onset = _onset(src, sp.episode_id)
    if onset is None:
        return "no onset labelled in this episode (a false alarm if the label is right)"
    off = sp.detected_at - onset
    if off >= 0:
        return f"+{off} steps after the onset at step {onset}"
    return f"{-off} steps before the onset at step {onset}: pre-onset alarm"


def _scanned_blocks(f: _File) -> list[_Block]:
    md = f.data.metadata
    opts = md.get("scan_options", "")
    rows = [
        ["sidecar", f.path],
        ["log", md.get("input_path") or md.get("input_file", "?")],
        ["log sha256", md.get("input_sha256", "?")],
        ["model", md.get("model", "?")],
        ["model sha256", md.get("artifact_sha256", "?")],
        ["oodd-logs", md.get("software_version", "?")],
        ["detectors", f"{len(f.data.detector_names)} ({md.get('threshold_method', '?')}): "
                      + ", ".join(f.data.detector_names)],
        ["alarm rule", md.get("alarm_rule", "any-detector")],
        ["snippet", f"Δ={md.get('snippet_len', '?')} steps, context C={md.get('context_len', '?')}"],
        ["scan options", opts or "-"],
        ["source log", f.source.status],
    ]
    if f.source.spec:
        rows.append(["read as", f.source.spec])
    if f.feature_names:
        rows.append(["features", ", ".join(f.feature_names)])
    blocks = [_Block("h", f"Scan of {md.get('input_file', '?')}", level=3), _Block("kv", rows=rows)]
    if not f.source.read:
        blocks.append(_Block("note", f"Source log missing: {f.source.status}.", cls="warn"))
    for w in f.warnings:
        blocks.append(_Block("note", f"warning: {w}", cls="warn"))
    return blocks


def _episode_rows(f: _File) -> list[list[str]]:
    d = f.data
    rows = []
    for eid in np.unique(d.episode_id).tolist():
        sel = d.episode_id == eid
        n = int(sel.sum())
        flagged = int(np.count_nonzero(d.flagged[sel]))
        spans = [s for s in d.spans if s.episode_id == eid]
        first = min((s.detected_at for s in spans), default=None)
        onset = _onset(f.source, eid)
        if not f.source.read:
            onset_text, delay = "?", "-"
        elif onset is None:
            onset_text, delay = "none", "-"
        else:
            onset_text = str(onset)
            after = [s.detected_at for s in spans if s.detected_at >= onset]
            delay = f"+{min(after) - onset}" if after else "no alarm"
        rows.append([
            os.path.basename(f.path), str(eid), str(n), str(flagged), f"{100.0 * flagged / max(n, 1):.1f}%",
            str(len(spans)), "-" if first is None else str(first), onset_text, delay,
        ])
    for eid, k in d.unscanned:
        rows.append([os.path.basename(f.path), str(eid), "0", "0", "-", "0", "not scanned "
                     f"({k} observations, shorter than a snippet)", "-", "-"])
    return rows


def _span_snippets(d: Any, sp: Span, lo: int, hi: int) -> np.ndarray:
    """Indices of the episode's snippets whose last step lies in ``lo..hi``."""
    sel = (d.episode_id == sp.episode_id) & (d.last_step >= lo) & (d.last_step <= hi)
    idx = np.flatnonzero(sel)
    return idx[np.argsort(d.last_step[idx], kind="stable")]


def _alarm_snippet(d: Any, sp: Span) -> int | None:
    """The snippet that raised the alarm: the one ending at ``detected_at`` (else the nearest)."""
    idx = np.flatnonzero(d.episode_id == sp.episode_id)
    if not idx.size:
        return None
    return int(idx[np.argmin(np.abs(d.last_step[idx] - sp.detected_at))])


def _window(sp: Span, d: Any) -> tuple[int, int]:
    idx = np.flatnonzero(d.episode_id == sp.episode_id)
    first = int(d.first_step[idx].min()) if idx.size else sp.first_step
    last = int(d.last_step[idx].max()) if idx.size else sp.last_step
    return max(first, sp.first_step - _PAD_STEPS), min(last, sp.last_step + _PAD_STEPS)


def _alarm_blocks(k: int, f: _File, sp: Span, stem: str) -> list[_Block]:
    d = f.data
    blocks = [_Block("h", f"Alarm {k}: episode {sp.episode_id} of {d.metadata.get('input_file', '?')}, "
                          f"step {sp.detected_at}", level=3)]
    blocks.append(_Block("kv", cls="alarm", rows=[
        ["detected at", f"step {sp.detected_at}, {_utc(sp.detected_at_ns)}"],
        ["evidence", f"steps {sp.first_step}-{sp.last_step} ({sp.length} steps, {sp.duration_s:.3f} s, "
                     f"{sp.num_snippets} flagged snippets)"],
        ["peak score", _fmt(sp.peak_score)],
        ["detectors", ", ".join(sp.detectors) or "-"],
        ["rule", sp.rule],
        ["delay from onset", _delay_text(sp, f.source)],
    ]))
    lo, hi = _window(sp, d)
    onset = _onset(f.source, sp.episode_id)
    if f.source.read:
        png = _state_plot(f, sp, lo, hi, onset)
        if png is None:
            blocks.append(_Block("note", f"episode {sp.episode_id} is not in the source log; no state plot", cls="warn"))
        else:
            blocks.append(_Block("img", f"State of episode {sp.episode_id}, steps {lo}-{hi}", name=f"{stem}-state", png=png))
    else:
        blocks.append(_Block("note", f"no state plot: {f.source.status}", cls="warn"))
    blocks.append(_Block("img", f"Detector errors against their OOD intervals, episode {sp.episode_id}",
                         name=f"{stem}-errors", png=_errors_plot(f, sp, lo, hi, onset)))
    j = _alarm_snippet(d, sp)
    if j is not None:
        ivs_all = _intervals_of(f)
        rows = []
        for m, name in enumerate(d.detector_names):
            ivs = ivs_all[m] if m < len(ivs_all) else []
            rows.append([name, _fmt(d.errors[j, m]), _intervals_text(ivs), "yes" if d.verdicts[j, m] else "no",
                         _fmt(d.scores[j, m])])
        blocks.append(_Block("p", f"Errors of the snippet that raised the alarm (steps {int(d.first_step[j])}-"
                                  f"{int(d.last_step[j])}):"))
        blocks.append(_Block("table", header=["detector", "error", "OOD intervals", "OOD", "score"], rows=rows,
                             cls="errors"))
    att = f.attribution.get((sp.episode_id, sp.first_step, sp.detected_at))
    if att:
        blocks.append(_Block("img", f"Attribution of alarm {k}", name=f"{stem}-attribution", png=_attribution_plot(att)))
        blocks.append(_Block("table", header=["feature", "share"], cls="attribution",
                             rows=[[n, f"{s:.3f}"] for n, s in att]))
    else:
        blocks.append(_Block("note", "attribution not recorded by this scan"))
    return blocks


def _intervals_of(f: _File) -> list[list[tuple[float, float]]]:
    """The OOD intervals per detector of a sidecar (empty where the record holds none)."""
    try:
        return f.data.intervals
    except OoddError:
        return []


def _intervals_text(ivs: Sequence[tuple[float, float]]) -> str:
    def b(x: float) -> str:
        return "∞" if x == math.inf else "-∞" if x == -math.inf else f"{x:.4g}"

    return " ∪ ".join(f"[{b(lo)}, {b(hi)})" for lo, hi in ivs) or "-"


# ---------------------------------------------------------------------------------------- plots
def _figure(width: float, height: float, *, left: float = 0.9, right: float = 0.2, top: float = 0.45,
            bottom: float = 0.5, wspace: float = 0.25, hspace: float = 0.35) -> Any:
    """A figure with fixed margins in inches (an automatic layout costs more than the drawing)."""
    from matplotlib.figure import Figure  # drawn by the Agg canvas, no display, no pyplot state

    fig = Figure(figsize=(width, height), dpi=_DPI)
    fig.subplots_adjust(left=left / width, right=1 - right / width, top=1 - top / height,
                        bottom=bottom / height, wspace=wspace, hspace=hspace)
    return fig


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI, metadata={"Software": _MARKER})
    return buf.getvalue()


def _mark(ax: Any, sp: Span, onset: int | None, lo: int, hi: int, alpha: float = 0.12) -> None:
    """Shade the span, mark ``detected_at`` (red) and the onset (dashed) within steps ``lo..hi``."""
    ax.axvspan(sp.first_step, sp.last_step, color="tab:red", alpha=alpha, lw=0)
    ax.axvline(sp.detected_at, color="tab:red", lw=1.2)
    if onset is not None and lo <= onset <= hi:
        ax.axvline(onset, color="black", lw=1.0, ls="--")
    ax.set_xlim(lo, hi)


def _state_plot(f: _File, sp: Span, lo: int, hi: int, onset: int | None) -> bytes | None:
    runs = [ep for ep in f.source.episodes.get(sp.episode_id, [])
            if ep.first_step <= hi and ep.first_step + ep.num_observations - 1 >= lo]
    if not runs:
        return None
    obs0 = np.asarray(runs[0].observations)
    n_var = int(np.prod(obs0.shape[1:])) if obs0.ndim > 1 else 1
    names = _names(f.data.metadata, "observation_names", n_var)
    shown = min(n_var, _MAX_STATE_PANELS)
    fig = _figure(11, 1.4 * shown + 0.9, hspace=0.12)
    axes = fig.subplots(shown, 1, sharex=True, squeeze=False)[:, 0]
    for ep in runs:
        obs = np.asarray(ep.observations, dtype=np.float64).reshape(ep.num_observations, -1)
        steps = ep.first_step + np.arange(ep.num_observations)
        sel = (steps >= lo) & (steps <= hi)
        for v, ax in enumerate(axes):
            ax.plot(steps[sel], obs[sel, v], color="tab:blue", lw=1.2)
    for v, ax in enumerate(axes):
        ax.set_ylabel(names[v], fontsize=9)
        _mark(ax, sp, onset, lo, hi)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("step")
    extra = f" (first {shown} of {n_var} variables)" if shown < n_var else ""
    axes[0].set_title(f"episode {sp.episode_id}: state{extra}; span shaded, red line = detected_at"
                      + ("" if onset is None or not lo <= onset <= hi else ", dashed = onset"), fontsize=10)
    return _png(fig)


def _names(md: Mapping[str, str], key: str, n: int) -> list[str]:
    try:
        names = json.loads(md.get(key, "[]"))
    except ValueError:
        names = []
    if not isinstance(names, list) or len(names) != n:
        return [f"state[{i}]" for i in range(n)]
    return [str(x) for x in names]


def _errors_plot(f: _File, sp: Span, lo: int, hi: int, onset: int | None) -> bytes:
    d = f.data
    idx = _span_snippets(d, sp, lo, hi)
    m_det = len(d.detector_names)
    cols = min(m_det, 5) or 1
    rows = max(1, math.ceil(m_det / cols))
    fig = _figure(11, 1.9 * rows + 0.8, left=0.6, top=0.6, hspace=0.45)
    axes = fig.subplots(rows, cols, sharex=True, squeeze=False).ravel()
    x = d.last_step[idx]
    ivs_all = _intervals_of(f)
    for m, ax in enumerate(axes):
        if m >= m_det:
            ax.set_visible(False)
            continue
        err = d.errors[idx, m]
        finite = err[np.isfinite(err)]
        ivs = ivs_all[m] if m < len(ivs_all) else []
        bounds = [b for iv in ivs for b in iv if math.isfinite(b)]
        vals = np.concatenate([finite, bounds]) if finite.size or bounds else np.array([0.0, 1.0])
        y0, y1 = float(vals.min()), float(vals.max())
        pad = 0.08 * (y1 - y0 or abs(y1) or 1.0)
        y0, y1 = y0 - pad, y1 + pad
        for a, b in ivs:  # the OOD intervals, shaded
            ax.axhspan(max(a, y0), min(b, y1), color="tab:orange", alpha=0.18, lw=0)
            for bound in (a, b):
                if math.isfinite(bound) and y0 <= bound <= y1:
                    ax.axhline(bound, color="tab:orange", lw=0.8)
        _mark(ax, sp, onset, lo, hi, alpha=0.08)
        ax.plot(x, err, color="tab:blue", lw=1.0)
        ax.set_ylim(y0, y1)
        ax.set_title(d.detector_names[m], fontsize=9)
        ax.tick_params(labelsize=7)
    fig.suptitle("errors per snippet (at its last step); orange = OOD intervals, red = span and detected_at",
                 fontsize=10)
    return _png(fig)


def _attribution_plot(att: Sequence[tuple[str, float]]) -> bytes:
    shown = list(att[:15])
    width = 7.0
    fig = _figure(width, 0.32 * len(shown) + 1.0, left=min(3.0, 0.5 + 0.08 * max(len(n) for n, _ in shown)))
    ax = fig.subplots()
    names = [n for n, _ in shown][::-1]
    shares = [s for _, s in shown][::-1]
    ax.barh(names, shares, color="tab:purple")
    ax.set_xlabel("share of the alarm's error")
    ax.set_xlim(0, max(1e-9, max(shares)) * 1.1)
    ax.tick_params(labelsize=8)
    ax.grid(axis="x", alpha=0.3)
    return _png(fig)


# ------------------------------------------------------------------------------------ rendering
_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:24px auto;max-width:1100px;
color:#222;background:#fff;line-height:1.4}
h1{font-size:1.6em;border-bottom:2px solid #c33;padding-bottom:4px}
h2{font-size:1.3em;margin-top:1.6em;border-bottom:1px solid #ccc}
h3{font-size:1.1em;margin-top:1.4em}
table{border-collapse:collapse;margin:8px 0;font-size:0.9em}
th,td{border:1px solid #ccc;padding:3px 8px;text-align:left;vertical-align:top}
th{background:#f3f3f3}
td.num{text-align:right;font-variant-numeric:tabular-nums}
table.kv th{width:11em}
.note{color:#555;font-style:italic}
.warn{color:#a40;font-style:normal;font-weight:600}
img{max-width:100%;display:block;margin:8px 0;border:1px solid #eee}
"""


def _is_num(text: str) -> bool:
    try:
        float(text.rstrip("%").lstrip("+"))
        return True
    except ValueError:
        return False


def _html(title: str, blocks: Sequence[_Block]) -> str:
    e = html.escape
    out = ["<!DOCTYPE html>", f"<!-- {_MARKER}: self-contained, images embedded -->",
           '<html lang="en"><head><meta charset="utf-8">',
           f"<title>{e(title)}</title><style>{_CSS}</style></head><body>"]
    for b in blocks:
        if b.kind == "h":
            out.append(f"<h{b.level}>{e(b.text)}</h{b.level}>")
        elif b.kind == "p":
            out.append(f"<p>{e(b.text)}</p>")
        elif b.kind == "note":
            out.append(f'<p class="note {b.cls}">{e(b.text)}</p>')
        elif b.kind == "kv":
            out.append(f'<table class="kv {b.cls}">')
            out.extend(f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>" for k, v in b.rows)
            out.append("</table>")
        elif b.kind == "table":
            out.append(f'<table class="{b.cls}"><thead><tr>' + "".join(f"<th>{e(h)}</th>" for h in b.header)
                       + "</tr></thead><tbody>")
            for r in b.rows:
                cells = "".join(f'<td class="num">{e(c)}</td>' if _is_num(c) else f"<td>{e(c)}</td>" for c in r)
                out.append(f"<tr>{cells}</tr>")
            out.append("</tbody></table>")
        elif b.kind == "img":
            data = base64.b64encode(b.png).decode("ascii")
            out.append(f'<img alt="{e(b.text)}" src="data:image/png;base64,{data}">')
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _markdown(title: str, blocks: Sequence[_Block], image_names: Mapping[str, str]) -> str:
    out = [f"<!-- {_MARKER} -->", "", f"# {title}", ""]
    for b in blocks:
        if b.kind == "h":
            out += ["#" * b.level + " " + b.text, ""]
        elif b.kind == "p":
            out += [b.text, ""]
        elif b.kind == "note":
            out += [f"**{b.text}**" if "warn" in b.cls else f"_{b.text}_", ""]
        elif b.kind == "kv":
            out += ["| | |", "|---|---|"] + [f"| {_md_cell(k)} | {_md_cell(v)} |" for k, v in b.rows] + [""]
        elif b.kind == "table":
            out += ["| " + " | ".join(_md_cell(h) for h in b.header) + " |", "|" + "---|" * len(b.header)]
            out += ["| " + " | ".join(_md_cell(c) for c in r) + " |" for r in b.rows] + [""]
        elif b.kind == "img":
            out += [f"![{b.text}]({image_names[b.name]})", ""]
    return "\n".join(out)


def _write_atomic(path: str, data: bytes) -> None:
    fd, tmp = temp_beside(path, hidden=True)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


# ------------------------------------------------------------------------------------- the entry
def _severity(sp: Span) -> float:
    return float(sp.peak_score) if math.isfinite(float(sp.peak_score)) else -math.inf


def write_report(
    sidecars: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    *,
    fmt: str = "html",
    max_alarms: int = 20,
    log: str | None = None,
    log_spec: Mapping[str, Any] | None = None,
    force: bool = False,
) -> ReportResult:
    """Write the incident report of ``sidecars`` to ``out``.

    Args:
        sidecars: scan sidecars (``RUN.oodd.mcap``); each names the log it annotates.
        out: the report file; with ``fmt="md"`` its PNGs go beside it (``STEM-alarm1-state.png`` ...).
        fmt: ``html`` (one self-contained file) or ``md``.
        max_alarms: alarms shown in detail, most severe (highest peak score) first.
        log: the source log, when it is not where the (single) sidecar says.
        log_spec: log-spec fields overriding the spec the scan recorded (foreign logs).
        force: replace an existing file of another kind.

    Raises:
        LogFormatError: a sidecar is missing, damaged beyond reading or not a sidecar.
        ConfigError: the output would replace an input or a file of another kind.
    """
    if fmt not in REPORT_FORMATS:
        raise ConfigError(f"unknown report format {fmt!r}; choose one of {', '.join(REPORT_FORMATS)}")
    if max_alarms < 0:
        raise ConfigError("--max-alarms must be 0 or more")
    try:
        import matplotlib  # noqa: F401 - a dependency; an older environment may lack it
    except ImportError:
        raise ConfigError("the report draws its plots with matplotlib, which is not installed: "
                          "pip install 'matplotlib>=3.7'") from None
    paths = [os.fspath(p) for p in sidecars]
    if log is not None and len(paths) != 1:
        raise ConfigError("--log names the source log of one sidecar; give one sidecar with it")
    out = os.fspath(out)
    inputs = [*paths, log]
    check_output(out, REPORT, inputs=inputs, force=force)  # before the work: a folder that takes no file fails here
    files = [_read_file(p, log, log_spec) for p in paths]

    alarms = [(f, sp) for f in files for sp in f.data.spans]
    order = sorted(range(len(alarms)), key=lambda i: (-_severity(alarms[i][1]), i))
    shown = [alarms[i] for i in order[:max_alarms]]

    title = "oodd-logs report: " + ", ".join(f.data.metadata.get("input_file", os.path.basename(f.path)) for f in files)
    blocks: list[_Block] = [_Block("h", title, level=1)] if fmt == "html" else []
    blocks.append(_Block("p", f"{len(files)} scan(s), {sum(f.data.num_snippets for f in files)} snippets, "
                              f"{len(alarms)} alarm(s); {len(shown)} shown below, most severe (highest peak "
                              "score) first."))
    blocks.append(_Block("h", "What was scanned"))
    for f in files:
        blocks.extend(_scanned_blocks(f))
    blocks.append(_Block("h", "Files"))
    blocks.append(_Block("table", cls="files", header=["sidecar", "log", "episodes", "snippets", "flagged", "alarms"],
                         rows=[[os.path.basename(f.path), f.data.metadata.get("input_file", "?"),
                                str(len(np.unique(f.data.episode_id)) + len(f.data.unscanned)), str(f.data.num_snippets),
                                str(int(np.count_nonzero(f.data.flagged))), str(len(f.data.spans))] for f in files]))
    blocks.append(_Block("h", "Episodes"))
    blocks.append(_Block("p", "first alarm = step of the earliest alarm; delay = steps from the labelled onset to "
                              "the first alarm at or after it."))
    blocks.append(_Block("table", cls="episodes",
                         header=["sidecar", "episode", "snippets", "flagged", "flagged %", "alarms", "first alarm",
                                 "onset", "delay"],
                         rows=[r for f in files for r in _episode_rows(f)]))
    blocks.append(_Block("h", "Alarms"))
    if not alarms:
        blocks.append(_Block("p", "No alarms."))
    else:
        blocks.append(_Block("table", cls="alarms",
                             header=["#", "sidecar", "episode", "detected at", "evidence", "peak score", "delay"],
                             rows=[[str(k), os.path.basename(f.path), str(sp.episode_id), str(sp.detected_at),
                                    f"{sp.first_step}-{sp.last_step}", _fmt(sp.peak_score), _delay_text(sp, f.source)]
                                   for k, (f, sp) in enumerate(shown, 1)]))
        if len(alarms) > len(shown):
            blocks.append(_Block("note", f"{len(alarms) - len(shown)} less severe alarm(s) not shown "
                                         f"(--max-alarms {max_alarms})."))
    for k, (f, sp) in enumerate(shown, 1):
        blocks.extend(_alarm_blocks(k, f, sp, f"alarm{k}"))

    images: list[str] = []
    stem = os.path.splitext(out)[0]
    names = {b.name: f"{stem}-{b.name}.png" for b in blocks if b.kind == "img"}
    if fmt == "md":
        for png in names.values():  # every output checked before the first is written
            check_output(png, REPORT, inputs=inputs, outputs=[out, *(n for n in names.values() if n != png)],
                         force=force, writing=False)
        for b in blocks:
            if b.kind == "img":
                check_output(names[b.name], REPORT, inputs=inputs, force=force)
                _write_atomic(names[b.name], b.png)
                images.append(names[b.name])
        text = _markdown(title, blocks, {k: os.path.basename(v) for k, v in names.items()})
    else:
        text = _html(title, blocks)
    check_output(out, REPORT, inputs=inputs, outputs=images, force=force)
    _write_atomic(out, text.encode("utf-8"))
    warnings = [f"{f.path}: {f.source.status}" for f in files if not f.source.read]
    return ReportResult(out, images, len(alarms), len(shown),
                        [{"sidecar": f.path, "log": f.source.path, "status": f.source.status} for f in files],
                        warnings)
