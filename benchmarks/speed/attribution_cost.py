"""What the per-feature errors cost a scan: the same scan with and without them, interleaved.

One process, one torch thread, the scan of one log written to a sidecar and an ``.rrd``; the runs
alternate between the shipped scan and one whose model call skips the per-variable errors (so no
feature errors, attribution or per-variable series), and the table gives process CPU seconds and
wall seconds of each::

    python -m benchmarks.speed.attribution_cost --model samples/cartpole.oodd.pt \\
        --log samples/cartpole-test-length1.4.mcap --repeats 8

``--smoke`` runs two repeats on a tiny model made on the spot.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

from benchmarks.common import emit, load_avg, smoke_artifacts


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model")
    ap.add_argument("--log")
    ap.add_argument("--repeats", type=int, default=8)
    ap.add_argument("--out", help="write the markdown table to this file too")
    ap.add_argument("--smoke", action="store_true", help="two repeats on a tiny model: checks the script runs")
    args = ap.parse_args()
    import torch

    import oodd_logs.scan.core as core
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.model.dynamics import snippet_errors
    from oodd_logs.view.sidecar import SidecarWriter
    from oodd_logs.view.viewer import RerunSink, finish_recording, open_recording

    out = tempfile.mkdtemp(prefix="attribution_cost_")
    if args.smoke:
        args.model, args.log = smoke_artifacts(os.path.join(out, "smoke"))
        args.repeats = 2
    torch.set_num_threads(1)
    art = Artifact.load(args.model)
    shipped = core._Scanner.errors

    def without(self, snippets):
        return snippet_errors(self.artifact.model, snippets, self.masks, batch_size=self.config.batch_size,
                              device=self.device, autocast=self.autocast), None

    cfg = core.ScanConfig(device="cpu", precision="fp32")
    runs: dict[str, list[tuple[float, float]]] = {"with feature errors": [], "without": []}
    core.scan_file(args.log, art, cfg)  # untimed: the first scan of a process pays for its warm-up
    start = load_avg()
    for r in range(args.repeats):
        order = [("with feature errors", shipped), ("without", without)]
        for name, fn in order if r % 2 == 0 else order[::-1]:
            core._Scanner.errors = fn
            target = f"save:{os.path.join(out, 'run.oodd.rrd')}"
            c, t = time.process_time(), time.perf_counter()
            rec = open_recording(target)
            core.scan_file(args.log, art, cfg, sinks=[SidecarWriter(os.path.join(out, "run.oodd.mcap")), RerunSink(rec)])
            finish_recording(rec, target)
            runs[name].append((time.process_time() - c, time.perf_counter() - t))
    core._Scanner.errors = shipped
    lines = [f"<!-- {args.model}, {args.log}, {args.repeats} repeats, start {start}, end {load_avg()} -->",
             "| scan | CPU s (median) | CPU s (min) | wall s (median) |", "|---|---:|---:|---:|"]
    for name, v in runs.items():
        cpu = [x[0] for x in v]
        lines.append(f"| {name} | {statistics.median(cpu):.3f} | {min(cpu):.3f} | {statistics.median(x[1] for x in v):.3f} |")
    a, b = (statistics.median(x[0] for x in runs[k]) for k in runs)
    lines.append(f"\nCPU-time ratio with / without: {a / b:.3f}")
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
