"""record -> train -> fit -> scan at toy size through the CLI, checking the sidecar and the .rrd."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import run_cli

from oodd_logs.cli.main import main


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2e")
    common = ["--max-steps", "120", "--noise", "0.001"]
    run_cli(["record", "cartpole", "-o", str(d / "train.mcap"), "--episodes", "6", "--seed", "1", *common])
    run_cli(["record", "cartpole", "-o", str(d / "val.mcap"), "--episodes", "3", "--seed", "2", *common])
    # force x 4: every push moves the cart four times as far; onset early so most snippets are perturbed
    run_cli(["record", "cartpole", "-o", str(d / "test.mcap"), "--episodes", "2", "--seed", "3",
          "--perturb", "force_mag=4", "--onset", "40:45", *common])
    run_cli(["train", str(d / "train.mcap"), "--val", str(d / "val.mcap"), "-o", str(d / "m.pt"),
          "--preset", "tiny", "--epochs", "4", "--seed", "0", "-q"])
    fit = run_cli(["fit", str(d / "m.pt"), str(d / "val.mcap"), "-o", str(d / "m.fitted.pt"), "--json"])
    scan = run_cli(["scan", str(d / "test.mcap"), "--model", str(d / "m.fitted.pt"), "--out-dir", str(d), "--json"])
    return d, json.loads(fit.stdout), json.loads(scan.stdout)


def test_scan_summary_matches_the_log(pipeline):
    d, _fit, doc = pipeline
    (f,) = doc["files"]
    assert f["error"] is None
    assert f["episodes"] == 2
    assert f["steps"] == 240
    # tiny preset: Δ = 8, stride 1 -> 121 - 8 + 1 snippets per episode
    assert f["snippets"] == 2 * (121 - 8 + 1)
    # each episode's onset as the scan reports it is the one the recorder labelled in the log
    from oodd_logs.io.reader import read_log

    assert [e["onset_step"] for e in f["per_episode"]] == [ep.onset_step for ep in read_log(d / "test.mcap").episodes]
    assert all(40 <= e["onset_step"] <= 45 for e in f["per_episode"])
    assert f["sidecar"].endswith("test.oodd.mcap") and f["rerun"].startswith("save:")


def test_sidecar_holds_every_snippet_and_span(pipeline):
    from oodd_logs.view.sidecar import read_sidecar

    d, _fit, doc = pipeline
    f = doc["files"][0]
    side = read_sidecar(d / "test.oodd.mcap")
    assert len(side.flagged) == f["snippets"]
    assert int(side.flagged.sum()) == f["flagged"]
    assert len(side.spans) == f["spans"]
    assert side.errors.shape == (f["snippets"], len(f["detectors"]))
    # the snippet verdict is "any detector"; the alarms are the fitted CUSUM rule's, each raised at
    # the end of one of its windows and never before its evidence began
    np.testing.assert_array_equal(side.flagged, side.verdicts.any(axis=1))
    assert side.metadata["alarm_rule"] == "cusum"
    for s in side.spans:
        assert s.rule == "cusum" and s.evidence_start <= s.detected_at <= s.last_step
        inside = (side.episode_id == s.episode_id) & (side.first_step >= s.first_step) & (side.last_step <= s.last_step)
        assert s.detected_at in set(side.last_step[inside].tolist()) and inside.sum() == s.num_snippets
    assert side.metadata["input_file"] == "test.mcap"


def test_perturbation_is_flagged_more_after_onset(pipeline):
    from oodd_logs.view.sidecar import read_sidecar

    d, _fit, doc = pipeline
    side = read_sidecar(d / "test.oodd.mcap")
    onsets = {e["episode_id"]: e["onset_step"] for e in doc["files"][0]["per_episode"]}
    onset = np.array([onsets[int(e)] for e in side.episode_id])
    before = side.last_step < onset
    after = side.first_step > onset + 5
    # the pushes move the cart much further: the error must rise after the onset
    assert np.median(side.score[after]) > 1.5 * np.median(side.score[before])
    assert side.flagged[after].mean() > side.flagged[before].mean()


def test_rrd_holds_the_error_timelines(pipeline):
    import pyarrow as pa
    from rerun.chunk import RrdReader

    d, _fit, doc = pipeline
    rrd = doc["files"][0]["rerun"][len("save:"):]
    paths = set()
    for c in RrdReader(rrd).stream().filter(content="/oodd/**").to_chunks():
        paths.add(c.entity_path)
        b = c.to_record_batch()
        assert any(pa.types.is_integer(b.column(n).type) or pa.types.is_timestamp(b.column(n).type)
                   for n in b.schema.names if n in ("step", "message_log_time")) or c.is_static
    assert any("error" in p for p in paths), sorted(paths)[:20]
    assert any("obs" in p for p in paths), sorted(paths)[:20]


def test_input_log_is_untouched_and_fail_on_ood(pipeline):
    d, _fit, _doc = pipeline
    before = (d / "test.mcap").read_bytes()
    r = CliRunner().invoke(main, ["scan", str(d / "test.mcap"), "--model", str(d / "m.fitted.pt"),
                                  "-o", str(d / "again.oodd.mcap"), "--rerun", "none", "--fail-on-ood"])
    assert r.exit_code == 3, r.output
    assert (d / "test.mcap").read_bytes() == before
    assert (d / "again.oodd.mcap").exists()


def test_annotations_lists_the_spans(pipeline):
    d, _fit, doc = pipeline
    r = run_cli(["annotations", str(d / "test.oodd.mcap"), "--json"])
    out = json.loads(r.stdout)
    assert json.dumps(out)  # one document
    assert str(doc["files"][0]["spans"]) in r.stdout


def test_scan_refuses_an_unfitted_model_and_mismatched_log(pipeline, tmp_path):
    d, _fit, _doc = pipeline
    r = CliRunner().invoke(main, ["scan", str(d / "test.mcap"), "--model", str(d / "m.pt"), "--rerun", "none",
                                  "--out-dir", str(tmp_path)])
    assert r.exit_code == 1 and "fit" in r.stderr and "Traceback" not in r.output
    run_cli(["record", "gridworld", "-o", str(tmp_path / "grid.mcap"), "--episodes", "1", "--seed", "0"])
    r = CliRunner().invoke(main, ["scan", str(tmp_path / "grid.mcap"), "--model", str(d / "m.fitted.pt"),
                                  "--rerun", "none", "--out-dir", str(tmp_path)])
    assert r.exit_code == 1
    assert "grid.mcap" in r.stderr and "Discrete(100)" in r.stderr and "Box" in r.stderr
    assert not list(tmp_path.glob("*.oodd.mcap*"))
