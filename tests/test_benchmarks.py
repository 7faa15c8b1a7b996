"""Every maintained benchmark and experiment script runs at toy size and writes its table.

Each script runs as its user runs it (``python -m benchmarks.... --smoke --out FILE``, a
subprocess from the repository root); the tests read the written file back and check its
columns and that its numbers are finite. The runs are started two at a time (the machine has
two cores) by one fixture, so the whole file takes one pass of the slowest pair.
``benchmarks.experiments.pedm`` has its own tests (``tests/test_pedm.py``).
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def _run(args: list[str]) -> tuple[subprocess.CompletedProcess, float]:
    env = dict(os.environ, MPLBACKEND="Agg", OMP_NUM_THREADS="1")
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    return p, time.perf_counter() - t0


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, Path]]:
    """name -> (the finished process, its output). The experiment cell and the first scan (which
    makes the shared tiny model) run first; the runs that read their outputs run after them."""
    d = tmp_path_factory.mktemp("bench")
    exp = d / "exp"
    first = {
        "experiments": (["benchmarks.experiments.experiments", "--smoke", "--results", str(exp),
                         "--fit-override", "alarms_per_hour=2.0"], exp / "gridworld.md"),
        "scan_speed single": (["benchmarks.speed.scan_speed", "single", "--smoke", "--out", str(d / "single.md")],
                              d / "single.md"),
    }
    then: dict[str, tuple[list[str], Path]] = {
        "experiments_analysis": (["benchmarks.experiments.experiments_analysis", "--work", str(exp / "work"),
                                  "--out", str(d / "false_alarms.md")], d / "false_alarms.md"),
        "experiments_summary": (["benchmarks.experiments.experiments_summary", "--results", str(exp),
                                 "--out", str(d / "summary.md")], d / "summary.md"),
    }
    for mode in ("workers", "memory", "rerun-memory"):
        then[f"scan_speed {mode}"] = (["benchmarks.speed.scan_speed", mode, "--smoke", "--out", str(d / f"{mode}.md")],
                                      d / f"{mode}.md")
    for name in ("scan_hour", "model_speed", "read_speed", "record_speed", "sources_speed", "bench_scan_outputs",
                 "rerun_budget", "attribution_cost", "op_profile", "gpu_check", "precision_quality"):
        then[name] = ([f"benchmarks.speed.{name}", "--smoke", "--out", str(d / f"{name}.md")], d / f"{name}.md")
    then["model_quality"] = (["benchmarks.experiments.model_quality", "--smoke", "--out", str(d / "mq.json")],
                             d / "mq.json")
    then["detector_figure"] = (["benchmarks.experiments.detector_figure", "--smoke", "--out", str(d / "fig.png")],
                               d / "fig.png")
    then["policy_quality"] = (["benchmarks.experiments.policy_quality", "--smoke", "--out", str(d / "policy.md")],
                              d / "policy.md")
    then["fuzz_inputs"] = (["benchmarks.robustness.fuzz_inputs", "--smoke", "--out", str(d / "fuzz.md")],
                           d / "fuzz.md")
    then["onestep"] = (["benchmarks.experiments.onestep", "--smoke", "--out", str(d / "onestep.md")], d / "onestep.md")
    then["episode_starts"] = (["benchmarks.experiments.episode_starts", "--smoke", "--out", str(d / "starts.md")],
                              d / "starts.md")
    then["shift_invariance"] = (["benchmarks.experiments.shift_invariance", "--smoke", "--out", str(d / "shift.md")],
                                d / "shift.md")
    then["short_masks"] = (["benchmarks.experiments.short_masks", "--smoke", "--out", str(d / "short.md")],
                           d / "short.md")
    then["ensembles"] = (["benchmarks.experiments.ensembles", "--smoke", "--out", str(d / "ens.md")], d / "ens.md")
    done: dict[str, tuple[subprocess.CompletedProcess, Path]] = {}
    with ThreadPoolExecutor(max_workers=2) as pool:
        for stage in (first, then):
            futures = {name: pool.submit(_run, args) for name, (args, _out) in stage.items()}
            for name, fut in futures.items():
                proc, _seconds = fut.result()
                done[name] = (proc, stage[name][1])
    return done


def _output(runs, name: str) -> Path:
    proc, out = runs[name]
    assert proc.returncode == 0, f"{name} failed ({proc.returncode}):\n{proc.stderr[-3000:]}"
    assert out.exists(), f"{name} wrote no {out.name}"
    return out


def _tables(text: str) -> list[list[dict[str, str]]]:
    """The markdown tables of ``text``, each as a list of {column: cell} rows."""
    tables, lines = [], text.splitlines()
    for i in range(len(lines) - 1):
        if lines[i].startswith("|") and re.fullmatch(r"\|(\s*:?-+:?\s*\|)+", lines[i + 1].strip()):
            head = [c.strip() for c in lines[i].strip().strip("|").split("|")]
            rows = []
            for ln in lines[i + 2:]:
                if not ln.startswith("|"):
                    break
                rows.append(dict(zip(head, (c.strip() for c in ln.strip().strip("|").split("|")), strict=True)))
            tables.append(rows)
    return tables


def _num(cell: str) -> float:
    """The first number of a cell such as ``1,234``, ``4.5%``, ``1.00x``, ``78 s`` or ``6 / 9``."""
    m = re.search(r"-?\d[\d,]*(\.\d+)?(e[-+]?\d+)?", cell.replace("**", ""))
    assert m, f"no number in {cell!r}"
    return float(m.group(0).replace(",", ""))


def _table(runs, name: str, columns: list[str], rows: int | None = None) -> list[dict[str, str]]:
    """The one table ``name`` wrote, checked: the expected columns, ``rows`` rows, and finite
    numbers in every one of ``columns``."""
    tables = _tables(_output(runs, name).read_text())
    assert len(tables) == 1, f"{name}: {len(tables)} tables"
    table = tables[0]
    assert table, f"{name}: empty table"
    if rows is not None:
        assert len(table) == rows, f"{name}: {len(table)} rows, expected {rows}"
    for col in columns:
        assert col in table[0], f"{name}: no column {col!r} in {list(table[0])}"
        for row in table:
            assert math.isfinite(_num(row[col])), f"{name}: {col} = {row[col]!r}"
    return table


def test_scan_speed_single(runs):
    t = _table(runs, "scan_speed single", ["log steps", "steps/s wall (median)", "steps per CPU-s", "read",
                                           "inference", "writing", "model GFLOP per CPU-s", "of fp32 mm"], rows=2)
    assert [r["precision"] for r in t] == ["fp32", "bf16"]
    assert all(_num(r["steps/s wall (median)"]) > 0 for r in t)
    # the share of the machine's matmul rate is the achieved rate over the reference printed above it
    ref = float(re.search(r"fp32 (\d+) GFLOP/s", _output(runs, "scan_speed single").read_text()).group(1))
    assert all(abs(_num(r["model GFLOP per CPU-s"]) / ref * 100 - _num(r["of fp32 mm"])) < 0.6 for r in t)
    assert "bf16 vs fp32 on" in _output(runs, "scan_speed single").read_text()


def test_scan_speed_workers(runs):
    t = _table(runs, "scan_speed workers", ["files", "steps", "wall s (median)", "steps/s", "vs pool",
                                            "model GFLOP/s (wall)", "of the cores' fp32 mm"], rows=3)
    assert {_num(r["steps"]) for r in t} == {80.0}  # 2 files x 1 episode x 40 steps
    assert _num(t[-1]["vs pool"]) == 1.0
    assert all(_num(r["model GFLOP/s (wall)"]) > 0 for r in t)


def test_scan_speed_memory(runs):
    t = _table(runs, "scan_speed memory", ["file MB", "RSS before scan MB", "peak RSS MB", "growth MB"], rows=1)
    assert _num(t[0]["peak RSS MB"]) >= _num(t[0]["RSS before scan MB"])


def test_scan_speed_rerun_memory(runs):
    t = _table(runs, "scan_speed rerun-memory", ["steps per episode", "send s", "ms / episode", "close s",
                                                 "chunks / episode"], rows=3)
    assert {_num(r["chunks / episode"]) for r in t} == {14.0}


def test_scan_hour(runs):
    t = _table(runs, "scan_hour", ["steps", "snippets", "wall s (whole command)", "steps/s", "CPU s (all processes)"],
               rows=1)
    assert _num(t[0]["steps"]) > _num(t[0]["snippets"]) > 0


def test_model_speed(runs):
    t = _table(runs, "model_speed", ["L", "d_model", "Δ", "train snippets/s (range)", "train GFLOP/s",
                                     "infer snippets/s"], rows=1)
    assert t[0]["preset"] == "tiny" and _num(t[0]["infer snippets/s"]) > 0


def test_op_profile(runs):
    from oodd_logs.model import gmlp

    speed, ops = _tables(_output(runs, "op_profile").read_text())
    bf16_fused = [("bf16", "fused oneDNN")] if gmlp._onednn_bf16() else []  # no fused bf16 without bf16 kernels
    assert [(r["precision"], r["kernels"]) for r in speed] == [
        ("fp32", "fused oneDNN"), ("fp32", "separate ops"), *bf16_fused, ("bf16", "separate ops")]
    for r in speed:
        assert _num(r["snippets per CPU-s (median)"]) > 0 and 0 < _num(r["of fp32 mm"]) and 0 < _num(r["of bf16 mm"])
    assert _num(speed[1]["max relative error change vs fp32 fused"]) < 1e-3  # the same formula, rounding only
    shares = [_num(r["fp32 share"]) for r in ops if r["operation"] != "total"]
    assert abs(sum(shares) - 100) < 1.0 and all(s >= 0 for s in shares)
    assert any("matmuls" in r["operation"] and _num(r["fp32 share"]) > 0 for r in ops)


def test_gpu_check_runs_on_the_cpu_in_smoke_mode(runs):
    t = _table(runs, "gpu_check", ["train snippets/s (1 epoch)", "fit s (model s)", "scan steps/s", "of fp32 mm"],
               rows=1)
    assert t[0]["preset"] == "tiny" and t[0]["fit precision"] == "fp32" and _num(t[0]["scan steps/s"]) > 0
    assert "Reference, same run: torch.mm" in _output(runs, "gpu_check").read_text()


def test_precision_quality(runs):
    t = _table(runs, "precision_quality", ["OOD F1", "ID snippets flagged", "CUSUM false alarms / h", "evaluate CPU-s"])
    from oodd_logs.runtime.precision import bf16_units

    assert [r["precision"] for r in t] == (["fp32", "bf16"] if bf16_units("cpu") else ["fp32"])
    assert t[0]["vs first"] == "+0.000" and t[0]["CPU vs first"] == "1.00x"


def test_read_speed(runs):
    t = _table(runs, "read_speed", ["median s", "messages/s", "vs raw iteration"], rows=3)
    assert t[-1]["reader"] == "oodd_logs iter_episodes"


def test_record_speed(runs):
    t = _table(runs, "record_speed", ["steps per run", "bare steps/s", "recorded steps/s", "slowdown", "bytes/step"],
               rows=3)
    assert [r["scenario"] for r in t] == ["cartpole", "mountaincar", "gridworld"]


def test_sources_speed(runs):
    t = _table(runs, "sources_speed", ["messages", "mcap iterate (msg/s)", "+ decode (msg/s)",
                                       "ForeignLog episodes (msg/s)", "steps"], rows=3)
    assert [r["encoding"] for r in t] == ["json", "protobuf", "ros2"]
    assert len({r["steps"] for r in t}) == 1  # the same log in every encoding


def test_bench_scan_outputs(runs):
    t = _table(runs, "bench_scan_outputs", ["write s", "size MiB"], rows=3)
    assert all(_num(r["size MiB"]) > 0 for r in t)


def test_rerun_budget(runs):
    t = _table(runs, "rerun_budget", ["episodes fed", "episodes logged", "chunks in file", ".rrd MB"], rows=1)
    assert _num(t[0]["episodes logged"]) == 8  # the --smoke budget, of 12 fed
    assert t[0]["RrdReader"] == "reads" and t[0]["rrd verify"] == "ok"


def test_experiments_cell_end_to_end(runs):
    md = _output(runs, "experiments")
    doc = json.loads((md.parent / "gridworld.json").read_text())
    cell = doc["cells"]["p=0.1 rotation=90"]
    assert cell["model"]["preset"] == "tiny"
    # a fit override reaches the fit and is recorded with the model
    assert cell["model"]["fit_overrides"]["alarms_per_hour"] == 2.0 == cell["model"]["fit_config"]["alarms_per_hour"]
    for method in ("intervals", "intervals_cal", "mean_std", "max"):
        assert 0.0 <= cell["ours"][method]["ood"]["f1"] <= 1.0
    assert set(cell["pedm"]["rules"]) == {"mean/quantile", "median/quantile"}
    events = cell["events"]["intervals"]
    assert list(events) == ["cusum", "any-detector"]  # the fitted rule first, then the thesis's
    for rep in events.values():
        assert rep["num_perturbed_episodes"] == 3 and 0 <= rep["num_detected"] <= 3
        assert rep["false_alarms_per_hour"] == pytest.approx(rep["false_alarms"] / rep["nominal_hours"])
    # the one-step peer beside PEDM: the same windows, both snippet rules, the thesis rule's events
    onestep = cell["onestep"]
    assert onestep["config"]["features"] == "poly"
    assert onestep["config"]["snippet_len"] == cell["pedm"]["config"]["snippet_len"]
    assert 0.0 <= onestep["native_step_auroc"] <= 1.0
    assert set(onestep["rules"]) == {"mean/quantile", "median/quantile"}
    for rule in onestep["rules"].values():
        assert rule["events"]["num_perturbed_episodes"] == 3 and 0 <= rule["events"]["num_detected"] <= 3
    # the group's nominal hour (five episodes at toy size): only false alarms, every rule, each method
    work = md.parent / "work" / "gridworld" / "p0.1"
    nominal = cell["nominal_hour"]
    # results name the file relative to $WORK, the parent of --work, not by this machine's path
    assert nominal["file"] == "$WORK/work/gridworld/p0.1/nominal-hour.mcap" and (work / "nominal-hour.mcap").exists()
    assert cell["test"]["id_file"] == "$WORK/work/gridworld/p0.1/test-id.mcap"
    assert (nominal["episodes"], nominal["seed"], nominal["stride"]) == (5, 7, 1)
    assert cell["commands"]["nominal_hour"].endswith("-o nominal-hour.mcap --episodes 5 --seed 7 --stochasticity 0.1")
    assert list(nominal["ours"]["events"]["intervals"]) == ["cusum", "any-detector"]
    peer_events = [r["events"] for peer in ("pedm", "onestep") for r in nominal[peer]["rules"].values()]
    assert set(nominal["pedm"]["rules"]) == set(nominal["onestep"]["rules"]) == {"mean/quantile", "median/quantile"}
    for rep in [*nominal["ours"]["events"]["intervals"].values(), *peer_events]:
        assert rep["num_perturbed_episodes"] == 0 and rep["num_nominal_episodes"] == 5
        assert 0 <= rep["nominal_episodes_alarmed"] <= 5 and rep["nominal_hours"] > 0
        assert rep["false_alarms_per_hour"] == pytest.approx(rep["false_alarms"] / rep["nominal_hours"])
    # the peers judge it at the thresholds they have in the cell
    for peer in ("pedm", "onestep"):
        for rule, r in nominal[peer]["rules"].items():
            assert r["threshold"] == cell[peer]["rules"][rule]["threshold"]
    tables = _tables(md.read_text())
    assert tables[0][0]["perturbation"] == "rotation=90"
    assert tables[0][0]["one-step OOD F1"] != "not run" and 0.0 <= _num(tables[0][0]["one-step per-step AUROC native"]) <= 1
    assert {"one-step mean", "one-step median"} <= {r["method"] for r in tables[1]}
    assert (md.parent / "gridworld.png").stat().st_size > 0


_CELL = "p=0.1 rotation=90"


def _rerun_without(runs, tmp_path, key: str):
    """The smoke harness run again on its results with ``key`` taken out of one cell: the run,
    that cell before and after, and whether the work folder's files were left untouched."""
    md = _output(runs, "experiments")
    work = md.parent / "work"
    before = json.loads((md.parent / "gridworld.json").read_text())
    doc = json.loads(json.dumps(before))
    del doc["cells"][_CELL][key]
    (tmp_path / "gridworld.json").write_text(json.dumps(doc))
    stamps = {f: f.stat().st_mtime_ns for f in work.rglob("*") if f.is_file()}
    proc, _ = _run(["benchmarks.experiments.experiments", "--smoke", "--results", str(tmp_path), "--work", str(work)])
    assert proc.returncode == 0, proc.stderr[-3000:]
    untouched = {f: f.stat().st_mtime_ns for f in work.rglob("*") if f.is_file()} == stamps
    new = json.loads((tmp_path / "gridworld.json").read_text())["cells"][_CELL]
    return proc, before["cells"][_CELL], new, untouched


