"""Draw the thesis's Fig 3.4: OOD intervals found on |N(0, 2)| ∪ |N(10, 2)| errors at rate 0.05.

Also times the interval detector's fit on 25,000 errors (``max_win = 625``), the size of a
large validation set, and prints the intervals, so the figure and the numbers come from one run.

Usage::

    python -m benchmarks.experiments.detector_figure [--out docs/figures/detector_intervals.png] [--seed 0]

``--smoke`` draws 200 + 200 samples and times the fit on 2,000.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import matplotlib

matplotlib.use("Agg")  # no display: write the PNG only
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from oodd_logs.detect.detectors import IntervalDetector, density_scores  # noqa: E402


def samples(rng: np.random.Generator, n_each: int) -> np.ndarray:
    """``(2 * n_each,)`` absolute values of N(0, 2) and N(10, 2) samples."""
    return np.abs(np.concatenate([rng.normal(0.0, 2.0, n_each), rng.normal(10.0, 2.0, n_each)]))


def draw(errors: np.ndarray, det: IntervalDetector, out: str) -> None:
    e = np.sort(errors)
    scores = density_scores(e, det.max_win_)
    cutoff = np.sort(scores)[-2 * det.max_win_]  # the lowest score still counted as low-density
    x_max = float(e[-1]) * 1.1
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, height_ratios=[3, 2])
    ax.hist(e, bins=80, range=(0.0, x_max), color="tab:blue", alpha=0.8, label="validation errors")
    for j, (lo, hi) in enumerate(det.intervals_):
        lo_d, hi_d = max(lo, 0.0), min(hi, x_max)  # the last interval reaches +inf; draw it to the edge
        ax.axvspan(lo_d, hi_d, color="tab:red", alpha=0.3, label="OOD intervals" if j == 0 else None)
    ax.set_ylabel("count")
    ax.set_title(
        f"|N(0,2)| ∪ |N(10,2)|, n = {len(e)}, rate = {det.rate}: {len(det.intervals_)} OOD intervals "
        "(last one reaches +∞)"
    )
    ax.legend(loc="upper right")
    ax2.plot(e, scores, color="tab:gray", lw=1.0, label="density score (high = low density)")
    ood = scores >= cutoff
    ax2.scatter(e[ood], scores[ood], s=6, color="tab:red", label=f"top {2 * det.max_win_} (rate · n)")
    ax2.set_xlabel("error")
    ax2.set_ylabel("mean gap")
    ax2.legend(loc="upper left")
    ax2.set_xlim(0.0, x_max)
    fig.tight_layout()
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    tmp = out + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, out)  # never leave a half-written figure


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/figures/detector_intervals.png")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-each", type=int, default=1000)
    ap.add_argument("--rate", type=float, default=0.05)
    ap.add_argument("--smoke", action="store_true", help="small sample sizes: checks the script runs")
    args = ap.parse_args()
    if args.smoke:
        args.n_each = 200
    n_big = 1_000 if args.smoke else 12_500

    rng = np.random.default_rng(args.seed)
    errors = samples(rng, args.n_each)
    det = IntervalDetector(rate=args.rate).fit(errors)
    print(f"n = {len(errors)}, rate = {args.rate}, max_win = {det.max_win_}, min_dist_ = {det.min_dist_:.4f}")
    for lo, hi in det.intervals_:
        print(f"  [{lo:8.4f}, {hi:8.4f})" if math.isfinite(hi) else f"  [{lo:8.4f}, +inf)")
    print(f"flagged share of the fitting errors: {det.predict(errors).mean():.4f}")
    draw(errors, det, args.out)
    print(f"wrote {args.out}")

    big = samples(np.random.default_rng(args.seed + 1), n_big)  # n = 25,000 -> max_win = 625
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        d = IntervalDetector(rate=args.rate).fit(big)
        times.append(time.perf_counter() - t0)
    print(f"fit on n = {len(big)} (max_win = {d.max_win_}): best of 3 = {min(times):.3f} s")


if __name__ == "__main__":
    main()
