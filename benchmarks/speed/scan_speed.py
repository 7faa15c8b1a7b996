"""Scan speed and memory: one file, many files on a pool and on Dask, long logs, the Rerun sink.

Usage (artifacts from ``oodd-logs train`` + ``fit``; logs from ``oodd-logs record``)::

    # one file: steps/s and the share of reading, inference and writing (sidecar + .rrd),
    # per batch size, precision and thread count, interleaved repeats, medians; bf16's error against fp32
    python -m benchmarks.speed.scan_speed single --model cc.fitted.pt --log s10k.mcap --label cpu-classic
    # many files: 1 process (torch's threads), 1 process x 1 thread, a pool of 2 x 1 thread,
    # Dask LocalCluster 2 x 1 thread (cold: first use; warm: the model already loaded)
    python -m benchmarks.speed.scan_speed workers --model cc.fitted.pt --like s10k.mcap --files 6 --episodes 4 --steps 500
    # peak memory of a scan in a fresh subprocess, for a 100k- and a 1M-step synthetic log
    python -m benchmarks.speed.scan_speed memory --model tiny.fitted.pt --like s10k.mcap --episodes 200,2000 --steps 500
    # the Rerun sink alone: memory per episode, with / without flush and RRD footer
    python -m benchmarks.speed.scan_speed rerun-memory --episodes 1000 --steps 50,2000

Every mode prints a markdown table (and writes it to ``--out``) with the load average at its start
and end: on a shared machine, prefer the ratios inside one run to absolute numbers. ``--smoke``
runs a mode at toy size on a tiny model made on the spot (``benchmarks.common.smoke_artifacts``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from benchmarks.common import REPO, emit, module_command, smoke_artifacts, smoke_folder, synth_log
from benchmarks.common import load_avg as _load
from oodd_logs.testing.scans import make_episode, scan_frame


# ------------------------------------------------------------------------------- (a) one file
def _scan_once(model, log, batch_size, precision, out_dir, threads, keep=False):
    import torch

    from oodd_logs.scan.core import ScanConfig, scan_file
    from oodd_logs.view.sidecar import SidecarWriter
    from oodd_logs.view.viewer import RerunSink, finish_recording, open_recording

    torch.set_num_threads(threads)
    side = os.path.join(out_dir, "bench.oodd.mcap")
    target = f"save:{os.path.join(out_dir, 'bench.oodd.rrd')}"
    cpu0 = time.process_time()
    rec = open_recording(target)
    cfg = ScanConfig(batch_size=batch_size, precision=precision, device="cpu", keep_arrays=keep)
    o = scan_file(log, model, cfg, sinks=[SidecarWriter(side), RerunSink(rec)], artifact_sha256="bench")
    t0 = time.perf_counter()
    finish_recording(rec, target)
    o.timings.write += time.perf_counter() - t0  # flushing the .rrd is writing too
    o.timings.total += time.perf_counter() - t0
    # CPU seconds of this process (all its threads): on a shared machine, steps per CPU-second
    # says what the scan costs, wall time says how much of the CPU it was given
    o.cpu_s = time.process_time() - cpu0
    return o


def cmd_single(args) -> None:
    from benchmarks.speed.scan_hour import model_flops_per_snippet, reference_gflops, reference_rates
    from oodd_logs.model.artifact import Artifact

    art = Artifact.load(args.model)
    per_snippet = model_flops_per_snippet(args.model)
    size, seconds = (256, 0.05) if args.smoke else (2048, 1.0)
    out = tempfile.mkdtemp(prefix="scan_speed_")
    lines: list[str] = []
    combos = [(t, b, p) for t in args.threads for b in args.batch_sizes for p in args.precisions]
    lines.append(f"<!-- single: {args.label}, {args.log}, start {_load()} -->")
    runs: dict[tuple[int, int, str], list] = {c: [] for c in combos}
    refs = [reference_gflops(seconds, size)]
    if args.warmup:
        _scan_once(art, args.log, combos[0][1], combos[0][2], out, combos[0][0])  # caches, allocator
    for _ in range(args.repeats):
        for c in combos:  # interleaved: a change of load hits every setting alike
            # arrays kept: the bf16 / fp32 comparison below reuses the last repeat's errors
            runs[c].append(_scan_once(art, args.log, c[1], c[2], out, c[0], keep=True))
    refs.append(reference_gflops(seconds, size))
    ref32, ref16, ref_text = reference_rates(refs, size, per_snippet)
    lines.append(ref_text + "\n")
    lines.append(
        "| preset | log steps | threads | batch | precision | steps/s wall (median) | steps per CPU-s | model GFLOP per CPU-s "
        "| of fp32 mm | of bf16 mm | read | inference | writing | 180k steps: wall at this rate |"
    )
    lines.append("|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for (t, b, p), os_ in runs.items():
        steps = os_[0].steps
        snippets = sum(e.num_snippets for e in os_[0].scan.episodes)
        tot = statistics.median(o.timings.total for o in os_)
        cpu = statistics.median(o.cpu_s for o in os_)
        gf = snippets * per_snippet / cpu / 1e9
        share = {k: statistics.median(getattr(o.timings, k) / o.timings.total for o in os_) for k in ("read", "inference", "write")}
        lines.append(
            f"| {args.label} | {steps} | {t} | {b} | {p} | {steps / tot:.0f} | {steps / cpu:.0f} | {gf:.1f} | {gf / ref32:.1%} "
            f"| {gf / ref16:.1%} | {share['read']:.1%} | {share['inference']:.1%} | {share['write']:.1%} "
            f"| {180_000 / (steps / tot):.0f} s |"
        )
    if "bf16" in args.precisions and "fp32" in args.precisions:
        first = (args.threads[0], args.batch_sizes[0])
        a, b = runs[(*first, "fp32")][-1], runs[(*first, "bf16")][-1]
        ea = np.concatenate([e.errors for e in a.scan.episodes])
        eb = np.concatenate([e.errors for e in b.scan.episodes])
        fa = np.concatenate([e.flagged for e in a.scan.episodes])
        fb = np.concatenate([e.flagged for e in b.scan.episodes])
        rel = np.abs(eb - ea) / np.maximum(np.abs(ea), 1e-12)
        lines.append(
            f"\nbf16 vs fp32 on {len(fa)} snippets x {ea.shape[1]} detectors: relative error of the errors "
            f"median {np.median(rel):.2e}, p99 {np.quantile(rel, 0.99):.2e}, max {rel.max():.2e}; "
            f"combined verdict differs on {np.mean(fa != fb):.2%} of snippets ({int((fa != fb).sum())}); "
            f"flagged {fa.mean():.2%} (fp32) vs {fb.mean():.2%} (bf16)"
        )
    lines.append(f"<!-- end {_load()} -->")
    shutil.rmtree(out, ignore_errors=True)
    emit("\n".join(lines), args.out)


# ----------------------------------------------------------------------------- (b) many files
def cmd_workers(args) -> None:
    from benchmarks.speed.scan_hour import model_flops_per_snippet, reference_gflops, reference_rates
    from oodd_logs.scan.core import ScanConfig
    from oodd_logs.scan.job import ScanJob, run_scan, usable_cores

    per_snippet = model_flops_per_snippet(args.model)
    size, seconds = (256, 0.05) if args.smoke else (2048, 1.0)
    refs = [reference_gflops(seconds, size)]
    snippets = 0

    root = tempfile.mkdtemp(prefix="scan_workers_")
    lines: list[str] = []
    logs, out = os.path.join(root, "logs"), os.path.join(root, "out")
    os.makedirs(logs)
    os.makedirs(out)
    steps = sum(
        synth_log(os.path.join(logs, f"run{i:03d}.mcap"), args.like, args.episodes, args.steps, seed=i)
        for i in range(args.files)
    )
    lines.append(f"<!-- workers: {args.files} files, {steps} steps, model {args.model}, start {_load()} -->")

    def job(**kw):
        return ScanJob(model=args.model, config=ScanConfig(device="cpu"), out_dir=out, rerun="save", force=True, **kw)

    settings = {
        "1 process, torch default threads": job(),
        "1 process, 1 thread": job(threads=1),
        f"pool, {args.pool} workers x 1 thread": job(workers=args.pool),
    }
    dask_name = f"Dask LocalCluster, {args.pool} workers x 1 thread, cold (first use)"
    if args.dask:
        settings[dask_name] = None
    walls: dict[str, list[float]] = {k: [] for k in settings}
    warm: list[float] = []
    starts: list[float] = []
    for _ in range(args.repeats):
        for name, j in settings.items():  # interleaved repeats
            if j is not None:
                rep = run_scan([logs], j)
                assert not rep.failed, [r.error for r in rep.failed]
                walls[name].append(rep.wall_s)
                snippets = sum(int(f.counts.get("snippets") or 0) for f in rep.files)
                continue
            from distributed import LocalCluster

            # an "existing" cluster: its start-up is reported, not counted; cold = the workers'
            # first files (torch import, model load), warm = the same scan again
            t0 = time.perf_counter()
            with LocalCluster(
                n_workers=args.pool, threads_per_worker=1, processes=True, dashboard_address=None,
                worker_dashboard_address=None,
            ) as cluster:
                starts.append(time.perf_counter() - t0)
                dj = job(scheduler=cluster.scheduler_address)
                rep = run_scan([logs], dj)
                assert not rep.failed, [r.error for r in rep.failed]
                walls[name].append(rep.wall_s)
                warm.append(run_scan([logs], dj).wall_s)
    if starts:
        lines.append(f"<!-- Dask LocalCluster({args.pool} workers) start-up {statistics.median(starts):.1f} s (median, not counted) -->")
    refs.append(reference_gflops(seconds, size))
    cores = usable_cores()
    ref32, ref16, ref_text = reference_rates(refs, size, per_snippet, cores=cores, extra=f", {snippets} snippets a scan")
    lines.append(ref_text + "\n")
    base = statistics.median(walls[f"pool, {args.pool} workers x 1 thread"])
    lines.append("| how | files | steps | wall s (median) | files/s | steps/s | vs pool | model GFLOP/s (wall) "
                 "| of the cores' fp32 mm | of their bf16 mm |")
    lines.append("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")

    def row(name: str, m: float) -> str:
        gf = snippets * per_snippet / m / 1e9
        return (f"| {name} | {args.files} | {steps} | {m:.1f} | {args.files / m:.2f} | {steps / m:.0f} | {m / base:.2f}x "
                f"| {gf:.4g} | {gf / (cores * ref32):.1%} | {gf / (cores * ref16):.1%} |")

    for name, w in walls.items():
        lines.append(row(name, statistics.median(w)))
    if warm:
        lines.append(row("Dask, warm (model already loaded in the workers)", statistics.median(warm)))
    lines.append(f"<!-- end {_load()} -->")
    shutil.rmtree(root, ignore_errors=True)
    emit("\n".join(lines), args.out)


# -------------------------------------------------------------------------------- (c) memory
_CHILD = r"""
import json, os, resource, sys, threading, time
import torch
from oodd_logs.runtime.allocator import tune_allocator
tune_allocator()  # as the oodd-logs command does
torch.set_num_threads(int(sys.argv[5]))
peak = {"RssAnon": 0, "RssFile": 0}
def status():
    with open("/proc/self/status") as f:
        return {l.split(":")[0]: int(l.split()[1]) for l in f if l.startswith(("RssAnon", "RssFile", "VmRSS"))}