def test_experiments_runs_a_missing_peer_only(runs, tmp_path):
    """A cell that has our results and PEDM's but not the one-step peer's gets the peer only: ours
    is not re-evaluated (nor the model retrained or refitted), PEDM not refitted."""
    proc, old, new, untouched = _rerun_without(runs, tmp_path, "onestep")
    assert "one-step (poly) fitted" in proc.stderr
    for line in (": ours ", "PEDM fitted", "model.pt in", "model.fitted.pt in"):  # ours evaluated, PEDM or ours fitted
        assert line not in proc.stderr, line
    assert untouched
    # the peer's results come out the same, its nominal hour (judged again with it) too, but for its wall times
    assert {k for k in old if _timeless(old[k]) != _timeless(new.get(k))} <= {"updated", "nominal_hour"}
    assert _timeless(new["nominal_hour"]) == _timeless(old["nominal_hour"])


def _timeless(v):
    """A result without its wall times (``seconds``, ``*_seconds``), which vary with the machine's load."""
    if isinstance(v, dict):
        return {k: _timeless(x) for k, x in v.items() if k != "seconds" and not k.endswith("_seconds")}
    return [_timeless(x) for x in v] if isinstance(v, list) else v


def test_experiments_judges_a_missing_nominal_hour_only(runs, tmp_path):
    """A cell with every result but the nominal hour gets that only: the stored model judges the
    cached log (nothing trained, refitted or recorded), the peers refit to the same thresholds."""
    proc, old, new, untouched = _rerun_without(runs, tmp_path, "nominal_hour")
    for line in ("nominal hour, ours", "nominal hour, PEDM", "nominal hour, one-step"):
        assert line in proc.stderr, line
    for line in (": ours ", "model.pt in", "model.fitted.pt in", "recorded "):
        assert line not in proc.stderr, line
    assert untouched
    assert {k for k in old if _timeless(old[k]) != _timeless(new.get(k))} <= {"updated", "nominal_hour"}
    assert _timeless(new["nominal_hour"]) == _timeless(old["nominal_hour"])


