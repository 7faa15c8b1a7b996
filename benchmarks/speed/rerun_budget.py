"""Does a scan's ``.rrd`` read back? Episodes per file against the RRD footer's limit.

An ``.rrd`` whose footer lists too many chunks is rejected by ``rerun.chunk.RrdReader`` and
``rerun rrd verify`` ("TooManyTables"). This feeds synthetic scanned episodes (no model) to
:class:`oodd_logs.view.viewer.RerunSink`, with the whole per-file ending (summary document and
blueprint), saves the file, and checks it both ways. Each setting runs in a fresh process.

Usage::

    # where the limit lies with no budget: worst-case episodes (ground truth + detections: 17 chunks)
    python -m benchmarks.speed.rerun_budget --episodes 3000,4000,5000 --cap none --perturbed 1
    # the default budget on an hour of grid world, every episode flagged (the budget fills with 17-chunk episodes)
    python -m benchmarks.speed.rerun_budget --episodes 7000 --cap default --perturbed 1

``--perturbed K``: every K-th episode is perturbed from its middle on (ground truth and
flagged snippets, so detections too); 0 = none (14 chunks each, nothing flagged). Re-run it when
the rerun-sdk version changes: the limit is the SDK's. ``--smoke`` feeds a few episodes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace

import numpy as np

from benchmarks.common import REPO, emit, module_command
from benchmarks.common import load_avg as _load
from oodd_logs.testing.scans import START_NS, make_episode, scan_frame


def _child(episodes: int, cap: int | None, perturbed: int, steps: int, detectors: int) -> dict:
    from rerun.chunk import RrdReader

    from oodd_logs.scan.results import EpisodeScan
    from oodd_logs.view import viewer

    rng = np.random.default_rng(0)
    thr = tuple((1.0, 2.0, 1.5)[j % 3] for j in range(detectors))
    scan = scan_frame(thr)
    normal = make_episode(rng, 0, steps + 1, thresholds=thr)
    # onset in the middle: its late snippets' errors are 3x, so most of them are flagged
    odd = make_episode(rng, 0, steps + 1, thresholds=thr, onset=steps // 2)
    folder = tempfile.mkdtemp(prefix="rerun_budget_")
    path = os.path.join(folder, "b.rrd")
    t0 = time.perf_counter()
    with viewer.recording(f"save:{path}") as rec:
        sink = viewer.RerunSink(rec, max_detailed_episodes=cap, sidecar="bench.oodd.mcap")
        sink.begin_file(scan)
        for i in range(episodes):
            ep = odd if perturbed and i % perturbed == 0 else normal
            ep.episode_id = i
            ep.log_times_ns = START_NS + (i * (steps + 1) + np.arange(steps + 1)) * 20_000_000
            ep.spans = [replace(s, episode_id=i) for s in ep.spans]
            sink.add_episode(scan, ep)
            # what the scan keeps of an episode: its spans, not its arrays
            scan.episodes.append(EpisodeScan(i, 0, np.zeros(0), None, *[np.zeros(0)] * 7, spans=ep.spans))
        sink.finish_file(scan)
    seconds = time.perf_counter() - t0
    try:
        chunks: int | None = sum(1 for _ in RrdReader(path).stream().to_chunks())
        logged = len(
            {
                c.entity_path.split("/")[3]
                for c in RrdReader(path).stream().filter(content="/oodd/**").to_chunks()
                if "/episode_" in c.entity_path
            }
        )
    except RuntimeError:  # "Corrupt RRD manifest ... TooManyTables"
        chunks = logged = None
    exe = shutil.which("rerun") or os.path.join(os.path.dirname(sys.executable), "rerun")
    verify = subprocess.run([exe, "rrd", "verify", path], capture_output=True, text=True, timeout=300)
    size = os.path.getsize(path) / 2**20
    shutil.rmtree(folder, ignore_errors=True)
    return {
        "chunks": chunks,
        "logged": logged,
        "verify_ok": verify.returncode == 0,
        "verify_err": verify.stderr.strip().splitlines()[-1][:120] if verify.returncode else "",
        "seconds": seconds,
        "rrd_mb": size,
        "warnings": sink.warnings,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", default="7000", help="comma-separated episode counts, one file each")
    ap.add_argument("--cap", default="default", help="max_detailed_episodes: a number, 'default' or 'none'")
    ap.add_argument("--perturbed", type=int, default=1, help="every K-th episode perturbed (0 = none)")
    ap.add_argument("--steps", type=int, default=25, help="steps per episode (grid world: ~25)")
    ap.add_argument("--detectors", type=int, default=10)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", help="write the markdown table to this file too")
    ap.add_argument("--smoke", action="store_true", help="a few episodes: checks the script runs")
    args = ap.parse_args()
    if args.smoke:
        args.episodes, args.cap, args.perturbed = "12", "8", 2
    from oodd_logs.view.viewer import MAX_DETAILED_EPISODES

    cap = {"default": MAX_DETAILED_EPISODES, "none": None}.get(args.cap.lower(), None)
    if args.cap.lower() not in ("default", "none"):
        cap = int(args.cap)
    counts = [int(x) for x in args.episodes.split(",")]
    if args.child:
        print(json.dumps(_child(counts[0], cap, args.perturbed, args.steps, args.detectors)))
        return
    lines = [
        f"<!-- rerun-budget: cap {cap}, perturbed every {args.perturbed}, {args.steps} steps, "
        f"M = {args.detectors}, start {_load()} -->",
        "| episodes fed | max_detailed_episodes | episodes logged | chunks in file | RrdReader | rrd verify | .rrd MB | s |",
        "|---:|---:|---:|---:|---|---|---:|---:|",
    ]
    for n in counts:
        p = subprocess.run(
            module_command(
                "benchmarks.speed.rerun_budget",
                "--child",
                "--episodes",
                str(n),
                "--cap",
                args.cap,
                "--perturbed",
                str(args.perturbed),
                "--steps",
                str(args.steps),
                "--detectors",
                str(args.detectors),
            ),
            check=True,
            capture_output=True,
            text=True,
            cwd=REPO,
        )
        r = json.loads(p.stdout.strip().splitlines()[-1])
        read = "unreadable" if r["chunks"] is None else "reads"
        lines.append(
            f"| {n} | {cap if cap is not None else 'none'} | {r['logged'] if r['logged'] is not None else '?'} "
            f"| {r['chunks'] if r['chunks'] is not None else '?'} | {read} "
            f"| {'ok' if r['verify_ok'] else 'fails: ' + r['verify_err']} | {r['rrd_mb']:.0f} | {r['seconds']:.1f} |"
        )
        for w in r["warnings"]:
            lines.append(f"<!-- warning: {w} -->")
    lines.append(f"<!-- end {_load()} -->")
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
