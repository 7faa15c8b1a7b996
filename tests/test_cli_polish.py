"""The command line as a new user meets it: help for every option, whole file names in piped
tables, clear usage errors, missing inputs named as missing, per-snippet progress."""

from __future__ import annotations

import io
import shutil

import click
from conftest import run_cli

from oodd_logs.cli.main import _COMMANDS, main


def test_every_option_of_every_command_has_help_text():
    ctx = click.Context(main)
    missing = []
    for name in _COMMANDS:
        cmd = main.get_command(ctx, name)
        missing += [f"{name} {'/'.join(p.opts)}" for p in cmd.params if isinstance(p, click.Option) and not p.help]
    assert missing == []


def test_every_command_that_reads_logs_takes_the_log_spec_options():
    ctx = click.Context(main)
    for name in ("train", "fit", "scan", "evaluate", "info"):
        opts = {o for p in main.get_command(ctx, name).params for o in p.opts}
        assert {"--spec", "--state", "--action", "--rate", "--episode-gap", "--episode-topic", "--ground-truth"} <= opts, name


def test_out_and_out_dir_together_are_a_usage_error(tiny_model, tmp_path):
    r = run_cli(["scan", tiny_model.val, "-m", tiny_model.fitted, "-o", tmp_path / "a.mcap", "--out-dir", tmp_path / "d"], code=2)
    assert "-o/--out and --out-dir exclude each other" in r.output
    assert not (tmp_path / "a.mcap").exists() and not (tmp_path / "d").exists()


def test_a_missing_input_is_reported_as_missing(tiny_model, tmp_path):
    for args in (["scan", tmp_path / "nowhere" / "run.mcap", "-m", tiny_model.fitted],
                 ["evaluate", tmp_path / "nowhere" / "run.mcap", "-m", tiny_model.fitted],
                 ["info", tmp_path / "run.bag"]):
        r = run_cli(args, code=1)
        assert r.stderr.count("\n") == 1 and "no such file" in r.stderr and "does not exist" not in r.stderr, r.stderr


def test_piped_tables_keep_long_file_names_whole(tiny_model, tmp_path):
    prefix = "cartpole-test-" + "length1.4-" * 20  # two names alike for their first 214 characters
    names = [tmp_path / f"{prefix}{tag}.mcap" for tag in ("first", "second")]
    for n in names:
        shutil.copy(tiny_model.val, n)
    r = run_cli(["scan", *names, "-m", tiny_model.fitted, "--out-dir", tmp_path / "out", "--rerun", "none",
                 "--workers", "1"])
    rows = [line for line in r.stdout.splitlines() if prefix in line]
    for n in names:  # each whole, on one line of the table
        assert sum(str(n) in line for line in rows) == 1, r.stdout
    assert "…" not in r.stdout


def test_scan_reports_each_episodes_snippets_as_they_are_scored(tiny_model):
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.scan.core import ScanConfig, scan_file

    calls = []
    outcome = scan_file(tiny_model.val, Artifact.load(tiny_model.fitted), ScanConfig(batch_size=7, device="cpu"),
                        on_snippets=lambda eid, done, total: calls.append((eid, done, total)))
    for s in outcome.summaries:
        mine = [(done, total) for eid, done, total in calls if eid == s.episode_id]
        assert len(mine) == -(-s.snippets // 7)  # once per batch
        assert [d for d, _ in mine] == sorted(d for d, _ in mine) and mine[-1] == (s.snippets, s.snippets)


def test_snippet_progress_shows_count_and_restarts_per_episode():
    from rich.console import Console
    from rich.progress import Progress

    from oodd_logs.cli.output import snippet_progress

    bar = Progress(console=Console(file=io.StringIO(), force_terminal=True))
    with bar:
        update = snippet_progress(bar)
        update("run.mcap", 0, 100, 400)
        (task,) = bar.tasks
        assert (task.completed, task.total) == (100, 400) and "run.mcap episode 0" in task.description
        update("run.mcap", 1, 10, 50)
        (task,) = bar.tasks
        assert (task.completed, task.total) == (10, 50) and "episode 1" in task.description
