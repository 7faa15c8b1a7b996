"""Precision is part of the fitted model: fit records it, scan and evaluate run at it, and a machine
without bf16 units falls back to fp32 with a warning."""

from __future__ import annotations

import numpy as np
import pytest

from oodd_logs.detect.config import FitConfig
from oodd_logs.detect.fitting import fit_inference
from oodd_logs.detect.inference import InferenceState
from oodd_logs.errors import ConfigError
from oodd_logs.io.reader import read_log
from oodd_logs.model.artifact import Artifact
from oodd_logs.model.dynamics import snippet_errors
from oodd_logs.model.snippets import build_snippets, make_snippets
from oodd_logs.runtime import precision as prec
from oodd_logs.scan.core import ScanConfig, scan_file


def _config(**kw) -> FitConfig:
    base = dict(num_inf_masks=3, min_unmasked=1, max_unmasked=2, num_per_unmasked=2, min_error_dist=0.0,
                num_threads=1, device="cpu", calibration_share=0.0)
    base.update(kw)
    return FitConfig(**base)


@pytest.fixture
def no_bf16_units(monkeypatch):
    monkeypatch.setattr(prec, "bf16_units", lambda device: False)


@pytest.fixture(scope="module")
def bf16_fit(tiny_model, tmp_path_factory):
    """The suite's tiny model fitted at bf16 (only where the machine has bf16 units) and saved."""
    if not prec.bf16_units("cpu"):
        pytest.skip("this CPU has no bf16 units")
    val = read_log(tiny_model.val)
    art = Artifact.load(tiny_model.model)
    fit_inference(art, val.episodes, _config(precision="bf16"))
    path = tmp_path_factory.mktemp("bf16") / "bf16.fitted.pt"
    art.save(path)
    return Artifact.load(path), val


def test_fit_records_its_precision_and_fits_on_its_errors(bf16_fit):
    art, val = bf16_fit
    state = art.inference
    assert state.precision == "bf16" and state.fit_config["precision"] == "bf16"
    D = int(art.config.context_len + art.config.recon_len)
    stride = state.fit_config["stride"]
    tokens = build_snippets(val.episodes, art.encoder, D, stride).snippets
    bf16 = snippet_errors(art.model, tokens, state.masks, precision="bf16")
    fp32 = snippet_errors(art.model, tokens, state.masks, precision="fp32")
    # the stored validation errors (what the intervals were fitted on) are the bf16 ones
    np.testing.assert_allclose(state.val_errors, bf16.astype(np.float32), rtol=1e-6)
    assert not np.allclose(state.val_errors, fp32.astype(np.float32), rtol=1e-6, atol=0)


def test_scan_runs_at_the_fitted_precision(bf16_fit, tiny_model):
    art, _ = bf16_fit
    out = scan_file(tiny_model.val, art, ScanConfig(keep_arrays=True, device="cpu"))
    first = read_log(tiny_model.val).episodes[0]
    D = int(art.config.context_len + art.config.recon_len)
    tokens = make_snippets(art.encoder.encode(first), D, 1)
    expected = snippet_errors(art.model, tokens, art.inference.masks, precision="bf16")
    np.testing.assert_array_equal(out.scan.episodes[0].errors, expected)
    assert not any("bf16" in w for w in out.scan.warnings)
    forced = scan_file(tiny_model.val, art, ScanConfig(keep_arrays=True, device="cpu", precision="fp32"))
    np.testing.assert_array_equal(forced.scan.episodes[0].errors,
                                  snippet_errors(art.model, tokens, art.inference.masks, precision="fp32"))


def test_without_bf16_units_a_bf16_model_scans_in_fp32_with_a_warning(bf16_fit, tiny_model, no_bf16_units):
    art, _ = bf16_fit
    out = scan_file(tiny_model.val, art, ScanConfig(keep_arrays=True, device="cpu"))
    first = read_log(tiny_model.val).episodes[0]
    D = int(art.config.context_len + art.config.recon_len)
    tokens = make_snippets(art.encoder.encode(first), D, 1)
    np.testing.assert_array_equal(out.scan.episodes[0].errors,
                                  snippet_errors(art.model, tokens, art.inference.masks, precision="fp32"))
    notes = [w for w in out.scan.warnings if "bf16" in w]
    assert len(notes) == 1 and "fitted on bf16 errors" in notes[0] and "\n" not in notes[0]


def test_fit_at_bf16_needs_bf16_units(tiny_model, no_bf16_units):
    art = Artifact.load(tiny_model.model)
    with pytest.raises(ConfigError, match="no bf16 units.*--precision fp32"):
        fit_inference(art, read_log(tiny_model.val).episodes, _config(precision="bf16"))
    with pytest.raises(ConfigError, match="precision must be fp32 or bf16"):
        _config(precision="fp16").validate()


def test_models_fitted_before_precision_was_recorded_are_fp32(tiny_model):
    state = Artifact.load(tiny_model.fitted).inference
    assert state.precision == "fp32"
    d = state.to_dict()
    d["fit_config"].pop("precision", None)
    old = InferenceState.from_dict(d, context_len=state.context_len, snippet_len=state.snippet_len)
    assert old.precision == "fp32"


def test_resolve_precision(no_bf16_units):
    assert prec.resolve_precision("auto", "fp32", "cpu") == ("fp32", None)
    assert prec.resolve_precision("fp32", "bf16", "cpu") == ("fp32", None)
    ran, note = prec.resolve_precision("auto", "bf16", "cpu")
    assert ran == "fp32" and "fitted on bf16 errors" in note
    ran, note = prec.resolve_precision("bf16", "fp32", "cpu")
    assert ran == "fp32" and "bf16 was asked for" in note
    with pytest.raises(ConfigError, match="auto, fp32 or bf16"):
        prec.resolve_precision("half", "fp32", "cpu")


def test_bf16_unit_detection_reads_torch_or_the_cpu_flags():
    import torch

    cap = str(torch.backends.cpu.get_cpu_capability()).upper()
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        flags = []
    expected = "AMX" in cap or "amx_bf16" in flags or "avx512_bf16" in flags
    assert prec.bf16_units("cpu") == expected