def test_experiments_analysis(runs):
    t = _table(runs, "experiments_analysis", ["M", "S val"], rows=1)
    assert t[0]["model"] == os.path.join("gridworld", "p0.1")
    for col in (c for c in t[0] if c.startswith("r=")):
        per_det, combined, independent = (float(x) for x in t[0][col].split(" / "))
        assert 0.0 <= per_det <= combined <= 1.0 and 0.0 <= independent <= 1.0


def test_experiments_summary(runs):
    tables = _tables(_output(runs, "experiments_summary").read_text())
    assert len(tables) == 2
    f1, alarms = tables
    assert (f1[0]["experiment"], f1[0]["level"], f1[0]["perturbation"]) == ("GridWorld", "p=0.1", "rotation=90")
    assert _num(f1[0]["ID FA (intervals)"]) >= 0
    # every rule's events: "FA/h · detected/perturbed · median delay", the cell's 3 perturbed episodes
    for col in ("ours, CUSUM", "ours, thesis rule", "PEDM, thesis rule", "one-step, thesis rule"):
        fa_h, detected, _delay = alarms[0][col].split(" · ")
        assert float(fa_h) >= 0 and detected.endswith("/3"), col
    # the group's nominal hour: "FA/h (count in hours h)"; zero alarms read as a rate of zero
    for col in ("ours, CUSUM", "ours, thesis rule", "PEDM", "one-step"):
        m = re.fullmatch(r"(\d+\.\d) \((\d+) in (\d+\.\d\d) h\)", alarms[0][f"nominal hour: {col}"])
        assert m, (col, alarms[0][f"nominal hour: {col}"])
        assert (float(m.group(1)) == 0) == (int(m.group(2)) == 0), col
    # the one-step peer beside PEDM: its per-step AUROC and its two rules' OOD F1
    assert 0.0 <= _num(f1[0]["one-step per-step AUROC"]) <= 1.0
    assert all(0.0 <= float(x) <= 1.0 for x in f1[0]["one-step OOD F1 mean / median"].split(" / "))


