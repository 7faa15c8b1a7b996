"""``oodd-logs info`` through click's runner: tables, --json, damaged and bad files."""

from __future__ import annotations

import json

from click.testing import CliRunner
from conftest import write_toy_log

from oodd_logs.cli.main import main


def test_info_table(toy_log):
    path, _ = toy_log
    r = CliRunner().invoke(main, ["info", str(path)])
    assert r.exit_code == 0, r.output
    assert "Toy-v0" in r.stdout and "Discrete(3)" in r.stdout and "120" in r.stdout


def test_info_json_is_one_document(tmp_path):
    p = tmp_path / "p.mcap"
    write_toy_log(p, episodes=3, steps=20, onset=5)
    r = CliRunner().invoke(main, ["info", "--json", str(p)])
    assert r.exit_code == 0
    doc = json.loads(r.stdout)
    f = doc["files"][0]
    assert f["episodes"] == 3 and f["steps"] == 60
    assert f["steps_per_episode"] == {"min": 20, "median": 20.0, "max": 20}
    assert f["perturbed_episodes"] == 3 and f["onset_range"] == [5, 5]
    assert f["damaged"] is False
    assert f["time_range_ns"][1] - f["time_range_ns"][0] == (3 * 21 - 1) * 20_000_000


def test_info_damaged_file_is_reported(tmp_path):
    p = tmp_path / "d.mcap"
    write_toy_log(p, episodes=5, steps=200, chunk_size=2000)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    r = CliRunner().invoke(main, ["info", "--json", str(cut)])
    assert r.exit_code == 0
    f = json.loads(r.stdout)["files"][0]
    assert f["damaged"] and "recovered" in f["damage"]


def test_info_bad_file_is_one_line_error(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_text("nope")
    r = CliRunner().invoke(main, ["info", str(p)])
    assert r.exit_code == 1
    assert r.stderr.strip().count("\n") == 0 and "x.mcap: not an MCAP file" in r.stderr
    assert "Traceback" not in r.output


def test_info_several_files_one_bad(tmp_path, toy_log):
    path, _ = toy_log
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"")
    r = CliRunner().invoke(main, ["info", "--json", str(path), str(bad)])
    assert r.exit_code == 1
    doc = json.loads(r.stdout)
    assert len(doc["files"]) == 1 and "file is empty" in doc["failed"][0]["error"]


# ------------------------------------------------------------------------------------- models
def test_info_on_the_bundled_model_shows_its_training_detectors_and_alarm_budget():
    import hashlib
    from pathlib import Path

    from oodd_logs.model.artifact import Artifact

    path = Path(__file__).resolve().parents[1] / "samples" / "cartpole.oodd.pt"
    art = Artifact.load(path)
    r = CliRunner().invoke(main, ["info", str(path), "--json"])
    assert r.exit_code == 0, r.output
    (doc,) = json.loads(r.stdout)["files"]
    assert doc["kind"] == "model" and doc["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert doc["preset"] == art.preset and doc["config"] == art.config.to_dict()
    s = doc["training"]["summary"]
    assert s == art.summary and doc["training"]["epochs"]["best"]["epoch"] == s["best_epoch"]
    assert doc["training"]["epochs"]["best"]["val_loss"] == s["best_val_loss"]
    assert doc["data"]["env_id"] == art.header.env_id and doc["log_spec"] == art.log_spec
    inf = doc["inference"]
    assert inf["masks"] and [m["mask"] for m in inf["masks"]] == art.inference.mask_strings
    for m, row in enumerate(inf["masks"]):
        det = art.inference.detectors["intervals"][m]
        assert row["threshold"]["intervals"] == det.threshold_
        assert row["intervals"]["intervals"][-1][1] == "inf"  # JSON has no infinity
    rule = art.inference.cusum_rule("intervals")
    stored = inf["alarms"]["cusum"]["intervals"]
    assert (stored["k"], stored["h"], stored["alarms_per_hour"]) == (rule.k_, rule.h_, rule.alarms_per_hour)
    assert inf["alarms"]["calibration_hours"] > 0 and inf["alarms"]["rule"] == art.inference.default_rule
    t = CliRunner().invoke(main, ["info", str(path)])
    assert t.exit_code == 0 and "(an oodd-logs model)" in t.stdout and doc["sha256"] in t.stdout
    assert f"CUSUM k={rule.k_:.3g}, h={rule.h_:.3g}" in t.stdout and art.inference.mask_strings[0] in t.stdout
    # how many nominal excursions the expected rate rests on, and the bound that raised h
    text = " ".join(t.stdout.replace("│", " ").split())  # the table's cell text, unwrapped
    assert stored["calibration_excursions"] == rule.calibration_excursions_ >= 1
    assert f"from {rule.calibration_excursions_} nominal excursions" in text
    assert rule.h_ > rule.point_h_ and f"(h raised from {rule.point_h_:.3g} to its 90% bootstrap bound)" in text
    # a rule stored before rules kept their excursion count: info says nothing rather than a wrong 0
    from oodd_logs.cli.info import _excursions
    from oodd_logs.detect.alarms import CusumRule

    old = {k: v for k, v in rule.to_dict().items() if k not in ("calibration_excursions",)}
    assert CusumRule.from_dict(old).calibration_excursions_ is None and _excursions(None) == ""


def test_info_says_how_many_nominal_excursions_the_alarm_tail_was_fitted_on(tiny_model):
    from oodd_logs.model.artifact import Artifact

    rule = Artifact.load(tiny_model.fitted).inference.cusum_rule()
    assert rule.calibration_excursions_ >= 1
    t = CliRunner().invoke(main, ["info", tiny_model.fitted])
    text = " ".join(t.stdout.replace("│", " ").split())  # the table's cell text, unwrapped
    assert t.exit_code == 0 and f"from {rule.calibration_excursions_} nominal excursions" in text


def test_info_on_an_unfitted_model_and_a_log_together(tiny_model):
    r = CliRunner().invoke(main, ["info", tiny_model.model, tiny_model.val, "--json"])
    assert r.exit_code == 0, r.output
    model, log = json.loads(r.stdout)["files"]
    assert model["kind"] == "model" and model["inference"] is None and model["preset"] == "tiny"
    assert log["episodes"] == 3
    t = CliRunner().invoke(main, ["info", tiny_model.model])
    assert "not fitted yet" in t.stdout


def test_info_on_a_sidecar_points_at_annotations(tiny_model, tmp_path):
    out = tmp_path / "val.oodd.mcap"
    r = CliRunner().invoke(main, ["scan", tiny_model.val, "-m", tiny_model.fitted, "-o", str(out), "--rerun", "none"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["info", str(out)])
    assert r.exit_code == 1 and r.stderr.count("\n") == 1
    assert f"oodd-logs annotations {out}" in r.stderr and "--state" not in r.stderr


def test_train_predicted_noise_reaches_the_model_and_info_says_so(tiny_model, tmp_path):
    out = tmp_path / "pn.pt"
    r = CliRunner().invoke(main, ["train", tiny_model.train, "--val", tiny_model.val, "-o", str(out), "--preset", "tiny",
                                  "--epochs", "1", "--num-threads", "1", "--predicted-noise", "-q"])
    assert r.exit_code == 0, r.output
    from oodd_logs.model.artifact import Artifact

    assert Artifact.load(out).model.predicted_noise
    r = CliRunner().invoke(main, ["info", str(out)])
    assert r.exit_code == 0 and "predicts its error levels" in r.output
    r = CliRunner().invoke(main, ["info", tiny_model.model])
    assert r.exit_code == 0 and "predicts its error levels" not in r.output
