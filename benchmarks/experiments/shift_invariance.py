"""Nominal episodes moved along a shift-invariant axis: does the model call them a change?

CartPole's dynamics do not depend on where the cart stands on the track, so a nominal log with
every cart position moved by a constant is still nominal. This script writes such copies of a
nominal log (first ``--episodes`` episodes, cart position + offset, everything else as recorded)
and scans each with every model; every flag and alarm on them is a false one.

    python -m benchmarks.experiments.shift_invariance --log $WORK/test-nom.mcap \\
        --model absolute=a.fitted.pt relative=r.fitted.pt --offsets 0 0.3 -0.5 \\
        --out benchmarks/results/shift_invariance.md
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Sequence

from benchmarks.common import command_line, emit, labelled, load_avg, machine, smoke_artifacts, smoke_folder


def shifted_copy(src: str, dst: str, component: int, offset: float, episodes: int) -> int:
    """Write the first ``episodes`` episodes of ``src`` to ``dst`` with observation component
    ``component`` moved by ``offset``; returns the episodes written."""
    from oodd_logs.io.logformat import EpisodeWriter
    from oodd_logs.io.reader import read_log

    data = read_log(src)
    written = 0
    with EpisodeWriter(dst, data.header) as w:
        for ep in data.episodes[:episodes]:
            obs = ep.observations.astype(float, copy=True)
            obs[:, component] += offset
            w.begin_episode(dict(ep.metadata))
            for t in range(ep.num_steps):
                act = None if ep.actions is None else ep.actions[t]
                w.add_step(obs[t], act, float(ep.rewards[t]), bool(ep.terminations[t]), bool(ep.truncations[t]),
                           bool(ep.perturbed[t]))
            w.end_episode(obs[-1])
            written += 1
    return written


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.experiments.shift_invariance",
                                description=__doc__.split("\n")[0])
    p.add_argument("--log", help="nominal log")
    p.add_argument("--model", nargs="+", help="fitted artifact(s), each PATH or LABEL=PATH")
    p.add_argument("--component", default="cart position", help="observation component to move (name)")
    p.add_argument("--offsets", type=float, nargs="+", default=[0.0, 0.3, -0.5])
    p.add_argument("--episodes", type=int, default=25)
    p.add_argument("--out", help="write the markdown table here")
    p.add_argument("--smoke", action="store_true", help="tiny synthetic model and log (for the tests)")
    args = p.parse_args(argv)
    from oodd_logs.detector import Detector
    from oodd_logs.errors import OoddError
    from oodd_logs.io.reader import EpisodeLog

    t0 = time.perf_counter()
    if args.smoke:
        model, log = smoke_artifacts(smoke_folder(args.out))
        args.model, args.log, args.episodes, args.offsets = [model], log, 2, [0.0, 0.5]
    if not args.model or not args.log:
        p.error("--model and --log are required (or --smoke)")
    names, _ = EpisodeLog(args.log).header.component_names
    if args.component not in names:
        print(f"error: {args.log}: no observation component {args.component!r} ({', '.join(names)})", file=sys.stderr)
        return 1
    column = names.index(args.component)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        copies = {}
        for off in args.offsets:
            copies[off] = os.path.join(tmp, f"shift{off:+g}.mcap")
            n = shifted_copy(args.log, copies[off], column, off, args.episodes)
        try:
            for item in args.model:
                label, path = labelled(item, os.path.basename(item))
                det = Detector.load(path)
                relative = det.artifact_.config.relative_features or ()
                for off, copy in copies.items():
                    res = det.scan(copy)
                    eps = res.scan.episodes
                    snippets = sum(len(e.flagged) for e in eps)
                    flagged = sum(int(e.flagged.sum()) for e in eps)
                    alarmed = sum(1 for e in eps if e.spans)
                    alarms = sum(len(e.spans) for e in eps)
                    rows.append((label, ", ".join(names[i] for i in relative) or "none", off, snippets, flagged,
                                 alarms, alarmed))
        except OoddError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
    lines = [
        "# Nominal episodes moved along the track",
        "",
        f"The first {n} episodes of `{os.path.basename(args.log)}` with **{args.component}** moved by the offset, "
        "everything else as recorded: the same nominal dynamics, so every flag and alarm is false. "
        "Each model's own threshold method and alarm rule.",
        "",
        "| model | read relative | offset | snippets | flagged | alarms | episodes alarmed |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for label, rel, off, snippets, flagged, alarms, alarmed in rows:
        lines.append(f"| {label} | {rel} | {off:+g} | {snippets:,} | {100 * flagged / max(1, snippets):.1f}% | "
                     f"{alarms} | {alarmed}/{n} |")
    lines += ["", f"Machine: {machine()}; {time.perf_counter() - t0:.0f} s; {load_avg()}.",
              f"Command: `{command_line('benchmarks.experiments.shift_invariance')}`"]
    emit("\n".join(lines), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
