"""Seeded mutation fuzzing: damaged and hostile inputs end in one line and exit 0/1, never a
traceback or a hang, and never change the input or leave a temporary file behind."""

from __future__ import annotations

import collections
import os

import numpy as np
import pytest

from oodd_logs.testing.harness import Campaign, check_run
from oodd_logs.testing.mutations import CLASSES, McapRecords, mutants, mutate

COUNT = 320


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    return Campaign(str(tmp_path_factory.mktemp("fuzz")), timeout_s=20.0)


def test_mutants_are_seeded_and_damage_the_file(campaign):
    data = open(campaign.log, "rb").read()
    for kind in CLASSES:
        a, b = mutate(data, kind, 7), mutate(data, kind, 7)
        assert a.data == b.data and a.note == b.note, kind
        assert a.data != data, f"{kind} left the file as it was"
    # a record-level rebuild of an unmutated file reads back the same
    from oodd_logs.io.reader import read_log

    p = os.path.join(campaign.work, "rebuilt.mcap")
    with open(p, "wb") as f:
        f.write(McapRecords(data).to_bytes())
    ref, got = read_log(campaign.log), read_log(p)
    assert [e.num_steps for e in got.episodes] == [e.num_steps for e in ref.episodes]
    assert not got.report.corrupt_chunks
    os.remove(p)


def test_every_mutant_ends_cleanly(campaign):
    results = campaign.run(COUNT, seed=1000)
    bad = [r for r in results if not r.outcome.clean]
    assert not bad, "\n".join(r.describe() + "\n" + (r.outcome.traceback or r.outcome.output)[-1500:] for r in bad[:5])
    by = collections.Counter((r.source, r.outcome.command) for r in results)
    # every command ran on mutants, and a fair share of mutants was still readable (salvaged)
    for cmd in ("info", "topics", "scan", "evaluate", "train", "fit", "annotations"):
        assert any(c == cmd for _, c in by), f"{cmd} never ran"
    kinds = {r.kind for r in results}
    assert kinds == set(CLASSES)
    ok = sum(r.outcome.exit_code == 0 for r in results if r.outcome.command == "info")
    failed = sum(r.outcome.exit_code == 1 for r in results if r.outcome.command == "info")
    assert ok > 50 and failed >= 5, (ok, failed)


def test_the_catch_all_counts_as_a_failure(campaign, monkeypatch):
    """The CLI's last-resort handler prints one line, but the harness must not take it as clean."""
    import oodd_logs.io.loginfo

    def boom(*a, **k):
        raise TypeError("planted bug")

    monkeypatch.setattr(oodd_logs.io.loginfo, "describe_log", boom)
    out = check_run(["info", campaign.log], [campaign.log], campaign.work)
    assert out.exit_code == 1 and "planted bug" in out.output
    assert not out.clean and out.traceback is not None


_WHERE = ["info", "topics", "scan", "evaluate", "train", "train --val", "fit", "annotations",
          "scan --model", "evaluate --model", "fit MODEL", "info --spec", "train --spec"]


