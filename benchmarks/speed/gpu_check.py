"""Train, fit and scan on a GPU: the figures of the speed tables for a CUDA machine, in minutes.

For each preset (default ``cpu-classic`` and ``thesis-classic``) it records small CartPole logs,
trains one capped epoch (training snippets/s, from the epoch's own rate), fits the masks,
detectors and alarm rule at each precision (fit seconds), and scans a log in-process without
output files (steps/s and the model's achieved GFLOP/s), all on ``--device``; beside them a large
``torch.mm`` in fp32 and bf16 on the same device, i.e. what it can reach. It needs only the
package (``pip install -e .``) and a CUDA build of torch. Run::

    python -m benchmarks.speed.gpu_check --out "$WORK/gpu_check.md"

``--smoke`` runs the same steps on the CPU at toy size in seconds (it checks the script, not a GPU).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch

from benchmarks.common import command_line, emit, load_avg, machine
from benchmarks.speed.model_speed import matmul_gflops


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def _record(folder: str, episodes: dict[str, int], steps: int) -> dict[str, str]:
    from oodd_logs.recorders.scenarios import record_scenario

    paths = {}
    for i, (name, n) in enumerate(episodes.items()):
        paths[name] = os.path.join(folder, f"{name}.mcap")
        record_scenario("cartpole", paths[name], episodes=n, seed=10 + i, noise=0.001, max_steps=steps)
    return paths


def check_preset(preset: str, logs: dict[str, str], folder: str, device: str, epoch_snippets: int,
                 precisions: list[str]) -> list[dict]:
    from oodd_logs.detect.fitting import fit_from_files
    from oodd_logs.io.reader import EpisodeLog
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.scan.core import ScanConfig, scan_file
    from oodd_logs.train.loop import train_from_files

    epochs = []
    t0 = time.perf_counter()
    art = train_from_files([logs["train"]], [logs["val"]], preset=preset, progress=epochs.append,
                           overrides={"epochs": 1, "max_epoch_snippets": epoch_snippets, "device": device})
    train_s = time.perf_counter() - t0
    model_path = os.path.join(folder, f"{preset}.pt")
    art.save(model_path)
    rows = []
    steps = sum(ep.num_steps for ep in EpisodeLog(logs["scan"]).iter_episodes())
    for precision in precisions:
        fitted = os.path.join(folder, f"{preset}-{precision}.fitted.pt")
        t0 = time.perf_counter()
        fit = fit_from_files(model_path, [logs["val"]], fitted, overrides={"device": device, "precision": precision})
        fit_s = time.perf_counter() - t0
        model = Artifact.load(fitted)
        config = ScanConfig(device=device)
        scan_file(logs["scan"], model, config)  # warm-up: kernels, allocator
        _sync(device)
        t0 = time.perf_counter()
        out = scan_file(logs["scan"], model, config)
        _sync(device)
        scan_s = time.perf_counter() - t0
        snippets = sum(s.snippets for s in out.summaries)
        flops = model.model.net.flops_per_sequence() * model.inference.num_masks * snippets
        rows.append({
            "preset": preset, "blocks": art.model.arch["n_blocks"], "d_model": art.model.arch["d_model"],
            "precision": precision, "train_sps": epochs[-1].snippets_per_s if epochs else float("nan"),
            "train_s": train_s, "autocast": bool(art.config.autocast), "fit_s": fit_s,
            "fit_model_s": fit.error_seconds, "steps": steps, "scan_s": scan_s, "steps_per_s": steps / scan_s,
            "gflops": flops / out.timings.inference / 1e9 if out.timings.inference > 0 else float("nan"),
        })
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", default="cpu-classic,thesis-classic")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--train-episodes", type=int, default=40)
    ap.add_argument("--val-episodes", type=int, default=10)
    ap.add_argument("--scan-episodes", type=int, default=40, help="the scanned log: 500-step episodes")
    ap.add_argument("--epoch-snippets", type=int, default=12_000, help="training snippets of the one epoch timed")
    ap.add_argument("--ref-size", type=int, default=8192, help="side of the reference torch.mm")
    ap.add_argument("--out", help="write the markdown table to this file too")
    ap.add_argument("--smoke", action="store_true", help="toy sizes on the CPU: checks the script runs")
    args = ap.parse_args()
    steps = 500
    if args.smoke:
        args.device, args.presets, args.precisions = "cpu", "tiny", "fp32"
        args.train_episodes, args.val_episodes, args.scan_episodes, args.epoch_snippets = 2, 2, 1, 64
        args.ref_size, steps = 256, 60
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("error: torch sees no CUDA device (this script measures a GPU; --smoke runs it on the CPU)")
    from oodd_logs.runtime.allocator import tune_allocator

    tune_allocator()
    t_start = time.perf_counter()
    where = torch.cuda.get_device_name(0) if args.device == "cuda" else "CPU"
    ref32 = matmul_gflops(torch.float32, 1.0 if not args.smoke else 0.05, args.ref_size, args.device)
    ref16 = matmul_gflops(torch.bfloat16, 1.0 if not args.smoke else 0.05, args.ref_size, args.device)
    rows = []
    with tempfile.TemporaryDirectory(prefix="oodd-gpu-check-") as folder:
        logs = _record(folder, {"train": args.train_episodes, "val": args.val_episodes, "scan": args.scan_episodes},
                       steps)
        for preset in args.presets.split(","):
            rows += check_preset(preset, logs, folder, args.device, args.epoch_snippets, args.precisions.split(","))
            print(f"{preset}: done after {time.perf_counter() - t_start:.0f} s", flush=True)
    lines = [
        f"{where} (`--device {args.device}`), {machine()}; {load_avg()}; whole check {time.perf_counter() - t_start:.0f} s.",
        "",
        f"Reference, same run: torch.mm {args.ref_size}x{args.ref_size} fp32 {ref32:,.0f} GFLOP/s, bf16 {ref16:,.0f} GFLOP/s.",
        "",
        "| preset | L | d_model | train snippets/s (1 epoch) | train autocast | fit precision | fit s (model s) "
        "| scan steps | scan s | scan steps/s | scan GFLOP/s | of fp32 mm | of bf16 mm |",
        "|---|---:|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['preset']} | {r['blocks']} | {r['d_model']} | {r['train_sps']:,.0f} | {'bf16' if r['autocast'] else 'no'} "
            f"| {r['precision']} | {r['fit_s']:.1f} ({r['fit_model_s']:.1f}) | {r['steps']} | {r['scan_s']:.1f} "
            f"| {r['steps_per_s']:,.0f} | {r['gflops']:.1f} | {r['gflops'] / ref32:.1%} | {r['gflops'] / ref16:.1%} |"
        )
    lines += ["", f"Command: `{command_line('benchmarks.speed.gpu_check')}`", ""]
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
