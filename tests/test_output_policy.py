"""No command writes over a user's data: not over an input of the run (plain, symlink or hardlink,
``--force`` or not), not over a file of another kind without ``--force``; unwritable outputs are
one line; temporary files a killed run left are removed by the next run."""

from __future__ import annotations

import fcntl
import os
import shutil
import threading
import time

import pytest
from _scanjob_data import write_toy_log
from click.testing import CliRunner

from oodd_logs.cli.main import main
from oodd_logs.io.fileio import STALE_AFTER_S, check_output, identify_file, remove_stale_temps, sha256_file, temp_beside
from oodd_logs.model.artifact import Artifact
from oodd_logs.view.sidecar import read_sidecar, read_sidecar_metadata

_TINY = ["--preset", "tiny", "--epochs", "1", "--num-threads", "1", "-q"]
_SCAN = ["--rerun", "none", "--device", "cpu", "--workers", "1"]


@pytest.fixture(scope="module")
def world(tmp_path_factory, tiny_model):
    """A fitted tiny model, its training and validation logs, and a log to scan (read-only use)."""
    d = tmp_path_factory.mktemp("world")
    write_toy_log(d / "run.mcap", episodes=2, steps=30, seed=3)
    return {"dir": d, "model": tiny_model.fitted, "train": tiny_model.train, "val": tiny_model.val,
            "run": str(d / "run.mcap")}


@pytest.fixture
def files(world, tmp_path):
    """Copies of the world's files in a fresh folder, so each test may try to destroy them."""
    out = {}
    for key in ("model", "train", "val", "run"):
        dst = tmp_path / os.path.basename(world[key])
        shutil.copyfile(world[key], dst)
        out[key] = str(dst)
    return out


