"""How the CUSUM alarm rule's reference value trades detection delay against false alarms, and
whether the calibration's tail model holds the budget on nominal hours it never saw.

The fitted rule chooses its reference value ``k`` for the fastest alarm on a window scoring the
design score (4 by default, a detector's threshold passed four times over), then fits the
threshold ``h`` to the false-alarm budget on the calibration episodes, at the upper confidence
bound of its bootstrap over them (``--rules`` fits other design scores and confidences beside it). A larger ``k`` ignores the
moderately high scores that nominal operation produces and reacts to a few very high ones, so a
strong change is caught sooner; but its threshold is then set by the rarest nominal windows,
which a short calibration log samples poorly. This script scores a harness cell's logs at
stride 1 with its fitted model (as :mod:`benchmarks.experiments.alarm_pool` does), fits the rule
on the calibration logs named by ``--calibrate`` both the way ``fit`` does and at ``k`` fixed to
each of ``--quantiles`` of the nominal log scores, and reports per rule the calibration
excursions its threshold was fitted on and the largest of them, the perturbed episodes detected,
the median delay and the false alarms on every nominal log named by ``--held-out`` (with the
largest excursion there, to read against ``h``), with how many of them came at a
state's range edge (within 2% of the calibration episodes' smallest or largest value of a Box
state component, from 8 steps before the alarm's evidence to its alarm step: where a wall, a
speed limit or another hard bound of the dynamics acts), and below the table how many episodes
of each held-out log come to a range edge at all, the base rate to read those against::

    python -m benchmarks.experiments.alarm_reference \\
        "MountainCar σ=0.01=$WORK/exp-mc/mountaincar/noise0.01" \\
        --calibrate calib nominal-hour --held-out nominal-hour-8 --out "$WORK/alarm_reference.md"

``--smoke`` runs a tiny model on short logs.
"""

from __future__ import annotations

import argparse
import glob
import os
from collections import Counter

import numpy as np

from benchmarks.common import command_line, emit, labelled, machine, smoke_folder
from benchmarks.experiments.alarm_pool import _smoke_cell, judge, score_log

#: quantiles of the nominal log scores the reference value is fixed at
QUANTILES = (0.95, 0.98, 0.99, 0.995, 0.998, 0.999)


#: range-edge test: share of a component's calibration range, and steps before the evidence
EDGE_SHARE, EDGE_LEAD = 0.02, 8


def state_edges(episodes) -> tuple[np.ndarray, np.ndarray] | None:
    """``(lo, hi)`` per Box state component over the episodes, or None without Box states."""
    states = [e.states for e in episodes if e.states is not None]
    if not states:
        return None
    x = np.concatenate(states)
    return x.min(axis=0), x.max(axis=0)


def edges_hit(states: np.ndarray | None, first: int, last: int, edges) -> list[tuple[int, str]]:
    """``(component, "min" or "max")`` of every range end that an observation ``first - EDGE_LEAD
    .. last`` (episode indices) comes within :data:`EDGE_SHARE` of the calibration range of."""
    if states is None or edges is None:
        return []
    lo, hi = edges
    tol = EDGE_SHARE * np.maximum(hi - lo, 1e-12)
    w = states[max(0, first - EDGE_LEAD) : last + 1]
    low, high = (w <= lo + tol).any(axis=0), (w >= hi - tol).any(axis=0)
    return [(j, end) for j in range(len(lo)) for end, hit in (("min", low[j]), ("max", high[j])) if hit]


def nominal_alarms(rule, episodes, snippet_len: int, edges) -> tuple[int, int, Counter]:
    """False alarms of ``rule`` on nominal episodes, how many of them were at a range edge, and
    how many at each ``(component, end)``."""
    n = edge = 0
    ends: Counter = Counter()
    for e in episodes:
        for span in rule.events(e.episode_id, e.snippet_start, _largest(e.scores), snippet_len, e.first_step,
                                e.log_times_ns, features=e.features):
            n += 1
            hit = edges_hit(e.states, span.evidence_start - e.first_step, span.detected_at - e.first_step, edges)
            edge += bool(hit)
            ends.update(hit)
    return n, edge, ends