@pytest.mark.parametrize("kind", ["fifo", "device", "folder"])
@pytest.mark.parametrize("where", _WHERE)
def test_non_regular_files_are_refused_at_once(campaign, tmp_path, kind, where):
    """A FIFO, a device or a folder where a command reads a file (a log, a model, a spec) is one
    error line naming it and exit 1, at once; never click's usage error."""
    name = "x.pt" if "-model" in where or "MODEL" in where else "x.toml" if "spec" in where else "x.mcap"
    path = str(tmp_path / name)
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "device":
        os.symlink("/dev/zero", path)
    else:
        os.mkdir(path)
    c, out_dir, model = campaign, str(tmp_path), str(tmp_path / "m.pt")
    train = ["--preset", "tiny", "--epochs", "1", "-o", model]
    argv = {
        "info": ["info", path], "topics": ["topics", path], "annotations": ["annotations", path],
        "scan": ["scan", path, "--model", c.fitted, "--rerun", "none", "--workers", "1", "--out-dir", out_dir],
        "evaluate": ["evaluate", path, "--model", c.fitted, "--device", "cpu"],
        "train": ["train", path, "--val", c.val, *train],
        "train --val": ["train", c.log, "--val", path, *train],
        "fit": ["fit", c.model, path, "-o", str(tmp_path / "f.pt")],
        "scan --model": ["scan", c.log, "--model", path, "--rerun", "none", "--workers", "1", "--out-dir", out_dir],
        "evaluate --model": ["evaluate", c.log, "--model", path, "--device", "cpu"],
        "fit MODEL": ["fit", path, c.val, "-o", str(tmp_path / "f.pt")],
        "info --spec": ["info", c.foreign, "--spec", path],
        "train --spec": ["train", c.foreign, "--val", c.foreign, "--spec", path, *train],
    }[where]
    out = check_run(argv, [], str(tmp_path), timeout_s=10)
    assert not out.hang and out.traceback is None
    assert out.exit_code == 1, out.output
    errors = [ln for ln in out.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and f"{path}: " in errors[0], out.output
    assert not os.path.exists(model) and not os.path.exists(tmp_path / "f.pt")


@pytest.mark.parametrize("rate", ["1e9", "1e7", "1e5"])
def test_a_rate_far_above_the_log_is_refused_before_allocating(campaign, rate):
    out = check_run(["info", campaign.foreign, "--state", "/odom:pose.x", "--rate", rate], [campaign.foreign],
                    campaign.work, timeout_s=10)
    assert out.exit_code == 1 and out.seconds < 5
    assert "--rate" in out.output and "foreign.mcap" in out.output


def test_huge_space_sizes_are_errors_naming_the_file(campaign, tmp_path):
    data = open(campaign.log, "rb").read()
    seen = set()
    for m in mutants(data, 60, seed=0, classes=["bogus_metadata"]):
        p = str(tmp_path / "bogus.mcap")
        with open(p, "wb") as f:
            f.write(m.data)
        out = check_run(["info", p], [p], str(tmp_path))
        assert out.clean, (m.note, out.output, out.traceback)
        if out.exit_code == 1:
            seen.add(out.output.split("bogus.mcap: ", 1)[-1].split(":")[0])
    assert seen  # some bogus metadata was refused, with the file named


def test_overflowing_observations_give_one_warning_line_per_file(tmp_path):
    import json

    from mcap.writer import Writer

    p = str(tmp_path / "big.mcap")
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        c = w.register_channel(topic="/s", message_encoding="json", schema_id=0)
        for k in range(60):
            v = (1e308, -1e308, 0.5)[k % 3]
            w.add_message(channel_id=c, log_time=10**18 + k * 10**7, data=json.dumps({"x": v, "y": float(k)}).encode(),
                          publish_time=0)
        w.finish()
    spec = tmp_path / "s.toml"
    spec.write_text('state = ["/s:x", "/s:y"]\ndtype = "float32"\n')
    out = check_run(["info", p, "--spec", str(spec)], [p], str(tmp_path))
    assert out.clean and out.exit_code == 0, out.output
    warned = [ln for ln in out.output.splitlines() if "too large for floating point" in ln]
    assert len(warned) == 1 and warned[0].startswith(f"warning: {p}: ")
    assert "RuntimeWarning" not in out.output


def test_values_too_large_for_a_float32_log_are_warnings_naming_the_file(campaign, tmp_path):
    """±1e308 in an episode log of float32 observations: split around, warned about per file and
    episode, never a numpy RuntimeWarning; info, scan and train all go on."""
    from oodd_logs.io.logformat import EpisodeWriter
    from oodd_logs.io.reader import EpisodeLog

    p = str(tmp_path / "big.mcap")
    header = EpisodeLog(campaign.log).header
    assert header.observation_space.dtype == "float32"
    rng = np.random.default_rng(0)
    with EpisodeWriter(p, header) as w:
        for e in range(3):
            w.begin_episode({"onset_step": ""})
            for t in range(30):
                x = rng.normal(size=2)
                if t == 20:
                    x[e % 2] = 1e308 if e % 2 else -1e308
                w.add_step(x, int(rng.integers(3)), 1.0, False, t == 29, False)
            w.end_episode(rng.normal(size=2), False)
    runs = [
        ["info", p],
        ["scan", p, "--model", campaign.fitted, "--rerun", "none", "--workers", "1", "--out-dir", str(tmp_path),
         "--device", "cpu"],
        ["train", p, "--val", p, "-o", str(tmp_path / "m.pt"), "--preset", "tiny", "--epochs", "1", "--device", "cpu",
         "-q"],
    ]
    for argv in runs:
        out = check_run(argv, [p], str(tmp_path), timeout_s=60)
        assert out.clean and out.exit_code == 0, (argv[0], out.output)
        assert "RuntimeWarning" not in out.output and "Warning:" not in out.output
        warned = [ln for ln in out.output.splitlines() if ln.startswith("warning:")]
        assert warned and all(ln.startswith(f"warning: {p}: ") for ln in warned), out.output
        assert all("step(s) 20" in ln for ln in warned), warned
