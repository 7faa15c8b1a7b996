"""How much does recording cost? Steps/s of each scenario with its policy, bare vs. under McapRecorder.

Both loops do the same work (same env stack, policy, seeds); the recorded one also writes every step
to an MCAP file in a temporary folder. Median of ``--repeats`` runs each, interleaved, in one process.

    python -m benchmarks.speed.record_speed --repeats 7 --out benchmarks/results/record_speed.md

``--smoke`` records two episodes of each scenario once.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time

from benchmarks.common import command_line, emit
from oodd_logs.io.logformat import EpisodeWriter
from oodd_logs.recorders import McapRecorder, episode_seed, load_policy, make_header, make_scenario_env
from oodd_logs.recorders.scenarios import SCENARIOS

#: scenario -> (options, episodes per run): sized so one run is about 10^4 steps.
CASES = {
    "cartpole": (dict(noise=0.01, perturb="length=1.4", onset=(150, 250)), 20),
    "mountaincar": (dict(noise=0.01, perturb="force=0.5", onset=(20, 70)), 70),
    "gridworld": (dict(stochasticity=0.1, perturb="rotation=90", onset=(5, 9)), 200),
}


def _run(scenario: str, opts: dict, episodes: int, record_to: str | None) -> tuple[int, float, float]:
    """(steps, wall-clock s, CPU s of this process) of one run."""
    env, md = make_scenario_env(scenario, **opts)
    policy = load_policy(None, env, default=SCENARIOS[scenario].default_policy)
    if record_to is not None:
        env = McapRecorder(env, EpisodeWriter(record_to, make_header(env, md), atomic=True))
    steps = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(episodes):
        s = episode_seed(0, i)
        obs, _ = env.reset(seed=s)
        policy.reset(s)
        done = False
        while not done:
            obs, _, te, tr, _ = env.step(policy(obs))
            steps += 1
            done = te or tr
    env.close()  # finishes the file: part of the recording cost
    return steps, time.perf_counter() - t0, time.process_time() - c0


def _per_message_costs(n: int = 20_000, repeat: int = 5) -> dict[str, float]:
    """Microseconds per CartPole step message: generic json.dumps vs. encode_step, EpisodeWriter.add_step
    (encoding, appending the record to the open chunk, and its share of closing 1 MiB chunks), and,
    for comparison, mcap's own ``Writer.add_message`` on already-encoded bytes."""
    import io
    import json
    import timeit

    import numpy as np
    from mcap.writer import Writer

    from oodd_logs.io.logformat import LogHeader, encode_step
    from oodd_logs.io.spaces import SpaceSpec

    obs = [0.012340000085532665, -0.23450000584125519, 0.034499999135732651, 0.45600000023841858]
    obs32 = np.asarray(obs, dtype=np.float32)
    msg = {"episode_id": 3, "step": 120, "observation": obs, "action": 1, "reward": 1.0}
    msg.update(terminated=False, truncated=False, perturbed=True)
    w = Writer(io.BytesIO())
    w.start()
    cid = w.register_channel(topic="/e", message_encoding="json", schema_id=0)
    data = encode_step(3, 120, obs, 1, 1.0, False, False, True)
    assert data == json.dumps(msg, separators=(",", ":")).encode()
    header = LogHeader("CartPole-v1", SpaceSpec.box([-np.inf] * 4, [np.inf] * 4), SpaceSpec.discrete(2), 20_000_000, {})
    with tempfile.TemporaryDirectory() as tmp:
        ew = EpisodeWriter(os.path.join(tmp, "m.mcap"), header)
        ew.begin_episode()
        # one long episode: its share of closing the 1 MiB chunks is included
        add_step = min(timeit.repeat(lambda: ew.add_step(obs32, 1, 1.0, False, False, True), number=n, repeat=repeat)) / n * 1e6
        ew.end_episode(obs32)
        ew.finish()
    def best(fn) -> float:
        # the minimum: the least disturbed estimate on a shared machine
        return min(timeit.repeat(fn, number=n, repeat=repeat)) / n * 1e6

    return {
        "json.dumps": best(lambda: json.dumps(msg, separators=(",", ":")).encode()),
        "encode_step": best(lambda: encode_step(3, 120, obs, 1, 1.0, False, False, True)),
        "EpisodeWriter.add_step (encoding included)": add_step,
        "mcap Writer.add_message (encoding excluded)": best(
            lambda: w.add_message(channel_id=cid, log_time=1, data=data, publish_time=1, sequence=1)
        ),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None, help="write the markdown table here")
    ap.add_argument("--smoke", action="store_true", help="two episodes per scenario, once: checks the script runs")
    args = ap.parse_args()
    cases = {k: (opts, 2 if args.smoke else n) for k, (opts, n) in CASES.items()}
    if args.smoke:
        args.repeats = 1
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, (opts, episodes) in cases.items():
            bare, rec, bare_cpu, rec_cpu = [], [], [], []
            size = 0
            for r in range(args.repeats):
                n, dt, ct = _run(name, opts, episodes, None)
                bare.append(n / dt)
                bare_cpu.append(ct)
                path = os.path.join(tmp, f"{name}-{r}.mcap")
                n2, dt2, ct2 = _run(name, opts, episodes, path)
                assert n2 == n, "recording changed the episodes"
                rec.append(n / dt2)
                rec_cpu.append(ct2)
                size = os.path.getsize(path)
            b, w = statistics.median(bare), statistics.median(rec)
            cpu_ratio = statistics.median(rec_cpu) / statistics.median(bare_cpu)
            rows.append((name, n, b, w, b / w, cpu_ratio, size / n))
            print(f"{name}: {n} steps, bare {b:,.0f} steps/s, recorded {w:,.0f} steps/s, x{b / w:.2f}", file=sys.stderr)
    lines = [
        "# Recording speed",
        "",
        "Steps per second of each scenario with its default policy (perturbation on, observation noise on),",
        f"bare vs. recorded with `McapRecorder` to an MCAP file; median of {args.repeats} interleaved runs",
        "(wall clock; the CPU-time slowdown, this process's user + system time, is less disturbed by other",
        "work on a shared machine).",
        "",
        "| scenario | steps per run | bare steps/s | recorded steps/s | slowdown | slowdown (CPU time) | recording µs/step | bytes/step |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, n, b, w, ratio, cpu_ratio, bps in rows:
        lines.append(
            f"| {name} | {n} | {b:,.0f} | {w:,.0f} | {ratio:.2f}x | {cpu_ratio:.2f}x | {1e6 / w - 1e6 / b:.1f} | {bps:.1f} |"
        )
    costs = _per_message_costs(200, 1) if args.smoke else _per_message_costs()
    lines += [
        "",
        "Per step message (CartPole), microseconds, the minimum of repeated timings: "
        + ", ".join(f"{k} {v:.1f}" for k, v in costs.items())
        + ".",
        "",
        "`EpisodeWriter` writes the MCAP records itself instead of calling `Writer.add_message` per step:",
        "a step formats its JSON (the same bytes as `json.dumps`; `encode_step` is that code on its own)",
        "and appends one Message record to the open chunk; the chunk (zstd), its message index and the",
        "chunk index are built in bulk when the chunk closes, at episode end (the flush that keeps a",
        "crash from losing more than the current episode) or past `chunk_size`. The file is byte for",
        "byte what mcap's `Writer` makes for the same calls (`tests/recorders/test_episode_writer.py`).",
        "What remains per step is mostly the JSON text itself (a float32 value's exact `repr` costs about",
        "0.5 µs); the wrapper's own bookkeeping (observation copy, ground-truth lookup) measured 0.4-0.7 µs",
        "per step with a writer that does nothing (CPU time, min of 7, not part of this script).",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}.",
        f"Command: `{command_line('benchmarks.speed.record_speed')}`",
        "",
    ]
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
