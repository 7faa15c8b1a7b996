"""The fit stage on a tiny trained model: masks, detectors, the artifact's inference section, the CLI."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from oodd_logs.cli.main import main
from oodd_logs.detect.detectors import METHODS
from oodd_logs.detect.fitting import FitConfig, default_output_path, fit_inference
from oodd_logs.detect.inference import fitted_state
from oodd_logs.errors import ConfigError
from oodd_logs.io.reader import read_log
from oodd_logs.model.artifact import Artifact
from oodd_logs.model.dynamics import snippet_errors
from oodd_logs.model.snippets import build_snippets
from oodd_logs.train.presets import get_preset


@pytest.fixture(scope="module")
def trained(tmp_path_factory, tiny_model):
    """The suite's tiny model (C=3, R=5), unfitted, and its validation log, copied to a folder of
    this module's own (the fit command writes beside the model)."""
    d = tmp_path_factory.mktemp("fit")
    shutil.copyfile(tiny_model.model, d / "model.pt")
    shutil.copyfile(tiny_model.val, d / "val.mcap")
    val = read_log(d / "val.mcap")
    return {"dir": d, "model": str(d / "model.pt"), "val": d / "val.mcap", "val_episodes": val.episodes}


def small_config(**kw) -> FitConfig:
    base = dict(num_inf_masks=4, min_unmasked=1, max_unmasked=3, num_per_unmasked=3, pwr=0.27,
                detection_err_rate=0.05, min_error_dist=0.0, num_threads=1, device="cpu", calibration_share=0.0)
    base.update(kw)
    return FitConfig(**base)


def test_fit_inference_fills_the_artifact(trained):
    art = Artifact.load(trained["model"])
    res = fit_inference(art, trained["val_episodes"], small_config())
    inf = art.inference
    masks = inf.masks
    assert masks.shape == (4, 8) and masks.dtype == bool
    assert not masks[:, :3].any()
    visible = (~masks[:, 3:]).sum(axis=1)
    assert visible.tolist() == inf.visible_counts and ((1 <= visible) & (visible <= 3)).all()
    assert len(res.selection.candidates) == 9  # 3 visible counts x 3 each
    # chosen = the lowest eps_adj of all candidates
    assert max(inf.eps_adj) <= np.delete(res.selection.candidate_eps_adj, res.selection.index).min()
    np.testing.assert_allclose(inf.eps_adj, np.asarray(inf.eps) * visible**0.27)
    assert set(inf.detectors) == set(METHODS) and all(len(v) == 4 for v in inf.detectors.values())
    assert inf.val_errors.shape == (res.num_snippets, 4) and inf.val_errors.dtype == np.float32
    stored = inf.to_dict()["val_errors"]
    assert stored.dtype == torch.float32 and np.array_equal(stored.numpy(), inf.val_errors)
    assert res.num_snippets == 3 * (41 - 8 + 1)
    for method in METHODS:
        share = inf.val_flag_share[method]
        assert share["combined"] >= max(share["per_detector"])
        assert share["combined"] <= sum(share["per_detector"]) + 1e-12
    # each interval detector flags at most 2 * floor(rate * S / 2) of its own validation errors
    cap = 2 * max(1, int(0.5 * 0.05 * res.num_snippets)) / res.num_snippets
    assert all(s <= cap + 1e-12 for s in inf.val_flag_share["intervals"]["per_detector"])
    for dets in res.detectors.values():
        for d in dets:
            assert d.intervals_[-1][1] == math.inf


def test_saved_detectors_reproduce_the_validation_verdicts(trained, tmp_path):
    art = Artifact.load(trained["model"])
    res = fit_inference(art, trained["val_episodes"], small_config())
    back = Artifact.load(art.save(tmp_path / "fitted.pt"))  # weights_only load of the inference dict
    snippets = build_snippets(trained["val_episodes"], back.encoder, back.snippet_len).snippets
    assert back.inference == art.inference
    for method in METHODS:
        masks = back.inference.masks
        np.testing.assert_array_equal(masks, res.selection.masks)
        errors = snippet_errors(back.model, snippets, masks)  # (S, M)
        np.testing.assert_allclose(errors, back.inference.val_errors, rtol=1e-5)
        flagged = back.inference.judge(errors, method).flagged
        assert flagged.mean() == pytest.approx(res.val_flag_share[method]["combined"], abs=1.5 / len(errors))
    dets = back.inference.detectors_for()  # default method
    assert type(dets[0]).__name__ == "IntervalDetector"


