"""How fast does `oodd-logs scan` go through ONE log, as a user runs it?

Runs the real command (a subprocess, so start-up, reading, the model and writing all count) on one
log for each setting, interleaved over ``--repeats`` (repeat 1 of every setting, then repeat 2,
...), and reports the median wall time, steps/s, the CPU time of the command and its children
(all threads and worker processes), the model's achieved matmul GFLOP per CPU-second beside a large
``torch.mm`` on one thread in fp32 and bf16 timed in the same run (what one core can reach), and
the load average around each run. Settings are
``NAME=ARGS`` with the scan options that distinguish them, e.g.::

    python -m benchmarks.speed.scan_hour --log hour.mcap --model samples/cartpole.oodd.pt --repeats 1 \\
        "1 thread=--threads 1" "2 threads=--threads 2" "2 workers=--workers 2" --out "$WORK/scan_hour.md"

Every run scans with ``--force`` into a fresh temporary folder; the default outputs (sidecar with
``/oodd/steps`` and a ``.rrd``) are written unless a setting says otherwise (``--rerun none``).
``--smoke`` scans a short log with a tiny model made on the spot.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

from benchmarks.common import command_line, emit, load_avg, machine, smoke_artifacts, smoke_folder


def model_flops_per_snippet(model: str) -> float:
    """Matmul FLOPs the model spends on one snippet: every inference mask's forward pass."""
    from oodd_logs.model.artifact import Artifact

    art = Artifact.load(model)
    return float(art.model.net.flops_per_sequence() * art.inference.num_masks)


def reference_gflops(seconds: float, size: int) -> tuple[float, float]:
    """One-thread ``torch.mm`` GFLOP/s in fp32 and bf16, for the ratio to this machine's limit."""
    import torch

    from benchmarks.speed.model_speed import matmul_gflops

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return matmul_gflops(torch.float32, seconds, size), matmul_gflops(torch.bfloat16, seconds, size)
    finally:
        torch.set_num_threads(threads)


def reference_rates(refs: list[tuple[float, float]], size: int, per_snippet: float, *, cores: int | None = None,
                    extra: str = "") -> tuple[float, float, str]:
    """The medians ``(fp32, bf16)`` of :func:`reference_gflops` runs taken around a measurement
    and the table's "Reference, same run" sentence; ``cores``: say the limit is that many times one core's."""
    ref32, ref16 = statistics.median(r[0] for r in refs), statistics.median(r[1] for r in refs)
    limit = f", times the {cores} usable cores for the machine's limit" if cores else ""
    text = (f"Reference, same run: one-thread torch.mm {size}x{size} fp32 {ref32:.0f} GFLOP/s, bf16 {ref16:.0f} GFLOP/s "
            f"(medians of {len(refs)}, before and after the scans){limit}; the model's matmuls are "
            f"{per_snippet / 1e6:.1f} MFLOP a snippet (all masks){extra}.")
    return ref32, ref16, text


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_once(log: str, model: str, extra: list[str]) -> dict[str, float]:
    out = tempfile.mkdtemp(prefix="oodd-scan-hour-")
    try:
        cmd = [sys.executable, "-m", "oodd_logs.cli.main", "scan", log, "--model", model, "--force",
               "--out-dir", out, "--json", *extra]
        load0 = os.getloadavg()[0]
        cpu0 = _children_cpu()
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        cpu = _children_cpu() - cpu0
        if proc.returncode not in (0, 3):
            raise SystemExit(f"scan failed ({proc.returncode}): {' '.join(cmd)}\n{proc.stderr[-2000:]}")
        doc = json.loads(proc.stdout)
        f = doc["files"][0]
        return {
            "wall": wall,
            "cpu": cpu,
            "steps": float(f["steps"]),
            "snippets": float(f["snippets"]),
            "flagged": float(f["flagged"]),
            "scan_s": float(f["timings_s"]["total"]),
            "read": float(f["timings_s"]["read"]),
            "inference": float(f["timings_s"]["inference"]),
            "write": float(f["timings_s"]["write"]),
            "load0": load0,
            "load1": os.getloadavg()[0],
        }
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log")
    ap.add_argument("--model")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", help="write the markdown table to this file too")
    ap.add_argument("--smoke", action="store_true", help="a short log and a tiny model: checks the script runs")
    ap.add_argument("settings", nargs="*", help='"NAME=SCAN OPTIONS"')
    args = ap.parse_args()
    if args.smoke:
        folder = smoke_folder(args.out)
        model, log = smoke_artifacts(folder)
        args.model, args.log = args.model or model, args.log or log
        args.settings = args.settings or ["1 thread=--threads 1"]
    if not (args.log and args.model and args.settings):
        ap.error("give --log, --model and at least one setting (or --smoke)")
    settings = [(s.split("=", 1)[0], shlex.split(s.split("=", 1)[1]) if "=" in s else []) for s in args.settings]
    runs: dict[str, list[dict[str, float]]] = {name: [] for name, _ in settings}
    per_snippet = model_flops_per_snippet(args.model)
    size, seconds = (256, 0.05) if args.smoke else (2048, 1.0)
    refs = [reference_gflops(seconds, size)]
    load_start = load_avg()
    for rep in range(args.repeats):
        for name, extra in settings:
            r = run_once(args.log, args.model, extra)
            runs[name].append(r)
            print(f"[repeat {rep + 1}] {name}: {r['wall']:.1f} s wall, {r['steps'] / r['wall']:.0f} steps/s, "
                  f"CPU {r['cpu']:.1f} s, load {r['load0']:.1f} -> {r['load1']:.1f}", file=sys.stderr, flush=True)
    refs.append(reference_gflops(seconds, size))
    ref32, ref16, ref_text = reference_rates(refs, size, per_snippet)
    base = None
    lines = [
        f"Log `{os.path.basename(args.log)}`, model `{os.path.basename(args.model)}`; median of {args.repeats} "
        f"interleaved run(s); {machine()}; {load_start} at the start, {load_avg()} at the end.",
        "",
        ref_text,
        "",
        "| setting | scan options | steps | snippets | wall s (whole command) | steps/s | vs first | CPU s (all processes) "
        "| model GFLOP per CPU-s | of fp32 mm | of bf16 mm | read / inference / write s | load avg at start → end |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for name, extra in settings:
        rs = runs[name]
        wall = statistics.median(r["wall"] for r in rs)
        base = base or wall
        r0 = rs[0]
        loads = ", ".join(f"{r['load0']:.1f} → {r['load1']:.1f}" for r in rs)
        parts = " / ".join(f"{statistics.median(r[k] for r in rs):.1f}" for k in ("read", "inference", "write"))
        cpu = statistics.median(r["cpu"] for r in rs)
        gf = r0["snippets"] * per_snippet / cpu / 1e9 if cpu > 0 else float("nan")
        lines.append(
            f"| {name} | `{' '.join(extra)}` | {r0['steps']:.0f} | {r0['snippets']:.0f} | {wall:.1f} | "
            f"{r0['steps'] / wall:,.0f} | {base / wall:.2f}x | {cpu:.1f} | {gf:.1f} | {gf / ref32:.1%} | {gf / ref16:.1%} | "
            f"{parts} | {loads} |"
        )
    lines += ["", f"Command: `{command_line('benchmarks.speed.scan_hour')}`", ""]
    text = "\n".join(lines)
    emit(text, args.out)


if __name__ == "__main__":
    main()