def test_model_quality(runs):
    doc = json.loads(_output(runs, "model_quality").read_text())
    assert doc["preset"] == "tiny" and doc["epochs"] == 1
    for key in ("best_val", "id_err_N3", "ood_err_N3", "auroc_N3"):
        assert math.isfinite(doc[key]), key
    assert 0.0 <= doc["auroc_N3"] <= 1.0


def test_detector_figure(runs):
    png = _output(runs, "detector_figure")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = runs["detector_figure"][0].stdout
    share = float(re.search(r"flagged share of the fitting errors: ([\d.]+)", out).group(1))
    assert 0.0 < share <= 0.1  # rate 0.05, of 400 samples
    assert re.search(r"best of 3 = [\d.]+ s", out)


def test_policy_quality(runs):
    t = _table(runs, "policy_quality", ["mean return", "mean length", "success", "perturbed episodes"], rows=16)
    assert {r["scenario"] for r in t} == {"cartpole", "mountaincar", "gridworld"}


def test_fuzz_inputs(runs):
    cols = ["mutants", "runs", "exit 0", "exit 1", "tracebacks", "hangs", "inputs changed", "other problems"]
    t = _table(runs, "fuzz_inputs", cols, rows=15)  # one row per mutation class, then all
    total = t[-1]
    assert total["class"] == "**all**" and _num(total["mutants"]) == 37
    assert _num(total["runs"]) == _num(total["exit 0"]) + _num(total["exit 1"]) >= 37
    for col in ("tracebacks", "hangs", "inputs changed", "other problems"):
        assert _num(total[col]) == 0, col
    text = _output(runs, "fuzz_inputs").read_text()
    for cmd in ("info", "topics", "scan", "evaluate", "train", "fit", "annotations"):
        assert re.search(rf"\b{cmd} [1-9]", text), f"{cmd} never ran"


