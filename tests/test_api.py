"""The Python API: Detector.fit on arrays and on logs, save/load, scan, score_episode, the docs example."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import write_toy_log

from oodd_logs.errors import ConfigError

torch.set_num_threads(1)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def oscillator(episodes: int, steps: int = 40, stiffness: float = 0.1, seed: int = 0) -> list[np.ndarray]:
    """Noisy oscillator episodes on the unit circle's orbit, a list of (steps, 2) arrays."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(episodes):
        phase = rng.uniform(0, 2 * np.pi)
        x = np.zeros((steps, 2))
        x[0] = np.cos(phase), np.sin(phase)
        for t in range(steps - 1):
            x[t + 1] = x[t, 0] + 0.1 * x[t, 1], x[t, 1] - stiffness * x[t, 0]
        out.append(x + rng.normal(scale=0.01, size=x.shape))
    return out


@pytest.fixture(scope="module")
def arrays_detector():
    from oodd_logs import Detector

    return Detector(preset="tiny", epochs=4, num_threads=1, fit_batch_size=512).fit(
        oscillator(12, seed=1), oscillator(6, seed=2)
    )


def test_import_stays_light_and_exports_the_api():
    code = ("import sys, oodd_logs; assert 'torch' not in sys.modules;"
            "assert {'Detector', 'ScanResult', 'InferenceState', 'episode_from_arrays'} <= set(dir(oodd_logs));"
            "assert oodd_logs.Detector.__name__ == 'Detector' and oodd_logs.ScanResult.__name__ == 'ScanResult'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_fit_on_arrays(arrays_detector):
    det = arrays_detector
    state = det.inference_
    assert det.artifact_.preset == "tiny" and det.artifact_.config.epochs == 4
    assert state.num_masks == 3 and state.masks.shape == (3, det.snippet_len_)  # tiny: 3 masks, Δ = 8
    assert det.fit_result_.config.batch_size == 512  # fit_ prefix: the fit's batch size only
    assert det.artifact_.config.batch_size == 64  # the tiny preset's training batch size is left alone
    # the last quarter of the 6 validation episodes (2) is held out to fit the alarm budget
    assert det.fit_result_.num_snippets == 4 * (40 - 8 + 1)
    assert det.fit_result_.alarms["episodes"] == 2 and state.default_rule == "cusum"
    assert det.artifact_.header.observation_space.shape == (2,) and det.artifact_.header.action_space is None


def test_score_episode_shapes_and_agreement_with_judge(arrays_detector):
    det = arrays_detector
    obs = oscillator(1, steps=30, seed=5)[0]
    scored = det.score_episode(obs)
    S = 30 - det.snippet_len_ + 1
    assert scored.snippet_start.tolist() == list(range(S))
    assert scored.errors.shape == scored.scores.shape == scored.verdicts.shape == (S, 3)
    assert scored.flagged.shape == scored.score.shape == (S,)
    judged = det.inference_.judge(scored.errors)
    np.testing.assert_array_equal(det.decision_function(obs), judged.score)
    np.testing.assert_array_equal(det.predict(obs), judged.flagged)
    np.testing.assert_array_equal(det.predict(obs, threshold="max"), det.inference_.judge(scored.errors, "max").flagged)
    assert det.score_episode(obs, stride=4).errors.shape == (len(range(0, S, 4)), 3)
    with pytest.raises(ConfigError, match="has 5 observation"):
        det.score_episode(obs[:5])


def test_a_perturbed_episode_scores_higher(arrays_detector):
    det = arrays_detector
    normal = det.score_episodes(oscillator(4, seed=3))
    stiffer = det.score_episodes(oscillator(4, stiffness=0.3, seed=3))
    assert np.mean([e.score.mean() for e in stiffer]) > 2 * np.mean([e.score.mean() for e in normal])
    assert np.mean([e.flagged.mean() for e in stiffer]) > np.mean([e.flagged.mean() for e in normal])


def test_save_and_load_give_identical_scores(arrays_detector, tmp_path):
    from oodd_logs import Detector

    path = arrays_detector.save(tmp_path / "osc.pt")
    back = Detector.load(path)
    assert back.path_ == str(tmp_path / "osc.pt") and back.inference_ == arrays_detector.inference_
    obs = oscillator(1, stiffness=0.2, seed=9)[0]
    np.testing.assert_array_equal(back.decision_function(obs), arrays_detector.decision_function(obs))
    np.testing.assert_array_equal(back.score_episode(obs).errors, arrays_detector.score_episode(obs).errors)


def test_fit_and_scan_on_log_paths(tmp_path):
    from oodd_logs import Detector
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.scan.core import ScanConfig, scan_file

    write_toy_log(tmp_path / "train.mcap", episodes=6, steps=30, seed=1)
    write_toy_log(tmp_path / "val.mcap", episodes=4, steps=30, seed=2)
    write_toy_log(tmp_path / "test.mcap", episodes=2, steps=30, seed=3, onset=12)
    det = Detector(preset="tiny", epochs=2, num_threads=1, num_inf_masks=2)
    assert det.fit(str(tmp_path / "train.mcap"), [tmp_path / "val.mcap"]) is det
    assert det.inference_.num_masks == 2 and det.artifact_.header.env_id == "Toy-v0"
    result = det.scan(tmp_path / "test.mcap", device="cpu")
    want = scan_file(tmp_path / "test.mcap", det.artifact_, ScanConfig(device="cpu", keep_arrays=True))
    assert result.flagged == want.flagged and result.snippets == want.snippets == 2 * (31 - 8 + 1)
    assert result.spans == want.scan.spans and result.sidecar is None
    np.testing.assert_array_equal(result.score, np.concatenate([e.score for e in want.scan.episodes]))
    assert result.to_dict()["flagged"] == want.flagged

    with pytest.raises(ConfigError, match="save the detector"):
        det.scan(tmp_path / "test.mcap", write=True)
    model = det.save(tmp_path / "toy.pt")
    written = det.scan(tmp_path / "test.mcap", out_dir=str(tmp_path / "out"), device="cpu")
    assert written.sidecar == str(tmp_path / "out" / "test.oodd.mcap") and os.path.exists(written.sidecar)
    assert written.flagged == want.flagged and written.rerun is None
    assert Artifact.load(model).inference == det.inference_


def test_refit_keeps_the_model_and_refits_the_detectors(arrays_detector, tmp_path):
    from oodd_logs import Detector

    det = Detector.load(arrays_detector.save(tmp_path / "refit.pt"))
    weights = {k: v.clone() for k, v in det.artifact_.model.state_dict().items()}
    det.refit(oscillator(6, seed=2), threshold="max", num_inf_masks=2)
    assert det.inference_.num_masks == 2 and det.inference_.default_method == "max"
    assert all(torch.equal(weights[k], v) for k, v in det.artifact_.model.state_dict().items())


def test_options_are_routed_or_refused():
    from oodd_logs import Detector
    from oodd_logs.detector import split_overrides

    train, fit = split_overrides({"epochs": 3, "num_inf_masks": 4, "seed": 7, "train_stride": 2, "fit_stride": 5})
    assert train == {"epochs": 3, "seed": 7, "stride": 2} and fit == {"num_inf_masks": 4, "seed": 7, "stride": 5}
    with pytest.raises(ConfigError, match="unknown option.*epoch_count"):
        Detector(epoch_count=3)
    with pytest.raises(ConfigError, match="write train_stride or fit_stride"):
        Detector(stride=2)
    with pytest.raises(ConfigError, match="unknown preset"):
        Detector(preset="huge")
    with pytest.raises(ConfigError, match="not trained"):
        Detector().predict(np.zeros((10, 2)))
    with pytest.raises(ConfigError, match="both as log paths or both as arrays"):
        Detector(preset="tiny").fit("train.mcap", oscillator(2))
    with pytest.raises(ConfigError, match="invalid fit config"):  # before any training
        Detector(preset="tiny", min_unmasked=4, max_unmasked=1).fit(oscillator(2), oscillator(2))


def test_episode_from_arrays():
    from oodd_logs import episode_from_arrays

    obs = np.arange(20.0).reshape(10, 2)
    ep = episode_from_arrays(obs, np.arange(10), dt=0.5)  # T actions: the last is dropped
    assert ep.num_observations == 10 and ep.actions.tolist() == list(range(9))
    assert ep.log_times_ns.tolist() == [500_000_000 * t for t in range(10)]
    assert not ep.perturbed.any() and ep.rewards.shape == (9,)
    assert episode_from_arrays(np.arange(5.0)).observations.shape == (5, 1)  # one float feature
    with pytest.raises(ConfigError, match="10 observations need 9 actions"):
        episode_from_arrays(obs, np.arange(4))
    with pytest.raises(ConfigError, match="at least 2 steps"):
        episode_from_arrays(obs[:1])


def test_the_docs_example_runs(tmp_path, monkeypatch):
    text = open(os.path.join(ROOT, "docs", "python-api.md"), encoding="utf-8").read()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) == 2
    os.symlink(os.path.join(ROOT, "samples"), tmp_path / "samples")
    monkeypatch.chdir(tmp_path)
    for block in blocks:
        exec(compile(block, "docs/python-api.md", "exec"), {"__name__": "docs_example"})
    assert (tmp_path / "oscillator.oodd.pt").exists()


def test_scan_takes_the_alarm_rule():
    from pathlib import Path

    from oodd_logs import Detector

    samples = Path(__file__).resolve().parents[1] / "samples"
    det = Detector.load(samples / "cartpole.oodd.pt")
    cusum = det.scan(samples / "cartpole-test-nominal.mcap", stride=4)
    thesis = det.scan(samples / "cartpole-test-nominal.mcap", stride=4, alarm_rule="any-detector")
    assert all(s.rule == "cusum" for s in cusum.spans) and all(s.rule == "any-detector" for s in thesis.spans)
    assert thesis.flagged == cusum.flagged  # the snippet verdicts do not depend on the rule
    assert len(cusum.spans) < len(thesis.spans)  # the fitted rule raises fewer alarms on nominal data
