"""Per-feature attribution and component names: recorder -> log -> model -> scan -> sidecar -> Rerun.

The synthetic log has three state variables, each an independent noisy sine of its own frequency;
in the test log only ``gamma``'s frequency changes from an onset on. Its attribution must lead,
the detector errors must be those of a scan without attribution, bit for bit, and the names the
log records must reach every output.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import run_cli

from oodd_logs.io.logformat import EpisodeWriter, LogHeader
from oodd_logs.io.names import names_metadata
from oodd_logs.io.spaces import SpaceSpec

NAMES = ["alpha", "beta", "gamma"]
OMEGA = np.array([0.35, 0.55, 0.8])  # rad per step
ONSET = 40
STEPS = 90


def _write(path, *, episodes: int, seed: int, onset: int | None = None, names: bool = True) -> None:
    """Three independent sines; from ``onset`` on, gamma's frequency is 1.8 times as high."""
    rng = np.random.default_rng(seed)
    md = {"scenario": "sines", **(names_metadata(NAMES, []) if names else {})}
    header = LogHeader("Sines-v0", SpaceSpec.box([-np.inf] * 3, [np.inf] * 3), None, 20_000_000, md)
    with EpisodeWriter(path, header) as w:
        for _ in range(episodes):
            w.begin_episode({"onset_step": "" if onset is None else str(onset)})
            phase = rng.uniform(0, 2 * np.pi, size=3)
            amp = rng.uniform(0.8, 1.2, size=3)
            obs = []
            for t in range(STEPS + 1):
                omega = OMEGA.copy()
                if onset is not None and t >= onset:
                    omega[2] *= 1.8
                phase = phase + omega
                obs.append((amp * np.sin(phase) + rng.normal(0, 0.01, 3)).astype(np.float32))
            for t in range(STEPS):
                w.add_step(obs[t], None, 0.0, False, t == STEPS - 1, onset is not None and t >= onset)
            w.end_episode(obs[-1], onset is not None)


@pytest.fixture(scope="module")
def sines(tmp_path_factory):
    """A tiny model trained and fitted on nominal sines, and the scan of a log where gamma changes."""
    d = tmp_path_factory.mktemp("sines")
    _write(d / "train.mcap", episodes=8, seed=1)
    _write(d / "val.mcap", episodes=4, seed=2)
    _write(d / "test.mcap", episodes=3, seed=3, onset=ONSET)
    run_cli(["train", d / "train.mcap", "--val", d / "val.mcap", "-o", d / "m.pt", "--preset", "tiny",
             "--epochs", "12", "--seed", "0", "--num-threads", "1", "-q", "--json"])
    run_cli(["fit", d / "m.pt", d / "val.mcap", "-o", d / "m.fitted.pt", "--num-threads", "1", "--json"])
    r = run_cli(["scan", d / "test.mcap", "--model", d / "m.fitted.pt", "--out-dir", d, "--alarm-rule",
                 "any-detector", "--rerun", f"save:{d / 'test.rrd'}", "--json"])
    return d, json.loads(r.stdout)


def test_the_changed_variable_leads_the_attribution(sines):
    from oodd_logs.view.sidecar import read_sidecar

    d, doc = sines
    side = read_sidecar(d / "test.oodd.mcap")
    assert side.feature_names == NAMES
    after = side.first_step >= ONSET
    assert after.sum() > 50 and side.flagged[after].mean() > 0.5
    # normalised by their nominal level, the untouched variables stay near 1 and gamma does not
    level = np.nanmean(side.feature_errors[after & side.flagged], axis=0)
    assert np.argmax(level) == 2 and level[2] > 3 * max(level[0], level[1])
    spans = [sp for ep in doc["files"][0]["per_episode"] for sp in ep["spans"] if sp["last_step"] >= ONSET + 10]
    assert spans
    for sp in spans:
        att = sp["attribution"]
        assert [a["name"] for a in att][0] == "gamma" and att[0]["share"] > 0.5
        assert sorted(a["name"] for a in att) == sorted(NAMES)
        assert math.isclose(sum(a["share"] for a in att), 1.0, rel_tol=1e-9)
        assert [a["share"] for a in att] == sorted((a["share"] for a in att), reverse=True)
    # the sidecar's spans carry the same attribution as the scan's
    assert [dict(sp.attribution) for sp in side.spans] == [
        {a["name"]: a["share"] for a in sp["attribution"]} for ep in doc["files"][0]["per_episode"] for sp in ep["spans"]
    ]


def test_attribution_leaves_the_detector_errors_bit_for_bit(sines):
    """Errors and verdicts in the sidecar equal those of a plain ``snippet_errors`` call judged
    by the same detectors: attribution comes out of the same forward passes and changes nothing."""
    from oodd_logs.io.reader import read_log
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.model.dynamics import snippet_errors
    from oodd_logs.model.snippets import build_snippets
    from oodd_logs.view.sidecar import read_sidecar

    d, _doc = sines
    art = Artifact.load(d / "m.fitted.pt")
    assert art.inference.feature_scale is not None and len(art.inference.feature_scale) == 3
    assert art.feature_names == NAMES
    # episode by episode, as the scan calls the model
    plain, both, per_var = [], [], []
    for ep in read_log(d / "test.mcap").episodes:
        snips = build_snippets([ep], art.encoder, art.snippet_len).snippets
        plain.append(snippet_errors(art.model, snips, art.inference.masks))
        e, v = snippet_errors(art.model, snips, art.inference.masks, per_variable=True)
        both.append(e)
        per_var.append(v)
    plain, both, per_var = np.concatenate(plain), np.concatenate(both), np.concatenate(per_var)
    np.testing.assert_array_equal(plain, both)
    side = read_sidecar(d / "test.oodd.mcap")
    np.testing.assert_array_equal(side.errors, plain)
    np.testing.assert_array_equal(side.verdicts, art.inference.judge(plain).verdicts)
    # the sidecar's feature errors are the per-variable errors over the stored nominal scale
    np.testing.assert_allclose(side.feature_errors, per_var / np.asarray(art.inference.feature_scale), rtol=1e-12)
    # and the variables split the detectors' error: their mean is the mean over masks
    np.testing.assert_allclose(per_var.mean(axis=1), plain.mean(axis=1), rtol=1e-5)