def test_episode_starts(runs):
    t = _table(runs, "episode_starts", ["snippets", "flagged", "median score", "rel. error", "alarms"], rows=4)
    assert [r["first step"] for r in t] == ["0-4", "5-9", "10-19", "20+"]
    # two episodes longer than 20 + Δ steps, stride 1: each gives every start of the closed bins once
    assert [_num(r["snippets"]) for r in t[:3]] == [10, 10, 20] and _num(t[3]["snippets"]) > 0
    assert all(0 <= _num(r["flagged"]) <= 100 for r in t)


def test_onestep(runs):
    t = _table(runs, "onestep", ["columns", "step AUROC", "snippet-end AUROC", "OOD F1"], rows=3)
    assert [r["features"] for r in t] == ["poly", "linear", "cartpole10"]
    assert all(_num(r["step AUROC"]) > 0.9 for r in t)  # masspole x5 is plain in every map


def test_short_masks(runs):
    tables = _tables(_output(runs, "short_masks").read_text())
    assert len(tables) == 2
    noise, cells = tables
    names = ["cart position", "cart velocity", "pole angle", "pole angular velocity"]
    assert len(noise) == 1 and all(_num(noise[0][n]) > 0 for n in names)  # above zero: errors include the noise
    assert [r["cell"] for r in cells] == ["length=3"]
    assert 0.5 < _num(cells[0]["smoke.fitted.pt"]) <= 1.0  # a pole three times longer is seen by a 1-epoch model


