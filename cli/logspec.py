"""The log-spec options every command that reads logs shares (``train``, ``fit``, ``scan``, ``evaluate``, ``info``).

One decorator, :func:`logspec_options`, adds ``--spec FILE``, ``--state``, ``--action``, ``--rate``,
``--episode-gap``, ``--episode-topic`` and ``--ground-truth``, and hands the command ONE argument,
``log_spec``: the spec fields given (a dict; the spec file's keys overridden by each option), or
None when none was given. ``oodd_logs.io.logspec.resolve_spec`` turns it into a spec, filling the
fields not given from a model's stored spec. The spec file counts as an input of the run, so no
output of the run may replace it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import click

__all__ = ["logspec_options", "DURATION", "INPUT_FILE"]

#: The type of every input file argument: click checks nothing, so a folder, FIFO or device given
#: where a file is read fails in the reader, with one ``error: FILE: problem`` line and exit 1.
INPUT_FILE = click.Path()


class _Duration(click.ParamType):
    """A duration such as ``2s``, ``500ms`` or ``1.5min``; converts to seconds (float)."""

    name = "duration"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> float:
        from oodd_logs.errors import ConfigError
        from oodd_logs.io.logspec import parse_duration

        if isinstance(value, float):
            return value
        try:
            return parse_duration(value)
        except ConfigError as exc:
            self.fail(str(exc), param, ctx)


DURATION = _Duration()

_OPTIONS = [
    click.option("--spec", "spec_file", type=INPUT_FILE, metavar="FILE",
                 help="Log spec (TOML) of a log another tool recorded: state/action fields, rate, episodes. "
                      "Options below override its keys. See docs/foreign-logs.md."),
    click.option("--state", "state", multiple=True, metavar="TOPIC:FIELD",
                 help="State field of a foreign log (repeat), e.g. /odom:pose.pose.position.x, /imu:data[2], "
                      "or a whole numeric array (/imu:data). List fields with `oodd-logs topics FILE`."),
    click.option("--action", "action", multiple=True, metavar="TOPIC:FIELD",
                 help="Action field of a foreign log (repeat), e.g. /cmd_vel:linear.x."),
    click.option("--rate", "rate", type=click.FloatRange(min=0, min_open=True), metavar="HZ",
                 help="Step rate of a foreign log (default: the first state topic's median rate)."),
    click.option("--episode-gap", "episode_gap", type=DURATION, metavar="DURATION",
                 help="Split a foreign log into episodes where the state topics fall silent longer than this (e.g. 2s)."),
    click.option("--episode-topic", "episode_topic", metavar="TOPIC",
                 help="Split a foreign log into episodes at every message on this topic."),
    click.option("--ground-truth", "ground_truth", metavar="TOPIC:FIELD",
                 help="Boolean field of a foreign log that is true while the dynamics are perturbed (for evaluation)."),
]


def logspec_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """Add the log-spec options to a click command; it receives them as one ``log_spec`` argument.

    Place it among the ``@click.option`` lines (below ``@click.command()``).
    """

    @functools.wraps(command)
    def wrapper(*args: Any, spec_file: str | None, state: tuple[str, ...], action: tuple[str, ...],
                rate: float | None, episode_gap: float | None, episode_topic: str | None,
                ground_truth: str | None, **kwargs: Any) -> Any:
        from oodd_logs.io.fileio import run_inputs
        from oodd_logs.io.logspec import spec_from_options

        kwargs["log_spec"] = spec_from_options(
            spec_file=spec_file, state=state, action=action, rate=rate, episode_gap=episode_gap,
            episode_topic=episode_topic, ground_truth=ground_truth,
        )
        with run_inputs(spec_file):  # the spec is an input: no output of the run may replace it
            return command(*args, **kwargs)

    for option in reversed(_OPTIONS):
        wrapper = option(wrapper)
    return wrapper
