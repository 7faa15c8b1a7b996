"""evaluate: one model pass per file, every threshold method, same numbers as scanning per method."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import run_cli

from oodd_logs.cli.main import main
from oodd_logs.detect.detectors import METHODS


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """A fitted tiny model and two labelled test logs (perturbed, unperturbed) at toy size."""
    d = tmp_path_factory.mktemp("evaluate")
    common = ["--max-steps", "100", "--noise", "0.001"]
    run_cli(["record", "cartpole", "-o", str(d / "train.mcap"), "--episodes", "5", "--seed", "1", *common])
    run_cli(["record", "cartpole", "-o", str(d / "val.mcap"), "--episodes", "3", "--seed", "2", *common])
    # force x 4 from an early onset: most snippets of these episodes are perturbed
    run_cli(["record", "cartpole", "-o", str(d / "ood.mcap"), "--episodes", "2", "--seed", "3",
          "--perturb", "force_mag=4", "--onset", "30:35", *common])
    run_cli(["record", "cartpole", "-o", str(d / "id.mcap"), "--episodes", "2", "--seed", "4", *common])
    run_cli(["train", str(d / "train.mcap"), "--val", str(d / "val.mcap"), "-o", str(d / "m.pt"),
          "--preset", "tiny", "--epochs", "3", "--seed", "0", "-q"])
    run_cli(["fit", str(d / "m.pt"), str(d / "val.mcap"), "-o", str(d / "m.fitted.pt")])
    return d


def _scan(path, model, method, stride=1):
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.scan.core import ScanConfig, scan_file

    art = Artifact.load(model)
    return scan_file(path, art, ScanConfig(stride=stride, threshold=method, keep_arrays=True)).scan


@pytest.mark.parametrize("stride", [1, 3])
def test_evaluate_files_matches_separate_scans_for_every_method(toy, stride):
    from oodd_logs.evaluation.evaluate import evaluate_files
    from oodd_logs.evaluation.metrics import evaluate_scans

    files = [str(toy / "ood.mcap"), str(toy / "id.mcap")]
    reports = evaluate_files(files, str(toy / "m.fitted.pt"), stride=stride)
    assert list(reports) == list(METHODS)
    for m in METHODS:
        separate = evaluate_scans([_scan(f, toy / "m.fitted.pt", m, stride) for f in files])
        assert reports[m].to_dict() == separate.to_dict(), m
    # the three methods judge the same errors differently: they cannot all flag the same snippets
    flagged = {m: sum(e.num_flagged for e in reports[m].episodes) for m in METHODS}
    assert len(set(flagged.values())) > 1, flagged


def test_rejudge_reproduces_a_scan_under_another_method(toy):
    from oodd_logs.evaluation.evaluate import rejudge
    from oodd_logs.model.artifact import Artifact

    art = Artifact.load(toy / "m.fitted.pt")
    base = _scan(toy / "ood.mcap", toy / "m.fitted.pt", "intervals")
    for m in ("mean_std", "max"):
        dets = art.inference.detectors_for(m)
        got = rejudge(base, m, dets, cusum=art.inference.cusum_rule(m))
        want = _scan(toy / "ood.mcap", toy / "m.fitted.pt", m)
        assert got.threshold_method == m and got.thresholds == want.thresholds and got.intervals == want.intervals
        for a, b in zip(got.episodes, want.episodes, strict=True):
            np.testing.assert_array_equal(a.errors, b.errors)
            np.testing.assert_array_equal(a.verdicts, b.verdicts)
            np.testing.assert_array_equal(a.flagged, b.flagged)
            np.testing.assert_allclose(a.score, b.score)
            assert a.spans == b.spans
    assert base.threshold_method == "intervals"  # the input scan is left alone


def test_the_model_runs_once_per_episode_whatever_the_methods(toy, monkeypatch):
    import oodd_logs.model.dynamics as dynamics
    from oodd_logs.evaluation.evaluate import evaluate_files

    calls = []
    real = dynamics.snippet_errors

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(dynamics, "snippet_errors", counting)
    one = evaluate_files([str(toy / "ood.mcap")], str(toy / "m.fitted.pt"), methods=["max"])
    n_one = len(calls)
    calls.clear()
    three = evaluate_files([str(toy / "ood.mcap")], str(toy / "m.fitted.pt"))
    assert n_one == len(calls) == one["max"].num_episodes == 2
    assert three["max"].to_dict() == one["max"].to_dict()


def test_a_perturbation_scores_above_normal_dynamics(toy):
    from oodd_logs.evaluation.evaluate import evaluate_files

    r = evaluate_files([str(toy / "ood.mcap"), str(toy / "id.mcap")], str(toy / "m.fitted.pt"))["intervals"]
    assert r.num_perturbed_episodes == 2 and r.num_unperturbed_episodes == 2
    assert r.num_ood > 0 and r.num_id > 0
    # force x 4 moves the cart four times as far per push: errors rise after the onset
    assert r.step_auroc > 0.7
    assert r.ood.recall > r.snippet_false_alarm_rate


def test_rejudge_refuses_a_scan_without_arrays(toy):
    from oodd_logs.errors import ConfigError
    from oodd_logs.evaluation.evaluate import rejudge
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.scan.core import ScanConfig, scan_file

    art = Artifact.load(toy / "m.fitted.pt")
    light = scan_file(toy / "ood.mcap", art, ScanConfig(keep_arrays=False)).scan
    dets = art.inference.detectors_for("max")
    with pytest.raises(ConfigError, match="keep_arrays"):
        rejudge(light, "max", dets)
    with pytest.raises(ConfigError, match="3 max detectors for 2 masks|detectors for"):
        rejudge(_scan(toy / "ood.mcap", toy / "m.fitted.pt", "max"), "max", dets[:2])


def test_cli_json_is_one_document_with_every_method(toy):
    from oodd_logs.evaluation.evaluate import evaluate_files

    files = [str(toy / "ood.mcap"), str(toy / "id.mcap")]
    r = run_cli(["evaluate", *files, "--model", str(toy / "m.fitted.pt"), "--json"])
    doc = json.loads(r.stdout)
    assert set(doc["methods"]) == set(METHODS)
    want = evaluate_files(files, str(toy / "m.fitted.pt"))
    for m in METHODS:
        assert doc["methods"][m] == json.loads(json.dumps(want[m].to_dict(episodes=False))), m
        assert "episodes" not in doc["methods"][m]
    r = run_cli(["evaluate", files[0], "--model", str(toy / "m.fitted.pt"), "--threshold", "max", "--json", "--per-episode"])
    doc = json.loads(r.stdout)
    assert list(doc["methods"]) == ["max"] and len(doc["methods"]["max"]["episodes"]) == 2


def test_cli_table_has_a_column_per_method_and_the_headline_rows(toy):
    r = run_cli(["evaluate", str(toy / "ood.mcap"), str(toy / "id.mcap"), "--model", str(toy / "m.fitted.pt"),
              "--stride", "2"])
    for word in ("intervals", "mean_std", "max", "OOD F1", "ID precision", "ID recall", "mixed flagged",
                 "per-step AUROC", "delay median", "false alarms"):
        assert word in r.stdout, word
    assert "stride 2" in r.stdout


def test_cli_errors_are_one_line(toy, tmp_path):
    r = CliRunner().invoke(main, ["evaluate", str(toy / "ood.mcap"), "--model", str(toy / "m.pt")])
    assert r.exit_code == 1 and "fit" in r.stderr and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["evaluate", str(tmp_path / "nope.mcap"), "--model", str(toy / "m.fitted.pt")])
    assert r.exit_code == 1 and "nope.mcap" in r.stderr and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["evaluate", str(toy / "ood.mcap"), "--model", str(toy / "m.fitted.pt"),
                                  "--threshold", "median"])
    assert r.exit_code == 2


def test_unknown_method_and_no_files_are_config_errors(toy):
    from oodd_logs.errors import ConfigError
    from oodd_logs.evaluation.evaluate import evaluate_files

    with pytest.raises(ConfigError, match="unknown threshold method"):
        evaluate_files([str(toy / "ood.mcap")], str(toy / "m.fitted.pt"), methods=["quantile"])
    with pytest.raises(ConfigError, match="no test logs"):
        evaluate_files([], str(toy / "m.fitted.pt"))
