"""The fitted alarm rule: calibrated on held-out nominal episodes, stored with the model, used by scan."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest
import torch

from oodd_logs.detect.alarms import CusumRule, calibration_allowance
from oodd_logs.detect.fitting import FitConfig, fit_inference
from oodd_logs.errors import ArtifactError
from oodd_logs.io.reader import read_log
from oodd_logs.model.artifact import Artifact


def _config(**kw) -> FitConfig:
    base = dict(num_inf_masks=3, min_unmasked=1, max_unmasked=3, num_per_unmasked=2, num_threads=1, device="cpu")
    return FitConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def fitted(tmp_path_factory, tiny_model):
    d = tmp_path_factory.mktemp("rule")
    art = Artifact.load(tiny_model.model)
    val = read_log(tiny_model.val).episodes
    res = fit_inference(art, val, _config(alarms_per_hour=50.0))
    art.save(d / "m.pt")
    return d, art, res, val


def test_the_budget_is_fitted_on_held_out_episodes(fitted):
    _d, art, res, val = fitted
    # 3 validation episodes: the last one is held out, the first two choose masks and intervals
    assert res.num_episodes == 2 and res.alarms["episodes"] == 1
    assert "held out" in res.alarms["source"]
    by = art.inference.rules["cusum"]["by_method"]
    assert set(by) == set(art.inference.detectors)
    rule = art.inference.cusum_rule()
    assert isinstance(rule, CusumRule) and rule.alarms_per_hour == 50.0 and rule.h_ > 0
    # the held-out episode's hours: its observations times its step
    ep = val[-1]
    dt = float(np.median(np.diff(ep.log_times_ns))) / 1e9
    assert res.alarms["hours"] == pytest.approx(ep.num_observations * dt / 3600)
    assert art.inference.default_rule == "cusum"


def test_given_calibration_episodes_leave_the_validation_episodes_whole(tiny_model):
    art = Artifact.load(tiny_model.model)
    val = read_log(tiny_model.val).episodes
    train = read_log(tiny_model.train).episodes
    res = fit_inference(art, val, _config(), calibration_episodes=train, calibration_source="train.mcap")
    assert res.num_episodes == len(val) and res.alarms["episodes"] == len(train)
    assert res.alarms["source"] == "train.mcap"


def test_the_rule_survives_save_and_load_and_scan_uses_it(fitted, tiny_model):
    from oodd_logs.scan.core import ScanConfig, scan_file

    d, art, _res, _val = fitted
    back = Artifact.load(d / "m.pt")
    assert back.inference.rules == art.inference.rules
    assert back.inference.cusum_rule().to_dict() == art.inference.cusum_rule().to_dict()
    cusum = scan_file(tiny_model.val, back, ScanConfig(device="cpu", keep_arrays=True)).scan
    thesis = scan_file(tiny_model.val, back, ScanConfig(device="cpu", keep_arrays=True,
                                                        alarm_rule="any-detector")).scan
    assert cusum.alarm_rule == "cusum" and thesis.alarm_rule == "any-detector"
    rule = back.inference.cusum_rule()
    for a, b in zip(cusum.episodes, thesis.episodes, strict=True):
        np.testing.assert_array_equal(a.flagged, b.flagged)  # the snippet verdicts do not depend on the rule
        assert a.spans == rule.events(a.episode_id, a.snippet_start, a.score, cusum.snippet_len, a.first_step,
                                      a.log_times_ns, verdicts=a.verdicts, detector_names=cusum.detector_names,
                                      features=a.region)
        assert all(s.rule == "cusum" for s in a.spans) and all(s.rule == "any-detector" for s in b.spans)


def test_a_region_baseline_is_stored_and_the_scan_and_evaluation_judge_with_it(tiny_model, monkeypatch, tmp_path):
    import oodd_logs.detect.alarms as alarms
    from oodd_logs.detect.baseline import episode_region_features
    from oodd_logs.evaluation.evaluate import evaluate_events, scan_for_evaluation
    from oodd_logs.scan.core import ScanConfig, scan_file

    art = Artifact.load(tiny_model.model)
    val = read_log(tiny_model.val).episodes
    train = read_log(tiny_model.train).episodes
    monkeypatch.setattr(alarms, "MIN_BASELINE_R2", -math.inf)  # keep it whatever the tiny model's scores say
    res = fit_inference(art, val, _config(alarms_per_hour=50.0), calibration_episodes=train, calibration_source="train")
    art.save(tmp_path / "m.pt")
    back = Artifact.load(tmp_path / "m.pt")
    rule = back.inference.cusum_rule()
    assert rule.baseline_ is not None and res.alarms["cusum"]["intervals"]["baseline"]["windows"] > 0
    np.testing.assert_array_equal(rule.baseline_.reference_, art.inference.cusum_rule().baseline_.reference_)
    scan = scan_file(tiny_model.val, back, ScanConfig(device="cpu", keep_arrays=True)).scan
    D = scan.snippet_len
    for es, ep in zip(scan.episodes, val, strict=True):
        np.testing.assert_array_equal(es.region, episode_region_features(back.encoder, ep, D, es.snippet_start - ep.first_step))
        assert es.spans == rule.events(es.episode_id, es.snippet_start, es.score, D, es.first_step, es.log_times_ns,
                                       verdicts=es.verdicts, detector_names=scan.detector_names, features=es.region)
    # evaluation re-judges every method with its own rule, from the regions the scan kept
    scans = scan_for_evaluation([tiny_model.val], back, methods=["intervals", "max"])
    events = evaluate_events(scans, back)
    assert set(events) == {"intervals", "max"} and "cusum" in events["max"]


def test_a_damaged_rule_is_refused_on_load(fitted, tmp_path):
    d, _art, _res, _val = fitted
    doc = torch.load(d / "m.pt", weights_only=True)
    doc["inference"]["rules"]["cusum"]["by_method"]["intervals"]["h"] = float("nan")
    bad = tmp_path / "bad.pt"
    torch.save(doc, bad)
    with pytest.raises(ArtifactError, match=str(bad)):
        Artifact.load(bad)


def test_fit_and_scan_commands(fitted, tiny_model, tmp_path):
    from conftest import run_cli

    d = tmp_path
    shutil.copyfile(tiny_model.model, d / "m.pt")
    r = run_cli(["fit", d / "m.pt", tiny_model.val, "--calibrate", tiny_model.train, "--alarms-per-hour", "20",
                 "--num-threads", "1", "--device", "cpu"])
    assert "alarm rule (cusum by default)" in r.output and "(budget 20/h)" in r.output
    assert "region baseline:" in r.output  # used or not, fit says which
    rule = Artifact.load(d / "m.fitted.pt").inference.cusum_rule()
    assert rule.tail_h_ <= rule.h_ and rule.calibration_alarms_ <= calibration_allowance(20, rule.calibration_hours_)
    # fit says when the calibration data's own alarms, not the tail model, set h, and when the
    # confidence bound raised it above both
    assert rule.tail_h_ <= rule.point_h_ <= rule.h_ and rule.confidence == 0.9
    assert ("h raised from the tail model's" in r.output) == (rule.point_h_ > rule.tail_h_)
    assert ("to the 90% bound of the thresholds fitted on 200 resamples" in r.output) == (rule.h_ > rule.point_h_)
    n = rule.calibration_excursions_
    assert n >= 1  # fit says how many excursions the expected rate rests on, or that they were too few
    assert (f"from the tail of {n} nominal excursions" if not math.isnan(rule.expected_per_hour_)
            else f"too few nominal excursions ({n})") in r.output
    # and whether the tail it modelled is heavier than exponential
    assert ("heavier than exponential" in r.output) == bool(rule.tail_shape_ > 0)
    assert str(tiny_model.train) in r.output
    # the calibration log is an input of the run: fit refuses to write over it
    r = run_cli(["fit", d / "m.pt", tiny_model.val, "--calibrate", tiny_model.train, "-o", tiny_model.train,
                 "--force"], code=1)
    assert str(tiny_model.train) in r.output
    r = run_cli(["scan", tiny_model.val, "--model", d / "m.fitted.pt", "--out-dir", d, "--rerun", "none",
                 "--alarm-rule", "any-detector"])
    assert "any-detector alarms" in r.output
    r = run_cli(["scan", tiny_model.val, "--model", d / "m.fitted.pt", "--out-dir", d, "--rerun", "none", "--force"])
    assert "cusum alarms" in r.output
