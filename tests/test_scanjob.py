"""The scan job in one process: inputs expanded, outputs owned, work already done skipped."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from _scanjob_data import write_cut_log, write_toy_log, write_wild_log
from click.testing import CliRunner

from oodd_logs.cli.main import main
from oodd_logs.errors import ConfigError, LogFormatError
from oodd_logs.scan.core import ScanConfig
from oodd_logs.scan.job import FAILED, SCANNED, SKIPPED, ScanJob, run_scan
from oodd_logs.scan.parallel import expand_inputs
from oodd_logs.view.sidecar import read_sidecar, read_sidecar_metadata


@pytest.fixture(scope="module")
def model(tiny_model):
    return tiny_model.fitted


def _job(model, **kw):
    kw.setdefault("rerun", "none")
    return ScanJob(model=model, config=ScanConfig(device="cpu"), **kw)


# ------------------------------------------------------------------------------------- inputs
def test_folders_expand_to_logs_without_sidecars_or_temp_files(tmp_path):
    (tmp_path / "b").mkdir()
    (tmp_path / ".hidden").mkdir()
    for name in ["a.mcap", "b/c.mcap", "a.oodd.mcap", ".a.mcap.tmp", ".d.mcap", "notes.txt", ".hidden/e.mcap"]:
        (tmp_path / name).write_bytes(b"x")
    got = expand_inputs([str(tmp_path)])
    assert [os.path.relpath(p, tmp_path) for p in got] == ["a.mcap", os.path.join("b", "c.mcap")]


def test_globs_expand_and_a_file_named_twice_is_scanned_once(tmp_path):
    for name in ["r1.mcap", "r2.mcap", "r1.oodd.mcap", "x.mcap"]:
        (tmp_path / name).write_bytes(b"x")
    got = expand_inputs([str(tmp_path / "r*.mcap"), str(tmp_path / "r1.mcap"), str(tmp_path)])
    assert [os.path.basename(p) for p in got] == ["r1.mcap", "r2.mcap", "x.mcap"]


def test_a_folder_or_glob_naming_no_log_is_an_error(tmp_path):
    (tmp_path / "only.oodd.mcap").write_bytes(b"x")
    with pytest.raises(ConfigError, match=r"no logs \(.mcap, .bag, ROS 2 bag folders\) in this folder"):
        expand_inputs([str(tmp_path)])
    with pytest.raises(ConfigError, match="matches no log"):
        expand_inputs([str(tmp_path / "*.bag")])
    # a plain missing file is kept: the scan fails on it, naming it
    assert expand_inputs([str(tmp_path / "gone.mcap")]) == [str(tmp_path / "gone.mcap")]


# ---------------------------------------------------------------------------------- ownership
def test_two_inputs_may_not_share_a_sidecar(tmp_path, model):
    for d in ("x", "y"):
        (tmp_path / d).mkdir()
        write_toy_log(tmp_path / d / "run.mcap", episodes=1, steps=20)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(ConfigError, match="would both write"):
        run_scan([str(tmp_path / "x"), str(tmp_path / "y")], _job(model, out_dir=str(out)))


@pytest.mark.parametrize(
    ("rerun", "kw", "match"),
    [
        ("connect", {"workers": 2}, "streams from one process"),
        ("spawn", {"scheduler": "tcp://127.0.0.1:1"}, "streams from one process"),
        ("save:one.rrd", {}, "names one .rrd file"),
    ],
)
def test_outputs_that_several_files_cannot_share_are_refused(tmp_path, model, rerun, kw, match):
    for n in ("a", "b"):
        write_toy_log(tmp_path / f"{n}.mcap", episodes=1, steps=20)
    with pytest.raises(ConfigError, match=match):
        run_scan([str(tmp_path)], _job(model, rerun=rerun, **kw))


# ----------------------------------------------------------------------- one bad file, exit codes
def test_a_bad_file_is_reported_and_the_others_are_scanned(tmp_path, model):
    write_toy_log(tmp_path / "a.mcap", episodes=2, steps=30)
    write_cut_log(tmp_path / "b.mcap")
    (tmp_path / "c.mcap").write_bytes(b"not an mcap file at all")
    write_wild_log(tmp_path / "d.mcap")
    rep = run_scan([str(tmp_path)], _job(model))
    status = {os.path.basename(r.path): r.status for r in rep.files}
    assert status == {"a.mcap": SCANNED, "b.mcap": FAILED, "c.mcap": FAILED, "d.mcap": SCANNED}
    for r in rep.failed:
        assert r.error.startswith(r.path) and r.sidecar is None
        assert not os.path.exists(tmp_path / os.path.basename(r.path).replace(".mcap", ".oodd.mcap"))
    a = rep.files[0]
    assert a.counts == {"episodes": 2, "steps": 60, "snippets": 2 * (31 - 8 + 1), "flagged": 0, "spans": 0}
    assert rep.files[3].flagged == rep.files[3].counts["snippets"] > 0  # 100x the training scale: all OOD
    # nothing half-written anywhere: only the two finished sidecars were added
    assert sorted(os.listdir(tmp_path)) == ["a.mcap", "a.oodd.layout.json", "a.oodd.mcap", "b.mcap", "c.mcap", "d.mcap",
                                           "d.oodd.layout.json", "d.oodd.mcap"]


def test_one_named_file_that_fails_is_a_one_line_error(tmp_path, model):
    write_cut_log(tmp_path / "b.mcap")
    with pytest.raises(LogFormatError, match="b.mcap"):
        run_scan([str(tmp_path / "b.mcap")], _job(model))


def test_cli_exit_codes_and_summary(tmp_path, model):
    ok, wild = tmp_path / "ok", tmp_path / "wild"
    ok.mkdir()
    wild.mkdir()
    write_toy_log(ok / "a.mcap", episodes=1, steps=30)
    write_toy_log(ok / "b.mcap", episodes=1, steps=30)  # seed 0 gives in-distribution data here
    write_wild_log(wild / "w.mcap")
    base = ["scan", "--model", model, "--rerun", "none", "--device", "cpu"]
    r = CliRunner().invoke(main, [*base, str(ok), "--fail-on-ood"])
    assert r.exit_code == 0, r.output
    assert "2 scanned, 0 skipped (up to date), 0 failed" in r.stdout and r.stdout.count("scanned in") == 2
    r = CliRunner().invoke(main, [*base, str(ok), str(wild), "--fail-on-ood", "--json"])
    assert r.exit_code == 3, r.output
    doc = json.loads(r.stdout)
    assert [f["status"] for f in doc["files"]] == [SKIPPED, SKIPPED, SCANNED]
    assert doc["summary"]["flagged_files"] == 1 and doc["summary"]["failed"] == 0
    write_cut_log(ok / "c.mcap")  # a failure wins over flags: exit 1, the rest still reported
    r = CliRunner().invoke(main, [*base, str(ok), str(wild), "--fail-on-ood"])
    assert r.exit_code == 1
    assert "0 scanned, 3 skipped (up to date), 1 failed" in r.stdout
    assert "failed: " in r.stdout and "c.mcap: cut before its first complete chunk" in r.stdout


# ------------------------------------------------------------------------------ up to date / force
def test_an_up_to_date_sidecar_is_skipped_and_force_rescans(tmp_path, model):
    log = tmp_path / "a.mcap"
    write_toy_log(log, episodes=2, steps=30)
    first = run_scan([str(log)], _job(model)).files[0]
    side = tmp_path / "a.oodd.mcap"
    md, topics = read_sidecar_metadata(side)
    assert md["complete"] == "true" and json.loads(md["scan_options"])["stride"] == 1
    mtime = os.stat(side).st_mtime_ns
    before = read_sidecar(side)
    again = run_scan([str(log)], _job(model)).files[0]
    assert again.status == SKIPPED and os.stat(side).st_mtime_ns == mtime
    assert again.counts == first.counts  # read back from the sidecar, steps from /oodd/steps
    forced = run_scan([str(log)], _job(model, force=True)).files[0]
    assert forced.status == SCANNED and os.stat(side).st_mtime_ns != mtime
    np.testing.assert_array_equal(read_sidecar(side).score, before.score)  # the same work, redone


def test_other_options_or_other_input_bytes_are_not_up_to_date(tmp_path, model):
    log = tmp_path / "a.mcap"
    write_toy_log(log, episodes=2, steps=30)
    run_scan([str(log)], _job(model))
    strided = ScanJob(model=model, config=ScanConfig(device="cpu", stride=2), rerun="none")
    assert run_scan([str(log)], strided).files[0].status == SCANNED
    assert run_scan([str(log)], strided).files[0].status == SKIPPED
    assert run_scan([str(log)], _job(model, sidecar_steps=False)).files[0].status == SCANNED
    write_toy_log(log, episodes=2, steps=30, seed=4)  # same name, new content
    r = run_scan([str(log)], _job(model, sidecar_steps=False)).files[0]
    assert r.status == SCANNED and r.counts["steps"] == 60
    skipped = run_scan([str(log)], _job(model, sidecar_steps=False)).files[0]
    assert skipped.status == SKIPPED and skipped.counts["steps"] is None  # no /oodd/steps to count


def test_a_sidecar_saved_rrd_missing_is_redone(tmp_path, model):
    log = tmp_path / "a.mcap"
    write_toy_log(log, episodes=1, steps=30)
    job = _job(model, rerun="save")
    assert run_scan([str(log)], job).files[0].rerun == f"save:{tmp_path / 'a.oodd.rrd'}"
    assert run_scan([str(log)], job).files[0].status == SKIPPED
    os.remove(tmp_path / "a.oodd.rrd")
    assert run_scan([str(log)], job).files[0].status == SCANNED
    assert os.path.exists(tmp_path / "a.oodd.rrd")


def test_a_rerun_after_an_interruption_picks_up_where_it_stopped(tmp_path, model):
    for n in ("a", "b", "c"):
        write_toy_log(tmp_path / f"{n}.mcap", episodes=2, steps=30)

    def stop_in_b(path, summary):
        if path.endswith("b.mcap"):
            raise KeyboardInterrupt  # Ctrl-C in the middle of b's episodes

    with pytest.raises(KeyboardInterrupt):
        run_scan([str(tmp_path)], _job(model), on_episode=stop_in_b)
    # a is done, b left nothing behind (sidecars are atomic), c never started
    assert sorted(os.listdir(tmp_path)) == ["a.mcap", "a.oodd.layout.json", "a.oodd.mcap", "b.mcap", "c.mcap"]
    rep = run_scan([str(tmp_path)], _job(model))
    assert [r.status for r in rep.files] == [SKIPPED, SCANNED, SCANNED]
    assert rep.totals()["scanned"] == 2 and rep.totals()["skipped"] == 1


def test_a_cut_or_foreign_sidecar_is_not_up_to_date(tmp_path, model):
    log = tmp_path / "a.mcap"
    write_toy_log(log, episodes=2, steps=30)
    run_scan([str(log)], _job(model))
    side = tmp_path / "a.oodd.mcap"
    data = side.read_bytes()
    side.write_bytes(data[: len(data) // 2])  # cut: no summary, no closing record
    with pytest.raises(LogFormatError, match="a.oodd.mcap"):
        read_sidecar_metadata(side)
    assert run_scan([str(log)], _job(model)).files[0].status == SCANNED
    assert read_sidecar_metadata(side)[0]["complete"] == "true"
    write_toy_log(side, episodes=1, steps=5)  # an episode log where the sidecar should be
    with pytest.raises(LogFormatError, match="not an oodd-logs sidecar"):
        read_sidecar_metadata(side)
    with pytest.raises(ConfigError, match="is an MCAP log, not a sidecar"):  # data: kept unless overwrite
        run_scan([str(log)], _job(model))
    assert run_scan([str(log)], _job(model, overwrite=True)).files[0].status == SCANNED


# ------------------------------------------------------------------------------ --workers auto
def test_auto_workers_splits_big_files_and_several_files_over_the_cores(tmp_path, monkeypatch):
    import oodd_logs.scan.job as sj

    monkeypatch.setattr(sj, "usable_cores", lambda: 4)
    monkeypatch.setattr(sj, "_available_memory", lambda: None)  # whatever the host has free
    small, big = tmp_path / "small.mcap", tmp_path / "big.mcap"
    small.write_bytes(b"x" * 1000)
    with open(big, "wb") as f:  # sparse: the size is what counts
        f.truncate(sj.AUTO_SPLIT_BYTES)
    job = ScanJob(model="m", config=ScanConfig(device="cpu"), workers=None)
    assert sj.auto_workers([str(small)], job) == 1  # start-up would not be won back
    assert sj.auto_workers([str(big)], job) == 4  # one file's snippets over the cores
    assert sj.auto_workers([str(small), str(small)], job) == 4  # files at once
    assert sj.auto_workers([str(small), str(small)], ScanJob(model="m", config=ScanConfig(device="cpu"), rerun="spawn")) == 1
    assert sj.auto_workers([str(big)], ScanJob(model="m", config=ScanConfig(device="cpu"), rerun="connect")) == 4
    assert sj.auto_workers([str(big)], ScanJob(model="m", config=ScanConfig(device="cpu"), scheduler="tcp://x:1")) == 1
    assert sj.auto_workers([str(tmp_path / "missing.mcap")], job) == 1
    monkeypatch.setattr(sj, "usable_cores", lambda: 64)
    assert sj.auto_workers([str(big)], job) == sj.AUTO_MAX_WORKERS
    monkeypatch.setattr(sj, "_available_memory", lambda: 3 * sj.WORKER_MEMORY_BYTES + 1)
    assert sj.auto_workers([str(big)], job) == 3  # as many as the memory holds
    monkeypatch.setattr(sj, "_available_memory", lambda: 10)
    assert sj.auto_workers([str(big)], job) == 1
    monkeypatch.setattr(sj, "_available_memory", lambda: None)
    monkeypatch.setattr(sj, "usable_cores", lambda: 4)
    monkeypatch.setattr(sj, "on_cuda", lambda config: True)
    assert sj.auto_workers([str(big)], job) == 1  # one process feeds a GPU
    monkeypatch.setattr(sj, "usable_cores", lambda: 1)
    monkeypatch.setattr(sj, "on_cuda", lambda config: False)
    assert sj.auto_workers([str(big), str(small)], job) == 1


def test_workers_option_takes_auto_or_a_count(model, tmp_path):
    log = str(tmp_path / "run.mcap")
    write_toy_log(log, episodes=2, steps=30)
    r = CliRunner().invoke(main, ["scan", log, "--model", model, "--rerun", "none", "--json"])
    assert r.exit_code in (0, 3), r.output
    doc = json.loads(r.output)
    assert doc["summary"]["workers"] == 1 and doc["summary"]["backend"] == "serial"  # a small file: auto is one process
    for bad in ("0", "many"):
        r = CliRunner().invoke(main, ["scan", log, "--model", model, "--workers", bad])
        assert r.exit_code == 2 and "--workers" in r.output