def test_shift_invariance(runs):
    t = _table(runs, "shift_invariance", ["offset", "snippets", "flagged", "alarms"], rows=2)
    # the smoke model trains on CartPole logs, so it reads the cart position relative to the
    # context: moving every position by 0.5 m leaves its errors, flags and alarms as they were
    assert all(r["read relative"] == "cart position" for r in t)
    assert abs(_num(t[0]["flagged"]) - _num(t[1]["flagged"])) <= 1.0
    assert _num(t[0]["alarms"]) == _num(t[1]["alarms"])


def test_commands_in_tables_name_the_scratch_folder_not_the_machine_s(monkeypatch):
    sys.path.insert(0, str(REPO))
    from benchmarks.common import command_line

    monkeypatch.setenv("WORK", "/scratch/run1/")
    monkeypatch.setattr(sys, "argv", ["x", "--work", "/scratch/run1/exp", "--results=/scratch/run1/a b", "/other/log.mcap",
                                      "0.005=/scratch/run1/m.pt", "/scratch/run1", "Cart σ=0.01=/scratch/run1/c"])
    shown = command_line("m")
    assert shown == ('python -m m --work $WORK/exp "--results=$WORK/a b" /other/log.mcap '
                     '0.005=$WORK/m.pt $WORK "Cart σ=0.01=$WORK/c"')
    # the shell gives back the arguments it was given
    out = subprocess.run(["bash", "-c", 'printf "%s\\n" ' + shown.removeprefix("python -m m ")], capture_output=True,
                         text=True, env={"WORK": "/scratch/run1"}, check=True).stdout.splitlines()
    assert out == sys.argv[1:]
    monkeypatch.delenv("WORK")
    assert command_line("m").startswith("python -m m --work /scratch/run1/exp '--results=/scratch/run1/a b' /other/log.mcap")


def test_ensembles(runs):
    t = _table(runs, "ensembles", ["model", "snippet-end AUROC", "OOD F1"], rows=3)
    assert [r["model"] for r in t] == ["seed0.pt", "seed1.pt", "ensemble of 2"]
    assert all(0.0 <= _num(r["snippet-end AUROC"]) <= 1.0 and 0.0 <= _num(r["OOD F1"]) <= 1.0 for r in t)


def test_an_ensemble_score_is_the_geometric_mean_of_its_models():
    sys.path.insert(0, str(REPO))
    from benchmarks.experiments.ensembles import ensemble_scores

    a, b = [1.0, 4.0, 0.5], [4.0, 1.0, 0.5]
    assert ensemble_scores([a, b]).tolist() == pytest.approx([2.0, 2.0, 0.5])
    assert ensemble_scores([a]).tolist() == pytest.approx(a)


def test_ceiling_smoke(tmp_path):
    """The known-physics reference detectors on a tiny recorded CartPole set (their own run: the
    shared fixture would start every script)."""
    out = tmp_path / "ceiling.md"
    proc, _ = _run(["benchmarks.experiments.ceiling", "--smoke", "--out", str(out)])
    assert proc.returncode == 0, proc.stderr[-3000:]
    check, auc, effect, sweep = _tables(out.read_text())
    # the step function is the logs' physics: the nominal one-step residual is two noise draws, σ√2 each
    std = next(r for r in check if "residual std" in r[""])
    assert all(abs(_num(std[c]) / (0.005 * math.sqrt(2)) - 1) < 0.1 for c in ("x", "ẋ", "θ", "θ̇"))
    assert len(auc) == 5 and all(0.0 <= _num(r[c]) <= 1.0 for r in auc for c in r if c != "detector")
    ekf = next(r for r in auc if r["detector"].startswith("EKF LR"))
    assert _num(ekf["masspole=2 clean"]) > 0.9  # the true physics sees a doubled pole mass in every window
    assert [r["change"] for r in effect] == [r["change"] for r in sweep] == ["masspole=2", "gravity=1.25"]
    assert list(sweep[0]) == ["change", "8 obs", "16 obs", "32 obs"]
    assert "Command: `python -m benchmarks.experiments.ceiling --smoke --out" in out.read_text()


