"""How good are the built-in policies? Mean return, length and success over 100 recorded episodes each.

Runs ``record_scenario`` (the code behind ``oodd-logs record``) per configuration into a temporary
folder and reads the logs back, so the numbers describe exactly the data the recorder produces.
Success: CartPole balanced all 500 steps; MountainCar and GridWorld reached the goal (terminated).

    python -m benchmarks.experiments.policy_quality --episodes 100 --seed 0 --out benchmarks/results/policy_quality.md

``--smoke`` records two episodes per configuration.
"""

from __future__ import annotations

import argparse
import os
import tempfile

import numpy as np

from benchmarks.common import command_line, emit
from oodd_logs.io.reader import read_log
from oodd_logs.recorders import record_scenario

CONFIGS = [
    ("cartpole", dict(noise=0.01)),
    ("cartpole", dict(noise=0.05)),
    ("cartpole", dict(noise=0.01, perturb="length=1.4")),
    ("cartpole", dict(noise=0.01, perturb="length=0.2")),
    ("cartpole", dict(noise=0.01, perturb="gravity=3")),
    ("cartpole", dict(noise=0.01, perturb="force_mag=0.5")),
    ("mountaincar", dict(noise=0.01)),
    ("mountaincar", dict(noise=0.05)),
    ("mountaincar", dict(noise=0.01, perturb="force=0.5")),
    ("mountaincar", dict(noise=0.01, perturb="force=1.5")),
    ("mountaincar", dict(noise=0.01, perturb="gravity=1.25")),
    ("gridworld", dict(stochasticity=0.1)),
    ("gridworld", dict(stochasticity=0.2)),
    ("gridworld", dict(stochasticity=0.3)),
    ("gridworld", dict(stochasticity=0.4)),
    ("gridworld", dict(stochasticity=0.1, perturb="rotation=90")),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write the markdown table to this file")
    ap.add_argument("--smoke", action="store_true", help="two episodes per configuration: checks the script runs")
    args = ap.parse_args()
    if args.smoke:
        args.episodes = 2
    lines = [
        "# Policy quality",
        "",
        "| scenario | options | policy | mean return | mean length | success | perturbed episodes |",
        "|---|---|---|---:|---:|---:|---:|",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for k, (name, opts) in enumerate(CONFIGS):
            path = os.path.join(tmp, f"{k}.mcap")
            s = record_scenario(name, path, episodes=args.episodes, seed=args.seed, **opts)
            eps = read_log(path).episodes
            if name == "cartpole":
                ok = [e.num_steps == 500 for e in eps]
            else:
                ok = [bool(e.terminations[-1]) for e in eps]
            rets = [float(np.nansum(e.rewards)) for e in eps]
            lens = [e.num_steps for e in eps]
            o = " ".join(f"--{a.replace('_', '-')} {v}" for a, v in opts.items())
            lines.append(
                f"| {name} | `{o}` | {s.policy} | {np.mean(rets):.1f} ± {np.std(rets):.1f} | "
                f"{np.mean(lens):.1f} ± {np.std(lens):.1f} | {np.mean(ok):.0%} | {s.perturbed_episodes} |"
            )

    lines += [
        "",
        f"{args.episodes} episodes each, seed {args.seed}; ± is the standard deviation over episodes. Perturbations use",
        "the scenario's default onset range (cartpole 150:250, mountaincar 20:70, gridworld 5:9).",
        f"Command: `{command_line('benchmarks.experiments.policy_quality')}`",
    ]
    emit("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