def test_names_reach_the_rerun_recording(sines):
    from rerun.chunk import RrdReader

    d, _doc = sines
    styles: dict[str, list] = {}
    paths = set()
    for c in RrdReader(str(d / "test.rrd")).stream().filter(content="/oodd/**").to_chunks():
        paths.add(c.entity_path)
        b = c.to_record_batch()
        for name in b.schema.names:
            if name.endswith("SeriesLines:names"):
                styles[c.entity_path] = b.column(name).to_pylist()[0]
    e = "/oodd/test/episode_0"
    assert styles[f"{e}/observations"] == NAMES
    assert styles[f"{e}/feature_errors"] == [f"{n} (error / nominal)" for n in NAMES]
    assert f"{e}/verdict/ground_truth" in paths  # this log has ground truth


def test_an_old_model_without_a_feature_scale_still_scans(sines, tmp_path):
    """A model fitted before the scale was stored loads and scans with unit scale."""
    import torch

    from oodd_logs.model.artifact import Artifact
    from oodd_logs.scan.core import ScanConfig, scan_file

    d, _doc = sines
    doc = torch.load(d / "m.fitted.pt", weights_only=True)
    scale = doc["inference"].pop("feature_scale")
    torch.save(doc, tmp_path / "old.pt")
    old = Artifact.load(tmp_path / "old.pt")
    assert old.inference.feature_scale is None
    res = scan_file(d / "test.mcap", old, ScanConfig(keep_arrays=True, alarm_rule="any-detector")).scan
    new = scan_file(d / "test.mcap", Artifact.load(d / "m.fitted.pt"),
                    ScanConfig(keep_arrays=True, alarm_rule="any-detector")).scan
    for a, b in zip(res.episodes, new.episodes, strict=True):
        np.testing.assert_array_equal(a.errors, b.errors)
        np.testing.assert_allclose(a.feature_errors, b.feature_errors * np.asarray(scale), rtol=1e-12)
    # a scale of the wrong length is refused when the model loads
    doc["inference"]["feature_scale"] = [1.0, 2.0]
    torch.save(doc, tmp_path / "bad.pt")
    from oodd_logs.errors import ArtifactError

    with pytest.raises(ArtifactError, match="feature_scale"):
        Artifact.load(tmp_path / "bad.pt")


def test_logs_without_names_fall_back(tmp_path):
    """An old log without names: its environment's known names, else ``obs[i]``."""
    from oodd_logs.io.reader import read_log

    _write(tmp_path / "plain.mcap", episodes=1, seed=0, names=False)
    assert read_log(tmp_path / "plain.mcap").header.component_names == (["obs[0]", "obs[1]", "obs[2]"], [])
    header = LogHeader("CartPole-v1", SpaceSpec.box([-1] * 4, [1] * 4), SpaceSpec.discrete(2), 20_000_000, {})
    assert header.component_names == (
        ["cart position", "cart velocity", "pole angle", "pole angular velocity"], ["push"])
    # names that do not fit the space are ignored rather than misapplied
    odd = LogHeader("MountainCar-v0", SpaceSpec.box([-1] * 2, [1] * 2), SpaceSpec.discrete(3), 1, names_metadata(["a"], []))
    assert odd.component_names == (["position", "velocity"], ["acceleration"])


@pytest.mark.parametrize(("scenario", "obs", "act"), [
    ("cartpole", ["cart position", "cart velocity", "pole angle", "pole angular velocity"], ["push"]),
    ("mountaincar", ["position", "velocity"], ["acceleration"]),
    ("gridworld", ["cell"], ["move"]),
])
def test_recorders_write_the_names_into_the_log(tmp_path, scenario, obs, act):
    from oodd_logs.io.reader import read_log
    from oodd_logs.recorders.scenarios import record_scenario

    out = tmp_path / f"{scenario}.mcap"
    record_scenario(scenario, out, episodes=1, seed=0, max_steps=12)
    md = read_log(out).header.metadata
    assert json.loads(md["observation_names"]) == obs and json.loads(md["action_names"]) == act


def test_an_unknown_gymnasium_env_gets_indexed_names(tmp_path):
    import gymnasium as gym

    from oodd_logs.recorders.recorder import make_header

    env = gym.make("Acrobot-v1")
    assert make_header(env).component_names[0][0] == "cos theta1"

    class Blob(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, shape=(2,))
        action_space = gym.spaces.MultiDiscrete([2, 3])

    md = make_header(Blob()).metadata
    assert json.loads(md["observation_names"]) == ["obs[0]", "obs[1]"]
    assert json.loads(md["action_names"]) == ["action[0]", "action[1]"]