def test_ceiling_names_the_command_that_records_a_missing_log(tmp_path):
    proc, _ = _run(["benchmarks.experiments.ceiling", "--work", str(tmp_path), "--changes", "length=1.2"])
    assert proc.returncode == 1
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("error: ")
    assert f"--work {tmp_path} --noise 0.005 --perturb length=1.2 --methods onestep" in proc.stderr


def test_whitened_forecast_smoke(tmp_path):
    """The four scores of a toy model on a toy change, each an AUROC in [0, 1], and the forecast
    mask hides every step after the context."""
    from benchmarks.experiments.whitened_forecast import forecast_mask

    assert forecast_mask(8, 3).tolist() == [False] * 3 + [True] * 5
    out = tmp_path / "whiten.md"
    proc, _ = _run(["benchmarks.experiments.whitened_forecast", "--smoke", "--out", str(out)])
    assert proc.returncode == 0, proc.stderr[-3000:]
    (table,) = _tables(out.read_text())
    assert len(table) == 1 and table[0]["change"] == "length=2" and len(table[0]) == 6
    for col in list(table[0])[2:]:
        assert all(0.0 <= float(x) <= 1.0 for x in table[0][col].split(" / "))


def _seed_cell(f1: float, detected: float, fa_h: float) -> dict:
    return {"level": 0.1, "perturbation": "rotation=90",
            "ours": {"intervals": {"ood": {"f1": f1}, "step_auroc": 0.9}, "intervals_cal": {"ood": {"f1": f1 - 0.1}}},
            "events": {"intervals": {"cusum": {"detected_share": detected, "delay_steps_median": 8.0}}},
            "nominal_hour": {"ours": {"events": {"intervals": {"cusum": {"false_alarms_per_hour": fa_h}}}}}}


def test_experiments_seeds_reports_each_seed_and_the_spread(tmp_path):
    from benchmarks.experiments.experiments_seeds import main

    for i, (f1, det, fa) in enumerate([(0.90, 1.0, 0.0), (0.94, 0.96, 2.0)]):
        cells = {"p=0.1 rotation=90": _seed_cell(f1, det, fa)}
        if i == 0:  # a cell only one seed ran is left out
            cells["p=0.2 rotation=90"] = dict(_seed_cell(0.5, 1.0, 0.0), level=0.2)
        (tmp_path / f"s{i}").mkdir()
        (tmp_path / f"s{i}" / "gridworld.json").write_text(json.dumps({"cells": cells}))
    out = tmp_path / "seeds.md"
    assert main(["--env", "gridworld", f"seed 0={tmp_path / 's0'}", f"seed 1={tmp_path / 's1'}", "--out", str(out)]) == 0
    (table,) = _tables(out.read_text())
    assert [r["cell"] for r in table] == ["p=0.1 rotation=90"]
    row = table[0]
    assert row["OOD F1 intervals: seed 0 / seed 1"] == "0.900 / 0.940"
    assert row["OOD F1 intervals: mean ± std"] == "0.920 ± 0.020"
    assert row["OOD F1 intervals_cal: mean ± std"] == "0.820 ± 0.020"
    assert row["CUSUM detected: mean ± std"] == "0.98 ± 0.02"
    assert row["nominal hour: CUSUM false alarms / h: mean ± std"] == "1.00 ± 1.00"
    assert "Largest std over the cells: OOD F1 intervals 0.020" in out.read_text()
    with pytest.raises(SystemExit, match="not an experiment results file"):
        main(["--env", "cartpole", f"a={tmp_path / 's0'}", f"b={tmp_path / 's1'}"])


def test_alarm_pool_smoke(tmp_path):
    """One row per pooling of the detector scores, each a rule fitted on the calibration log and
    judged on the perturbed and nominal logs of the toy cell."""
    from benchmarks.experiments.alarm_pool import POOLS

    out = tmp_path / "pool.md"
    proc, _ = _run(["benchmarks.experiments.alarm_pool", "--smoke", "--out", str(out)])
    assert proc.returncode == 0, proc.stderr[-3000:]
    (rows,) = _tables(out.read_text())
    assert [r["pooling"] for r in rows] == list(POOLS)
    for r in rows:
        assert _num(r["h"]) > 0
        m = re.fullmatch(r"length=3: (\d+)/(\d+) · (\S+) · (\d+)", r["perturbed: detected / scorable · median delay (steps) · pre-onset alarms"])
        assert m and int(m.group(1)) <= int(m.group(2)) <= 3, r
        assert re.fullmatch(r"\d+ in \d+\.\d\d h", r["nominal hour: false alarms"])


