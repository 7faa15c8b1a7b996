"""A model file edited with only the types the safe loader accepts is refused on load, by every
command, with one line naming the file; it never loads as a model that silently flags nothing."""

from __future__ import annotations

import json
import math
import re
import shutil

import pytest
import torch
from _scanjob_data import write_toy_log, write_wild_log
from click.testing import CliRunner

from oodd_logs.cli.main import main
from oodd_logs.errors import ArtifactError
from oodd_logs.model.artifact import Artifact

torch.set_num_threads(1)
NAN, INF = math.nan, math.inf


@pytest.fixture(scope="module")
def model(tmp_path_factory, tiny_model):
    """A tiny fitted model, an in-distribution log, a log it must flag, and a clean scan of both."""
    d = tmp_path_factory.mktemp("validation")
    path = tiny_model.fitted
    shutil.copyfile(tiny_model.val, d / "val.mcap")
    write_toy_log(d / "normal.mcap", episodes=2, steps=40, seed=3)
    write_wild_log(d / "wild.mcap")
    return {"dir": d, "path": path, "doc": torch.load(path, weights_only=True)}


def _scan(model_path, log, out_dir, *extra):
    return CliRunner().invoke(main, ["scan", str(log), "--model", str(model_path), "--rerun", "none",
                                     "--out-dir", str(out_dir), "--device", "cpu", "-j", "1", *extra])


def _intervals(doc, m=0):
    return doc["inference"]["detectors"]["intervals"][m]["state"]


def _reverse_bounds(doc):
    state = _intervals(doc)
    t = state["threshold_"]
    state["intervals_"] = [[t / 2, t / 4], [t, INF]]  # first interval's low above its high


def _set(path, value):
    """Tamper: set ``doc[path[0]][path[1]]...`` to ``value``."""
    def tamper(doc):
        target = doc
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return tamper


def _weight_nan(doc):
    doc["state_dict"]["net.decoder.weight"][0, 0] = NAN


def _del(*path):
    def tamper(doc):
        target = doc
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]
    return tamper


def _mask_outside(doc):
    doc["inference"]["masks"][0].append(True)  # masks step Δ, one past the snippet


def _mask_shape(doc):
    masks = torch.tensor(doc["inference"]["masks"], dtype=torch.bool)
    doc["inference"]["masks"] = masks[:, :-1].clone()  # (M, Δ - 1)


def _wider_space(doc):
    """Encoder and header agree on a Box(3,) observation, but the weights were trained on Box(2,)."""
    from oodd_logs.io.spaces import SpaceSpec

    space = SpaceSpec.box([-INF] * 3, [INF] * 3)
    doc["encoder"]["observation_space"] = space.to_dict()
    doc["encoder"]["obs_mean"], doc["encoder"]["obs_std"] = [0.0] * 3, [1.0] * 3
    doc["header"]["observation_space"] = space.to_json()


def _fewer_detectors(doc):
    doc["inference"]["detectors"]["intervals"].pop()


#: name -> (tamper, what the message must say)
TAMPERS = {
    "std 0": (_set(["encoder", "obs_std", 0], 0.0), r"obs_std\[0\] is 0.0; a standard deviation must be > 0"),
    "std NaN": (_set(["encoder", "obs_std", 1], NAN), r"obs_std\[1\] is nan, not a finite number"),
    "mean inf": (_set(["encoder", "obs_mean", 0], INF), r"obs_mean\[0\] is inf, not a finite number"),
    "weight NaN": (_weight_nan, r"weight net.decoder.weight has 1 non-finite value"),
    "interval bounds NaN": (lambda doc: _intervals(doc).update(intervals_=[[NAN, NAN]]), r"NaN bound"),
    "interval bounds reversed": (_reverse_bounds, r"intervals detector 0: interval 0 is reversed"),
    "threshold NaN": (lambda doc: _intervals(doc, 1).update(threshold_=NAN), r"threshold_ is nan, not a finite"),
    "max threshold inf": (lambda doc: doc["inference"]["detectors"]["max"][0]["state"].update(threshold_=INF),
                          r"max detector threshold_ is inf"),
    "mask index outside the snippet": (_mask_outside, r"mask 0 has 9 steps; the model's snippets have 8"),
    "mask of the wrong shape": (_mask_shape, r"masks have shape \(\d+, 7\), expected \(M >= 1, 8\)"),
    "mask hides a context step": (_set(["inference", "masks", 1, 0], True), r"mask 1 masks a context step"),
    "space wider than the weights": (_wider_space, r"weight net.encoder.weight has shape \(32, 3\), the stored config needs \(32, 4\)"),
    "header space differs from the encoder's": (_set(["header", "observation_space"], '{"type":"discrete","shape":[],"n":4}'),
                                                r"the header's spaces differ"),
    "fewer detectors than masks": (_fewer_detectors, r"has 2 intervals detector\(s\) for 3 mask\(s\)"),
    "negative context length": (_set(["config", "context_len"], -1), r"context_len must be >= 0"),
    "missing key": (_del("encoder"), r"lacks 'encoder'"),
    "missing inference key": (_del("inference", "default_method"), r"inference lacks 'default_method'"),
    "key of the wrong type": (_set(["config", "d_model"], "32"), r"config d_model is '32', not of type int"),
    "detectors of the wrong type": (_set(["inference", "detectors"], []), r"detectors must be a non-empty dict"),
    "unknown detector state": (lambda doc: _intervals(doc).update(predict=1), r"unknown \['predict'\]"),
    "default method missing": (_set(["inference", "default_method"], "median"), r"default_method 'median'"),
}


