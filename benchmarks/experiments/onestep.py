"""One-step baseline peer: least squares of the state change on a fixed feature map of (state, action).

The simplest dynamics model that can see a changed physical parameter: ordinary least squares
(with a small ridge term) of the standardised change ``Δobs = obs[t+1] - obs[t]`` on features of
``(obs[t], action[t])``, fitted on nominal training episodes. A step's score is its squared
residual, component by component, in units of that component's validation residual std, summed,
so each component weighs by its own noise. It follows the contract of
:mod:`benchmarks.experiments.pedm` (fit on episode lists, step and snippet scores, a validation
quantile threshold, the project's :class:`~oodd_logs.evaluation.metrics.EvalReport`).

Feature maps (``features``):

* ``poly`` (default, any space): for a Box observation ``s`` the base ``b = [s, sin s, cos s, s²]``,
  the features ``1, b`` and every product ``b_i b_j`` (``i <= j``; left out when ``b`` has more
  than 48 columns), and each of them times each action column. Discrete actions enter as
  indicators of every value but the first (the constant covers the first), Box actions as they
  are. This closed set holds CartPole's physics: ``u``, ``u cos θ``, ``sin θ``, ``θ̇² sin θ``,
  ``u cos² θ``. A discrete observation enters as its one-hot cells ``c``: ``1, c``, and ``c``
  times each action column.
* ``linear``: ``1, s, u`` (the same encodings), for linear systems.
* ``cartpole10``: the ten hand-picked CartPole terms ``1, x, ẋ, θ, θ̇, u, u cos θ, sin θ,
  θ̇² sin θ, u cos² θ`` with ``u = 2a - 1``; a reference for what ``poly`` should reach, not a
  default.

The fit solves the ridge normal equations on standardised features, accumulated in chunks (the
design matrix is never held at once); there is nothing random, so the same episodes give the
same model.

Library use::

    model = OneStep(OneStepConfig(snippet_len=32, context_len=5)).fit(train, val, observation_space=obs, action_space=act)
    report, native_auroc = evaluate_onestep(model, test)

Commands::

    python -m benchmarks.experiments.onestep --train train.mcap --val val.mcap --test test.mcap
    python -m benchmarks.experiments.onestep family --work DIR --out benchmarks/results/cartpole_family.md

``--smoke`` records a tiny CartPole set on the spot and compares the feature maps on it;
``family`` records, fits and evaluates the CartPole family of mild and strong parameter changes
against PEDM and a bundled oodd-logs model (logs and per-cell results cached in ``--work``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from benchmarks.common import emit
from benchmarks.experiments.peers import AGGREGATES, StepScorePeer, evaluate_peer, one_hot
from oodd_logs.errors import ConfigError
from oodd_logs.evaluation.metrics import EvalReport
from oodd_logs.io.reader import Episode
from oodd_logs.io.spaces import BOX, SpaceSpec

__all__ = ["OneStepConfig", "OneStep", "FEATURE_MAPS", "evaluate_onestep", "main"]

FEATURE_MAPS = ("poly", "linear", "cartpole10")
_MAX_PAIR_BASE = 48  # products of the base are left out above this many base columns
_REL_CONSTANT = 1e-9  # a feature whose std is below this share of its mean is a constant
_MIN_RESID_STD = 1e-3  # standardised-Δ units; keeps a component that never varied from dividing by ~0
_CHUNK = 8192


@dataclass(frozen=True)
class OneStepConfig:
    """Settings of the one-step baseline.

    Attributes:
        features: the feature map, one of :data:`FEATURE_MAPS`.
        ridge: ridge term on the standardised features' normal equations (per transition, so
            its weight against the data does not depend on how many transitions there are).
        use_actions: feed the action (off for logs without actions).
        snippet_len: Δ of the snippets the snippet score is taken over (match the artifact compared).
        context_len: C: the snippet's first C steps are context, not scored.
        snippet_aggregate: ``"mean"``, ``"median"`` or ``"max"`` of a window's step scores.
        threshold: ``"quantile"``, ``"mean_std"`` or ``"max"`` of validation snippet scores.
        threshold_q: the quantile for ``"quantile"``.
        threshold_k: ``k`` for ``"mean_std"`` (``μ + kσ``).
    """

    features: str = "poly"
    ridge: float = 1e-6
    use_actions: bool = True
    snippet_len: int = 32
    context_len: int = 5
    snippet_aggregate: str = "mean"
    threshold: str = "quantile"
    threshold_q: float = 0.99
    threshold_k: float = 3.0

    def __post_init__(self) -> None:
        if self.features not in FEATURE_MAPS:
            raise ConfigError(f"one-step features {self.features!r}: expected one of {', '.join(FEATURE_MAPS)}")
        if not (self.ridge >= 0 and math.isfinite(self.ridge)):
            raise ConfigError(f"one-step ridge {self.ridge} must be a finite number >= 0")
        if not 0 <= self.context_len < self.snippet_len:
            raise ConfigError(
                f"one-step snippet: need 0 <= context_len < snippet_len, got C={self.context_len}, Δ={self.snippet_len}"
            )
        if self.snippet_aggregate not in AGGREGATES:
            raise ConfigError(f"one-step snippet_aggregate {self.snippet_aggregate!r}: expected mean, median or max")
        if self.threshold not in ("quantile", "mean_std", "max"):
            raise ConfigError(f"one-step threshold {self.threshold!r}: expected quantile, mean_std or max")
        if not 0.0 < self.threshold_q <= 1.0:
            raise ConfigError(f"one-step threshold_q {self.threshold_q} must be in (0, 1]")


# --------------------------------------------------------------------------- encodings
def _pairs(b: np.ndarray) -> np.ndarray:
    """Every product ``b_i b_j``, ``i <= j``: ``(n, k) -> (n, k (k + 1) / 2)``."""
    i, j = np.triu_indices(b.shape[1])
    return b[:, i] * b[:, j]


def _features(kind: str, s: np.ndarray, u: np.ndarray, obs_box: bool) -> np.ndarray:
    """The feature map ``kind`` of states ``s (n, d)`` (Box values or one-hot cells) and action columns ``u (n, k)``.

    The constant column is included; standardisation leaves it out of the ridge.
    """
    n = len(s)
    one = np.ones((n, 1))
    if kind == "linear":
        return np.concatenate([one, s, u], axis=1)
    if kind == "cartpole10":
        if not obs_box or s.shape[1] != 4 or u.shape[1] != 1:
            raise ConfigError("one-step features cartpole10 need CartPole's 4-component state and Discrete(2) action")
        x, xd, th, thd = s.T
        f = 2.0 * u[:, 0] - 1.0  # the push's sign
        cols = [np.ones(n), x, xd, th, thd, f, f * np.cos(th), np.sin(th), thd**2 * np.sin(th), f * np.cos(th) ** 2]
        return np.stack(cols, axis=1)
    # poly
    if obs_box:
        b = np.concatenate([s, np.sin(s), np.cos(s), s**2], axis=1)
        core = [one, b] + ([_pairs(b)] if b.shape[1] <= _MAX_PAIR_BASE else [])
    else:
        core = [one, s]
    base = np.concatenate(core, axis=1)
    if u.shape[1] == 0:
        return base
    return np.concatenate([base] + [base * u[:, k : k + 1] for k in range(u.shape[1])], axis=1)


# --------------------------------------------------------------------------- estimator
class OneStep(StepScorePeer):
    """Least-squares one-step dynamics model used as an OOD detector, sklearn-style.

    Learned state after :meth:`fit`: ``coef_`` (standardised features -> standardised Δ),
    ``intercept_``, ``feat_mean_``/``feat_std_`` (feature standardisation; constant columns get
    std 0 and are left out), ``delta_mean_``/``delta_std_`` (Δ standardisation), ``resid_std_``
    (each component's validation residual std), ``threshold_`` (on the snippet score).
    """

    def __init__(self, config: OneStepConfig | None = None):
        self.config = config or OneStepConfig()
        self.coef_: np.ndarray | None = None
        self.threshold_: float | None = None

    # ------------------------------------------------------------- encoding
    def _state(self, obs: np.ndarray) -> np.ndarray:
        if self.obs_space_.kind == BOX:
            return obs.astype(np.float64)
        return one_hot(obs, self.obs_space_, "one-step")

    def _encode(self, ep: Episode) -> tuple[np.ndarray, np.ndarray]:
        """One episode's transitions: raw features ``(n, F)`` and Δ targets ``(n, D)``."""
        n = ep.num_steps
        obs = np.asarray(ep.observations).reshape(n + 1, -1)
        state = self._state(obs)
        if self.use_actions_:
            if ep.actions is None:
                raise ConfigError(
                    f"episode {ep.episode_id} has no actions, but the one-step model was fitted with actions"
                )
            act = np.asarray(ep.actions).reshape(n, -1)
            u = (
                act.astype(np.float64)
                if self.act_space_.kind == BOX
                else one_hot(act, self.act_space_, "one-step", drop_first=True)
            )
        else:
            u = np.zeros((n, 0))
        x = _features(self.config.features, state[:-1], u, self.obs_space_.kind == BOX)
        return x, state[1:] - state[:-1]

    def _batches(self, episodes: Sequence[Episode]):
        """Encoded transitions of ``episodes`` in chunks of about ``_CHUNK`` rows."""
        xs, ds, rows = [], [], 0
        for ep in episodes:
            if ep.num_steps == 0:
                continue
            x, d = self._encode(ep)
            xs.append(x)
            ds.append(d)
            rows += len(x)
            if rows >= _CHUNK:
                yield np.concatenate(xs), np.concatenate(ds)
                xs, ds, rows = [], [], 0
        if xs:
            yield np.concatenate(xs), np.concatenate(ds)

    # ------------------------------------------------------------- fit
    def fit(
        self,
        train: Sequence[Episode],
        val: Sequence[Episode],
        *,
        observation_space: SpaceSpec,
        action_space: SpaceSpec | None = None,
    ) -> OneStep:
        """Fit the least-squares model on ``train``; set residual scales and the threshold on ``val``.

        Args:
            train: training episodes (ID dynamics).
            val: validation episodes (ID dynamics), for the residual scales and the threshold.
            observation_space: the logs' observation space (Box, Discrete or MultiDiscrete).
            action_space: the logs' action space, or None when the logs record no actions.

        Returns:
            self.
        """
        cfg = self.config
        self.obs_space_ = observation_space
        self.act_space_ = action_space
        self.use_actions_ = bool(cfg.use_actions and action_space is not None)
        # Moments of the features and targets about the first chunk's means (float64, chunked;
        # the shift keeps a nearly constant feature such as cos θ from cancelling in E[x²] - E[x]²).
        n, cx, cd = 0, None, None
        for x, d in self._batches(train):
            if cx is None:
                cx, cd = x.mean(axis=0), d.mean(axis=0)
                sx, sxx = np.zeros(x.shape[1]), np.zeros((x.shape[1], x.shape[1]))
                sd, sdd, sxd = np.zeros(d.shape[1]), np.zeros(d.shape[1]), np.zeros((x.shape[1], d.shape[1]))
            x, d = x - cx, d - cd
            n += len(x)
            sx += x.sum(axis=0)
            sd += d.sum(axis=0)
            sxx += x.T @ x
            sdd += (d * d).sum(axis=0)
            sxd += x.T @ d
        if n == 0:
            raise ConfigError("one-step: no transitions in the training episodes")
        mx, md = sx / n, sd / n  # means of the shifted values
        cov_xx = sxx / n - np.outer(mx, mx)
        cov_xd = sxd / n - np.outer(mx, md)
        var_d = np.maximum(sdd / n - md**2, 0.0)
        mx, md = mx + cx, md + cd
        fstd = np.sqrt(np.maximum(np.diag(cov_xx), 0.0))
        keep = fstd > _REL_CONSTANT * np.abs(mx)  # constant columns (the 1, a never-seen cell) carry nothing
        keep &= fstd > 0
        self.feat_mean_, self.feat_std_ = mx, np.where(keep, fstd, 0.0)
        self.delta_mean_ = md
        dstd = np.sqrt(var_d)
        self.delta_std_ = np.where(dstd > 0, dstd, 1.0)  # a component that never changed stays unscaled
        k = int(keep.sum())
        coef = np.zeros((len(mx), len(md)))
        if k:
            fs = fstd[keep]
            corr = cov_xx[np.ix_(keep, keep)] / np.outer(fs, fs)  # standardised features' Gram / n
            rhs = cov_xd[keep] / fs[:, None] / self.delta_std_[None, :]
            coef[keep] = np.linalg.lstsq(corr + cfg.ridge * np.eye(k), rhs, rcond=None)[0]
        self.coef_ = coef
        self.num_features_ = k
        self.num_train_transitions_ = n
        # Residual scales on validation, in standardised-Δ units.
        res = [self._residuals(x, d) for x, d in self._batches(val)]
        if not res:
            raise ConfigError("one-step: no transitions in the validation episodes")
        r = np.concatenate(res)
        self.resid_std_ = np.maximum(r.std(axis=0), _MIN_RESID_STD)
        self.train_resid_std_ = np.sqrt(
            np.mean(np.concatenate([self._residuals(x, d) ** 2 for x, d in self._batches(train)]), axis=0)
        )
        return self.fit_threshold(val)

    def _residuals(self, x: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Standardised Δ minus its prediction: ``(n, D)``."""
        assert self.coef_ is not None
        xs = np.divide(x - self.feat_mean_, self.feat_std_, out=np.zeros_like(x), where=self.feat_std_ > 0)
        target = (delta - self.delta_mean_) / self.delta_std_
        return target - xs @ self.coef_

    def fit_threshold(self, val: Sequence[Episode]) -> OneStep:
        """Set ``threshold_`` from validation snippet scores under the current config's snippet rule."""
        cfg = self.config
        val_scores = np.concatenate([self.snippet_scores(e) for e in val]) if val else np.zeros(0)
        if val_scores.size == 0:
            raise ConfigError(
                f"one-step: no validation episode has {cfg.snippet_len} observations; cannot set a threshold"
            )
        if cfg.threshold == "quantile":
            self.threshold_ = float(np.quantile(val_scores, cfg.threshold_q))
        elif cfg.threshold == "mean_std":
            self.threshold_ = float(val_scores.mean() + cfg.threshold_k * val_scores.std())
        else:
            self.threshold_ = float(val_scores.max())
        return self

    # ------------------------------------------------------------- scores
    def step_scores(self, episode: Episode) -> np.ndarray:
        """Each transition's score: ``sum_i (residual_i / validation residual std_i)²``.

        Score ``t`` judges transition ``t -> t+1`` (observation ``t + 1``).

        Returns:
            ``(n,)`` float64, higher = more OOD.
        """
        if self.coef_ is None:
            raise RuntimeError("OneStep used before fit()")
        if episode.num_steps == 0:
            return np.zeros(0)
        r = self._residuals(*self._encode(episode)) / self.resid_std_
        return (r * r).sum(axis=1)

    def _check_fitted(self) -> None:
        if self.coef_ is None or self.threshold_ is None:
            raise RuntimeError("OneStep used before fit()")


#: the metrics report of a fitted one-step model on labelled episodes, and its per-transition AUROC
evaluate_onestep = evaluate_peer


# --------------------------------------------------------------------------- the CartPole family
#: seeds of the logs (the experiments' seeds: train 0, val 1, perturbed test 2, nominal test 3)
SEED_TRAIN, SEED_VAL, SEED_TEST_OOD, SEED_TEST_ID = 0, 1, 2, 3
FAMILY_PERTURBATIONS = (
    "length=1.2", "length=0.7", "masspole=2", "masspole=5", "masscart=1.5", "masscart=0.6",
    "force_mag=0.8", "force_mag=1.25", "gravity=1.25",
)  # fmt: skip
FAMILY_NOISE = (0.001, 0.005)
FAMILY_ONSET = (150, 250)
FAMILY_SIZES = {"train": 200, "val": 50, "test_ood": 50, "test_id": 50}
DEFAULT_MODEL = os.path.join(os.path.dirname(__file__), "..", "..", "samples", "cartpole.oodd.pt")
METHODS = ("onestep", "pedm", "oodd")
DEFAULT_WORK = os.path.join(tempfile.gettempdir(), "oodd-onestep-family")
PEDM_EPOCHS = 50  # PEDMConfig.epochs, without importing torch to parse the options


def _log(msg: str) -> None:
    print(f"[onestep {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _record_command(
    out: str, *, seed: int, episodes: int, noise: float, perturb: str | None, max_steps: int | None
) -> str:
    cmd = f"oodd-logs record cartpole -o {out} --episodes {episodes} --seed {seed} --noise {noise:g}"
    if perturb:
        cmd += f" --perturb {perturb} --onset {FAMILY_ONSET[0]}:{FAMILY_ONSET[1]}"
    if max_steps:
        cmd += f" --max-steps {max_steps}"
    return cmd


def _record(path: str, *, seed: int, episodes: int, noise: float, perturb: str | None, max_steps: int | None) -> str:
    """Record one seeded CartPole log unless it is already there (the recorder writes atomically)."""
    from oodd_logs.recorders.scenarios import record_scenario

    if not os.path.exists(path):
        record_scenario(
            "cartpole", path, episodes=episodes, seed=seed, noise=noise, perturb=perturb,
            onset=FAMILY_ONSET if perturb else None, max_steps=max_steps,
        )  # fmt: skip
    return path


def _cached(path: str, compute: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """The JSON result at ``path``, computing and writing it (atomically) when missing, with its ``seconds``."""
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    t0 = time.perf_counter()
    doc = compute()
    doc["seconds"] = time.perf_counter() - t0  # the fit included, for the cell that made it
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(tmp, path)
    return doc


def _metrics(report: EvalReport, native: float | None) -> dict[str, Any]:
    return {
        "native_step_auroc": None if native is None or math.isnan(native) else float(native),
        "step_auroc": None if math.isnan(report.step_auroc) else float(report.step_auroc),
        "ood_f1": None if report.ood.f1 is None or math.isnan(report.ood.f1) else float(report.ood.f1),
        "detected": [report.num_detected, report.num_perturbed_episodes],
        "delay_median": None if report.delay_median is None or math.isnan(report.delay_median) else report.delay_median,
        "snippet_false_alarm_rate": report.snippet_false_alarm_rate,
    }


def _family(argv: Sequence[str]) -> int:
    from oodd_logs.errors import OoddError

    p = argparse.ArgumentParser(
        prog="python -m benchmarks.experiments.onestep family",
        description="Record, fit and evaluate the CartPole family of mild and strong parameter changes.",
    )
    p.add_argument(
        "--work", default=DEFAULT_WORK, help="folder for the logs and per-cell results (reused when present)"
    )
    p.add_argument("--out", help="write the markdown table here")
    p.add_argument("--noise", type=float, nargs="+", default=list(FAMILY_NOISE))
    p.add_argument("--perturb", nargs="+", default=list(FAMILY_PERTURBATIONS))
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument(
        "--features",
        nargs="+",
        choices=FEATURE_MAPS,
        default=list(FEATURE_MAPS),
        help="one-step feature maps to evaluate (the first is the headline)",
    )
    p.add_argument("--pedm-noise", type=float, nargs="*", default=[0.001], help="noise levels PEDM runs on")
    p.add_argument("--pedm-epochs", type=int, default=PEDM_EPOCHS, help="PEDM's most epochs")
    p.add_argument(
        "--pedm-train-episodes",
        type=int,
        default=0,
        help="PEDM trains on the first this many training episodes (0: all)",
    )
    p.add_argument(
        "--oodd-noise", type=float, nargs="*", default=[0.001], help="noise levels the bundled model runs on"
    )
    p.add_argument(
        "--model", nargs="+", default=[os.path.normpath(DEFAULT_MODEL)], metavar="[SIGMA=]PATH",
        help="oodd-logs artifact to evaluate: PATH for every --oodd-noise level, SIGMA=PATH for one",
    )
    p.add_argument(
        "--seed-models", nargs="*", default=[], metavar="SIGMA=PATH",
        help="more artifacts of the same recipe with other training seeds, for the mean ± std table of that σ",
    )
    p.add_argument("--stride", type=int, default=8, help="snippet stride of the oodd-logs scan")
    p.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the env's 500)")
    p.add_argument(
        "--episodes",
        type=int,
        nargs=4,
        metavar=("TRAIN", "VAL", "OOD", "ID"),
        default=[FAMILY_SIZES[k] for k in ("train", "val", "test_ood", "test_id")],
    )
    p.add_argument("--threads", type=int, default=1, help="torch threads (PEDM and the oodd-logs scan)")
    args = p.parse_args(argv)
    n_train, n_val, n_ood, n_id = args.episodes
    snippet_len, context_len = 32, 5
    t_all = time.perf_counter()
    rows: list[dict[str, Any]] = []
    commands: list[str] = []
    timings: dict[str, float] = {}
    seed_rows: dict[float, list[list[dict[str, Any]]]] = {}
    try:
        models, seeds = _family_models(args)
        arts = {noise: _load(path) for noise, path in models.items()}
        if arts:
            first = next(iter(arts.values()))
            snippet_len, context_len = int(first.snippet_len), int(first.context_len)
        for noise in args.noise:
            group = _Group(args, noise, snippet_len, context_len, timings)
            commands += group.record()
            rows += [group.cell(pt, arts.get(noise)) for pt in args.perturb]
            if noise in seeds and noise in arts:
                runs = [[r["oodd"] for r in rows if r["noise"] == noise]]
                for path in seeds[noise]:
                    art = _load(path)
                    runs.append([group.oodd(pt, art) for pt in args.perturb])
                seed_rows[noise] = runs
    except OoddError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    timings["total"] = time.perf_counter() - t_all
    text = _family_markdown(rows, commands, args, snippet_len, context_len, timings, models, seeds, seed_rows)
    emit(text, args.out)
    return 0


def _family_models(args: argparse.Namespace) -> tuple[dict[float, str], dict[float, list[str]]]:
    """The oodd-logs artifact of each σ it runs on, and each σ's extra seed artifacts."""
    from benchmarks.common import labelled

    if "oodd" not in args.methods:
        return {}, {}
    default, per = None, {}
    for item in args.model:
        label, path = labelled(item)
        if label:
            per[float(label)] = path
        else:
            default = path
    models = {n: per.get(n, default) for n in args.oodd_noise if per.get(n, default)}
    seeds: dict[float, list[str]] = {}
    for item in args.seed_models:
        label, path = labelled(item)
        if not label:
            raise SystemExit(f"--seed-models takes SIGMA=PATH, got {item!r}")
        seeds.setdefault(float(label), []).append(path)
    return models, seeds


def _load(path: str) -> Any:
    from oodd_logs.model.artifact import Artifact

    return Artifact.load(path)


class _Group:
    """The cells of one noise level: its logs, the models fitted once on its nominal logs, each cell's results."""

    def __init__(
        self, args: argparse.Namespace, noise: float, snippet_len: int, context_len: int, timings: dict[str, float]
    ):
        self.args, self.noise, self.timings = args, noise, timings
        self.snippet_len, self.context_len = snippet_len, context_len
        self.gdir = os.path.join(args.work, f"noise{noise:g}")
        self.models: dict[str, Any] = {}

    def record(self) -> list[str]:
        """Record the group's logs that are missing; the equivalent ``oodd-logs record`` commands."""
        from oodd_logs.io.reader import read_log

        n_train, n_val, n_ood, n_id = self.args.episodes
        os.makedirs(os.path.join(self.gdir, "results"), exist_ok=True)
        rec = {"max_steps": self.args.max_steps, "noise": self.noise}
        files = {
            "train": (SEED_TRAIN, n_train, None),
            "val": (SEED_VAL, n_val, None),
            "test-id": (SEED_TEST_ID, n_id, None),
        }
        files.update({f"test-{pt}": (SEED_TEST_OOD, n_ood, pt) for pt in self.args.perturb})
        t0 = time.perf_counter()
        commands = []
        for name, (seed, n, pt) in files.items():
            _record(os.path.join(self.gdir, f"{name}.mcap"), seed=seed, episodes=n, perturb=pt, **rec)
            out = os.path.join(f"noise{self.noise:g}", f"{name}.mcap")
            commands.append(_record_command(out, seed=seed, episodes=n, perturb=pt, **rec))
        self.timings[f"record σ={self.noise:g}"] = time.perf_counter() - t0
        self.train = read_log(os.path.join(self.gdir, "train.mcap"))
        self.val = read_log(os.path.join(self.gdir, "val.mcap"))
        self.id_eps = list(read_log(os.path.join(self.gdir, "test-id.mcap")).episodes)
        self.spaces = {
            "observation_space": self.train.header.observation_space,
            "action_space": self.train.header.action_space,
        }
        return commands

    def _fitted(self, key: str, make: Callable[[], Any]) -> Any:
        if key not in self.models:
            _log(f"σ={self.noise:g}: fitting {key}")
            self.models[key] = make()
        return self.models[key]

    def _onestep(self, feat: str, tests: list[Episode]) -> dict[str, Any]:
        cfg = OneStepConfig(features=feat, snippet_len=self.snippet_len, context_len=self.context_len)
        m = self._fitted(
            f"onestep-{feat}", lambda: OneStep(cfg).fit(self.train.episodes, self.val.episodes, **self.spaces)
        )
        return _metrics(*evaluate_onestep(m, tests))

    def _pedm(self, tests: list[Episode]) -> dict[str, Any]:
        import torch

        from benchmarks.experiments.pedm import PEDM, PEDMConfig, evaluate_pedm

        torch.set_num_threads(self.args.threads)
        cfg = PEDMConfig(snippet_len=self.snippet_len, context_len=self.context_len, epochs=self.args.pedm_epochs)
        eps = self.train.episodes[: self.args.pedm_train_episodes or None]
        m = self._fitted("pedm", lambda: PEDM(cfg).fit(eps, self.val.episodes, **self.spaces))
        out = _metrics(*evaluate_pedm(m, tests))
        out["epochs_run"] = m.epochs_run_
        return out

    def _oodd(self, test_file: str, art: Any) -> dict[str, Any]:
        import torch

        from oodd_logs.evaluation.evaluate import evaluate_files

        torch.set_num_threads(self.args.threads)
        files = [test_file, os.path.join(self.gdir, "test-id.mcap")]
        rep = evaluate_files(files, art, methods=["intervals"], stride=self.args.stride, device="cpu")["intervals"]
        return _metrics(rep, None)

    def oodd(self, pt: str, art: Any) -> dict[str, Any]:
        """oodd-logs' result on one perturbation, cached by the artifact's hash (another artifact
        never reads this one's results)."""
        res = os.path.join(self.gdir, "results")
        test_file = os.path.join(self.gdir, f"test-{pt}.mcap")
        return _cached(
            os.path.join(res, f"oodd-{art.sha256()[:12]}-s{self.args.stride}_{pt}.json"), lambda: self._oodd(test_file, art)
        )

    def cell(self, pt: str, art: Any) -> dict[str, Any]:
        """One perturbation's results for every method that runs at this noise level (cached in ``--work``)."""
        from oodd_logs.io.reader import read_log

        args, res = self.args, os.path.join(self.gdir, "results")
        test_file = os.path.join(self.gdir, f"test-{pt}.mcap")
        loaded: list[list[Episode]] = []

        def tests() -> list[Episode]:
            if not loaded:
                loaded.append(list(read_log(test_file).episodes) + self.id_eps)
            return loaded[0]

        row: dict[str, Any] = {"noise": self.noise, "perturb": pt}
        if "onestep" in args.methods:
            for feat in args.features:
                row[f"onestep-{feat}"] = _cached(
                    os.path.join(res, f"onestep-{feat}_{pt}.json"), lambda f=feat: self._onestep(f, tests())
                )
        if "pedm" in args.methods and self.noise in args.pedm_noise:
            tag = f"e{args.pedm_epochs}-n{args.pedm_train_episodes}"
            row["pedm"] = _cached(os.path.join(res, f"pedm-{tag}_{pt}.json"), lambda: self._pedm(tests()))
        if "oodd" in args.methods and self.noise in args.oodd_noise and art is not None:
            row["oodd"] = self.oodd(pt, art)
        _log(
            f"σ={self.noise:g} {pt}: "
            + ", ".join(
                f"{k} {_f(v['native_step_auroc'] or v['step_auroc'])}/{_f(v['ood_f1'])}"
                for k, v in row.items()
                if isinstance(v, dict)
            )
        )
        return row


def _f(x: Any) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def _seed_table(noise: float, runs: list[list[dict[str, Any]]], perturbations: Sequence[str]) -> list[str]:
    """Mean ± std (population) over training seeds of oodd-logs' snippet-end AUROC and OOD F1."""
    import statistics as st

    n = len(runs)
    names = " / ".join(str(i) for i in range(n))
    lines = [
        f"## {n} training seeds (σ = {noise:g})",
        "",
        f"The model above (seed 0) and {n - 1} more of the same recipe with other training seeds "
        "(`--seed-models`), each fitted the same way; oodd-logs snippet-end AUROC and OOD F1, mean ± std over "
        f"the {n} (population std).",
        "",
        f"| perturbation | AUROC seed {names} | AUROC mean ± std | F1 seed {names} | F1 mean ± std |",
        "|---|---|---:|---|---:|",
    ]
    for i, pt in enumerate(perturbations):
        a = [r[i]["step_auroc"] for r in runs]
        f = [r[i]["ood_f1"] or 0.0 for r in runs]
        lines.append(
            f"| {pt} | {' / '.join(f'{x:.2f}' for x in a)} | {st.mean(a):.2f} ± {st.pstdev(a):.2f} | "
            f"{' / '.join(f'{x:.2f}' for x in f)} | {st.mean(f):.2f} ± {st.pstdev(f):.2f} |"
        )
    return lines


def _family_markdown(rows, commands, args, snippet_len, context_len, timings, models=None, seeds=None,
                     seed_rows=None) -> str:
    from benchmarks.common import command_line, load_avg, machine

    feats = list(args.features) if "onestep" in args.methods else []
    cols: list[tuple[str, str, str]] = []  # (header, result key, metric key)
    if feats:
        cols += [
            (f"one-step ({feats[0]}) step AUROC", f"onestep-{feats[0]}", "native_step_auroc"),
            ("snippet-end AUROC", f"onestep-{feats[0]}", "step_auroc"),
            ("OOD F1", f"onestep-{feats[0]}", "ood_f1"),
        ]
    if "pedm" in args.methods and args.pedm_noise:
        cols += [
            ("PEDM step AUROC", "pedm", "native_step_auroc"),
            ("snippet-end AUROC", "pedm", "step_auroc"),
            ("OOD F1", "pedm", "ood_f1"),
        ]
    if "oodd" in args.methods and args.oodd_noise:
        cols += [("oodd-logs snippet-end AUROC", "oodd", "step_auroc"), ("OOD F1", "oodd", "ood_f1")]
    maps = [(f"{f}: step AUROC", f"onestep-{f}", "native_step_auroc") for f in feats]
    maps += [(f"{f}: OOD F1", f"onestep-{f}", "ood_f1") for f in feats]

    def table(columns: list[tuple[str, str, str]]) -> list[str]:
        lines = [
            "| σ | perturbation | " + " | ".join(c[0] for c in columns) + " |",
            "|---|---|" + "---:|" * len(columns),
        ]
        for r in rows:
            cells = [_f(r[k][m]) if k in r else "–" for _h, k, m in columns]
            lines.append(f"| {r['noise']:g} | {r['perturb']} | " + " | ".join(cells) + " |")
        return lines

    lines = table(cols)
    if len(feats) > 1:
        lines += [
            "",
            "Feature maps of the one-step baseline (step AUROC and OOD F1 as above; see the module docstring):",
            "",
            *table(maps),
        ]
    spent: dict[str, float] = {}
    untimed: set[str] = set()
    for r in rows:
        for k, v in r.items():
            if isinstance(v, dict):
                key = f"{k} σ={r['noise']:g}"
                if "seconds" in v:
                    spent[key] = spent.get(key, 0.0) + v["seconds"]
                else:
                    untimed.add(key)
    n_train, n_val, n_ood, n_id = args.episodes
    steps = args.max_steps or 500
    out = [
        "# CartPole family: mild and strong parameter changes, one-step baseline, PEDM, oodd-logs",
        "",
        f"Per cell: train {n_train} / val {n_val} nominal episodes, test {n_ood} perturbed + {n_id} nominal, "
        f"{steps}-step episodes, onset drawn in {FAMILY_ONSET[0]}-{FAMILY_ONSET[1]}; the train, val and nominal "
        "test logs are recorded once per σ and shared by its cells, and each method is fitted once per σ. "
        f"Snippets Δ={snippet_len}, C={context_len} (the bundled model's).",
        "",
        "- **step AUROC**: each transition's score against its `perturbed` label (the baselines' own per-step score).",
        "- **snippet-end AUROC**: the project's per-step AUROC (`EvalReport.step_auroc`: a step's score is the "
        "largest score of the snippets ending there), the only per-step AUROC oodd-logs has.",
        "- **OOD F1**: the snippet F1 of `EvalReport` (threshold: the 0.99 quantile of validation snippet scores for "
        "the baselines, the artifact's fitted `intervals` detectors for oodd-logs).",
        f"- one-step: `OneStepConfig` defaults (ridge {OneStepConfig.ridge:g}, mean of the window's step scores); "
        f"PEDM: `PEDMConfig` defaults (5 x 3x200, K=20, patience 8), at most {args.pedm_epochs} epochs on "
        f"{args.pedm_train_episodes or n_train} of the {n_train} training episodes, on the σ in "
        f"{', '.join(f'{x:g}' for x in args.pedm_noise) or 'none'}; oodd-logs: "
        + ("; ".join(f"`{os.path.basename(p)}` on σ = {n:g}" for n, p in (models or {}).items()) or "not run")
        + f" (each trained and fitted on that σ's train and val logs: `oodd-logs train noiseS/train.mcap --val "
        "noiseS/val.mcap -o M.pt --num-threads 1 [--seed K]`, `oodd-logs fit M.pt noiseS/val.mcap --false-alarm-rate "
        f"0.05`; the bundled model's fit also calibrated its alarm rule, which these metrics do not use), "
        f"`intervals` method, scan stride {args.stride}.",
        "",
        *lines,
        "",
        *[line for n, runs in (seed_rows or {}).items() for line in [*_seed_table(n, runs, args.perturb), ""]],
        "Logs (in `--work`, the same bytes again for the same command):",
        "",
        "```",
        *dict.fromkeys(commands),
        "```",
        "",
        "Compute (s, fits included, summed over a σ's cells, when the result was made): "
        + ", ".join(f"{k} {v:.0f}" for k, v in spent.items())
        + (f" (untimed, made before results recorded their time: {', '.join(sorted(untimed))})" if untimed else "")
        + ". This run (s): "
        + ", ".join(f"{k} {v:.0f}" for k, v in timings.items())
        + f"; {load_avg()}.",
        "",
        f"Machine: {machine()}.",
        f"Command: `{command_line('benchmarks.experiments.onestep')}`",
        "",
    ]
    return "\n".join(out)


# --------------------------------------------------------------------------- single fit / smoke
def _smoke_logs(folder: str) -> tuple[str, str, list[str]]:
    """A tiny recorded CartPole set: 8 train, 3 val, 3 perturbed (masspole x5) + 2 nominal test episodes."""
    rec = {"noise": 0.001, "max_steps": 300}
    train = _record(os.path.join(folder, "train.mcap"), seed=SEED_TRAIN, episodes=8, perturb=None, **rec)
    val = _record(os.path.join(folder, "val.mcap"), seed=SEED_VAL, episodes=3, perturb=None, **rec)
    ood = _record(os.path.join(folder, "ood.mcap"), seed=SEED_TEST_OOD, episodes=3, perturb="masspole=5", **rec)
    nom = _record(os.path.join(folder, "id.mcap"), seed=SEED_TEST_ID, episodes=2, perturb=None, **rec)
    return train, val, [ood, nom]


def main(argv: Sequence[str] | None = None) -> int:
    """Fit the one-step baseline on a training log and evaluate it on labelled test logs (or ``family``)."""
    from oodd_logs.errors import OoddError
    from oodd_logs.io.reader import read_log

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["family"]:
        return _family(argv[1:])
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--train", help="training log (ID episodes)")
    p.add_argument("--val", help="validation log (ID episodes)")
    p.add_argument("--test", nargs="+", help="labelled test log(s)")
    p.add_argument("--features", nargs="+", choices=FEATURE_MAPS, default=[OneStepConfig.features])
    p.add_argument("--ridge", type=float, default=OneStepConfig.ridge)
    p.add_argument("--snippet-len", type=int, default=OneStepConfig.snippet_len)
    p.add_argument("--context-len", type=int, default=OneStepConfig.context_len)
    p.add_argument("--aggregate", choices=sorted(AGGREGATES), default=OneStepConfig.snippet_aggregate)
    p.add_argument("--threshold-q", type=float, default=OneStepConfig.threshold_q)
    p.add_argument("--no-actions", action="store_true", help="do not feed actions to the model")
    p.add_argument("--out", help="write the markdown table to this file")
    p.add_argument(
        "--smoke",
        action="store_true",
        help="record a tiny CartPole set (masspole x5) and compare every feature map on it, Δ = 16, C = 3",
    )
    args = p.parse_args(argv)
    tmp = None
    try:
        if args.smoke:
            tmp = tempfile.TemporaryDirectory(prefix="onestep-smoke-")
            args.train, args.val, args.test = _smoke_logs(tmp.name)
            args.features, args.snippet_len, args.context_len = list(FEATURE_MAPS), 16, 3
        elif not (args.train and args.val and args.test):
            p.error("--train, --val and --test are required (or --smoke)")
        train, val = read_log(args.train), read_log(args.val)
        test_eps = [e for t in args.test for e in read_log(t).episodes]
        spaces = {"observation_space": train.header.observation_space, "action_space": train.header.action_space}
        lines = [
            "| features | columns | fit s | step AUROC | snippet-end AUROC | snippet AUROC | OOD F1 | detected | "
            "delay median | FA snippets |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        configs = []
        for feat in args.features:
            cfg = OneStepConfig(
                features=feat, ridge=args.ridge, use_actions=not args.no_actions, snippet_len=args.snippet_len,
                context_len=args.context_len, snippet_aggregate=args.aggregate, threshold_q=args.threshold_q,
            )  # fmt: skip
            t0 = time.perf_counter()
            model = OneStep(cfg).fit(train.episodes, val.episodes, **spaces)
            fit_s = time.perf_counter() - t0
            rep, native = evaluate_onestep(model, test_eps)
            configs.append(asdict(cfg))
            lines.append(
                f"| {feat} | {model.num_features_} | {fit_s:.2f} | {_f(native)} | {_f(rep.step_auroc)} | "
                f"{_f(rep.snippet_auroc)} | {_f(rep.ood.f1)} | {rep.num_detected}/{rep.num_perturbed_episodes} | "
                f"{_f(rep.delay_median)} | {rep.snippet_false_alarm_rate:.4f} |"
            )
    except OoddError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        if tmp is not None:
            tmp.cleanup()
    text = "\n".join(
        ["# One-step least-squares baseline", "",
         f"Train {args.train}; " if not args.smoke else "A tiny recorded CartPole set (masspole x5); "
         f"Δ={args.snippet_len}, "
         f"C={args.context_len}, ridge {args.ridge:g}.", "", *lines, ""]
    )  # fmt: skip
    emit(text, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