def sample():  # anonymous memory (the scan's own) apart from file-backed pages (the mmap'd log)
    while True:
        s = status()
        for k in peak:
            peak[k] = max(peak[k], s[k])
        time.sleep(0.05)
threading.Thread(target=sample, daemon=True).start()
from oodd_logs.model.artifact import Artifact
from oodd_logs.view.sidecar import SidecarWriter
from oodd_logs.scan.core import ScanConfig, scan_file
from oodd_logs.view.viewer import RerunSink, finish_recording, open_recording
model, log, out, rrd = sys.argv[1:5]
art = Artifact.load(model)
base = status()
sinks = [SidecarWriter(out)]
rec = None
if rrd != "none":
    rec = open_recording("save:" + rrd)
    sinks.append(RerunSink(rec))
t = time.perf_counter()
o = scan_file(log, art, ScanConfig(stride=1, device="cpu"), sinks=sinks, artifact_sha256="bench")
if rec is not None:
    finish_recording(rec, "save:" + rrd)
time.sleep(0.2)
print(json.dumps({"steps": o.steps, "snippets": o.snippets, "seconds": time.perf_counter() - t,
                  "rss_before_kb": base["VmRSS"], "anon_before_kb": base["RssAnon"], "peak_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                  "peak_anon_kb": peak["RssAnon"], "peak_file_kb": peak["RssFile"]}))
"""


def cmd_memory(args) -> None:
    root = tempfile.mkdtemp(prefix="scan_memory_")
    lines: list[str] = []
    lines.append(f"<!-- memory: model {args.model}, start {_load()} -->")
    lines.append(
        "| log | episodes x steps | file MB | outputs | scan s | RSS before scan MB | peak RSS MB | growth MB "
        "| anonymous: before / peak / growth MB | file-backed peak MB |"
    )
    lines.append("|---|---:|---:|---|---:|---:|---:|---:|---:|---:|")
    for n_ep in args.episodes:
        log = os.path.join(root, f"log{n_ep}.mcap")
        steps = synth_log(log, args.like, n_ep, args.steps, seed=n_ep)
        for with_rrd in args.rrd:
            side = os.path.join(root, f"log{n_ep}.oodd.mcap")
            rrd = os.path.join(root, f"log{n_ep}.oodd.rrd") if with_rrd else "none"
            p = subprocess.run(
                [sys.executable, "-c", _CHILD, args.model, log, side, rrd, str(args.threads)],
                check=True, capture_output=True, text=True,
            )
            r = json.loads(p.stdout.strip().splitlines()[-1])
            outs = "sidecar + .rrd" if with_rrd else "sidecar"
            mb = {k: v / 1024 for k, v in r.items() if k.endswith("_kb")}
            lines.append(
                f"| {steps} steps | {n_ep} x {args.steps} | {os.path.getsize(log) / 2**20:.0f} | {outs} | {r['seconds']:.0f} "
                f"| {mb['rss_before_kb']:.0f} | {mb['peak_kb']:.0f} | {mb['peak_kb'] - mb['rss_before_kb']:.0f} "
                f"| {mb['anon_before_kb']:.0f} / {mb['peak_anon_kb']:.0f} / {mb['peak_anon_kb'] - mb['anon_before_kb']:.0f} "
                f"| {mb['peak_file_kb']:.0f} |"
            )
            for f in (side, rrd):
                if os.path.exists(f):
                    os.remove(f)
        os.remove(log)
    lines.append(f"<!-- end {_load()} -->")
    shutil.rmtree(root, ignore_errors=True)
    emit("\n".join(lines), args.out)


def _rerun_memory_child(episodes: int, steps: int, flush: bool, footer: bool, detectors: int = 3) -> dict:
    import rerun as rr
    from rerun.chunk import RrdReader

    from oodd_logs.view.viewer import RerunSink

    def anon_mb() -> float:
        with open("/proc/self/status") as f:
            return next(int(ln.split()[1]) for ln in f if ln.startswith("RssAnon")) / 1024

    rng = np.random.default_rng(0)
    thr = tuple((1.0, 2.0, 1.5)[j % 3] for j in range(detectors))
    scan = scan_frame(thr, snippet_len=8)
    path = os.path.join(tempfile.mkdtemp(prefix="rerun_memory_"), "m.rrd")
    rec = rr.RecordingStream("oodd-logs")
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    rec.save(path, write_footer=footer)
    sink = RerunSink(rec)
    ep = make_episode(rng, 0, steps + 1, snippet_len=8, thresholds=thr)
    a0 = anon_mb()
    peak = [a0]

    def sample() -> None:  # a thread: the close happens inside one call
        while True:
            peak[0] = max(peak[0], anon_mb())
            time.sleep(0.02)

    threading.Thread(target=sample, daemon=True).start()
    t0 = time.perf_counter()
    for i in range(episodes):
        ep.episode_id = i
        sink.add_episode(scan, ep)
        if flush:
            rec.flush()
    rec.flush()
    seconds = time.perf_counter() - t0
    time.sleep(0.1)
    sending = peak[0]
    # closing writes the RRD footer (its chunk manifest): a transient peak of its own
    t1 = time.perf_counter()
    rec.disconnect()
    close_s = time.perf_counter() - t1
    time.sleep(0.1)
    size = os.path.getsize(path) / 2**20
    # what the RRD footer's manifest holds a row for: the chunks, counted by reading them back
    try:
        chunks: float | None = sum(1 for _ in RrdReader(path).stream().filter(content="/oodd/**")) / episodes
    except RuntimeError:  # a footer too big for its reader ("TooManyTables"): the file is unreadable
        chunks = None
    shutil.rmtree(os.path.dirname(path), ignore_errors=True)
    return {
        "growth": sending - a0, "growth_close": peak[0] - a0, "seconds": seconds, "close_s": close_s,
        "rrd_mb": size, "chunks_per_episode": chunks,
    }


def cmd_rerun_memory(args) -> None:
    """Anonymous-memory growth of the Rerun sink alone, fed synthetic scanned episodes (no model),
    each setting in a fresh process: per episode length, with and without a flush after every
    episode, with and without the RRD footer. "send s" and "ms / episode" time the sink's calls
    and the final flush; "close s" the closing of the file, which writes the footer. The memory
    is sampled by a thread every 20 ms: while sending, and again through the close."""
    if args.child:
        steps, flush, footer = args.child.split(",")
        r = _rerun_memory_child(args.episodes, int(steps), flush == "1", footer == "1", args.detectors)
        print(json.dumps(r))
        return
    lines: list[str] = []
    lines.append(f"<!-- rerun-memory: {args.episodes} episodes, {args.detectors} detectors, start {_load()} -->")
    lines.append(
        "| steps per episode | flush after each episode | RRD footer | anonymous growth MB: sending / with the close "
        "| send s | ms / episode | close s | .rrd MB | chunks / episode |"
    )
    lines.append("|---:|---|---|---:|---:|---:|---:|---:|---:|")
    for steps in args.steps:
        for flush, footer in ((0, 1), (1, 1), (0, 0)):
            p = subprocess.run(
                module_command("benchmarks.speed.scan_speed", "rerun-memory", "--episodes", str(args.episodes),
                               "--detectors", str(args.detectors), "--child", f"{steps},{flush},{footer}"),
                check=True, capture_output=True, text=True, cwd=REPO,
            )
            r = json.loads(p.stdout.strip().splitlines()[-1])
            lines.append(
                f"| {steps} | {bool(flush)} | {bool(footer)} | {r['growth']:.0f} / {r['growth_close']:.0f} "
                f"| {r['seconds']:.1f} | {1000 * r['seconds'] / args.episodes:.1f} | {r['close_s']:.2f} | {r['rrd_mb']:.0f} "
                f"| {'unreadable' if r['chunks_per_episode'] is None else format(r['chunks_per_episode'], '.1f')} |"
            )
    lines.append(f"<!-- end {_load()} -->")
    emit("\n".join(lines), args.out)


def _smoke(args) -> None:
    """Toy sizes for ``--smoke``: a tiny model and log made next to ``--out`` unless given."""
    if args.cmd != "rerun-memory" and not getattr(args, "model", None):
        folder = smoke_folder(args.out)
        args.model, log = smoke_artifacts(folder)
        if args.cmd == "single":
            args.log = args.log or log
        else:
            args.like = args.like or log
    if args.cmd == "single":
        args.repeats, args.threads, args.label = 1, [1], args.label or "tiny"
    elif args.cmd == "workers":
        args.files, args.episodes, args.steps, args.pool, args.repeats, args.dask = 2, 1, 40, 2, 1, False
    elif args.cmd == "memory":
        args.episodes, args.steps, args.rrd, args.threads = [2], 40, [True], 1
    else:
        args.episodes, args.steps = 20, [20]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    ints = lambda s: [int(x) for x in s.split(",")]  # noqa: E731
    s = sub.add_parser("single")
    s.add_argument("--model")
    s.add_argument("--log")
    s.add_argument("--label", default="")
    s.add_argument("--batch-sizes", type=ints, default=[512])
    s.add_argument("--precisions", type=lambda t: t.split(","), default=["fp32", "bf16"])
    s.add_argument("--threads", type=ints, default=[2], help="torch threads, e.g. 1,2")
    s.add_argument("--repeats", type=int, default=3)
    s.add_argument("--warmup", action="store_true", help="one untimed scan first")
    w = sub.add_parser("workers")
    w.add_argument("--model")
    w.add_argument("--like", help="a log whose header (spaces) the synthetic files copy")
    w.add_argument("--files", type=int, default=6)
    w.add_argument("--episodes", type=int, default=2)
    w.add_argument("--steps", type=int, default=500)
    w.add_argument("--pool", type=int, default=os.cpu_count() or 2)
    w.add_argument("--repeats", type=int, default=2)
    w.add_argument("--no-dask", dest="dask", action="store_false")
    m = sub.add_parser("memory")
    m.add_argument("--model")
    m.add_argument("--like", help="a log whose header (spaces) the synthetic logs copy")
    m.add_argument("--episodes", type=ints, default=[200, 2000])
    m.add_argument("--steps", type=int, default=500)
    m.add_argument("--threads", type=int, default=2)
    m.add_argument("--rrd", type=lambda t: [x == "1" for x in t.split(",")], default=[False, True],
                   help="0,1: without and with the .rrd output")
    r = sub.add_parser("rerun-memory")
    r.add_argument("--episodes", type=int, default=1000)
    r.add_argument("--steps", type=ints, default=[50, 2000])
    r.add_argument("--detectors", type=int, default=3, help="M, the number of detectors of the synthetic scan")
    r.add_argument("--child", default=None, help=argparse.SUPPRESS)
    for p in (s, w, m, r):
        p.add_argument("--out", help="write the markdown table to this file too")
        p.add_argument("--smoke", action="store_true", help="toy sizes, a tiny model: checks the mode runs")
    args = ap.parse_args()
    from oodd_logs.runtime.allocator import tune_allocator

    tune_allocator()  # in-process scans run as under the oodd-logs command
    if args.smoke:
        _smoke(args)
    need = {"single": ("model", "log"), "workers": ("model", "like"), "memory": ("model", "like")}.get(args.cmd, ())
    missing = [f"--{n}" for n in need if not getattr(args, n)]
    if missing:
        ap.error(f"{args.cmd} needs {' and '.join(missing)} (or --smoke)")
    cmds = {"single": cmd_single, "workers": cmd_workers, "memory": cmd_memory, "rerun-memory": cmd_rerun_memory}
    cmds[args.cmd](args)


if __name__ == "__main__":
    main()