def test_alarm_reference_smoke(tmp_path):
    """The fitted rule, then one rule per fixed reference quantile, with k rising with the quantile,
    each judged on the toy cell's perturbed log and its held-out nominal log."""
    out = tmp_path / "ref.md"
    proc, _ = _run(["benchmarks.experiments.alarm_reference", "--smoke", "--quantiles", "0.5", "0.9", "--out", str(out),
                    "--rules", "4:0.9", "2:0"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    (rows,) = _tables(out.read_text())
    assert [r["rule"] for r in rows] == ["fitted (design score 4, confidence 0.9)", "fitted (design score 2, confidence 0)",
                                         "k at q0.5", "k at q0.9"]
    assert _num(rows[2]["k"]) < _num(rows[3]["k"])
    for r in rows:
        assert _num(r["h"]) > 0 and int(r["calibration excursions"]) >= 0
        m = re.fullmatch(r"length=3: (\d+)/(\d+) · (\S+)", r["perturbed: detected / scorable · median delay (steps)"])
        assert m and int(m.group(1)) <= int(m.group(2)) <= 3, r
        m = re.fullmatch(r"nominal-hour: (\d+) in \d+\.\d\d h \(\d+\.\d/h; (\d+) at a range edge(: .+)?; "
                         r"largest excursion (\d+\.\d)\)", r["held-out nominal: false alarms"])
        assert m and int(m.group(2)) <= int(m.group(1)), r
        # a held-out log alarms exactly where its statistic climbs past h (both shown to 0.1)
        largest, h = float(m.group(4)), _num(r["h"])
        assert largest >= h if int(m.group(1)) else largest <= h, r
        assert _num(r["largest calibration excursion"]) >= 0
    base = re.search(r"^- smoke, nominal-hour: (\d+) of (\d+) episodes come to a range edge", out.read_text(), re.M)
    assert base and 0 <= int(base.group(1)) <= int(base.group(2)) > 0
    proc, _ = _run(["benchmarks.experiments.alarm_reference", "--smoke", "--held-out", "calib"])
    assert proc.returncode != 0 and "cannot both calibrate and judge" in proc.stderr
    proc, _ = _run(["benchmarks.experiments.alarm_reference", "--smoke", "--rules", "4"])
    assert proc.returncode != 0 and "DESIGN:CONFIDENCE" in proc.stderr


def test_range_edges_are_the_calibration_extremes_and_reach_back_before_the_evidence():
    from benchmarks.experiments.alarm_pool import _box_states
    from benchmarks.experiments.alarm_reference import EDGE_LEAD, _edge_text, edges_hit

    x = np.zeros((40, 2))
    x[:, 0] = np.linspace(-1.0, 1.0, 40)
    x[:, 1] = 0.5
    edges = (np.array([-1.0, 0.0]), np.array([1.0, 1.0]))
    assert edges_hit(x, 0, 3, edges) == [(0, "min")] and edges_hit(x, 36, 39, edges) == [(0, "max")]
    assert edges_hit(x, 10 + EDGE_LEAD, 20, edges) == []  # the middle of both ranges
    assert edges_hit(x, EDGE_LEAD, 20, edges) == [(0, "min")]  # the lead reaches the minimum at step 0
    assert edges_hit(None, 0, 3, edges) == [] and edges_hit(x, 0, 3, None) == []
    assert edges_hit(x, 0, 39, (np.array([-1.0, 0.5]), np.array([1.0, 0.5]))) == [(0, "min"), (0, "max"), (1, "min"), (1, "max")]
    from collections import Counter

    assert _edge_text(2, Counter({(0, "min"): 2, (1, "max"): 1}), ["position"]) == "2 at a range edge: position min 2, component 1 max 1"
    assert _edge_text(0, Counter(), ["position"]) == "0 at a range edge"
    from types import SimpleNamespace

    from benchmarks.experiments.alarm_reference import episodes_at_edges

    inside = np.full((40, 2), 0.5)
    eps = [SimpleNamespace(states=x), SimpleNamespace(states=inside), SimpleNamespace(states=None)]
    assert episodes_at_edges(eps, edges) == (1, Counter({(0, "min"): 1, (0, "max"): 1}))
    assert _box_states(np.arange(5)) is None and _box_states(np.ones((5, 2), dtype=np.float32)).shape == (5, 2)


def test_every_pooling_lies_between_the_masks_least_and_largest_score():
    from benchmarks.experiments.alarm_pool import POOLS

    s = np.random.default_rng(0).lognormal(size=(50, 10))
    for name, pool in POOLS.items():
        p = pool(s)
        assert p.shape == (50,) and np.all(p <= s.max(axis=1) + 1e-12) and np.all(p >= s.min(axis=1) - 1e-12), name
        np.testing.assert_allclose(pool(s[:, :1]), s[:, 0], err_msg=name)
    np.testing.assert_array_equal(POOLS["max (the fitted rule's)"](s), s.max(axis=1))
