"""Detection quality and speed of one model fitted at each precision, side by side.

Fits the model with ``oodd-logs fit --precision P`` for every precision (same validation and
calibration logs, same options), then runs ``oodd-logs evaluate`` of each fitted model on every
test set, as subprocesses the way a user runs them. Reports OOD F1, snippet AUROC, the share of
ID snippets flagged, the CUSUM rule's false alarms per hour of nominal operation, detection share
and delay, and the CPU seconds of each fit and evaluation (all threads). Run::

    python -m benchmarks.speed.precision_quality --model samples/cartpole.oodd.pt \\
        --val "$WORK/val.mcap" --calibrate "$WORK/calib.mcap" --fit-args "--false-alarm-rate 0.05 --num-threads 1" \\
        --test "samples=samples/cartpole-test-length1.4.mcap,samples/cartpole-test-nominal.mcap" --out "$WORK/pq.md"

``--smoke`` does it for a tiny model on short logs (fp32 only where the CPU has no bf16 units).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import subprocess
import sys
import tempfile
import time

from benchmarks.common import REPO, command_line, emit, load_avg, machine, smoke_artifacts, smoke_folder


def _run(args: list[str]) -> tuple[subprocess.CompletedProcess, float, float]:
    """``oodd-logs ARGS``: the finished process, its wall and CPU seconds (children included)."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "oodd_logs.cli.main", *args], capture_output=True, text=True, cwd=REPO)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"oodd-logs {' '.join(args[:2])} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    return proc, wall, (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", help="a trained (or fitted: it is refitted) model")
    ap.add_argument("--val", help="validation log of the fit")
    ap.add_argument("--calibrate", help="nominal log that fits the alarm budget (fit --calibrate)")
    ap.add_argument("--fit-args", default="", help="more fit options, one string")
    ap.add_argument("--test", action="append", default=[], metavar="NAME=FILE,FILE", help="a test set (repeatable)")
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--work", help="folder for the fitted models (default: a temporary one)")
    ap.add_argument("--out", help="write the markdown table to this file too")
    ap.add_argument("--smoke", action="store_true", help="a tiny model on short logs: checks the script runs")
    args = ap.parse_args()
    if args.smoke:
        from oodd_logs.runtime.precision import bf16_units

        folder = smoke_folder(args.out)
        model, log = smoke_artifacts(folder)
        args.model, args.val = model, os.path.join(folder, "smoke-val.mcap")
        args.test = [f"smoke={log}"]
        args.fit_args = "--num-threads 1 --calibration-share 0.5"
        args.precisions = "fp32,bf16" if bf16_units("cpu") else "fp32"
    if not (args.model and args.val and args.test):
        ap.error("give --model, --val and at least one --test (or --smoke)")
    work = args.work or tempfile.mkdtemp(prefix="oodd-precision-")
    os.makedirs(work, exist_ok=True)
    load_start = load_avg()
    fits: dict[str, dict] = {}
    evals: dict[tuple[str, str], dict] = {}
    precisions = args.precisions.split(",")
    for p in precisions:
        out = os.path.join(work, f"fitted-{p}.pt")
        extra = ["--calibrate", args.calibrate] if args.calibrate else []
        _, wall, cpu = _run(["fit", args.model, args.val, "-o", out, "--force", "--precision", p, "--json",
                             *extra, *shlex.split(args.fit_args)])
        fits[p] = {"path": out, "wall": wall, "cpu": cpu}
        print(f"fit {p}: {wall:.1f} s wall, {cpu:.1f} CPU-s", file=sys.stderr, flush=True)
    for spec in args.test:
        name, files = spec.split("=", 1)
        for p in precisions:
            proc, wall, cpu = _run(["evaluate", *files.split(","), "--model", fits[p]["path"], "--json",
                                    "--threshold", "intervals"])
            doc = json.loads(proc.stdout)
            evals[(name, p)] = {"doc": doc, "wall": wall, "cpu": cpu}
            print(f"evaluate {name} {p}: {wall:.1f} s wall, {cpu:.1f} CPU-s", file=sys.stderr, flush=True)
    lines = [
        f"{machine()}; {load_start} at the start, {load_avg()} at the end. Model `{os.path.basename(args.model)}` "
        f"refitted on `{os.path.basename(args.val)}`" + (f", alarm budget on `{os.path.basename(args.calibrate)}`"
                                                          if args.calibrate else "")
        + (f", `{args.fit_args}`" if args.fit_args else "") + "; evaluated with its default (intervals) detectors.",
        "",
        "Fit: " + ", ".join(f"{p} {fits[p]['wall']:.1f} s wall / {fits[p]['cpu']:.1f} CPU-s" for p in precisions) + ".",
        "",
        "| test set | precision | OOD F1 | vs first | snippet AUROC | ID snippets flagged | CUSUM false alarms / h "
        "| nominal hours | episodes detected | delay median s | evaluate CPU-s | CPU vs first |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for spec in args.test:
        name = spec.split("=", 1)[0]
        first = evals[(name, precisions[0])]
        for p in precisions:
            e = evals[(name, p)]
            m = e["doc"]["methods"]["intervals"]
            ev = e["doc"]["events"]["intervals"]["cusum"]
            f1, f1_0 = m["ood"]["f1"], first["doc"]["methods"]["intervals"]["ood"]["f1"]

            def num(v, fmt=".3f"):
                return "-" if v is None else format(v, fmt)

            lines.append(
                f"| {name} | {p} | {num(f1)} | {num(None if f1 is None or f1_0 is None else f1 - f1_0, '+.3f')} "
                f"| {num(m['snippet_auroc'])} | {num(m['snippet_false_alarm_rate'], '.2%')} "
                f"| {num(ev['false_alarms_per_hour'], '.2f')} | {num(ev['nominal_hours'], '.3f')} "
                f"| {ev['num_detected']} / {ev['num_perturbed_episodes']} | {num(ev['delay_s_median'], '.2f')} "
                f"| {e['cpu']:.1f} | {first['cpu'] / e['cpu']:.2f}x |"
            )
    lines += ["", f"Command: `{command_line('benchmarks.speed.precision_quality')}`", ""]
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