def test_same_seed_same_fit(trained):
    a = fit_inference(Artifact.load(trained["model"]), trained["val_episodes"], small_config(seed=5))
    b = fit_inference(Artifact.load(trained["model"]), trained["val_episodes"], small_config(seed=5))
    np.testing.assert_array_equal(a.selection.candidates, b.selection.candidates)
    assert a.inference == b.inference
    c = fit_inference(Artifact.load(trained["model"]), trained["val_episodes"], small_config(seed=6))
    assert not np.array_equal(a.selection.candidates, c.selection.candidates)


def test_fit_errors_are_clear(trained):
    art = Artifact.load(trained["model"])
    with pytest.raises(ConfigError, match="exceeds"):
        fit_inference(art, trained["val_episodes"], small_config(num_inf_masks=50))
    e = trained["val_episodes"][0]
    e_short = dataclasses.replace(
        e, observations=e.observations[:5], actions=e.actions[:4], rewards=e.rewards[:4],
        terminations=e.terminations[:4], truncations=e.truncations[:4], perturbed=e.perturbed[:4],
        log_times_ns=e.log_times_ns[:5],
    )  # 5 observations < Δ = 8: no snippet
    with pytest.raises(ConfigError, match="at least 2"):
        fit_inference(art, [e_short], small_config(), source="short.mcap")
    with pytest.raises(ConfigError, match="invalid fit config"):
        fit_inference(art, trained["val_episodes"], small_config(threshold="median"))
    with pytest.raises(ConfigError, match="run `oodd-logs fit"):
        fitted_state(Artifact.load(trained["model"]))


def test_cli_fit_writes_a_new_artifact(trained, tmp_path):
    model = trained["model"]
    before = hashlib.sha256(open(model, "rb").read()).hexdigest()
    r = CliRunner().invoke(main, ["fit", str(model), str(trained["val"]), "--json", "--num-threads", "1",
                                  "--threshold", "mean_std", "--pwr", "0.5"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)  # one JSON document, nothing else on stdout
    out = default_output_path(model)
    assert doc["output"] == out and out.endswith("model.fitted.pt")
    assert hashlib.sha256(open(model, "rb").read()).hexdigest() == before  # input untouched
    assert Artifact.load(model).inference is None
    fitted = Artifact.load(out)
    assert fitted.inference.default_method == "mean_std"
    # unset options come from the model's preset (tiny: 3 masks of 1..2 visible steps), set ones win
    tiny = get_preset("tiny").fit
    assert len(doc["masks"]) == tiny.num_inf_masks and doc["config"]["pwr"] == 0.5
    assert all(row["mask"].startswith("ccc") and len(row["mask"]) == 8 for row in doc["masks"])
    assert set(doc["val_flag_share"]) == set(METHODS)
    assert doc["masks"][0]["intervals"]["intervals"][-1][1] == "inf"


def test_cli_fit_tables_and_errors(trained, tmp_path):
    out = tmp_path / "custom.pt"
    r = CliRunner().invoke(main, ["fit", str(trained["model"]), str(trained["val"]), "-o", str(out),
                                  "--num-threads", "1"])
    assert r.exit_code == 0, r.output
    assert out.exists() and f"wrote {out}" in r.stdout
    assert "ccc" in r.stdout and "+inf)" in r.stdout and "flagged by any detector" in r.stdout
    r = CliRunner().invoke(main, ["fit", str(tmp_path / "missing.pt"), str(trained["val"])])
    assert r.exit_code == 1 and "missing.pt" in r.stderr and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["fit", str(trained["model"]), str(trained["val"]), "-o", str(tmp_path / "x.pt"),
                                  "--num-inf-masks", "40"])
    assert r.exit_code == 1 and "num_inf_masks" in r.stderr
    assert not (tmp_path / "x.pt").exists()  # nothing half-written
    r = CliRunner().invoke(main, ["fit", str(trained["model"]), str(trained["val"]), "--threshold", "median"])
    assert r.exit_code == 2


