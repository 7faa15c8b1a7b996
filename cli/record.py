"""``oodd-logs record``: run a scenario with its policy and write the episodes to one MCAP log."""

from __future__ import annotations

import click

from oodd_logs.cli.output import console, print_json, progress


@click.command()
@click.argument("scenario")
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False), help="Output MCAP file.")
@click.option("--episodes", type=click.IntRange(min=1), default=10, show_default=True, help="Episodes to record.")
@click.option(
    "--seed", type=int, default=0, show_default=True, help="Seed of everything random (env, noise, onsets, policy)."
)
@click.option(
    "--noise",
    type=float,
    default=None,
    help="Gaussian observation noise std (cartpole: all components; mountaincar: position). "
    "gridworld: probability of observing a neighbouring cell (default 0.1). Default 0 for classic control.",
)
@click.option(
    "--stochasticity",
    type=float,
    default=None,
    help="gridworld: probability p that a move goes the opposite way (default 0.1).",
)
@click.option(
    "--perturb",
    default=None,
    metavar="PARAM=VALUE",
    help="Perturbation, e.g. length=1.4 (multiplier) or rotation=90 (gridworld, degrees).",
)
@click.option(
    "--onset",
    default=None,
    metavar="A:B",
    help="Onset step drawn uniformly from A..B per episode (default: the scenario's).",
)
@click.option(
    "--policy",
    default=None,
    help="lqr | energy | shortest-path | random | module:callable | sb3:PATH (default: the scenario's).",
)
@click.option(
    "--epsilon", type=float, default=None, help="Random-action rate of a built-in policy (default: the policy's)."
)
@click.option("--max-steps", type=click.IntRange(min=1), default=None, help="Episode step limit (default: the env's).")
@click.option("--force", is_flag=True, help="Overwrite OUT if it exists.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as one JSON document.")
def record(
    scenario: str,
    out: str,
    episodes: int,
    seed: int,
    noise: float | None,
    stochasticity: float | None,
    perturb: str | None,
    onset: str | None,
    policy: str | None,
    epsilon: float | None,
    max_steps: int | None,
    force: bool,
    as_json: bool,
) -> None:
    """Record episodes of SCENARIO (cartpole, mountaincar, gridworld, or a gymnasium id) to OUT.

    The same command and seed give a byte-identical file. The file appears under OUT only when
    complete; an existing OUT is kept unless --force.
    """
    from dataclasses import asdict

    from oodd_logs.recorders import parse_onset, record_scenario

    with progress() as bar:
        task = bar.add_task(f"recording {scenario}", total=episodes)
        summary = record_scenario(
            scenario,
            out,
            episodes=episodes,
            seed=seed,
            noise=noise,
            stochasticity=stochasticity,
            perturb=perturb,
            onset=parse_onset(onset) if onset is not None else None,
            policy=policy,
            max_steps=max_steps,
            force=force,
            epsilon=epsilon,
            progress=lambda done, total: bar.update(task, completed=done),
        )
    if as_json:
        print_json(asdict(summary))
    else:
        console().print(summary.describe(), markup=False, highlight=False)
