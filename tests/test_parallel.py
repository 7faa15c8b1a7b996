"""Many files at once: a local spawn pool and a Dask cluster run the same per-file function."""

from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest
from _scanjob_data import write_cut_log, write_toy_log, write_wild_log
from click.testing import CliRunner

from oodd_logs.cli.main import main
from oodd_logs.model.artifact import Artifact
from oodd_logs.scan import parallel
from oodd_logs.scan.core import ScanConfig
from oodd_logs.scan.job import FAILED, SCANNED, SKIPPED, ScanJob, run_scan
from oodd_logs.view.sidecar import read_sidecar


@pytest.fixture(scope="module")
def setup(tmp_path_factory, tiny_model):
    """A model, three small logs plus a cut one, and their serial (in-process) sidecars for reference."""
    root = tmp_path_factory.mktemp("par")
    model = tiny_model.fitted
    logs = root / "logs"
    logs.mkdir()
    write_toy_log(logs / "a.mcap", episodes=2, steps=30, seed=0)
    write_toy_log(logs / "b.mcap", episodes=3, steps=25, seed=6, onset=10)
    write_wild_log(logs / "c.mcap")
    write_cut_log(logs / "d.mcap")
    ref = root / "ref"
    ref.mkdir()
    serial = run_scan([str(logs)], ScanJob(model=model, config=ScanConfig(device="cpu"), out_dir=str(ref), rerun="none"))
    return model, logs, ref, serial


def _same_sidecars(a, b) -> None:
    sa, sb = read_sidecar(a), read_sidecar(b)
    np.testing.assert_array_equal(sa.first_step, sb.first_step)
    # one thread in a worker vs torch's default here: the same sums up to float32 rounding
    np.testing.assert_allclose(sa.errors, sb.errors, rtol=1e-4)
    np.testing.assert_array_equal(sa.flagged, sb.flagged)
    assert sa.metadata["input_sha256"] == sb.metadata["input_sha256"]
    assert sa.metadata["artifact_sha256"] == sb.metadata["artifact_sha256"]


def test_the_result_a_worker_returns_is_small_and_picklable(setup, tmp_path):
    model, logs, _ref, _serial = setup
    job = ScanJob(model=model, config=ScanConfig(device="cpu"), out_dir=str(tmp_path), rerun="none", workers=2)
    sha = Artifact.load(model).sha256()
    r = parallel.scan_file_task(str(logs / "b.mcap"), job, sha, threads=1)
    assert r.status == SCANNED and r.outcome.scan.episodes == []
    blob = pickle.dumps(r)
    assert len(blob) < 20_000  # summaries and spans, no per-snippet arrays
    back = pickle.loads(blob)
    assert back.to_dict()["per_episode"] == r.to_dict()["per_episode"]


def test_the_model_is_loaded_once_per_process_and_checked(setup, tmp_path, monkeypatch):
    model, logs, _ref, _serial = setup
    sha = Artifact.load(model).sha256()
    loads = []
    real = Artifact.load.__func__

    def counting(cls, path, device="cpu"):
        loads.append(path)
        return real(cls, path, device)

    monkeypatch.setattr(Artifact, "load", classmethod(counting))
    monkeypatch.setattr(parallel, "_cache", {})
    monkeypatch.setattr(parallel, "_init_error", None)
    job = ScanJob(model=model, config=ScanConfig(device="cpu"), out_dir=str(tmp_path), rerun="none", force=True)
    import torch

    threads = torch.get_num_threads()
    try:
        parallel.init_worker(model, sha, 1)  # what a pool worker runs once
        assert torch.get_num_threads() == 1
        for name in ("a.mcap", "b.mcap", "a.mcap"):
            assert parallel.scan_file_task(str(logs / name), job, sha).status == SCANNED
    finally:
        torch.set_num_threads(threads)
    assert loads == [model]
    # a worker that sees another file at the model's path fails its files instead of using it
    bad = parallel.scan_file_task(str(logs / "a.mcap"), job, "0" * 64)
    assert bad.status == FAILED and "different file" in bad.error and model in bad.error


