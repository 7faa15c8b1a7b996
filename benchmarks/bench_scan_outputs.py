"""Time and size of the scan's outputs (sidecar MCAP, Rerun .rrd) for a synthetic scan.

Usage: python benchmarks/bench_scan_outputs.py [--episodes 100] [--steps 500] [--detectors 10]
Prints one markdown table row per output. Synthetic FileScan (no model): the cost measured is
only the writing, which is what annotations.py and viewer.py own.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from _synthetic_scan import DT_NS, START_NS, make_episode, make_scan  # noqa: E402

from oodd_logs import viewer  # noqa: E402
from oodd_logs.annotations import read_sidecar, write_sidecar  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--detectors", type=int, default=10)
    ap.add_argument("--snippet-len", type=int, default=32)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    thr = tuple(float(t) for t in rng.uniform(0.5, 2.0, args.detectors))
    scan = make_scan("bench.mcap")
    scan.snippet_len = args.snippet_len
    scan.detector_names = [f"mask{j}" for j in range(args.detectors)]
    scan.masks = rng.random((args.detectors, args.snippet_len)) < 0.5
    scan.intervals = [[(t, float("inf"))] for t in thr]
    scan.thresholds = list(thr)
    scan.episodes = [
        make_episode(
            rng,
            i,
            args.steps + 1,
            snippet_len=args.snippet_len,
            thresholds=thr,
            onset=args.steps // 2 if i % 2 else None,
            t0_ns=START_NS + i * (args.steps + 10) * DT_NS,
        )
        for i in range(args.episodes)
    ]
    n_snip = sum(e.num_snippets for e in scan.episodes)
    print(f"{args.episodes} episodes x {args.steps} steps, {args.detectors} detectors, {n_snip} snippets\n")
    print("| output | write s | read s | size MiB |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory() as d:
        for steps in (True, False):
            p = os.path.join(d, f"s{steps}.oodd.mcap")
            t = time.perf_counter()
            write_sidecar(scan, p, steps=steps)
            tw = time.perf_counter() - t
            t = time.perf_counter()
            read_sidecar(p)
            tr = time.perf_counter() - t
            name = "sidecar (with /oodd/steps)" if steps else "sidecar (steps=False)"
            print(f"| {name} | {tw:.2f} | {tr:.2f} | {os.path.getsize(p) / 2**20:.2f} |")
        p = os.path.join(d, "scan.rrd")
        t = time.perf_counter()
        with viewer.recording(f"save:{p}") as rec:
            viewer.log_scan(rec, scan)
        tw = time.perf_counter() - t
        print(f"| Rerun .rrd (log_scan + flush) | {tw:.2f} | - | {os.path.getsize(p) / 2**20:.2f} |")


if __name__ == "__main__":
    main()
