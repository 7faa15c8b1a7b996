"""The fitted inference state: one object, the same stored layout, one judging loop."""

from __future__ import annotations

import copy
import os

import numpy as np
import pytest
import torch

from oodd_logs.detect.detectors import METHODS
from oodd_logs.detect.inference import INFERENCE_VERSION, InferenceState, Judgement, judge_errors
from oodd_logs.errors import ArtifactError, ConfigError
from oodd_logs.model.artifact import Artifact

torch.set_num_threads(1)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODEL = os.path.join(ROOT, "samples", "cartpole.oodd.pt")
LENGTH_LOG = os.path.join(ROOT, "samples", "cartpole-test-length1.4.mcap")

#: Flagged snippets of samples/cartpole-test-length1.4.mcap (2820 snippets at stride 1, device cpu)
#: under each threshold method of samples/cartpole.oodd.pt, as ``scan_file(LENGTH_LOG,
#: Artifact.load(MODEL), ScanConfig(threshold=method, device="cpu")).flagged`` gave them when the
#: model was bundled: a change to the inference path must leave them as they are.
FLAGGED_BEFORE = {"intervals": 1853, "mean_std": 1881, "max": 1797}


@pytest.fixture(scope="module")
def stored():
    return torch.load(MODEL, map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def sample():
    return Artifact.load(MODEL)


def _state(stored, d=None):
    c = stored["config"]
    return InferenceState.from_dict(stored["inference"] if d is None else d, context_len=c["context_len"],
                                    snippet_len=c["context_len"] + c["recon_len"], source="model.pt")


def _same_layout(a: dict, b: dict) -> None:
    assert list(a) == list(b)  # same keys in the same order
    for key in a:
        if isinstance(a[key], torch.Tensor):
            assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


def test_the_sample_model_round_trips_to_the_same_stored_dict(stored):
    state = _state(stored)
    assert state.version == INFERENCE_VERSION and state.num_masks == 10
    assert state.masks.dtype == bool and state.masks.shape == (10, stored["inference"]["snippet_len"])
    assert state.mask_strings == stored["inference"]["mask_strings"]
    assert state.visible_counts == stored["inference"]["visible_counts"]
    assert set(state.detectors) == set(METHODS) and state.default_method == "intervals"
    assert state.val_errors.dtype == np.float32 and set(state.rules["cusum"]["by_method"]) == set(METHODS)
    _same_layout(state.to_dict(), stored["inference"])
    assert _state(stored, state.to_dict()) == state
    # a changed threshold is a different state
    other = _state(stored, state.to_dict())
    other.detectors["max"][0].threshold_ += 1.0
    assert other != state


def test_masks_stored_as_a_bool_tensor_load_too(stored):
    d = copy.deepcopy(stored["inference"])
    d["masks"] = torch.tensor(d["masks"], dtype=torch.bool)
    assert np.array_equal(_state(stored, d).masks, _state(stored).masks)


def test_rules_pass_through_and_are_checked(stored):
    d = copy.deepcopy(stored["inference"])
    d["rules"] = {"debounce": {"min_snippets": 3, "method": "intervals"}}
    state = _state(stored, d)
    assert state.rules == d["rules"] and state.to_dict()["rules"] == d["rules"]
    d["rules"] = {"debounce": 3}
    with pytest.raises(ArtifactError, match=r"^model.pt: inference rules must map rule names to dicts; refit"):
        _state(stored, d)


@pytest.mark.parametrize("tamper, problem", [
    (lambda d: d.update(version=0), "inference version 0; this build reads 1"),
    (lambda d: d.pop("detectors"), "inference lacks 'detectors'"),
    (lambda d: d["eps"].pop(), "inference eps must be 10 finite number"),
    (lambda d: d.update(default_method="median"), "inference default_method 'median' is not one of its methods"),
    (lambda d: d["detectors"]["max"][3]["state"].update(threshold_=float("nan")), "inference max detector 3"),
    (lambda d: d.update(masks="all"), "inference masks must be a non-empty list"),
])
def test_a_damaged_section_is_one_line_naming_the_file(stored, tamper, problem):
    d = copy.deepcopy(stored["inference"])
    tamper(d)
    with pytest.raises(ArtifactError) as info:
        _state(stored, d)
    msg = str(info.value)
    assert msg.startswith(f"model.pt: {problem}") and msg.endswith("; refit or retrain it") and "\n" not in msg


def test_judge_is_the_per_detector_formula(sample):
    state = sample.inference
    rng = np.random.default_rng(0)
    errors = state.val_errors.astype(np.float64) * rng.uniform(0.5, 3.0, size=state.val_errors.shape)
    errors[5, 2] = np.nan  # an error the model could not compute is OOD for its detector
    for method in METHODS:
        dets = state.detectors[method]
        verdicts = np.stack([d.predict(errors[:, m]) for m, d in enumerate(dets)], axis=1)
        scores = np.stack([d.decision_function(errors[:, m]) for m, d in enumerate(dets)], axis=1)
        j = state.judge(errors, method)
        assert isinstance(j, Judgement)
        np.testing.assert_array_equal(j.verdicts, verdicts)
        np.testing.assert_array_equal(j.scores, scores)
        np.testing.assert_array_equal(j.flagged, verdicts.any(axis=1))
        np.testing.assert_array_equal(j.score, scores.max(axis=1))
        assert j.flagged[5] and 0 < j.flagged.mean() < 1
    np.testing.assert_array_equal(state.judge(errors).flagged, state.judge(errors, "intervals").flagged)
    with pytest.raises(ConfigError, match="errors have shape"):
        judge_errors(errors[:, :3], state.detectors["max"])
    with pytest.raises(ConfigError, match="threshold method 'median' is not in the model"):
        state.judge(errors, "median")


def test_the_sample_model_scans_as_before(sample):
    from oodd_logs.evaluation.evaluate import rejudge
    from oodd_logs.scan.core import ScanConfig, scan_file

    outcome = scan_file(LENGTH_LOG, sample, ScanConfig(device="cpu", keep_arrays=True))  # the default method
    assert outcome.snippets == 2820 and outcome.flagged == FLAGGED_BEFORE["intervals"]
    for method in ("mean_std", "max"):  # the model runs once; the other methods judge its errors
        scan = rejudge(outcome.scan, method, sample.inference.detectors_for(method),
                       cusum=sample.inference.cusum_rule(method))
        assert sum(int(e.flagged.sum()) for e in scan.episodes) == FLAGGED_BEFORE[method], method