def test_a_pool_of_two_writes_the_same_sidecars_as_one_process(setup, tmp_path):
    model, logs, ref, serial = setup
    r = CliRunner().invoke(
        main,
        ["scan", str(logs / "*.mcap"), "--model", model, "--out-dir", str(tmp_path), "--workers", "2",
         "--rerun", "save", "--device", "cpu", "--json"],
    )
    assert r.exit_code == 1, r.output  # d.mcap is cut: one failure, reported, the others scanned
    doc = json.loads(r.stdout)
    assert doc["summary"]["backend"] == "pool" and doc["summary"]["workers"] == 2
    assert doc["summary"]["scanned"] == 3 and doc["summary"]["failed"] == 1
    assert doc["summary"]["steps_scanned"] == 60 + 75 + 60
    files = doc["files"]
    assert [os.path.basename(f["file"]) for f in files] == ["a.mcap", "b.mcap", "c.mcap", "d.mcap"]  # input order
    assert [f["status"] for f in files] == [SCANNED, SCANNED, SCANNED, FAILED]
    assert "d.mcap" in files[3]["error"] and files[3]["sidecar"] is None
    assert {f["worker"].rsplit(":", 1)[1] for f in files[:3]}.isdisjoint({str(os.getpid())})
    for f, s in zip(files[:3], serial.files[:3], strict=True):
        assert {k: f[k] for k in s.counts} == s.counts
        _same_sidecars(f["sidecar"], s.sidecar)
        assert f["rerun"] == f"save:{f['sidecar'][: -len('.mcap')]}.rrd"
    # each worker saved its own file's .rrd; nothing temporary is left in the output folder
    assert sorted(os.listdir(tmp_path)) == sorted(f"{n}.oodd.{ext}" for n in "abc" for ext in ("mcap", "rrd", "layout.json"))
    job = ScanJob(model=model, config=ScanConfig(device="cpu"), out_dir=str(tmp_path), rerun="save", workers=2)
    seen = []
    again = run_scan([str(logs)], job, on_file=seen.append)
    assert [r.status for r in again.files] == [SKIPPED, SKIPPED, SKIPPED, FAILED]
    # one file left to try: its snippets, not files, would go to the workers
    assert len(seen) == 4 and again.backend == "snippet-pool"


def test_a_dask_cluster_runs_the_same_function(setup, tmp_path):
    distributed = pytest.importorskip("distributed", reason="Dask is the optional extra oodd-logs[dask]")
    model, logs, ref, serial = setup
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, worker_dashboard_address=None
    ) as cluster:
        job = ScanJob(
            model=model, config=ScanConfig(device="cpu"), out_dir=str(tmp_path), rerun="none",
            scheduler=cluster.scheduler_address,
        )
        rep = run_scan([str(logs)], job)
        assert rep.backend == "dask" and rep.workers == 2
        assert [r.status for r in rep.files] == [SCANNED, SCANNED, SCANNED, FAILED]
        assert {r.worker.rsplit(":", 1)[1] for r in rep.files[:3]}.isdisjoint({str(os.getpid())})
        for r, s in zip(rep.files[:3], serial.files[:3], strict=True):
            assert r.counts == s.counts
            _same_sidecars(r.sidecar, s.sidecar)
        assert [r.status for r in run_scan([str(logs)], job).files] == [SKIPPED, SKIPPED, SKIPPED, FAILED]


def test_an_unreachable_scheduler_is_a_clear_error(setup):
    pytest.importorskip("distributed", reason="Dask is the optional extra oodd-logs[dask]")
    model, logs, _ref, _serial = setup
    from oodd_logs.errors import ConfigError

    job = ScanJob(model=model, config=ScanConfig(device="cpu"), rerun="none", scheduler="tcp://127.0.0.1:9")
    with pytest.raises(ConfigError, match="cannot reach the Dask scheduler"):
        parallel.run_dask([str(logs / "a.mcap")], job, "0" * 64, connect_timeout_s=1.0)


def test_one_file_with_workers_splits_its_snippets_and_writes_the_same_sidecar(setup, tmp_path):
    model, logs, ref, serial = setup
    r = CliRunner().invoke(
        main,
        ["scan", str(logs / "b.mcap"), "--model", model, "--out-dir", str(tmp_path / "new"), "--workers", "2",
         "--rerun", "save", "--device", "cpu", "--json"],
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["summary"]["backend"] == "snippet-pool" and doc["summary"]["workers"] == 2
    f = doc["files"][0]
    # this process wrote: the workers only computed errors
    assert f["worker"].rsplit(":", 1)[1] == str(os.getpid())
    assert f["status"] == SCANNED and {k: f[k] for k in serial.files[1].counts} == serial.files[1].counts
    _same_sidecars(f["sidecar"], serial.files[1].sidecar)
    # --out-dir did not exist: the scan made it; the .rrd was saved beside the sidecar
    assert sorted(os.listdir(tmp_path / "new")) == ["b.oodd.layout.json", "b.oodd.mcap", "b.oodd.rrd"]
