"""Reading speed: oodd-logs' episode reader against raw mcap iteration over the same file.

Writes a synthetic CartPole-sized log (Box(4) observations, Discrete(2) actions), then times
(a) ``mcap.reader.make_reader(f).iter_messages(log_time_order=False)`` touching every message,
(b) the same plus ``json.loads`` of every payload (the least any JSON reader must do), and
(c) ``oodd_logs.io.reader.iter_episodes`` building the numpy arrays of every episode.
Reports the median of several repeats, in messages/s, and peak RSS growth while reading.

    python -m benchmarks.speed.read_speed --episodes 200 --steps 500 --repeats 5 --out "$WORK/read_speed.md"

``--smoke`` reads a file of a few short episodes once.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import tempfile
import time

import numpy as np

from benchmarks.common import command_line, emit
from oodd_logs.io.logformat import EpisodeWriter, LogHeader
from oodd_logs.io.reader import iter_episodes
from oodd_logs.io.spaces import SpaceSpec


def write_log(path: str, episodes: int, steps: int, seed: int = 0) -> int:
    rng = np.random.default_rng(seed)
    hi = np.array([4.8, np.inf, 0.42, np.inf])
    header = LogHeader("CartPole-v1", SpaceSpec.box(-hi, hi), SpaceSpec.discrete(2), 20_000_000, {})
    with EpisodeWriter(path, header) as w:
        for _ in range(episodes):
            w.begin_episode()
            obs = rng.normal(size=(steps + 1, 4)).astype(np.float32)
            acts = rng.integers(2, size=steps)
            for t in range(steps):
                w.add_step(obs[t], acts[t], 1.0, False, t == steps - 1, False)
            w.end_episode(obs[steps])
    return episodes * (steps + 1)


def raw_iter(path: str, decode: bool) -> int:
    from mcap.reader import make_reader

    n = 0
    with open(path, "rb") as f:
        for _s, _c, m in make_reader(f).iter_messages(log_time_order=False):
            if decode:
                json.loads(m.data)
            n += 1
    return n


def ours(path: str) -> int:
    return sum(e.num_observations for e in iter_episodes(path))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None, help="write the markdown table here too")
    ap.add_argument("--smoke", action="store_true", help="a few short episodes, one repeat: checks the script runs")
    args = ap.parse_args(argv)
    if args.smoke:
        args.episodes, args.steps, args.repeats = 4, 50, 1
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "bench.mcap")
        n = write_log(path, args.episodes, args.steps)
        size = os.path.getsize(path)
        cases = {
            "raw mcap iteration": lambda: raw_iter(path, False),
            "raw mcap + json.loads": lambda: raw_iter(path, True),
            "oodd_logs iter_episodes": lambda: ours(path),
        }
        times: dict[str, list[float]] = {k: [] for k in cases}
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        for _ in range(args.repeats):
            for name, fn in cases.items():  # interleaved so drift hits every case alike
                t0 = time.perf_counter()
                got = fn()
                times[name].append(time.perf_counter() - t0)
                assert got == n, (name, got, n)
        rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    med = {k: statistics.median(v) for k, v in times.items()}
    base = n / med["raw mcap iteration"]
    lines = [
        f"File: {args.episodes} episodes x {args.steps + 1} messages = {n:,} messages, {size / 1e6:.1f} MB (zstd chunks).",
        f"Median of {args.repeats} interleaved repeats; peak RSS grew {(rss1 - rss0) / 1024:.0f} MB over the runs.",
        "",
        "| reader | median s | messages/s | vs raw iteration |",
        "|---|---:|---:|---:|",
    ]
    for k, t in med.items():
        lines.append(f"| {k} | {t:.2f} | {n / t:,.0f} | {n / t / base:.2f}x |")
    lines += ["", f"Command: `{command_line('benchmarks.speed.read_speed')}`"]
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