def _tampered(model, tmp_path, tamper):
    doc = torch.load(model["path"], weights_only=True)  # a fresh copy each time
    tamper(doc)
    path = tmp_path / "tampered.pt"
    torch.save(doc, path)
    return path


@pytest.mark.parametrize("name", list(TAMPERS))
def test_tampered_model_is_refused_by_load_and_scan(model, tmp_path, name):
    tamper, expected = TAMPERS[name]
    path = _tampered(model, tmp_path, tamper)
    with pytest.raises(ArtifactError) as info:
        Artifact.load(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and message.endswith("; refit or retrain it"), message
    assert len(message.splitlines()) == 1
    assert re.search(expected, message), message
    for extra in ((), ("--fail-on-ood",)):
        for log in ("normal.mcap", "wild.mcap"):
            r = _scan(path, model["dir"] / log, tmp_path / "out", *extra)
            assert r.exit_code == 1, (extra, r.output)
            assert r.stderr == f"error: {message}\n" and "Traceback" not in r.output
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


@pytest.mark.parametrize("name", ["std 0", "interval bounds NaN"])
def test_fit_and_evaluate_refuse_a_tampered_model(model, tmp_path, name):
    path = _tampered(model, tmp_path, TAMPERS[name][0])
    runs = {
        "fit": ["fit", str(path), str(model["dir"] / "val.mcap"), "-o", str(tmp_path / "refit.pt")],
        "evaluate": ["evaluate", str(model["dir"] / "wild.mcap"), "--model", str(path)],
    }
    for command, args in runs.items():
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 1, (command, r.output)
        assert r.stderr.startswith(f"error: {path}: ") and r.stderr.endswith("; refit or retrain it\n"), r.stderr
        assert r.stderr.count("\n") == 1 and "Traceback" not in r.output
    assert not (tmp_path / "refit.pt").exists()


def test_clean_model_survives_the_round_trip_and_scans_the_same(model, tmp_path):
    copy = _tampered(model, tmp_path, lambda doc: None)  # loaded and saved again, nothing changed
    art = Artifact.load(copy)
    assert art.inference.to_dict()["detectors"] == model["doc"]["inference"]["detectors"]
    docs = []
    for i, path in enumerate((model["path"], copy)):
        r = _scan(path, model["dir"] / "wild.mcap", tmp_path / f"out{i}", "--json")
        assert r.exit_code == 0, r.output
        docs.append(json.loads(r.stdout)["files"][0])
    flags = [(f["snippets"], f["flagged"], f["spans"]) for f in docs]
    assert flags[0] == flags[1]
    assert flags[0][1] == flags[0][0] > 0  # every wild snippet is flagged
    r = _scan(copy, model["dir"] / "wild.mcap", tmp_path / "out2", "--fail-on-ood")
    assert r.exit_code == 3, r.output


def test_a_non_finite_error_is_flagged_not_passed():
    """Defence in depth: an error the model could not compute (NaN, inf) is OOD for every
    detector, and scores above every finite error."""
    import numpy as np

    from oodd_logs.detect.detectors import IntervalDetector, MaxDetector, MeanStdDetector

    fit = np.linspace(0.0, 1.0, 50)
    errors = np.array([0.5, NAN, INF, -INF])
    for det in (IntervalDetector(rate=0.1, min_dist=0.0), MeanStdDetector(), MaxDetector()):
        det.fit(fit)
        assert det.predict(errors).tolist() == [False, True, True, True]
        scores = det.decision_function(errors)
        assert scores[0] < 1 and (scores[1:] == INF).all()


def test_an_unfitted_model_is_named_by_scan_and_evaluate(model, tmp_path):
    path = _tampered(model, tmp_path, _set(["inference"], None))
    assert Artifact.load(path).inference is None  # a trained, unfitted model is valid
    for args in (["scan", str(model["dir"] / "wild.mcap"), "--model", str(path), "--rerun", "none",
                  "--out-dir", str(tmp_path / "out"), "--fail-on-ood"],
                 ["evaluate", str(model["dir"] / "wild.mcap"), "--model", str(path)]):
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 1, r.output
        assert r.stderr.startswith(f"error: {path}: the model has no inference masks") and "oodd-logs fit" in r.stderr
