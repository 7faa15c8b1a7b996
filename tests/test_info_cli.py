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
