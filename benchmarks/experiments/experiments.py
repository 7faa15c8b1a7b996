"""The thesis's three experiments at CPU scale: record, train, fit, evaluate (ours and the peers), tabulate.

One command runs one cell or a whole grid (run from the repository root)::

    python -m benchmarks.experiments.experiments --env mountaincar --noise 0.01 --perturb force=0.5
    python -m benchmarks.experiments.experiments --env gridworld --stochasticity 0.2
    python -m benchmarks.experiments.experiments --grid minimal        # every required cell, budget order
    python -m benchmarks.experiments.experiments --grid minimal --only cartpole
    python -m benchmarks.experiments.experiments --tables-only         # rebuild tables and figures
    python -m benchmarks.experiments.experiments --smoke --results "$WORK"   # one toy cell, end to end

For each group (env, noise level or slip p) it records seeded logs (train seed 0, val 1, perturbed
test 2, unperturbed test 3, alarm-rule calibration 5, and ``nominal-hour.mcap``, seed 7: over an
hour of unperturbed operation, where a false-alarm rate near 1 per hour is measurable) under
``--work`` (default ``oodd-exp`` in the temporary folder, never the repository), trains ONE model
and fits it once (all three threshold methods), then for each perturbation of the group records
the perturbed test set, scans it once and judges it with every threshold method
(:func:`oodd_logs.evaluation.evaluate.scan_for_evaluation`), and runs the two peers on the same logs:
the PEDM baseline (:mod:`benchmarks.experiments.pedm`) and the one-step least-squares baseline
(:mod:`benchmarks.experiments.onestep`, the floor ours must clear). Ours and each peer also judge
the group's nominal hour once, stored in every cell as ``nominal_hour``. Everything cached is
reused: a second run only evaluates what is missing, and only for the method that misses it
(``--redo`` re-evaluates ours, ``--redo-pedm`` / ``--redo-onestep`` a peer, ``--redo-nominal-hour``
every method's nominal hour, ``--retrain`` retrains).

Results go to ``docs/results/<env>.json`` (one entry per cell, updated atomically after each
cell) and from there to ``docs/results/<env>.md`` and ``docs/results/<env>.png``
(:mod:`~benchmarks.experiments.experiments_report`). Sizes, reductions and thesis values:
:mod:`~benchmarks.experiments.experiments_spec`. ``--smoke`` runs the smallest cell (grid world,
the ``tiny`` preset, a handful of episodes, PEDM for one epoch) into ``--results``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, replace
from typing import Any

import numpy as np

from benchmarks.common import REPO, command_line
from benchmarks.experiments.experiments_report import load_results, save_results, write_reports
from benchmarks.experiments.experiments_spec import ENVS, EnvSpec, cells_of_grid, level_label, thesis_value

DEFAULT_WORK = os.path.join(tempfile.gettempdir(), "oodd-exp")
DEFAULT_RESULTS = os.path.join(REPO, "docs", "results")

#: seeds of the logs of a group (docs/scenarios.md: different seeds share no episodes)
SEED_TRAIN, SEED_VAL, SEED_TEST_OOD, SEED_TEST_ID, SEED_CALIB, SEED_NOMINAL_HOUR = 0, 1, 2, 3, 5, 7
#: the group's long unperturbed log, judged for false alarms per hour only
NOMINAL_HOUR = "nominal-hour.mcap"

#: PEDM snippet rules reported (aggregate of a window's step scores, threshold rule): PEDM's
#: default, and the median, which benchmarks/results/pedm.md shows is robust to rare huge ID steps.
PEDM_RULES = (("mean", "quantile"), ("median", "quantile"))
#: the one-step peer's snippet rules: PEDM's two, so the peers compare rule by rule
ONESTEP_RULES = PEDM_RULES
#: the peers run beside ours (key in a cell -> name in the log) and their snippet rules
PEERS = {"pedm": "PEDM", "onestep": "one-step"}
PEER_RULES = {"pedm": PEDM_RULES, "onestep": ONESTEP_RULES}

_T0 = time.perf_counter()


def _shown(path: str, work: str) -> str:
    """A work-dir file as the result tables show it: relative to ``$WORK``, the folder the
    commands' ``--work`` names, so results name no machine's paths."""
    rel = os.path.relpath(path, os.path.dirname(os.path.abspath(work)))
    return path if rel.startswith("..") else f"$WORK/{rel}"


def log(msg: str) -> None:
    print(f"[{time.perf_counter() - _T0:7.1f}s] {msg}", file=sys.stderr, flush=True)


def _fmt_level(level: float) -> str:
    return f"{level:g}"


def group_dir(work: str, env: str, level: float) -> str:
    spec = ENVS[env]
    tag = "p" if spec.level_name == "stochasticity" else "noise"
    d = os.path.join(work, env, f"{tag}{_fmt_level(level)}")
    os.makedirs(d, exist_ok=True)
    return d


# --------------------------------------------------------------------------- data
def record(path: str, spec: EnvSpec, level: float, *, seed: int, episodes: int, perturb: str | None = None) -> str:
    """Record one seeded log unless it is cached (the recorder writes atomically, so a file that
    exists is complete)."""
    from oodd_logs.recorders.scenarios import record_scenario

    if os.path.exists(path):
        return path
    kw: dict[str, Any] = {}
    if spec.level_name == "noise":
        kw["noise"] = level
    else:
        kw["stochasticity"] = level
    t0 = time.perf_counter()
    s = record_scenario(
        spec.name, path, episodes=episodes, seed=seed, perturb=perturb, onset=spec.onset if perturb else None, **kw
    )
    log(f"recorded {path}: {s.episodes} episodes, {s.steps} steps ({time.perf_counter() - t0:.1f} s)")
    return path


def record_command(spec: EnvSpec, level: float, out: str, *, seed: int, episodes: int, perturb: str | None = None) -> str:
    """The ``oodd-logs record`` command that makes the same file."""
    opt = f"--noise {level:g}" if spec.level_name == "noise" else f"--stochasticity {level:g}"
    cmd = f"oodd-logs record {spec.name} -o {out} --episodes {episodes} --seed {seed} {opt}"
    if perturb:
        cmd += f" --perturb {perturb} --onset {spec.onset[0]}:{spec.onset[1]}"
    return cmd


# --------------------------------------------------------------------------- ours
def _overrides(items: Sequence[str] | None) -> dict[str, Any]:
    """``KEY=JSON`` command-line items as a dict of config fields."""
    out = {}
    for item in items or ():
        k, _, v = item.partition("=")
        out[k] = json.loads(v)
    return out


def train_and_fit(gdir: str, spec: EnvSpec, args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    """Train (cached) and fit (cached) the group's model; returns the fitted artifact's path and
    a summary of both stages."""
    from oodd_logs.detect.fitting import fit_from_files
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.train.loop import train_from_files

    train, val = os.path.join(gdir, "train.mcap"), os.path.join(gdir, "val.mcap")
    model, fitted = os.path.join(gdir, "model.pt"), os.path.join(gdir, "model.fitted.pt")
    info_path = os.path.join(gdir, "model.json")
    overrides = dict(spec.train_overrides)
    overrides["num_threads"] = args.threads
    overrides.update(_overrides(getattr(args, "train_override", None)))  # callers with their own Namespace have none
    if args.epochs is not None:
        overrides["epochs"] = args.epochs
    elif spec.train_budget is not None:
        overrides["epochs"] = budget_epochs(train, spec, overrides)
    if args.retrain or not os.path.exists(model):
        t0 = time.perf_counter()

        def progress(st: Any) -> None:
            log(f"  epoch {st.epoch}/{st.epochs}: train {st.train_loss:.4g}, val {st.val_loss:.4g}")

        art = train_from_files([train], [val], preset=spec.preset, overrides=overrides, progress=progress)
        art.save(model)
        log(f"trained {model} in {time.perf_counter() - t0:.1f} s")
        if os.path.exists(fitted):
            os.remove(fitted)
    fit_over = dict(spec.fit_overrides)
    fit_over["num_threads"] = args.threads
    fit_over.update(_overrides(getattr(args, "fit_override", None)))
    if getattr(args, "refit", False) and os.path.exists(fitted):
        os.remove(fitted)
    calib = os.path.join(gdir, "calib.mcap")
    calibrate = [calib] if spec.n_calib and os.path.exists(calib) else None
    if not os.path.exists(fitted):
        t0 = time.perf_counter()
        fr = fit_from_files(model, [val], fitted, overrides=fit_over, calibrate_files=calibrate)
        log(f"fitted {fitted} in {time.perf_counter() - t0:.1f} s; validation flag share "
            + ", ".join(f"{m} {v['combined']:.3f}" for m, v in fr.val_flag_share.items()))
    art = Artifact.load(fitted)
    inf = art.inference
    shares = (inf.val_flag_share if inf is not None else None) or {}
    info = {
        "preset": art.preset,
        "train_config": art.config.to_dict(),
        "train_overrides": overrides,
        "train_summary": art.summary,
        "fit_config": inf.fit_config if inf is not None else None,
        "fit_overrides": fit_over,
        "masks": inf.mask_strings if inf is not None else None,
        "val_flag_share": {m: v["combined"] for m, v in shares.items()},
        "val_flag_share_per_detector": {m: v["per_detector"] for m, v in shares.items()},
        "num_val_snippets": inf.num_val_snippets if inf is not None else None,
    }
    with open(info_path + ".tmp", "w") as f:
        json.dump(info, f, indent=1, default=str)
    os.replace(info_path + ".tmp", info_path)
    return fitted, info


def budget_epochs(train_file: str, spec: EnvSpec, overrides: dict[str, Any]) -> int:
    """The preset's epochs, cut so that epochs x training snippets stays within ``spec.train_budget``."""
    from oodd_logs.io.reader import read_log
    from oodd_logs.train.presets import get_preset

    cfg = get_preset(spec.preset).train_config(**overrides)
    delta = cfg.context_len + cfg.recon_len
    n = sum(max(0, (e.num_observations - delta) // cfg.stride + 1) for e in read_log(train_file).episodes)
    cap = getattr(cfg, "max_epoch_snippets", None)
    if cap:  # the preset draws at most this many snippets per epoch
        n = min(n, int(cap))
    epochs = max(3, min(cfg.epochs, int(spec.train_budget // max(n, 1))))
    log(f"{train_file}: {n} training snippets per epoch -> {epochs} epochs (budget {spec.train_budget})")
    return epochs


def _error_diagnostics(ood_scan: Any, id_scans: Sequence[Any], val_errors: np.ndarray | None) -> dict[str, Any]:
    """Why a cell scores as it does: per-mask error levels on ID vs OOD snippets.

    Returns per mask: the median validation error, the median error of the test's ID snippets and
    of its OOD snippets, and the AUROC of the raw error (OOD vs ID snippets; < 0.5 means the
    perturbation made the dynamics *easier* to reconstruct), plus the share of OOD snippets whose
    error is below the smallest validation error (only a low-side interval can flag those).
    """
    from oodd_logs.evaluation.metrics import ID, OOD, auroc, snippet_labels

    errs, labs = [], []
    for fs in [ood_scan, *id_scans]:
        for es in fs.episodes:
            if es.observation_perturbed is None or es.num_snippets == 0:
                continue
            labs.append(snippet_labels(es.observation_perturbed, es.snippet_start, fs.snippet_len, fs.context_len,
                                       es.first_step))
            errs.append(es.errors)
    if not errs:
        return {}
    e = np.concatenate(errs)  # (S, M)
    lab = np.concatenate(labs)
    is_id, is_ood = lab == ID, lab == OOD
    out: dict[str, Any] = {"per_mask": []}
    for m in range(e.shape[1]):
        row: dict[str, Any] = {
            "id_median": float(np.median(e[is_id, m])) if is_id.any() else None,
            "ood_median": float(np.median(e[is_ood, m])) if is_ood.any() else None,
            "error_auroc": _nan_none(auroc(e[is_id | is_ood, m], is_ood[is_id | is_ood])),
        }
        if val_errors is not None:
            row["val_median"] = float(np.median(val_errors[:, m]))
            row["ood_below_val_min"] = float((e[is_ood, m] < val_errors[:, m].min()).mean()) if is_ood.any() else None
            row["id_above_val_max"] = float((e[is_id, m] > val_errors[:, m].max()).mean()) if is_id.any() else None
        out["per_mask"].append(row)
    return out


def _nan_none(x: float) -> float | None:
    return None if isinstance(x, float) and math.isnan(x) else x


CALIBRATED = "intervals_cal"


def calibrated_detectors(art: Any) -> tuple[list[Any], dict[str, Any]]:
    """Interval detectors whose COMBINED validation false-alarm rate matches the fit's rate:
    what ``oodd-logs fit --false-alarm-rate r`` fits, with r = the preset's per-detector rate.

    The fit's ``detection_err_rate`` r is a per-detector share, but a snippet is OOD if any of
    the M detectors flags it, so the scan flags more than r of ID snippets. This rule, fixed
    before any test result was seen and using validation data only, picks the largest rate in
    ``fitting.CALIBRATION_RATES`` whose held-out combined flag share (first half of the
    validation snippets fits, second half is judged; :func:`oodd_logs.detect.fitting.rate_sweep`) is at
    most r, then refits every mask's detector at that rate on all validation errors.
    """
    from oodd_logs.detect.detectors import IntervalDetector
    from oodd_logs.detect.fitting import calibrate_rate

    inf = art.inference
    errs = inf.val_errors.astype(np.float64)  # (S, M)
    fc = inf.fit_config
    target = float(fc["detection_err_rate"])
    kw = {"min_dist": fc["min_error_dist"], "min_dist_mode": fc["min_error_dist_mode"]}
    rate, sweep = calibrate_rate(errs, target, **kw)
    dets = [IntervalDetector(rate=rate, **kw).fit(errs[:, m]) for m in range(errs.shape[1])]
    return dets, {"rate": rate, "target": target, "sweep": sweep}


def evaluate_ours(fitted: str, ood_file: str, id_scans: dict[str, list[Any]], spec: EnvSpec, args: argparse.Namespace,
                  calibrated: list[Any] | None = None) -> dict[str, Any]:
    """Every threshold method's report for one cell; the model runs once over the perturbed file.

    ``calibrated``: detectors from :func:`calibrated_detectors`, judged as one more method.
    """
    from oodd_logs.evaluation.evaluate import evaluate_events, rejudge, scan_for_evaluation
    from oodd_logs.evaluation.metrics import evaluate_scans
    from oodd_logs.model.artifact import Artifact

    art = Artifact.load(fitted)
    t0 = time.perf_counter()
    ood = scan_for_evaluation([ood_file], art, stride=spec.scan_stride, batch_size=args.batch_size)
    if calibrated is not None:
        ood[CALIBRATED] = [rejudge(ood["intervals"][0], CALIBRATED, calibrated, rule="any-detector")]
    seconds = time.perf_counter() - t0
    ours, fa = {}, {}
    for m, (ood_scan,) in ood.items():
        comp = [ood_scan, *id_scans[m]] if spec.pool_id_in_snippet_metrics else [ood_scan]
        ours[m] = evaluate_scans(comp).to_dict(episodes=False)
        clean = evaluate_scans([ood_scan, *id_scans[m]])  # every unperturbed episode, for the false-alarm rates
        fa[m] = {
            "episodes": clean.num_unperturbed_episodes,
            "episode_rate": _nan_none(clean.episode_false_alarm_rate),
            "snippet_rate": _nan_none(clean.snippet_false_alarm_rate),
        }
    val_errors = None
    if art.inference is not None and art.inference.val_errors is not None:
        val_errors = art.inference.val_errors.astype(np.float64)
    first = next(iter(ood))
    diag = _error_diagnostics(ood[first][0], id_scans[first], val_errors)
    # alarms a person reads: every rule the model has (its fitted CUSUM rule, the thesis's any-detector)
    pooled = {m: [scan, *id_scans[m]] for m, (scan,) in ood.items() if m != CALIBRATED}
    events = {m: {rule: rep.to_dict() for rule, rep in by_rule.items()}
              for m, by_rule in evaluate_events(pooled, art, stride=spec.scan_stride).items()}
    return {"ours": ours, "false_alarms": fa, "events": events, "diagnostics": diag, "scan_seconds": seconds}


# --------------------------------------------------------------------------- the nominal hour
def nominal_hour_ours(fitted: str, path: str, spec: EnvSpec, args: argparse.Namespace) -> dict[str, Any]:
    """Our model's alarms on the group's nominal hour: per threshold method, each alarm rule's
    event report (false alarms, nominal hours, episodes alarmed), scanned at the cells' stride."""
    from oodd_logs.evaluation.evaluate import evaluate_events, scan_for_evaluation
    from oodd_logs.model.artifact import Artifact

    art = Artifact.load(fitted)
    t0 = time.perf_counter()
    scans = scan_for_evaluation([path], art, stride=spec.scan_stride, batch_size=args.batch_size)
    events = {m: {rule: rep.to_dict() for rule, rep in by_rule.items()}
              for m, by_rule in evaluate_events(scans, art, stride=spec.scan_stride).items()}
    return {"events": events, "seconds": round(time.perf_counter() - t0, 1)}


def nominal_hour_peer(model: Any, val_eps: Any, path: str, rules: Sequence[tuple[str, str]]) -> dict[str, Any]:
    """A fitted peer's thesis-rule alarms on the group's nominal hour, per snippet rule, with the
    threshold each rule has in the cells (refitted on the validation episodes)."""
    from benchmarks.experiments.peers import peer_events
    from oodd_logs.io.reader import read_log

    t0 = time.perf_counter()
    eps = read_log(path).episodes
    cfg = model.config
    out: dict[str, Any] = {}
    try:
        for agg, thr in rules:
            model.config = replace(cfg, snippet_aggregate=agg, threshold=thr)
            model.fit_threshold(val_eps)
            out[f"{agg}/{thr}"] = {"threshold": float(model.threshold_), "events": peer_events(model, eps).to_dict()}
    finally:
        model.config = cfg
    return {"rules": out, "seconds": round(time.perf_counter() - t0, 1)}


def _per_hour(ev: dict[str, Any]) -> str:
    r = ev.get("false_alarms_per_hour")
    return "n/a per hour" if r is None else f"{r:.2f} per hour"


def _log_nominal_hour(name: str, events: dict[str, Any]) -> None:
    log(f"  nominal hour, {name}: " + ", ".join(
        f"{rule} {ev['false_alarms']} false alarm(s) in {ev['nominal_hours']:.2f} h "
        f"({_per_hour(ev)}, {ev['nominal_episodes_alarmed']}/{ev['num_nominal_episodes']} episodes alarmed)"
        for rule, ev in events.items()))


# --------------------------------------------------------------------------- PEDM
def fit_pedm(gdir: str, spec: EnvSpec, snippet_len: int, context_len: int, args: argparse.Namespace) -> tuple[Any, Any, dict]:
    """Fit the PEDM baseline on the group's training log (not cached: it has no file format)."""
    import torch

    from benchmarks.experiments.pedm import PEDM, PEDMConfig
    from oodd_logs.io.reader import read_log

    torch.set_num_threads(args.threads)
    train, val = read_log(os.path.join(gdir, "train.mcap")), read_log(os.path.join(gdir, "val.mcap"))
    train_eps = train.episodes[: spec.pedm_train_episodes] if spec.pedm_train_episodes else train.episodes
    overrides = dict(spec.pedm)
    if args.pedm_epochs is not None:
        overrides["epochs"] = args.pedm_epochs
    cfg = PEDMConfig(snippet_len=snippet_len, context_len=context_len, **overrides)
    t0 = time.perf_counter()
    model = PEDM(cfg).fit(train_eps, val.episodes, observation_space=train.header.observation_space,
                          action_space=train.header.action_space)
    seconds = time.perf_counter() - t0
    log(f"PEDM fitted on {len(train_eps)} episodes in {seconds:.1f} s ({model.epochs_run_} epochs)")
    info = {"config": asdict(cfg), "fit_seconds": round(seconds, 1), "epochs_run": model.epochs_run_,
            "train_episodes": len(train_eps)}
    return model, val.episodes, info


def evaluate_peer_cell(model: Any, val_eps: Any, ood_file: str, id_file: str, spec: EnvSpec, info: dict,
                       rules: Sequence[tuple[str, str]]) -> dict[str, Any]:
    """A fitted peer's results on one cell: per snippet rule its threshold, snippet metrics, false
    alarms and thesis-rule events, and its native per-step AUROC (judged as ours is: the same
    test episodes, the unperturbed ones pooled where the experiment pools them)."""
    from benchmarks.experiments.peers import evaluate_peer, peer_events
    from oodd_logs.io.reader import read_log

    ood_eps = read_log(ood_file).episodes
    id_eps = read_log(id_file).episodes
    comp = ood_eps + id_eps if spec.pool_id_in_snippet_metrics else ood_eps
    cfg = model.config
    out: dict[str, Any] = {}
    native = None
    for agg, thr in rules:
        model.config = replace(cfg, snippet_aggregate=agg, threshold=thr)
        model.fit_threshold(val_eps)
        report, nat = evaluate_peer(model, comp)
        clean, _ = evaluate_peer(model, ood_eps + id_eps)
        native = _nan_none(nat)
        out[f"{agg}/{thr}"] = {
            "threshold": float(model.threshold_),
            "metrics": report.to_dict(episodes=False),
            "false_alarms": {
                "episodes": clean.num_unperturbed_episodes,
                "episode_rate": _nan_none(clean.episode_false_alarm_rate),
                "snippet_rate": _nan_none(clean.snippet_false_alarm_rate),
            },
            "events": peer_events(model, ood_eps + id_eps).to_dict(),
        }
    model.config = cfg
    return {**info, "native_step_auroc": native, "rules": out}


# --------------------------------------------------------------------------- one-step
def fit_onestep(gdir: str, snippet_len: int, context_len: int) -> tuple[Any, Any, dict]:
    """Fit the one-step least-squares peer (``poly`` features) on the group's whole training log,
    its residual scales and threshold on the validation log (not cached: it fits in seconds)."""
    from benchmarks.experiments.onestep import OneStep, OneStepConfig
    from oodd_logs.io.reader import read_log

    train, val = read_log(os.path.join(gdir, "train.mcap")), read_log(os.path.join(gdir, "val.mcap"))
    cfg = OneStepConfig(snippet_len=snippet_len, context_len=context_len)
    t0 = time.perf_counter()
    model = OneStep(cfg).fit(train.episodes, val.episodes, observation_space=train.header.observation_space,
                             action_space=train.header.action_space)
    seconds = time.perf_counter() - t0
    log(f"one-step ({cfg.features}) fitted on {len(train.episodes)} episodes in {seconds:.1f} s "
        f"({model.num_features_} features)")
    info = {"config": asdict(cfg), "fit_seconds": round(seconds, 1), "train_episodes": len(train.episodes),
            "num_features": model.num_features_, "train_transitions": model.num_train_transitions_}
    return model, val.episodes, info


# --------------------------------------------------------------------------- driver
def run_group(env: str, level: float, perts: Sequence[str], args: argparse.Namespace) -> None:
    """One model: record, train, fit, then every requested perturbation cell (ours and each peer,
    each only where its results are missing or asked for again)."""
    from oodd_logs.errors import ConfigError
    from oodd_logs.evaluation.evaluate import rejudge, scan_for_evaluation

    spec = ENVS[env]
    gdir = group_dir(args.work, env, level)
    results = load_results(args.results, env)
    key = lambda p: f"{level_label(env, level)} {p}"  # noqa: E731
    refit = getattr(args, "refit", False)
    redo_ours = args.redo or refit or args.retrain
    stored = lambda p, what: bool(results["cells"].get(key(p), {}).get(what))  # noqa: E731
    # what each cell needs, method by method: a cell missing only a peer runs that peer only
    need = {p: {"ours": redo_ours or not stored(p, "ours"),
                "pedm": not args.no_pedm and (args.redo_pedm or not stored(p, "pedm")),
                "onestep": not getattr(args, "no_onestep", False)
                           and (getattr(args, "redo_onestep", False) or not stored(p, "onestep"))}
            for p in perts}
    # the group's nominal hour, method by method: judged again with the method it belongs to
    redo_nominal = getattr(args, "redo_nominal_hour", False)
    skip = {"ours": False, "pedm": args.no_pedm, "onestep": getattr(args, "no_onestep", False)}
    for p in perts if spec.n_nominal_hour else ():
        have = results["cells"].get(key(p), {}).get("nominal_hour") or {}
        for m in ("ours", "pedm", "onestep"):
            need[p][f"nominal_{m}"] = not skip[m] and (need[p][m] or redo_nominal or not have.get(m))
    todo = [p for p in perts if any(need[p].values())]
    if not todo:
        log(f"{env} {level_label(env, level)}: all {len(perts)} cell(s) done (use --redo to re-evaluate)")
        return
    log(f"== {env} {level_label(env, level)}: cells {', '.join(todo)} (work dir {gdir})")
    files = {
        "train": (SEED_TRAIN, spec.n_train, None),
        "val": (SEED_VAL, spec.n_val, None),
        "test-id": (SEED_TEST_ID, spec.n_test_id, None),
    }
    if spec.n_calib:
        files["calib"] = (SEED_CALIB, spec.n_calib, None)
    if spec.n_nominal_hour:
        files[NOMINAL_HOUR.removesuffix(".mcap")] = (SEED_NOMINAL_HOUR, spec.n_nominal_hour, None)
    for name, (seed, n, _p) in files.items():
        record(os.path.join(gdir, f"{name}.mcap"), spec, level, seed=seed, episodes=n)
    from oodd_logs.model.artifact import Artifact

    id_file = os.path.join(gdir, "test-id.mcap")
    run_ours = any(need[p]["ours"] for p in todo)
    # the peers judge the snippets ours judges: Δ and C of the model stored with the cells, so a
    # run of the peers alone needs no model (and never trains one)
    windows = None if run_ours else _stored_windows([results["cells"][key(p)] for p in todo])
    fitted = os.path.join(gdir, "model.fitted.pt")
    if windows is None:
        t0 = time.perf_counter()
        fitted, model_info = train_and_fit(gdir, spec, args)
        model_info["seconds_train_and_fit_this_run"] = round(time.perf_counter() - t0, 1)
        art = Artifact.load(fitted)
        windows = (art.snippet_len, art.context_len)
    elif any(need[p].get("nominal_ours") for p in todo) and not os.path.exists(fitted):
        # the stored cells' model is gone: a new one would not be the model they report
        raise ConfigError(f"{fitted}: the fitted model of the stored cells is missing; run with --redo "
                          "to train, fit and evaluate it again")
    if run_ours:
        id_scans = scan_for_evaluation([id_file], art, stride=spec.scan_stride, batch_size=args.batch_size)
        cal_dets, cal_info = calibrated_detectors(art)
        model_info["calibration"] = cal_info
        log(f"validation calibration: per-detector rate {cal_info['rate']} (combined held-out target {cal_info['target']})")
        id_scans[CALIBRATED] = [rejudge(id_scans["intervals"][0], CALIBRATED, cal_dets, rule="any-detector")]
    # the peers, each fitted once and only when a cell or the nominal hour needs it
    fitted_peers: dict[str, tuple[Any, Any, dict]] = {}

    def peer(name: str) -> tuple[Any, Any, dict]:
        if name not in fitted_peers:
            fitted_peers[name] = fit_pedm(gdir, spec, *windows, args) if name == "pedm" else fit_onestep(gdir, *windows)
        return fitted_peers[name]

    nominal: dict[str, Any] = {}  # method -> the group's nominal-hour results, judged once per run
    for pert in todo:
        ood_file = record(os.path.join(gdir, f"test-{pert}.mcap"), spec, level, seed=SEED_TEST_OOD,
                          episodes=spec.n_test_ood, perturb=pert)
        cell = dict(results["cells"].get(key(pert), {}))
        if need[pert]["ours"]:
            _evaluate_ours_cell(cell, env, level, pert, spec, fitted, ood_file, id_file, id_scans, cal_dets,
                                model_info, args)
        for name in PEERS:
            if need[pert][name]:
                model, val_eps, info = peer(name)
                cell[name] = evaluate_peer_cell(model, val_eps, ood_file, id_file, spec, info, PEER_RULES[name])
        if any(need[pert].get(f"nominal_{m}") for m in ("ours", *PEERS)):
            nominal_path = os.path.join(gdir, NOMINAL_HOUR)
            if need[pert]["nominal_ours"] and "ours" not in nominal:
                nominal["ours"] = nominal_hour_ours(fitted, nominal_path, spec, args)
                _log_nominal_hour("ours (intervals)", nominal["ours"]["events"]["intervals"])
            for name in PEERS:
                if need[pert][f"nominal_{name}"] and name not in nominal:
                    model, val_eps, _ = peer(name)
                    nominal[name] = nominal_hour_peer(model, val_eps, nominal_path, PEER_RULES[name])
                    _log_nominal_hour(PEERS[name], {k: v["events"] for k, v in nominal[name]["rules"].items()})
            nh = dict(cell.get("nominal_hour") or {})
            nh.update({"file": _shown(nominal_path, args.work), "episodes": spec.n_nominal_hour, "seed": SEED_NOMINAL_HOUR,
                       "stride": spec.scan_stride})
            nh.update({m: nominal[m] for m in ("ours", *PEERS) if need[pert][f"nominal_{m}"]})
            cell["nominal_hour"] = nh
            cell.setdefault("commands", {})["nominal_hour"] = _nominal_hour_command(spec, level)
        for name, label in PEERS.items():
            if cell.get(name):
                r = cell[name]["rules"]
                log(f"  {label} " + ", ".join(f"{k} F1 {v['metrics']['ood']['f1']}" for k, v in r.items())
                    + f", native step AUROC {cell[name]['native_step_auroc']}")
        cell["updated"] = time.strftime("%Y-%m-%d %H:%M:%S")
        results["cells"][key(pert)] = cell
        results["machine"] = f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, torch threads {args.threads}"
        results.setdefault("commands", [])
        cmd = command_line("benchmarks.experiments.experiments")
        if cmd not in results["commands"]:
            results["commands"].append(cmd)
        save_results(args.results, env, results)
        write_reports(args.results, [env])


def _nominal_hour_command(spec: EnvSpec, level: float) -> str:
    return record_command(spec, level, NOMINAL_HOUR, seed=SEED_NOMINAL_HOUR, episodes=spec.n_nominal_hour)


def _stored_windows(cells: Sequence[dict[str, Any]]) -> tuple[int, int] | None:
    """``(Δ, C)`` of the model whose results the stored cells hold (from its training config), or
    None when a cell lacks it or the cells disagree."""
    found = set()
    for c in cells:
        tc = (c.get("model") or {}).get("train_config") or {}
        if "context_len" not in tc or "recon_len" not in tc:
            return None
        found.add((int(tc["context_len"]) + int(tc["recon_len"]), int(tc["context_len"])))
    return found.pop() if len(found) == 1 else None


def _evaluate_ours_cell(cell: dict[str, Any], env: str, level: float, pert: str, spec: EnvSpec, fitted: str,
                        ood_file: str, id_file: str, id_scans: dict[str, list[Any]], cal_dets: list[Any],
                        model_info: dict[str, Any], args: argparse.Namespace) -> None:
    """Evaluate our model on one cell and write its results, set-up and commands into ``cell``."""
    t0 = time.perf_counter()
    ours = evaluate_ours(fitted, ood_file, id_scans, spec, args, cal_dets)
    cell.update({
        "env": env,
        "level_name": spec.level_name,
        "level": level,
        "perturbation": pert,
        "test": {
            "ood_file": _shown(ood_file, args.work), "id_file": _shown(id_file, args.work), "n_test_ood": spec.n_test_ood, "n_test_id": spec.n_test_id,
            "onset": list(spec.onset), "stride": spec.scan_stride,
            "id_episodes_in_snippet_metrics": spec.pool_id_in_snippet_metrics,
        },
        "commands": {
            "train": record_command(spec, level, "train.mcap", seed=SEED_TRAIN, episodes=spec.n_train),
            "val": record_command(spec, level, "val.mcap", seed=SEED_VAL, episodes=spec.n_val),
            "test_id": record_command(spec, level, "test-id.mcap", seed=SEED_TEST_ID, episodes=spec.n_test_id),
            **({"calib": record_command(spec, level, "calib.mcap", seed=SEED_CALIB, episodes=spec.n_calib)}
               if spec.n_calib else {}),
            **({"nominal_hour": _nominal_hour_command(spec, level)} if spec.n_nominal_hour else {}),
            "test_ood": record_command(spec, level, f"test-{pert}.mcap", seed=SEED_TEST_OOD,
                                       episodes=spec.n_test_ood, perturb=pert),
        },
        "thesis": {k: asdict(v) for k, v in thesis_value(env, level, pert).items()},
        "model": model_info,
        **ours,
    })
    log(f"{env} {level_label(env, level)} {pert}: ours "
        + ", ".join(f"{m} F1 {r['ood']['f1'] if r['ood']['f1'] is not None else float('nan'):.3f}"
                    for m, r in ours["ours"].items())
        + f" ({time.perf_counter() - t0:.1f} s)")


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", choices=sorted(ENVS), help="run cells of one experiment")
    p.add_argument("--noise", type=float, nargs="+", help="noise level(s) σ (classic control)")
    p.add_argument("--stochasticity", type=float, nargs="+", help="slip p (grid world)")
    p.add_argument("--perturb", nargs="+", help="perturbation(s), e.g. force=0.5 (default: the required ones)")
    p.add_argument("--grid", choices=["minimal", "full"], help="run a named grid of cells")
    p.add_argument("--only", nargs="+", choices=sorted(ENVS), help="with --grid: only these experiments")
    p.add_argument("--work", default=DEFAULT_WORK, help="cache of logs and models (default %(default)s)")
    p.add_argument("--results", default=DEFAULT_RESULTS, help="where tables and figures go (default docs/results)")
    p.add_argument("--epochs", type=int, help="training epochs (default: the preset's)")
    p.add_argument("--train-override", action="append", metavar="KEY=JSON",
                   help="a TrainConfig field over the preset and the experiment's overrides, e.g. n_blocks=6 (repeatable)")
    p.add_argument("--fit-override", action="append", metavar="KEY=JSON",
                   help="a FitConfig field over the experiment's fit overrides, e.g. forecast_detector=true (repeatable)")
    p.add_argument("--pedm-epochs", type=int, help="PEDM epochs (default: experiments_spec)")
    p.add_argument("--no-pedm", action="store_true", help="skip the PEDM baseline")
    p.add_argument("--no-onestep", action="store_true", help="skip the one-step least-squares baseline")
    p.add_argument("--threads", type=int, default=2, help="torch threads (the machine is shared)")
    p.add_argument("--batch-size", type=int, default=512, help="snippets per forward pass when scanning")
    p.add_argument("--redo", action="store_true", help="re-evaluate our method on cells already in the results")
    p.add_argument("--redo-pedm", action="store_true", help="refit and re-evaluate PEDM on cells already in the results")
    p.add_argument("--redo-onestep", action="store_true",
                   help="refit and re-evaluate the one-step baseline on cells already in the results")
    p.add_argument("--redo-nominal-hour", action="store_true",
                   help="judge the nominal hour again (ours and each peer run) on cells already in the results")
    p.add_argument("--retrain", action="store_true", help="retrain and refit the models of the cells run")
    p.add_argument("--refit", action="store_true", help="refit the models of the cells run (masks, detectors, alarm rule)")
    p.add_argument("--tables-only", action="store_true", help="only rebuild tables and figures from the results")
    p.add_argument("--smoke", action="store_true",
                   help="one grid-world cell at toy size (tiny preset, a handful of episodes) into --results")
    args = p.parse_args(argv)
    if args.smoke:
        if os.path.abspath(args.results) == os.path.abspath(DEFAULT_RESULTS):
            p.error("--smoke needs --results DIR (it never writes docs/results)")
        if args.work == DEFAULT_WORK:
            args.work = os.path.join(args.results, "work")
        args.env, args.stochasticity, args.threads = "gridworld", [0.1], 1
    if not args.tables_only and not args.grid and not args.env:
        p.error("give --grid, --env, --tables-only or --smoke")
    return args


def smoke_spec(spec: EnvSpec) -> EnvSpec:
    """``spec`` at toy size: the ``tiny`` preset for one epoch, a few episodes (a nominal "hour" of
    five), PEDM for one epoch."""
    return replace(spec, n_train=6, n_val=4, n_test_ood=3, n_test_id=3, n_calib=3, n_nominal_hour=5, preset="tiny",
                   train_budget=None,
                   train_overrides={"epochs": 1}, fit_overrides={}, pedm_train_episodes=6,
                   pedm={"epochs": 1, "ensemble_size": 2, "hidden": 16, "layers": 1, "particles": 4})


def main(argv: Sequence[str] | None = None) -> int:
    from oodd_logs.errors import OoddError

    args = parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    if args.smoke:
        ENVS["gridworld"] = smoke_spec(ENVS["gridworld"])
    os.makedirs(args.work, exist_ok=True)
    os.makedirs(args.results, exist_ok=True)
    if args.tables_only:
        write_reports(args.results, sorted(ENVS))
        return 0
    if args.grid:
        cells = cells_of_grid(args.grid, set(args.only) if args.only else None)
    else:
        spec = ENVS[args.env]
        levels = (args.stochasticity if spec.level_name == "stochasticity" else args.noise) or list(spec.minimal)
        perts = args.perturb or list(spec.minimal_perturbations)
        cells = [(args.env, float(lv), pt) for lv in levels for pt in perts]
    groups: dict[tuple[str, float], list[str]] = {}
    for env, lv, pt in cells:
        groups.setdefault((env, lv), []).append(pt)
    try:
        for (env, lv), perts in groups.items():
            run_group(env, lv, perts, args)
    except OoddError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    log("done")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