def test_rate_sweep_and_calibration_on_hand_made_errors():
    from oodd_logs.detect.fitting import calibrate_rate, rate_sweep

    rng = np.random.default_rng(0)
    # 4 detectors on independent half-normal errors: held-out shares follow the rate, and the
    # combined share (any of 4) sits between the per-detector share and 4x it
    errs = np.abs(rng.normal(size=(8000, 4)))
    sweep = rate_sweep(errs, [0.01, 0.05], min_dist=0.0, min_dist_mode="relative")
    for row in sweep:
        assert 0.5 * row["rate"] < row["per_detector"] < 2 * row["rate"]
        assert row["per_detector"] < row["combined"] <= 4 * row["per_detector"]
        assert row["combined"] == pytest.approx(row["independent"], abs=0.02)  # independent masks
    # perfectly dependent detectors (one error repeated): combined == per-detector
    same = rate_sweep(np.repeat(errs[:, :1], 4, axis=1), [0.05], min_dist=0.0, min_dist_mode="relative")[0]
    assert same["combined"] == pytest.approx(same["per_detector"])
    # calibration: the largest grid rate whose combined held-out share is at most the target
    rate, sw = calibrate_rate(errs, 0.05, min_dist=0.0, min_dist_mode="relative")
    by_rate = {r["rate"]: r["combined"] for r in sw}
    assert by_rate[rate] <= 0.05
    assert all(c > 0.05 for r, c in by_rate.items() if r > rate)
    assert rate < 0.05  # 4 independent detectors need a smaller per-detector rate
    # a target nothing meets falls back to the smallest rate
    assert calibrate_rate(errs, 1e-6, min_dist=0.0, min_dist_mode="relative")[0] == 0.001


def test_fit_with_a_false_alarm_rate_calibrates_the_interval_detectors(trained):
    art = Artifact.load(trained["model"])
    res = fit_inference(art, trained["val_episodes"], small_config(false_alarm_rate=0.05))
    cal = art.inference.calibration
    assert cal["target"] == 0.05 and cal["rate"] == res.config.detection_err_rate
    assert art.inference.fit_config["detection_err_rate"] == cal["rate"]
    # the stored detectors were fitted at the chosen rate
    assert {d.rate for d in art.inference.detectors["intervals"]} == {cal["rate"]}
    plain = Artifact.load(trained["model"])
    fit_inference(plain, trained["val_episodes"], small_config())
    assert plain.inference.calibration is None
    with pytest.raises(ConfigError, match="false_alarm_rate"):
        small_config(false_alarm_rate=1.5).validate()
    r = CliRunner().invoke(main, ["fit", str(trained["model"]), str(trained["val"]), "-o",
                                  str(trained["dir"] / "cal.pt"), "--num-threads", "1", "--false-alarm-rate", "0.05"])
    assert r.exit_code == 0, r.output
    assert "calibrated for a false-alarm rate of 5.0%" in r.stdout


def test_given_masks_are_the_inference_masks(trained, tmp_path):
    """fit --masks uses exactly the masks given (here prediction masks hiding the last steps) and
    refuses a mask that does not fit the model's snippets, in one line."""
    given = ["ccc....#", "ccc...##", "ccc..###"]
    out = tmp_path / "pred.pt"
    r = CliRunner().invoke(main, ["fit", trained["model"], str(trained["val"]), "-o", str(out), "--num-threads", "1",
                                  "--masks", ",".join(given)])
    assert r.exit_code == 0, r.output
    inf = Artifact.load(out).inference
    assert inf.mask_strings == given and all(len(inf.detectors[m]) == 3 for m in METHODS)
    for bad, why in (("cccc...#", "3 context steps"), ("ccc.....", "hides no step"), ("ccc..x.#", "use c for context")):
        r = CliRunner().invoke(main, ["fit", trained["model"], str(trained["val"]), "-o", str(tmp_path / "b.pt"),
                                      "--num-threads", "1", "--masks", bad])
        assert r.exit_code == 1 and why in r.stderr and "Traceback" not in r.output, (bad, r.output)


