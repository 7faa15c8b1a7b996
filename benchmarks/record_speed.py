"""How much does recording cost? Steps/s of each scenario with its policy, bare vs. under McapRecorder.

Both loops do the same work (same env stack, policy, seeds); the recorded one also writes every step
to an MCAP file in a temporary folder. Median of ``--repeats`` runs each, interleaved, in one process.

    python benchmarks/record_speed.py --out benchmarks/results/record_speed.md
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time

from oodd_logs.logformat import EpisodeWriter
from oodd_logs.recorders import McapRecorder, episode_seed, load_policy, make_header, make_scenario_env
from oodd_logs.recorders.scenarios import SCENARIOS

#: scenario -> (options, episodes per run): sized so one run is about 10^4 steps.
CASES = {
    "cartpole": (dict(noise=0.01, perturb="length=1.4", onset=(150, 250)), 20),
    "mountaincar": (dict(noise=0.01, perturb="force=0.5", onset=(20, 70)), 70),
    "gridworld": (dict(stochasticity=0.1, perturb="rotation=90", onset=(5, 9)), 200),
}


def _run(scenario: str, opts: dict, episodes: int, record_to: str | None) -> tuple[int, float]:
    env, md = make_scenario_env(scenario, **opts)
    policy = load_policy(None, env, default=SCENARIOS[scenario].default_policy)
    if record_to is not None:
        env = McapRecorder(env, EpisodeWriter(record_to, make_header(env, md), atomic=True))
    steps = 0
    t0 = time.perf_counter()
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
    return steps, time.perf_counter() - t0


def _per_message_costs(n: int = 50_000) -> dict[str, float]:
    """Microseconds per CartPole step message: generic json.dumps vs. encode_step, and mcap's add_message."""
    import io
    import json
    import timeit

    from mcap.writer import Writer

    from oodd_logs.logformat import encode_step

    obs = [0.012340000085532665, -0.23450000584125519, 0.034499999135732651, 0.45600000023841858]
    msg = {"episode_id": 3, "step": 120, "observation": obs, "action": 1, "reward": 1.0}
    msg.update(terminated=False, truncated=False, perturbed=True)
    w = Writer(io.BytesIO())
    w.start()
    cid = w.register_channel(topic="/e", message_encoding="json", schema_id=0)
    data = encode_step(3, 120, obs, 1, 1.0, False, False, True)
    assert data == json.dumps(msg, separators=(",", ":")).encode()
    return {
        "json.dumps": timeit.timeit(lambda: json.dumps(msg, separators=(",", ":")).encode(), number=n) / n * 1e6,
        "encode_step": timeit.timeit(lambda: encode_step(3, 120, obs, 1, 1.0, False, False, True), number=n) / n * 1e6,
        "mcap Writer.add_message": timeit.timeit(
            lambda: w.add_message(channel_id=cid, log_time=1, data=data, publish_time=1, sequence=1), number=n
        )
        / n
        * 1e6,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None, help="write the markdown table here")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, (opts, episodes) in CASES.items():
            bare, rec = [], []
            size = 0
            for r in range(args.repeats):
                n, dt = _run(name, opts, episodes, None)
                bare.append(n / dt)
                path = os.path.join(tmp, f"{name}-{r}.mcap")
                n2, dt2 = _run(name, opts, episodes, path)
                assert n2 == n, "recording changed the episodes"
                rec.append(n / dt2)
                size = os.path.getsize(path)
            b, w = statistics.median(bare), statistics.median(rec)
            rows.append((name, n, b, w, b / w, size / n))
            print(f"{name}: {n} steps, bare {b:,.0f} steps/s, recorded {w:,.0f} steps/s, x{b / w:.2f}", file=sys.stderr)
    lines = [
        "# Recording speed",
        "",
        "Steps per second of each scenario with its default policy (perturbation on, observation noise on),",
        f"bare vs. recorded with `McapRecorder` to an MCAP file; median of {args.repeats} interleaved runs.",
        "",
        "| scenario | steps per run | bare steps/s | recorded steps/s | slowdown | bytes/step |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, n, b, w, ratio, bps in rows:
        lines.append(f"| {name} | {n} | {b:,.0f} | {w:,.0f} | {ratio:.2f}x | {bps:.1f} |")
    costs = _per_message_costs()
    lines += [
        "",
        "Per step message (CartPole), microseconds: "
        + ", ".join(f"{k} {v:.1f}" for k, v in costs.items())
        + ". `EpisodeWriter` encodes with `encode_step` (same bytes as `json.dumps`, checked by a test);",
        "what remains is mostly the pure-Python MCAP writer and the wrapper itself, so the slowdown is",
        "largest for the grid world, whose own step is the cheapest.",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}.",
        "Command: `python benchmarks/record_speed.py --out benchmarks/results/record_speed.md`",
        "",
    ]
    text = "\n".join(lines)
    if args.out:
        tmp_out = args.out + ".tmp"
        with open(tmp_out, "w") as f:
            f.write(text)
        os.replace(tmp_out, args.out)
    print(text)


if __name__ == "__main__":
    main()
