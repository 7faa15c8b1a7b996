"""Time and size of the scan's outputs (sidecar MCAP, Rerun .rrd) for a synthetic scan.

Synthetic FileScan (no model): the cost measured is only the writing, which is what
``oodd_logs.view.sidecar`` and ``oodd_logs.view.viewer`` own. One markdown table row per output::

    python -m benchmarks.speed.bench_scan_outputs --episodes 100 --steps 500 --detectors 10 --out "$WORK/outputs.md"

``--smoke`` writes a few short episodes.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from benchmarks.common import command_line, emit
from oodd_logs.testing.scans import DT_NS, START_NS, make_episode, scan_frame
from oodd_logs.view import viewer
from oodd_logs.view.sidecar import read_sidecar, write_sidecar


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--detectors", type=int, default=10)
    ap.add_argument("--snippet-len", type=int, default=32)
    ap.add_argument("--out", help="write the markdown table to this file too")
    ap.add_argument("--smoke", action="store_true", help="4 episodes of 60 steps: checks the script runs")
    args = ap.parse_args()
    if args.smoke:
        args.episodes, args.steps = 4, 60
    rng = np.random.default_rng(0)
    thr = tuple(float(t) for t in rng.uniform(0.5, 2.0, args.detectors))
    scan = scan_frame(thr, snippet_len=args.snippet_len)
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
    lines = [
        f"{args.episodes} episodes x {args.steps} steps, {args.detectors} detectors, {n_snip} snippets",
        "",
        "| output | write s | read s | size MiB |",
        "|---|---:|---:|---:|",
    ]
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
            lines.append(f"| {name} | {tw:.2f} | {tr:.2f} | {os.path.getsize(p) / 2**20:.2f} |")
        p = os.path.join(d, "scan.rrd")
        t = time.perf_counter()
        with viewer.recording(f"save:{p}") as rec:
            viewer.log_scan(rec, scan)
        tw = time.perf_counter() - t
        lines.append(f"| Rerun .rrd (log_scan + flush) | {tw:.2f} | - | {os.path.getsize(p) / 2**20:.2f} |")
    lines += ["", f"Command: `{command_line('benchmarks.speed.bench_scan_outputs')}`"]
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