def episodes_at_edges(episodes, edges) -> tuple[int, Counter]:
    """How many of the episodes come to a range edge at any step, and how many to each
    ``(component, end)``: the base rate that the false alarms at an edge are read against."""
    n = 0
    ends: Counter = Counter()
    for e in episodes:  # first = EDGE_LEAD: the lead reaches back to step 0, the whole episode
        hit = edges_hit(e.states, EDGE_LEAD, len(e.states) - 1, edges) if e.states is not None else []
        n += bool(hit)
        ends.update(hit)
    return n, ends


def _ends_text(ends: Counter, names: list[str]) -> str:
    """``"position min 3, velocity max 1"``."""
    return ", ".join(f"{names[j] if j < len(names) else f'component {j}'} {end} {c}" for (j, end), c in sorted(ends.items()))


def _edge_text(edge: int, ends: Counter, names: list[str]) -> str:
    """``"3 at a range edge: position min 3"``."""
    return f"{edge} at a range edge: {_ends_text(ends, names)}" if edge else "0 at a range edge"


def largest_excursion(rule, episodes) -> float:
    """The highest the rule's statistic climbs on these episodes (0 where it never leaves 0)."""
    return max((float(rule.statistic(_largest(e.scores), features=e.features).max(initial=0.0)) for e in episodes),
               default=0.0)


def calibration_excursion(rule, scores: list[np.ndarray]) -> float:
    """The largest excursion peak the rule's threshold was fitted on: each calibration episode
    judged against the other episodes' regions, as the fit judges it."""
    from oodd_logs.detect.alarms import excursion_peaks

    peaks = excursion_peaks(rule.baseline_.held_out_ if rule.baseline_ is not None else scores, rule.k_)
    return float(peaks.max()) if peaks.size else 0.0


def _largest(s: np.ndarray) -> np.ndarray:
    """The combined score the fitted rule accumulates: the largest detector score."""
    return s.max(axis=1)


