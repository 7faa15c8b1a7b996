"""Hand-built scan results (no model, no scan run) for the annotation and viewer tests and the
write-speed benchmarks: synthetic episodes with seeded errors and the spans a scan would report."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from oodd_logs.scan.results import EpisodeScan, FileScan, Span, span_attribution

#: first log time of a synthetic scan, and its step period (50 Hz)
START_NS = 1_767_225_600_000_000_000
DT_NS = 20_000_000
#: the synthetic model's input features: three state variables and one action
FEATURE_NAMES = ["x", "v", "t", "action"]


def merge_spans(ep: EpisodeScan, snippet_len: int, names: list[str] | None = None) -> list[Span]:
    """Union of the windows of consecutive/overlapping flagged snippets, like the scan does,
    written out independently of the library so the tests can compare against it."""
    names = names if names is not None else [f"mask{j}" for j in range(ep.verdicts.shape[1])]
    spans: list[Span] = []
    cur: list[int] | None = None  # [first, last, n, snippet idx...]
    for k in np.flatnonzero(ep.flagged):
        a, b = int(ep.snippet_start[k]), int(ep.snippet_start[k]) + snippet_len - 1
        if cur is not None and a <= cur[1] + 1:
            cur[1] = max(cur[1], b)
            cur.append(int(k))
        else:
            if cur is not None:
                spans.append(_span(ep, cur, snippet_len, names))
            cur = [a, b, int(k)]
    if cur is not None:
        spans.append(_span(ep, cur, snippet_len, names))
    return spans


def _span(ep: EpisodeScan, cur: list[int], snippet_len: int, names: list[str]) -> Span:
    a, b, ks = cur[0], cur[1], cur[2:]
    at = int(ep.snippet_start[ks[0]]) + snippet_len - 1  # the first window's last step
    fired = ep.verdicts[ks].any(axis=0)
    return Span(
        episode_id=ep.episode_id,
        first_step=a,
        last_step=b,
        start_ns=int(ep.log_times_ns[a - ep.first_step]),
        end_ns=int(ep.log_times_ns[b - ep.first_step]),
        num_snippets=len(ks),
        peak_score=float(ep.score[ks].max()),
        detected_at=at,
        detected_at_ns=int(ep.log_times_ns[at - ep.first_step]),
        detectors=tuple(n for n, f in zip(names, fired, strict=True) if f),
    )


def make_episode(
    rng: np.random.Generator,
    episode_id: int,
    n_obs: int,
    *,
    first_step: int = 0,
    onset: int | None = None,
    snippet_len: int = 8,
    thresholds: tuple[float, ...] = (1.0, 2.0),
    t0_ns: int = START_NS,
    with_actions: bool = True,
) -> EpisodeScan:
    """One scanned episode: 3 observation columns, optionally one action, random errors below the
    thresholds, three times larger for snippets that reach past ``onset``."""
    steps = np.arange(first_step, first_step + n_obs)
    obs = np.stack([np.sin(steps / 5.0), np.cos(steps / 7.0), steps * 0.01], axis=1)
    acts = rng.integers(0, 3, size=(n_obs - 1, 1)).astype(np.float64) if with_actions else None
    starts = np.arange(first_step, first_step + n_obs - snippet_len + 1, dtype=np.int64)
    m = len(thresholds)
    base = rng.uniform(0.1, 0.8, size=(len(starts), m)) * np.asarray(thresholds)
    if onset is not None:
        # snippets whose last step reaches past the onset see the change: errors jump
        late = starts + snippet_len - 1 >= onset
        base[late] *= 3.0
    scores = base / np.asarray(thresholds)
    verdicts = scores >= 1.0
    pert = None
    if onset is not None:
        pert = steps >= onset
    ep = EpisodeScan(
        episode_id=episode_id,
        first_step=first_step,
        observations=obs,
        actions=acts,
        log_times_ns=(t0_ns + steps * DT_NS).astype(np.int64),
        snippet_start=starts,
        errors=base,
        verdicts=verdicts,
        scores=scores,
        flagged=verdicts.any(axis=1),
        score=scores.max(axis=1),
        observation_perturbed=pert,
    )
    # per-variable errors of x, v, t (their own seeded stream, so the detector errors above are
    # what they always were): around 1, the nominal level; after the onset v alone rises
    frng = np.random.default_rng([episode_id, 7])
    feats = frng.uniform(0.5, 1.5, size=(len(starts), 3))
    if onset is not None:
        feats[starts + snippet_len - 1 >= onset, 1] *= 6.0
    if with_actions:
        feats = np.column_stack([feats, np.full(len(starts), np.nan)])
    ep.feature_errors = feats
    names = FEATURE_NAMES if with_actions else FEATURE_NAMES[:3]
    ep.spans = [replace(sp, attribution=span_attribution(names, feats, starts, ep.flagged, sp, snippet_len))
                for sp in merge_spans(ep, snippet_len)]
    return ep


def make_scan(path: str = "run.mcap", seed: int = 0) -> FileScan:
    """Two scanned episodes (one normal, one perturbed from step 30, starting at step 3) and one too short."""
    rng = np.random.default_rng(seed)
    thresholds = (1.0, 2.0)
    ep0 = make_episode(rng, 0, 40, thresholds=thresholds)
    ep2 = make_episode(rng, 2, 50, first_step=3, onset=30, thresholds=thresholds, t0_ns=START_NS + 100 * DT_NS)
    masks = np.zeros((2, 8), dtype=bool)
    masks[0, [3, 5, 6, 7]] = True
    masks[1, [4, 5, 7]] = True
    return FileScan(
        path=path,
        snippet_len=8,
        context_len=3,
        detector_names=["mask0", "mask1"],
        masks=masks,
        intervals=[[(0.5, 0.6), (1.0, float("inf"))], [(float("-inf"), 0.01), (2.0, float("inf"))]],
        thresholds=list(thresholds),
        threshold_method="intervals",
        episodes=[ep0, ep2],
        unscanned=[(1, 5)],
        warnings=[],
        observation_names=FEATURE_NAMES[:3],
        action_names=FEATURE_NAMES[3:],
        feature_names=list(FEATURE_NAMES),
        artifact_sha256="a" * 64,
        input_sha256="b" * 64,
    )


def scan_frame(thresholds: tuple[float, ...], *, snippet_len: int = 8, path: str = "bench.mcap",
               seed: int = 0) -> FileScan:
    """A :class:`FileScan` of one detector per threshold (random masks, one high-side interval each)
    and no episodes yet: the frame for :func:`make_episode`'s."""
    rng = np.random.default_rng(seed)
    return FileScan(
        path=path, snippet_len=snippet_len, context_len=3,
        detector_names=[f"mask{j}" for j in range(len(thresholds))],
        masks=rng.random((len(thresholds), snippet_len)) < 0.5,
        intervals=[[(float(t), float("inf"))] for t in thresholds], thresholds=[float(t) for t in thresholds],
        threshold_method="intervals", episodes=[], unscanned=[], warnings=[],
        observation_names=FEATURE_NAMES[:3], action_names=FEATURE_NAMES[3:], feature_names=list(FEATURE_NAMES),
        artifact_sha256="a" * 64, input_sha256="b" * 64,
    )