def _cli(args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _refused(r, *needles):
    """Exit 1 with one line ``error: ...`` naming each needle, and no traceback."""
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output and isinstance(r.exception, SystemExit), r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    for n in needles:
        assert str(n) in lines[0], lines[0]
    return lines[0]


def _alias(src: str, how: str, folder) -> str:
    """``src`` itself, a symlink to it, or a hardlink to it."""
    if how == "plain":
        return src
    link = os.path.join(folder, f"{how}-{os.path.basename(src)}")
    (os.symlink if how == "symlink" else os.link)(src, link)
    return link


def _hashes(*paths):
    return {p: sha256_file(p) for p in paths}


HOW = ["plain", "symlink", "hardlink"]


# --------------------------------------------------------------------------------------- train
@pytest.mark.parametrize("how", HOW)
@pytest.mark.parametrize("which", ["train", "val"])
def test_train_never_writes_over_its_logs(files, tmp_path, which, how):
    target = _alias(files[which], how, tmp_path)
    before = _hashes(files["train"], files["val"])
    for force in ([], ["--force"]):
        r = _cli(["train", files["train"], "--val", files["val"], "-o", target, *_TINY, *force])
        _refused(r, target, "this run reads")
    assert _hashes(files["train"], files["val"]) == before


def test_train_writes_over_another_kind_only_with_force_and_over_a_model_freely(files, tmp_path):
    other = tmp_path / "other.mcap"
    shutil.copyfile(files["run"], other)
    before = sha256_file(other)
    args = ["train", files["train"], "--val", files["val"], *_TINY]
    _refused(_cli([*args, "-o", other]), other, "an MCAP log", "--force")
    assert sha256_file(other) == before
    assert _cli([*args, "-o", other, "--force"]).exit_code == 0
    assert identify_file(str(other)).kind == "model"
    # an older model is replaced as before, without --force
    r = _cli([*args, "-o", other, "--seed", "5"])
    assert r.exit_code == 0, r.output
    assert Artifact.load(other).config.seed == 5


# ----------------------------------------------------------------------------------------- fit
@pytest.mark.parametrize("how", HOW)
def test_fit_never_writes_over_its_validation_log(files, tmp_path, how):
    target = _alias(files["val"], how, tmp_path)
    before = _hashes(files["val"], files["model"])
    for force in ([], ["--force"]):
        _refused(_cli(["fit", files["model"], files["val"], "-o", target, "--num-threads", "1", *force]),
                 target, "this run reads")
    assert _hashes(files["val"], files["model"]) == before


def test_fit_in_place_is_allowed_and_another_kind_needs_force(files, tmp_path):
    before = sha256_file(files["model"])
    r = _cli(["fit", files["model"], files["val"], "-o", files["model"], "--num-threads", "1", "--seed", "3"])
    assert r.exit_code == 0, r.output
    assert sha256_file(files["model"]) != before and Artifact.load(files["model"]).inference is not None
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    _refused(_cli(["fit", files["model"], files["val"], "-o", notes]), notes, "did not write", "--force")
    assert notes.read_text() == "mine"
    assert _cli(["fit", files["model"], files["val"], "-o", notes, "--force", "--num-threads", "1"]).exit_code == 0
    assert identify_file(str(notes)).kind == "model"


# ---------------------------------------------------------------------------------------- scan
@pytest.mark.parametrize("how", HOW)
def test_scan_outputs_never_go_over_the_input_log(files, tmp_path, how):
    target = _alias(files["run"], how, tmp_path)
    before = _hashes(files["run"])
    for force in ([], ["--force"]):
        base = ["scan", files["run"], "--model", files["model"], "--device", "cpu", *force]
        _refused(_cli([*base, "--rerun", f"save:{target}"]), target, "this run reads")
        _refused(_cli([*base, "--rerun", "none", "-o", target]), target, "this run reads")
    assert _hashes(files["run"]) == before
    assert not os.path.exists(files["run"].replace(".mcap", ".oodd.mcap"))  # nothing written


@pytest.mark.parametrize("how", ["plain", "hardlink"])
def test_scan_outputs_never_go_over_the_model_or_each_other(files, tmp_path, how):
    model = _alias(files["model"], how, tmp_path)
    sidecar = files["run"].replace(".mcap", ".oodd.mcap")
    base = ["scan", files["run"], "--model", files["model"], "--device", "cpu"]
    assert _cli([*base, "--rerun", "none"]).exit_code == 0  # a sidecar to protect
    before = _hashes(files["model"], sidecar)
    for force in ([], ["--force"]):
        _refused(_cli([*base, "--rerun", f"save:{model}", *force]), model, "this run reads")
        _refused(_cli([*base, "--rerun", "none", "-o", model, *force]), model, "this run reads")
        _refused(_cli([*base, "--rerun", f"save:{sidecar}", *force]), sidecar, "another output of this run")
    assert _hashes(files["model"], sidecar) == before


def test_scan_writes_over_another_kind_only_with_force(files, tmp_path):
    base = ["scan", files["run"], "--model", files["model"], *_SCAN]
    log, other_model, rrd = tmp_path / "val-copy.mcap", tmp_path / "old.pt", tmp_path / "view.rrd"
    shutil.copyfile(files["val"], log)
    shutil.copyfile(files["model"], other_model)
    shutil.copyfile(files["val"], rrd)  # an MCAP log under an .rrd name: told by content
    before = _hashes(log, other_model, rrd)
    _refused(_cli([*base, "-o", log]), log, "is an MCAP log, not a sidecar", "--force")
    _refused(_cli([*base, "-o", other_model]), other_model, "model artifact", "--force")
    _refused(_cli(["scan", files["run"], "--model", files["model"], "--device", "cpu", "--rerun", f"save:{rrd}"]),
             rrd, "not a Rerun recording")
    assert _hashes(log, other_model, rrd) == before
    # the sidecar of another log is another kind too
    _cli(["scan", files["val"], "--model", files["model"], *_SCAN, "-o", tmp_path / "shared.oodd.mcap"])
    theirs = sha256_file(tmp_path / "shared.oodd.mcap")
    _refused(_cli([*base, "-o", tmp_path / "shared.oodd.mcap"]), "the sidecar of", files["val"])
    assert sha256_file(tmp_path / "shared.oodd.mcap") == theirs
    r = _cli([*base, "-o", log, "--force"])
    assert r.exit_code == 0, r.output
    assert read_sidecar_metadata(log)[0]["input_file"] == "run.mcap"
    # the same log's own sidecar and its own .rrd are re-written without --force
    r = _cli(["scan", files["run"], "--model", files["model"], "--device", "cpu", "--workers", "1", "-o", log,
              "--rerun", f"save:{tmp_path / 'own.rrd'}", "--stride", "2"])
    assert r.exit_code == 0, r.output
    again = _cli(["scan", files["run"], "--model", files["model"], "--device", "cpu", "--workers", "1", "-o", log,
                  "--rerun", f"save:{tmp_path / 'own.rrd'}", "--stride", "3"])
    assert again.exit_code == 0, again.output
    assert identify_file(str(tmp_path / "own.rrd")).kind == "rrd"


# ---------------------------------------------------------------------------------- --spec FILE
def test_no_output_goes_over_the_log_spec(tmp_path):
    """The ``--spec`` file is an input of train, fit and scan: refused as an output even with --force."""
    from oodd_logs.testing.harness import write_foreign_seed_log

    log = str(tmp_path / "foreign.mcap")
    args = write_foreign_seed_log(log)  # --state A --state B --action C
    spec = tmp_path / "s.toml"
    spec.write_text(f"state = {[args[1], args[3]]!r}\naction = [{args[5]!r}]\n".replace("'", '"'))
    link = _alias(str(spec), "symlink", tmp_path)
    before = _hashes(str(spec), log)
    train = ["train", log, "--val", log, "--spec", spec, *_TINY]
    for target in (spec, link):
        _refused(_cli([*train, "-o", target, "--force"]), target, "this run reads")
    model, fitted = tmp_path / "m.pt", tmp_path / "f.pt"
    assert _cli([*train, "-o", model]).exit_code == 0
    _refused(_cli(["fit", model, log, "--spec", spec, "-o", spec, "--force", "--num-threads", "1"]), spec, "this run reads")
    assert _cli(["fit", model, log, "--spec", spec, "-o", fitted, "--num-threads", "1"]).exit_code == 0
    scan = ["scan", log, "--model", fitted, "--spec", spec, "--device", "cpu", "--workers", "1", "--force"]
    _refused(_cli([*scan, "--rerun", "none", "-o", spec]), spec, "this run reads")
    _refused(_cli([*scan, "--rerun", f"save:{link}"]), link, "this run reads")
    assert _hashes(str(spec), log) == before
    # the spec counts only while its run lasts
    check_output(str(spec), "model", force=True, writing=False)


# -------------------------------------------------------------------------------------- record
def test_record_keeps_an_existing_log_unless_force_and_uses_the_policy(files, tmp_path):
    before = sha256_file(files["val"])
    args = ["record", "gridworld", "--episodes", "1", "--max-steps", "5", "-o", files["val"]]
    _refused(_cli(args), files["val"], "already exists", "an MCAP log", "--force")
    assert sha256_file(files["val"]) == before
    assert _cli([*args, "--force"]).exit_code == 0 and sha256_file(files["val"]) != before


# ------------------------------------------------------------------------------ cannot write
def _long_name(tmp_path, suffix):
    """A file name the folder takes, but whose temporary name (14 characters longer) it does not."""
    return tmp_path / ("n" * (250 - len(suffix)) + suffix)


@pytest.mark.parametrize("case", ["proc", "missing", "long"])
def test_unwritable_outputs_are_one_line(files, tmp_path, case):
    def where(suffix):
        return {"proc": f"/proc/x{suffix}", "missing": tmp_path / "nope" / f"x{suffix}",
                "long": _long_name(tmp_path, suffix)}[case]

    reason = {"proc": "no file can be created in /proc", "missing": "does not exist",
              "long": "file name too long"}[case]
    runs = [
        (["train", files["train"], "--val", files["val"], "-o", where(".pt"), *_TINY], where(".pt")),
        (["fit", files["model"], files["val"], "-o", where(".pt")], where(".pt")),
        (["record", "gridworld", "--episodes", "1", "--max-steps", "5", "-o", where(".mcap")], where(".mcap")),
        (["scan", files["run"], "--model", files["model"], *_SCAN, "-o", where(".oodd.mcap")], where(".oodd.mcap")),
        (["scan", files["run"], "--model", files["model"], "--device", "cpu", "-o", tmp_path / "ok.oodd.mcap",
          "--rerun", f"save:{where('.rrd')}"], where(".rrd")),
    ]
    for args, path in runs:
        line = _refused(_cli(args), f"{path}: cannot write")
        assert reason in line, line
    assert not os.path.exists(tmp_path / "ok.oodd.mcap")  # refused before any work


@pytest.mark.parametrize("out_dir", ["/proc", "/proc/sub"])
def test_unwritable_out_dir_is_one_line(files, out_dir):
    _refused(_cli(["scan", files["run"], "--model", files["model"], *_SCAN, "--out-dir", out_dir]),
             out_dir, "cannot write")


# ---------------------------------------------------------------------------- stale temp files
def _age(path, seconds):
    t = time.time() - seconds
    os.utime(path, (t, t))


def _leftovers(folder, out_name):
    """A killed run's temporary files of ``out_name`` (old), a fresh one and one a live writer
    holds (both to keep), and an old one of another output (to keep)."""
    old = [folder / f".{out_name}.abcd1234.tmp", folder / f"{out_name}.tmp"]
    for p in old:
        p.write_bytes(b"partial")
        _age(p, 3600)
    fresh = folder / f".{out_name}.fresh123.tmp"
    fresh.write_bytes(b"partial")
    held = folder / f".{out_name}.held1234.tmp"
    held.write_bytes(b"partial")
    _age(held, 3600)
    fd = os.open(held, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)
    other = folder / ".unrelated.mcap.abcd1234.tmp"
    other.write_bytes(b"partial")
    _age(other, 3600)
    return old, [fresh, held, other], fd


@pytest.mark.parametrize("command", ["train", "fit", "scan", "record"])
def test_the_next_run_removes_stale_temporary_files_only(files, tmp_path, command):
    out_name = {"train": "m.pt", "fit": "f.pt", "scan": "run.oodd.rrd", "record": "r.mcap"}[command]
    old, keep, fd = _leftovers(tmp_path, out_name)
    try:
        args = {
            "train": ["train", files["train"], "--val", files["val"], "-o", tmp_path / "m.pt", *_TINY],
            "fit": ["fit", files["model"], files["val"], "-o", tmp_path / "f.pt", "--num-threads", "1"],
            "scan": ["scan", files["run"], "--model", files["model"], "--device", "cpu", "--rerun", "save"],
            "record": ["record", "gridworld", "--episodes", "1", "--max-steps", "5", "-o", tmp_path / "r.mcap"],
        }[command]
        r = _cli(args)
        assert r.exit_code == 0, r.output
    finally:
        os.close(fd)
    assert not any(p.exists() for p in old)
    assert all(p.exists() for p in keep)
    assert os.path.exists(tmp_path / out_name)


def test_temp_files_are_locked_while_written_and_swept_by_age(tmp_path):
    out = str(tmp_path / "x.oodd.mcap")
    fd, tmp = temp_beside(out, hidden=True)
    try:
        _age(tmp, 3600)
        assert remove_stale_temps(out) == []  # its writer still holds it
    finally:
        os.close(fd)
    assert remove_stale_temps(out, now=time.time() - 3600 + STALE_AFTER_S / 2) == []  # within the grace
    assert remove_stale_temps(out) == [tmp]


def test_two_scans_racing_on_one_sidecar_leave_a_valid_file(files):
    from oodd_logs.scan.core import ScanConfig
    from oodd_logs.scan.job import ScanJob, run_scan

    job = ScanJob(model=files["model"], config=ScanConfig(device="cpu"), rerun="none", force=True)
    errors = []

    def one():
        try:
            run_scan([files["run"]], job)
        except Exception as exc:  # pragma: no cover - the assertion below shows it
            errors.append(exc)

    threads = [threading.Thread(target=one) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    side = files["run"].replace(".mcap", ".oodd.mcap")
    assert read_sidecar(side).num_snippets > 0 and read_sidecar_metadata(side)[0]["complete"] == "true"
    assert sorted(os.listdir(os.path.dirname(side))) == sorted(
        os.path.basename(p) for p in (*files.values(), side, side.replace(".mcap", ".layout.json"))
    )


def test_check_output_tells_kinds_by_content(files, tmp_path):
    assert identify_file(files["run"]).kind == "log"
    assert identify_file(files["model"]).kind == "model"
    (tmp_path / "e.pt").write_bytes(b"")
    check_output(str(tmp_path / "e.pt"), "model")  # an empty file holds nothing to lose
    with pytest.raises(Exception, match="pass --force"):
        check_output(files["run"], "model")