def run_cell(label: str, folder: str, calibrate: list[str], held_out: list[str],
             quantiles: list[float], baseline_windows: int | None = None,
             settings: list[tuple[float, float]] | None = None) -> tuple[list[list[str]], list[str]]:
    """The table rows of one harness cell folder (the rule fitted with each ``(design score,
    confidence)`` of ``settings``, default ``fit``'s, then one per fixed quantile at the first) and
    a line per held-out log: how many of its episodes come to a range edge at all. The budget is
    the model's."""
    from oodd_logs.detect.alarms import CusumRule, nominal_hours
    from oodd_logs.detect.config import FitConfig
    from oodd_logs.detect.inference import fitted_state
    from oodd_logs.model.artifact import Artifact

    def path(name: str) -> str:
        p = os.path.join(folder, f"{name}.mcap")
        if not os.path.exists(p):
            raise SystemExit(f"error: {folder}: no {name}.mcap")
        return p

    if not os.path.exists(os.path.join(folder, "model.fitted.pt")):
        raise SystemExit(f"error: {folder}: no model.fitted.pt; give a harness cell folder (experiments --work)")
    art = Artifact.load(os.path.join(folder, "model.fitted.pt"))
    state = fitted_state(art)
    method = state.resolve_method(None)
    fitted = state.cusum_rule(method)
    budget = fitted.alarms_per_hour if fitted is not None else FitConfig.alarms_per_hour
    settings = settings or [(FitConfig.alarm_design_score, FitConfig.alarm_confidence)]
    use_region = bool((state.fit_config or {}).get("region_baseline", True))
    D = state.snippet_len
    cal = [e for name in calibrate for e in score_log(art, state, method, path(name))]
    tests = sorted(p for p in glob.glob(os.path.join(folder, "test-*.mcap")) if not p.endswith("test-id.mcap"))
    scored = {os.path.basename(p)[5:-5]: score_log(art, state, method, p) for p in tests}
    nominal = {n: score_log(art, state, method, path(n)) for n in held_out}
    hours = nominal_hours([e.log_times_ns for e in cal])
    edges = state_edges(cal)
    names = list(art.header.component_names[0]) if art.header.component_names else []
    scores = [_largest(e.scores) for e in cal]
    features = [e.features for e in cal] if use_region else None
    def rule(design: float, confidence: float) -> CusumRule:
        return CusumRule(alarms_per_hour=budget, design_score=design, confidence=confidence)

    rules = [(f"fitted (design score {d:g}, confidence {c:g})",
              rule(d, c).fit(scores, hours, 1, features, baseline_windows=baseline_windows)) for d, c in settings]
    for q in quantiles:
        rules.append((f"k at q{q:g}", rule(*settings[0]).fit(
            scores, hours, 1, features, reference_quantile=q, baseline_windows=baseline_windows)))
    rows = []
    for name, rule in rules:
        cells = []
        for test, eps in scored.items():
            r = judge(rule, _largest, eps, D)
            med = f"{np.median(r['delays']):.0f}" if r["delays"] else "-"
            cells.append(f"{test}: {r['detected']}/{r['scorable']} · {med}")
        noms = []
        for n, eps in nominal.items():
            r = judge(rule, _largest, eps, D)
            count, edge, ends = nominal_alarms(rule, eps, D, edges)
            assert count == r["nominal"], (count, r["nominal"])  # the same alarms, counted as evaluate counts them
            h = nominal_hours([e.log_times_ns for e in eps])
            noms.append(f"{n}: {count} in {h:.2f} h ({count / h:.1f}/h; {_edge_text(edge, ends, names)}; "
                        f"largest excursion {largest_excursion(rule, eps):.1f})")
        expected = "-" if np.isnan(rule.expected_per_hour_) else f"{rule.expected_per_hour_:.2f}"
        rows.append([label, f"{hours:.2f} h", name, f"{rule.k_:.2f}", f"{rule.h_:.1f}", str(rule.calibration_excursions_),
                     f"{calibration_excursion(rule, scores):.1f}", expected, "; ".join(cells), "; ".join(noms)])
    notes = []
    for n, eps in nominal.items():
        with_edge, ends = episodes_at_edges(eps, edges)
        where = f": {_ends_text(ends, names)}" if with_edge else ""
        notes.append(f"{label}, {n}: {with_edge} of {len(eps)} episodes come to a range edge{where}")
    return rows, notes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cells", nargs="*", help="LABEL=FOLDER of a harness cell (model.fitted.pt, test-*.mcap, the named logs)")
    ap.add_argument("--calibrate", nargs="+", default=["calib"], help="logs of the cell the rules are fitted on (names without .mcap)")
    ap.add_argument("--held-out", nargs="+", default=["nominal-hour"], help="nominal logs of the cell the false alarms are counted on")
    ap.add_argument("--quantiles", nargs="+", type=float, default=list(QUANTILES), help="quantiles the reference value is fixed at")
    ap.add_argument("--baseline-windows", type=int, help="nominal windows the region baseline keeps (default: the rule's own)")
    ap.add_argument("--rules", nargs="+", metavar="DESIGN:CONFIDENCE",
                    help="fit the rule with each of these design scores and threshold confidences (default: fit's); "
                         "the fixed quantiles use the first")
    ap.add_argument("--out", help="write the markdown table to this file too")
    ap.add_argument("--smoke", action="store_true", help="a tiny model on short logs: checks the script runs")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    cells = [labelled(c) for c in args.cells]
    if args.smoke:
        cells = [("smoke", _smoke_cell(smoke_folder(args.out)))]
    if not cells:
        ap.error("give LABEL=FOLDER cells (or --smoke)")
    try:
        settings = [(float(d), float(c)) for d, c in (r.split(":") for r in args.rules or [])]
    except ValueError:
        ap.error(f"--rules takes DESIGN:CONFIDENCE pairs, got {' '.join(args.rules)}")
    overlap = set(args.calibrate) & set(args.held_out)
    if overlap:
        ap.error(f"a log cannot both calibrate and judge the rules: {', '.join(sorted(overlap))}")
    head = ["cell", "calibration", "rule", "k", "h", "calibration excursions", "largest calibration excursion",
            "expected false alarms / h",
            "perturbed: detected / scorable · median delay (steps)", "held-out nominal: false alarms"]
    lines = [f"{machine()}", "", f"Command: `{command_line('benchmarks.experiments.alarm_reference')}`", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    notes: list[str] = []
    for label, folder in cells:
        rows, cell_notes = run_cell(label or os.path.basename(folder.rstrip("/")), folder, args.calibrate,
                                    args.held_out, args.quantiles, args.baseline_windows, settings)
        lines.extend("| " + " | ".join(row) + " |" for row in rows)
        notes.extend(cell_notes)
    lines += ["", *[f"- {n}" for n in notes]]
    emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
