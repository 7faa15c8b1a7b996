"""The artifact: exact round trip, refuses what is not an artifact, never runs code from a file."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import pickle

import numpy as np
import pytest
import torch
from _dynamics_data import GRID_HEADER, OSC_HEADER, grid_episodes, oscillator_episodes

from oodd_logs.detect.fitting import FitConfig, fit_inference
from oodd_logs.errors import ArtifactError, ConfigError
from oodd_logs.io.logformat import LogHeader
from oodd_logs.io.spaces import SpaceSpec
from oodd_logs.model.artifact import FORMAT_VERSION, Artifact
from oodd_logs.model.dynamics import snippet_errors, training_masks
from oodd_logs.model.snippets import build_snippets
from oodd_logs.train.loop import train_model
from oodd_logs.train.presets import get_preset

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def grid_artifact():
    cfg = get_preset("tiny").train_config(epochs=1, use_actions=True, num_threads=1)
    return train_model(grid_episodes(4, 15, 0), grid_episodes(2, 15, 1), GRID_HEADER, cfg, preset="tiny")


def test_round_trip_is_exact(tmp_path, grid_artifact):
    art = grid_artifact
    fit_inference(art, grid_episodes(2, 15, 2), FitConfig.from_preset("tiny", num_threads=1, device="cpu"))
    path = art.save(tmp_path / "m.pt")
    assert os.listdir(tmp_path) == ["m.pt"]  # no temporary file left behind
    back = Artifact.load(path)
    sd, sb = art.model.state_dict(), back.model.state_dict()
    assert sd.keys() == sb.keys() and all(torch.equal(sd[k], sb[k]) for k in sd)
    assert back.config == art.config and back.preset == "tiny" and back.history == art.history
    assert back.header.observation_space == GRID_HEADER.observation_space and back.header.env_id == "Grid-v0"
    assert back.encoder.to_dict() == art.encoder.to_dict()
    assert back.summary == art.summary and back.software_version == art.software_version
    assert back.inference == art.inference and back.inference is not art.inference
    snip = build_snippets(grid_episodes(2, 15, 3), back.encoder, back.snippet_len).snippets
    masks = training_masks(4, 3, 5, (0.8,), np.random.default_rng(0))
    np.testing.assert_array_equal(snippet_errors(back.model, snip, masks), snippet_errors(art.model, snip, masks))
    assert back.sha256() == hashlib.sha256(open(path, "rb").read()).hexdigest()
    art.inference = None


def test_refuses_a_crafted_pickle_without_running_it(tmp_path):
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    for name, dump in (("raw.pt", lambda f: pickle.dump({"format": "x", "p": Payload()}, f)),
                       ("zip.pt", lambda f: torch.save({"format": "oodd-logs/artifact", "p": Payload()}, f))):
        path = tmp_path / name
        with open(path, "wb") as f:
            dump(f)
        with pytest.raises(ArtifactError, match=rf"{name}: not an oodd-logs model artifact"):
            Artifact.load(path)
        assert not marker.exists()
    with open(tmp_path / "raw.pt", "rb") as f:  # the payload is live: plain pickle runs it
        pickle.load(f)
    assert marker.exists()


def test_refuses_other_files_and_versions(tmp_path, grid_artifact):
    with pytest.raises(ArtifactError, match="no such file"):
        Artifact.load(tmp_path / "missing.pt")
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(ArtifactError, match="notes.txt: not an oodd-logs model artifact"):
        Artifact.load(text)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ArtifactError, match="other.pt: not an oodd-logs model artifact"):
        Artifact.load(other)
    doc = grid_artifact.to_dict()
    doc["format_version"] = FORMAT_VERSION + 1
    future = tmp_path / "future.pt"
    torch.save(doc, future)
    with pytest.raises(ArtifactError, match=rf"future.pt: artifact format version {FORMAT_VERSION + 1}"):
        Artifact.load(future)
    doc = grid_artifact.to_dict()
    doc["state_dict"].pop("net.decoder.weight")
    broken = tmp_path / "broken.pt"
    torch.save(doc, broken)
    with pytest.raises(ArtifactError, match=r"broken.pt: weights do not fit .*net.decoder.weight.*; refit or retrain it$"):
        Artifact.load(broken)
    cut = tmp_path / "cut.pt"
    grid_artifact.save(cut)
    data = cut.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ArtifactError, match="cut.pt"):
        Artifact.load(cut)


def test_inference_payload_must_load_safely(tmp_path, grid_artifact):
    fit_inference(grid_artifact, grid_episodes(2, 15, 2), FitConfig.from_preset("tiny", num_threads=1, device="cpu"))
    grid_artifact.inference.rules = {"hold": {"window": np.zeros(3)}}
    with pytest.raises(ConfigError, match=r"artifact inference\['rules'\]\['hold'\]\['window'\] is a numpy.ndarray"):
        grid_artifact.save(tmp_path / "m.pt")
    grid_artifact.inference.rules = None
    grid_artifact.inference.calibration = {"target": 0.05, "rate": np.float64(0.01), "sweep": []}
    with pytest.raises(ConfigError, match=r"\['calibration'\]\['rate'\] is a numpy.float64"):
        grid_artifact.save(tmp_path / "m.pt")
    assert os.listdir(tmp_path) == []
    grid_artifact.inference = None


def test_check_compatible_names_both_spaces():
    cfg = get_preset("tiny").train_config(epochs=1, num_threads=1)
    art = train_model(oscillator_episodes(3, 12, 0), oscillator_episodes(1, 12, 1), OSC_HEADER, cfg)
    same = LogHeader("Oscillator-v0", SpaceSpec.box([-1, -1], [1, 1]), SpaceSpec.discrete(2), 5, {})
    assert art.check_compatible(same, source="run.mcap") == []  # bounds differ, actions unused: fine
    other = LogHeader("Other-v0", SpaceSpec.box([-1] * 4, [1] * 4), None, 5, {})
    with pytest.raises(ArtifactError, match=r"^the model was trained on observation space Box\(2,\) float32, "
                                            r"but run.mcap has Box\(4,\) float32$"):
        art.check_compatible(other, source="run.mcap")
    art.path = "/models/osc.pt"
    with pytest.raises(ArtifactError, match=r"^/models/osc.pt: trained on observation space .* run.mcap has"):
        art.check_compatible(other, source="run.mcap")
    renamed = LogHeader("Renamed-v0", OSC_HEADER.observation_space, None, 5, {})
    assert "Renamed-v0" in art.check_compatible(renamed)[0]


def test_check_compatible_checks_actions_when_used(grid_artifact):
    wrong = LogHeader("Grid-v0", GRID_HEADER.observation_space, SpaceSpec.discrete(5), 5, {})
    art = dataclasses.replace(grid_artifact, path="/models/grid.pt")
    with pytest.raises(ArtifactError, match=r"^/models/grid.pt: trained on action space Discrete\(4\), "
                                            r"but g.mcap has Discrete\(5\)"):
        art.check_compatible(wrong, source="g.mcap")


def test_loaded_models_rebuild_their_column_buffers(tmp_path):
    """Buffers that follow from the layout are not stored; a loaded model must refill them rather
    than keep the uninitialised memory the meta-device build leaves."""
    import torch
    from _dynamics_data import OSC_HEADER, oscillator_episodes

    from oodd_logs.model.artifact import Artifact
    from oodd_logs.train.loop import TrainConfig, train_model

    cfg = TrainConfig(context_len=2, recon_len=4, n_blocks=1, d_model=8, d_ffn=16, epochs=1, relative_features=(1,),
                      noise_weighting=True, num_threads=1)
    art = train_model(oscillator_episodes(3, 20, 0), oscillator_episodes(1, 20, 1), OSC_HEADER, cfg)
    path = art.save(tmp_path / "m.pt")
    loaded = Artifact.load(path)
    torch.testing.assert_close(loaded.model._rel_cols, torch.tensor([0.0, 1.0]))
    torch.testing.assert_close(loaded.model._hidden_cols, art.model._hidden_cols)
    torch.testing.assert_close(loaded.model.noise_var, art.model.noise_var.cpu())


def test_a_model_predicting_its_noise_loads_as_one(tmp_path):
    """The predicted error levels are part of the network's shape: a saved model loads with them and
    gives the same errors; a model file from before they existed loads without them."""
    import torch
    from _dynamics_data import OSC_HEADER, oscillator_episodes

    from oodd_logs.model.artifact import Artifact
    from oodd_logs.train.loop import TrainConfig, train_model

    cfg = TrainConfig(context_len=2, recon_len=4, n_blocks=1, d_model=8, d_ffn=16, epochs=1, noise_weighting=True,
                      predicted_noise=True, num_threads=1)
    art = train_model(oscillator_episodes(3, 20, 0), oscillator_episodes(1, 20, 1), OSC_HEADER, cfg)
    loaded = Artifact.load(art.save(tmp_path / "m.pt"))
    assert loaded.model.predicted_noise and loaded.config.predicted_noise
    x = torch.randn(5, 6, 2)
    masks = torch.zeros(1, 6, dtype=torch.bool)
    masks[0, 3:] = True
    with torch.no_grad():
        torch.testing.assert_close(loaded.model.masked_errors(x, masks), art.model.cpu().masked_errors(x, masks))
    old = TrainConfig.from_dict({k: v for k, v in cfg.to_dict().items() if k != "predicted_noise"})
    assert old.predicted_noise is False