def test_whitened_errors_are_the_residuals_mahalanobis_norm(trained, tmp_path):
    """fit --whiten stores each mask's nominal residual mean and precision; a mask's error is then
    the Mahalanobis norm per dimension of its residuals, the same in one process, in the scan's
    worker pool and after a save and load; a damaged precision is refused in one line."""
    from oodd_logs.detect.inference import InferenceState
    from oodd_logs.errors import ArtifactError
    from oodd_logs.model.dynamics import mask_residuals
    from oodd_logs.scan.errorpool import ErrorPool

    given = ["ccc#####", "ccc##.##"]
    out = tmp_path / "white.pt"
    r = CliRunner().invoke(main, ["fit", trained["model"], str(trained["val"]), "-o", str(out), "--num-threads", "1",
                                  "--masks", ",".join(given), "--whiten", "--pwr", "0"])
    assert r.exit_code == 0, r.output
    art = Artifact.load(out)
    inf = art.inference
    c = art.model.layout.num_continuous
    assert inf.fit_config["whiten"] and sorted(mu.shape for mu, _ in inf.whitening) == [(4 * c,), (5 * c,)]
    assert [mu.shape[0] for mu, _ in inf.whitening] == [int(m.sum()) * c for m in inf.masks]
    snippets = build_snippets(trained["val_episodes"], art.encoder, art.snippet_len, 2).snippets
    white = snippet_errors(art.model, snippets, inf.masks, whitening=inf.whitening)
    plain = snippet_errors(art.model, snippets, inf.masks)
    with torch.no_grad():
        for j, (mu, prec) in enumerate(inf.whitening):
            res = mask_residuals(art.model, torch.from_numpy(snippets), torch.from_numpy(inf.masks[j])).double().numpy()
            d = res - mu
            np.testing.assert_allclose(white[:, j], np.einsum("ij,jk,ik->i", d, prec, d) / d.shape[1], rtol=1e-4)
    assert not np.allclose(white, plain)
    with ErrorPool(art.model, inf.masks, workers=2, whitening=inf.whitening) as pool:
        np.testing.assert_allclose(pool.submit(snippets).get(), white, rtol=1e-5)
    stored = inf.to_dict()
    back = InferenceState.from_dict(stored, context_len=inf.context_len, snippet_len=inf.snippet_len)
    assert back == inf
    stored["whitening"][1]["precision"] = torch.zeros(3, 3)
    with pytest.raises(ArtifactError, match="whitening entry 1 does not fit mask 1"):
        InferenceState.from_dict(stored, context_len=inf.context_len, snippet_len=inf.snippet_len, source="m.pt")


def test_a_forecast_detector_joins_the_chosen_masks_whitened_alone(trained, tmp_path):
    """fit --forecast-detector adds one mask that hides every step after the context, whitened,
    while the chosen masks keep their plain errors: the same errors as each path on its own, in
    one process, in the worker pool and after a save and load, with a detector per method."""
    from oodd_logs.detect.inference import InferenceState
    from oodd_logs.scan.errorpool import ErrorPool

    out = tmp_path / "fd.pt"
    r = CliRunner().invoke(main, ["fit", trained["model"], str(trained["val"]), "-o", str(out), "--num-threads", "1",
                                  "--forecast-detector"])
    assert r.exit_code == 0, r.output
    art = Artifact.load(out)
    inf = art.inference
    C, D = inf.context_len, inf.snippet_len
    M = len(inf.masks)
    assert inf.fit_config["forecast_detector"] and inf.mask_strings[-1] == "c" * C + "#" * (D - C)
    assert all(w is None for w in inf.whitening[:-1]) and inf.whitening[-1] is not None
    assert all(len(inf.detectors[m]) == M for m in METHODS) and inf.val_errors.shape[1] == M
    snippets = build_snippets(trained["val_episodes"], art.encoder, art.snippet_len, 2).snippets
    mixed, per_var = snippet_errors(art.model, snippets, inf.masks, whitening=inf.whitening, per_variable=True)
    np.testing.assert_allclose(mixed[:, :-1], snippet_errors(art.model, snippets, inf.masks[:-1]), rtol=1e-6)
    np.testing.assert_allclose(mixed[:, -1:], snippet_errors(art.model, snippets, inf.masks[-1:],
                                                             whitening=inf.whitening[-1:]), rtol=1e-6)
    assert per_var.shape == (len(snippets), art.model.num_state_variables) and np.all(per_var > 0)
    with ErrorPool(art.model, inf.masks, workers=2, whitening=inf.whitening) as pool:
        np.testing.assert_allclose(pool.submit(snippets).get(), mixed, rtol=1e-5)
    back = InferenceState.from_dict(inf.to_dict(), context_len=C, snippet_len=D)
    assert back == inf and back.whitening[0] is None
