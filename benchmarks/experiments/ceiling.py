"""Known-physics reference detectors for CartPole: how well can any detector do with a 32-step window?

A learned detector that misses a parameter change may be weak, or the change may not be in the
window at the observation noise. This script settles which, for the CartPole family logs: it
scores the same 32-observation windows (stride 4, the project's snippets) with detectors that
know the physics exactly (gymnasium's CartPole-v1 step function, the Euler integrator, the
derived masses recomputed as the recorder's ``PerturbationWrapper`` does), so their AUROC bounds
what any window detector can reach on those logs.

Detectors (a window's score, higher = "changed"):

* **one-step LR** (true physics): the one-step residuals ``r_t = o_{t+1} - f_H(o_t, a_t)`` of the
  noisy observations under the nominal (H0) and the changed (H1) step function, a 4x4 Gaussian
  residual covariance per hypothesis (H0 fitted on ``train.mcap``, H1 on the perturbed
  transitions of half the perturbed episodes; the AUROC is the mean of the two folds, each
  evaluated on the other half), score ``Σ_t log N(r1_t | C1) - log N(r0_t | C0)``.
* **EKF LR** (true physics): an extended Kalman filter per window and hypothesis (the true state
  follows the noise-free dynamics, the observation is state + N(0, σ² I), prior ``s_0 ~
  N(o_0, σ² I)``); score ``log p(o_1..o_31 | o_0, H1) - log p(o_1..o_31 | o_0, H0)``, up to the
  linearisation the Neyman-Pearson likelihood ratio of the window.
* **GLR** (true physics): Gauss-Newton least squares of the window's initial true state under
  each hypothesis on all its observations; score ``(SSR0 - SSR1) / (2 σ²)``.
* **nominal SSR**: ``Σ_t ||o_{t+1} - f_H0(o_t, a_t)||²`` over the window (knows only the nominal
  physics, like a learned one-step model that fits it perfectly).
* **nominal EKF NLL**: ``-log p(o_1..o_31 | o_0, H0)`` of the EKF (nominal physics and a noise model).

AUROCs, over all perturbed and all nominal test episodes:

* **clean**: positives are the windows whose every transition is perturbed, negatives the windows
  with none (every ``test-id`` window and the pre-onset windows of the perturbed episodes); the
  windows straddling the onset are left out.
* **snippet-end**: the project's ``EvalReport.step_auroc`` (a step's score is the largest of the
  windows ending there, against ``observation_perturbed``), the metric of
  ``results/cartpole_family.md``; straddling windows count as positives.
* the window-length sweep (EKF LR): windows entirely after the onset against the ``test-id``
  windows, for each length.

It also checks the step function against the logs: on nominal training episodes the one-step
residual of the exact physics is the difference of two independent noise draws, std ``σ √2`` per
component (a wrong integrator shows at once), and gymnasium's own ``CartPoleEnv.step`` agrees with
it on random states. The per-step effect of each change against the noise and its accumulated,
initial-state-projected effect over a window (the noncentrality ``d²`` of the optimal test, and the
AUROC ``Φ(d / √2)`` a Gaussian shift of that size gives) say why a change is or is not separable.

Commands::

    python -m benchmarks.experiments.ceiling --work DIR --out benchmarks/results/cartpole_ceiling.md
    python -m benchmarks.experiments.ceiling --smoke

``--work`` is the folder of ``python -m benchmarks.experiments.onestep family``: its ``noiseS/``
sub-folder holds ``train.mcap``, ``test-id.mcap`` and ``test-PARAM=FACTOR.mcap``. ``--smoke``
records a tiny CartPole set on the spot and runs everything small.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.common import command_line, emit, load_avg, machine

__all__ = ["NOMINAL", "step", "ekf_loglik", "glr_fit", "parse_change", "main"]

#: gymnasium CartPole-v1's physical parameters (``tau`` is the Euler step, not changed)
NOMINAL = {"gravity": 9.8, "masscart": 1.0, "masspole": 0.1, "length": 0.5, "force_mag": 10.0, "tau": 0.02}
PARAMS = ("length", "masspole", "masscart", "force_mag", "gravity")
COMPONENTS = ("x", "ẋ", "θ", "θ̇")
DEFAULT_CHANGES = ("masspole=2", "gravity=1.25")
DEFAULT_WINDOWS = (8, 16, 32, 64, 128)
WINDOW, STRIDE, CONTEXT_LEN = 32, 4, 5  # the bundled model's snippets (Δ, C) at the scan's stride
GN_ITERATIONS = 8  # Gauss-Newton steps of the GLR fit (converged well before on these windows)
CHECK_SEED, CHECK_STATES = 0, 200  # random states per hypothesis of the gymnasium cross-check
#: the family's seeds and sizes (benchmarks.experiments.onestep), for the command that records a missing log
SEED_TRAIN, SEED_TEST_OOD, SEED_TEST_ID = 0, 2, 3
SMOKE = {"steps": 160, "onset": (50, 70), "train": 6, "test_id": 4, "test_ood": 4, "windows": (8, 16, 32)}
LOG2PI = math.log(2 * math.pi)


def _log(msg: str) -> None:
    print(f"[ceiling {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- changes
def parse_change(text: str) -> tuple[str, float]:
    """``"gravity=1.25"`` -> ``("gravity", 1.25)``: a CartPole parameter and its factor; ConfigError else."""
    from oodd_logs.errors import ConfigError
    from oodd_logs.recorders.wrappers import parse_perturbation

    param, factor = parse_perturbation(text)
    if param not in PARAMS:
        raise ConfigError(f"--changes {text!r}: PARAM must be one of {', '.join(PARAMS)}")
    if factor <= 0:
        raise ConfigError(f"--changes {text!r}: the factor must be > 0")
    return param, factor


def params_of(change: tuple[str, float] | None) -> dict[str, float]:
    """The physical parameters under ``change`` (None: nominal)."""
    p = dict(NOMINAL)
    if change is not None:
        p[change[0]] *= change[1]
    return p


def label(change: tuple[str, float]) -> str:
    return f"{change[0]}={change[1]:g}"


# ----------------------------------------------------------------------------- physics
def step(s: np.ndarray, a: np.ndarray, p: dict[str, float]) -> np.ndarray:
    """gymnasium's CartPole-v1 step (Euler), vectorised: states ``s (..., 4)`` float64, actions ``a (...)``
    in {0, 1}. ``total_mass`` and ``polemass_length`` follow ``masspole``, ``masscart`` and ``length``."""
    x, xd, th, thd = s[..., 0], s[..., 1], s[..., 2], s[..., 3]
    total = p["masspole"] + p["masscart"]
    pml = p["masspole"] * p["length"]
    force = np.where(a == 1, p["force_mag"], -p["force_mag"])
    ct, st = np.cos(th), np.sin(th)
    temp = (force + pml * thd**2 * st) / total
    thacc = (p["gravity"] * st - ct * temp) / (p["length"] * (4.0 / 3.0 - p["masspole"] * ct**2 / total))
    xacc = temp - pml * thacc * ct / total
    tau = p["tau"]
    return np.stack([x + tau * xd, xd + tau * xacc, th + tau * thd, thd + tau * thacc], axis=-1)


def jac(s: np.ndarray, a: np.ndarray, p: dict[str, float], h: float = 1e-6) -> np.ndarray:
    """``d step / d s``, ``(..., 4, 4)``, central differences in float64."""
    cols = []
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        cols.append((step(s + e, a, p) - step(s - e, a, p)) / (2 * h))
    return np.stack(cols, axis=-1)


def rollout(s0: np.ndarray, a: np.ndarray, p: dict[str, float]) -> np.ndarray:
    """``(W, T, 4)`` noise-free trajectories from ``s0 (W, 4)`` under actions ``a (W, T - 1)``."""
    traj = [s0]
    s = s0
    for t in range(a.shape[1]):
        s = step(s, a[:, t], p)
        traj.append(s)
    return np.stack(traj, axis=1)


def rollout_jac(s0: np.ndarray, a: np.ndarray, p: dict[str, float], h: float = 1e-6) -> np.ndarray:
    """``(W, T * 4, 4)``: d trajectory / d ``s0``, central differences."""
    cols = []
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        cols.append(((rollout(s0 + e, a, p) - rollout(s0 - e, a, p)) / (2 * h)).reshape(len(s0), -1))
    return np.stack(cols, axis=-1)


def ekf_loglik(o: np.ndarray, a: np.ndarray, p: dict[str, float], sigma: float, q: float = 1e-12):
    """``(log p(o_1..o_{T-1} | o_0, H), Σ NIS)`` per window of an extended Kalman filter: windows
    ``o (W, T, 4)``, actions ``a (W, T - 1)``, observation noise ``σ² I``, process noise ``q I`` (~0)."""
    w, t_len, _ = o.shape
    r = sigma**2 * np.eye(4)
    m = o[:, 0].copy()
    cov = np.broadcast_to(r, (w, 4, 4)).copy()
    ll = np.zeros(w)
    nis = np.zeros(w)
    eye = np.eye(4)
    for t in range(t_len - 1):
        j = jac(m, a[:, t], p)
        m = step(m, a[:, t], p)
        cov = j @ cov @ j.transpose(0, 2, 1) + q * eye
        e = o[:, t + 1] - m
        s_inv = np.linalg.inv(cov + r)
        _, logdet = np.linalg.slogdet(cov + r)
        d2 = np.einsum("wi,wij,wj->w", e, s_inv, e)
        ll += -0.5 * (d2 + logdet + 4 * LOG2PI)
        nis += d2
        k = cov @ s_inv
        m = m + np.einsum("wij,wj->wi", k, e)
        ik = eye - k
        cov = ik @ cov @ ik.transpose(0, 2, 1) + k @ r @ k.transpose(0, 2, 1)  # Joseph form
    return ll, nis


def glr_fit(o: np.ndarray, a: np.ndarray, p: dict[str, float], iterations: int = GN_ITERATIONS):
    """``(SSR, s0)``: the initial true state that best explains each window ``o (W, T, 4)`` under ``p``
    (Gauss-Newton on ``Σ_t ||o_t - F^t(s0)||²``) and the sum of squares left."""
    s0 = o[:, 0].copy()
    y = o.reshape(len(o), -1)
    for _ in range(iterations):
        r = y - rollout(s0, a, p).reshape(len(o), -1)
        g = rollout_jac(s0, a, p)
        gtg = np.einsum("wki,wkj->wij", g, g)
        s0 = s0 + np.linalg.solve(gtg, np.einsum("wki,wk->wi", g, r)[..., None])[..., 0]
    r = y - rollout(s0, a, p).reshape(len(o), -1)
    return np.sum(r**2, axis=1), s0


def projected_noncentrality(s0: np.ndarray, a: np.ndarray, p0: dict, p1: dict, sigma: float):
    """``(d², raw)`` per window from the true (denoised) initial state ``s0``: ``raw = ||F1(s0) - F0(s0)||² / σ²``
    over the window, ``d²`` the part of that difference no other H0 initial state explains
    (``||(I - P_G) (F1 - F0)||² / σ²``, ``G = dF0 / ds0``). An equal-variance Gaussian shift of that
    size has optimal AUROC ``Φ(d / √2)``. A noisy ``s0`` would be amplified by the unstable pole."""
    delta = (rollout(s0, a, p1) - rollout(s0, a, p0)).reshape(len(s0), -1)
    g = rollout_jac(s0, a, p0)
    gtg = np.einsum("wki,wkj->wij", g, g)
    coef = np.linalg.solve(gtg, np.einsum("wki,wk->wi", g, delta)[..., None])[..., 0]
    resid = delta - np.einsum("wki,wi->wk", g, coef)
    return np.sum(resid**2, axis=1) / sigma**2, np.sum(delta**2, axis=1) / sigma**2


def phi(z: np.ndarray) -> np.ndarray:
    return 0.5 * (1 + np.vectorize(math.erf)(np.asarray(z) / math.sqrt(2)))


def check_step_against_gymnasium(changes: Sequence[tuple[str, float]], seed: int = CHECK_SEED) -> float:
    """The largest ``|step - gymnasium CartPoleEnv.step|`` over random states, nominal and each change."""
    import gymnasium as gym

    env = gym.make("CartPole-v1").unwrapped
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    worst = 0.0
    for change in (None, *changes):
        p = params_of(change)
        for name in PARAMS:
            setattr(env, name, p[name])
        env.total_mass = env.masspole + env.masscart
        env.polemass_length = env.masspole * env.length
        for _ in range(CHECK_STATES):
            s = rng.normal(0, [0.5, 0.5, 0.05, 0.5])
            a = int(rng.integers(0, 2))
            env.state = s.copy()
            env.steps_beyond_terminated = None
            env.step(a)
            worst = max(worst, float(np.max(np.abs(np.asarray(env.state) - step(s, np.array(a), p)))))
    env.close()
    return worst


# ----------------------------------------------------------------------------- data
def load(path: str) -> list[Any]:
    """Every episode of a CartPole log (whole episodes with actions)."""
    from oodd_logs.errors import ConfigError
    from oodd_logs.io.reader import iter_episodes

    eps = list(iter_episodes(path))
    for e in eps:
        if e.first_step != 0 or e.actions is None or e.observations.shape[1:] != (4,):
            raise ConfigError(f"{path}: episode {e.episode_id} is not a whole CartPole episode with actions")
    return eps


def windows(eps: Sequence[Any], length: int, stride: int = STRIDE) -> list[dict[str, np.ndarray]]:
    """Per episode: window ``starts``, observations ``O (S, length, 4)``, actions ``A (S, length - 1)``,
    per-transition labels ``P (S, length - 1)`` and the episode's ``observation_perturbed``."""
    res = []
    for e in eps:
        o = e.observations.astype(np.float64)
        a = e.actions.astype(np.int64).reshape(-1)
        starts = np.arange(0, len(o) - length + 1, stride)
        idx = starts[:, None] + np.arange(length)[None, :]
        res.append({"starts": starts, "O": o[idx], "A": a[idx[:, :-1]], "P": e.perturbed.astype(bool)[idx[:, :-1]],
                    "obs_pert": e.observation_perturbed})
    return res


def residuals(eps: Sequence[Any], p: dict[str, float]) -> list[np.ndarray]:
    """Per episode, the ``(n, 4)`` one-step residuals ``o_{t+1} - f(o_t, a_t)``."""
    out = []
    for e in eps:
        o = e.observations.astype(np.float64)
        out.append(o[1:] - step(o[:-1], e.actions.astype(np.int64).reshape(-1), p))
    return out


def gauss_ll(r: np.ndarray, cov: np.ndarray) -> np.ndarray:
    _, logdet = np.linalg.slogdet(cov)
    return -0.5 * (np.einsum("ni,ij,nj->n", r, np.linalg.inv(cov), r) + logdet + 4 * LOG2PI)


def window_sum(per_step: np.ndarray, starts: np.ndarray, length: int) -> np.ndarray:
    """Sum of per-transition values over each window's ``length - 1`` transitions."""
    cs = np.concatenate([[0.0], np.cumsum(per_step)])
    return cs[starts + length - 1] - cs[starts]


def _split(values: np.ndarray, counts: Sequence[int]) -> list[np.ndarray]:
    return np.split(values, np.cumsum(counts)[:-1])


# ----------------------------------------------------------------------------- AUROCs
def aurocs(win_pert, win_id, score_pert, score_id, length: int) -> dict[str, float]:
    """Clean and snippet-end AUROC (see the module docstring) of per-episode window scores."""
    from oodd_logs.evaluation.metrics import auroc, evaluate_arrays

    pos = np.concatenate([s[w["P"].all(1)] for w, s in zip(win_pert, score_pert, strict=True)])
    pre = np.concatenate([s[~w["P"].any(1)] for w, s in zip(win_pert, score_pert, strict=True)])
    neg = np.concatenate([*score_id, pre])
    clean = auroc(np.concatenate([pos, neg]), np.r_[np.ones(len(pos), bool), np.zeros(len(neg), bool)])
    ws, ss = [*win_pert, *win_id], [*score_pert, *score_id]
    rep = evaluate_arrays([w["starts"] for w in ws], [np.zeros(len(w["starts"]), bool) for w in ws], ss,
                          [w["obs_pert"] for w in ws], snippet_len=length, context_len=min(CONTEXT_LEN, length - 1))
    return {"clean": clean, "snippet_end": rep.step_auroc, "n_pos": len(pos), "n_neg": len(neg)}


def sweep_auroc(pert, test_id, p0, p1, length: int, sigma: float) -> float:
    """EKF-LR AUROC of windows of ``length`` entirely after the onset against every nominal test window."""
    from oodd_logs.evaluation.metrics import auroc

    def scores(ws, keep_all_perturbed: bool) -> list[np.ndarray]:
        out = []
        for w in ws:
            keep = w["P"].all(1) if keep_all_perturbed else np.ones(len(w["starts"]), bool)
            if keep.any():
                o, a = w["O"][keep], w["A"][keep]
                out.append(ekf_loglik(o, a, p1, sigma)[0] - ekf_loglik(o, a, p0, sigma)[0])
        return out

    sp, si = scores(windows(pert, length), True), scores(windows(test_id, length), False)
    if not sp or not si:
        return float("nan")
    pos, neg = np.concatenate(sp), np.concatenate(si)
    return auroc(np.r_[pos, neg], np.r_[np.ones(len(pos), bool), np.zeros(len(neg), bool)])


# ----------------------------------------------------------------------------- the analysis
DETECTORS = {
    "onestep": "one-step LR (true physics; mean of 2 folds)",
    "ekf": "EKF LR (true physics)",
    "glr": "GLR, least squares of the initial state (true physics)",
    "ssr": "nominal one-step SSR (nominal physics)",
    "nll": "nominal EKF NLL (nominal physics + noise model)",
}


def self_check(train, test_id, changes, sigma: float, length: int) -> dict[str, Any]:
    """The step function against gymnasium and against the nominal logs' one-step residuals."""
    p0 = params_of(None)
    r = np.concatenate(residuals(train, p0))
    j0 = jac(np.zeros(4), np.array(1), p0)
    # the same with the semi-implicit Euler integrator: the check is sensitive to the physics
    wrong = []
    for e in train[:20]:
        o = e.observations.astype(np.float64)
        nx = step(o[:-1], e.actions.astype(np.int64).reshape(-1), p0)
        tau = p0["tau"]
        wrong.append(o[1:] - np.stack([o[:-1, 0] + tau * nx[:, 1], nx[:, 1], o[:-1, 2] + tau * nx[:, 3], nx[:, 3]], 1))
    w_id = windows(test_id, length)
    o_id, a_id = np.concatenate([w["O"] for w in w_id]), np.concatenate([w["A"] for w in w_id])
    ssr0, s0hat = glr_fit(o_id, a_id, p0)
    ll0, nis0 = ekf_loglik(o_id, a_id, p0, sigma)
    return {
        "gym_max_diff": check_step_against_gymnasium(changes),
        "n": len(r),
        "cov": (r.T @ r) / len(r),
        "mean": r.mean(0),
        "std": r.std(0),
        "pred_std": sigma * np.sqrt(1 + np.sum(j0**2, axis=1)),
        "wrong_std": np.concatenate(wrong).std(0),
        "state_std": np.concatenate([e.observations for e in test_id]).std(0),
        "n_windows": len(o_id),
        "ssr_ratio": float(np.mean(ssr0) / sigma**2 / (length * 4 - 4)),
        "nis": float(np.mean(nis0) / (length - 1)),
        # reused by every change
        "w_id": w_id, "o_id": o_id, "a_id": a_id, "ssr0": ssr0, "s0hat": s0hat, "ll0": ll0,
    }


def analyse_change(change, pert, train, test_id, ck, sigma: float, length: int, sweep: Sequence[int]) -> dict:
    """Effect sizes, every detector's AUROC and the window-length sweep for one change."""
    p0, p1 = params_of(None), params_of(change)
    w_id, o_id, a_id = ck["w_id"], ck["o_id"], ck["a_id"]
    n_id = [len(w["starts"]) for w in w_id]
    res: dict[str, Any] = {}
    # ---- effect sizes on nominal states: the noisy observations (what a one-step detector sees)
    o = np.concatenate([e.observations[:-1] for e in test_id]).astype(np.float64)
    a = np.concatenate([e.actions.astype(np.int64).reshape(-1) for e in test_id])
    d = np.abs(step(o, a, p1) - step(o, a, p0))
    # ... and the exact-physics denoised states of the nominal windows
    sd = rollout(ck["s0hat"], a_id, p0)[:, :-1].reshape(-1, 4)
    dd = np.abs(step(sd, a_id.reshape(-1), p1) - step(sd, a_id.reshape(-1), p0))
    res["effect_noisy"] = np.median(d, axis=0)
    res["effect_denoised"] = np.median(dd, axis=0)
    res["effect_p90"] = np.percentile(d, 90, axis=0)
    # ---- windows of the perturbed episodes
    w_p = windows(pert, length)
    o_p, a_p = np.concatenate([w["O"] for w in w_p]), np.concatenate([w["A"] for w in w_p])
    n_p = [len(w["starts"]) for w in w_p]
    pos = np.concatenate([w["P"].all(1) for w in w_p])
    if not pos.any():
        from oodd_logs.errors import ConfigError

        raise ConfigError(f"{label(change)}: no window of {length} observations lies entirely after an onset")
    _, s0_pos = glr_fit(o_p[pos], a_p[pos], p1)  # denoised initial states under the true (H1) physics
    nc, nc_raw = projected_noncentrality(s0_pos, a_p[pos], p0, p1, sigma)
    nc_id, _ = projected_noncentrality(ck["s0hat"], a_id, p0, p1, sigma)
    acc = np.abs(rollout(s0_pos, a_p[pos], p1) - rollout(s0_pos, a_p[pos], p0))[:, -1]
    res.update(nc=nc, nc_raw=nc_raw, nc_id=nc_id, acc=np.median(acc, axis=0),
               predicted=float(np.mean(phi(np.sqrt(nc) / math.sqrt(2)))))
    # ---- 1. one-step LR, H1 covariance fitted on one half of the perturbed episodes, scored on the other
    r0_p, r1_p = residuals(pert, p0), residuals(pert, p1)
    r0_id, r1_id = residuals(test_id, p0), residuals(test_id, p1)
    c0 = ck["cov"]
    half = len(pert) // 2
    folds = (list(range(half)), list(range(half, len(pert))))
    if not all(any(pert[i].perturbed.any() for i in f) for f in folds):
        from oodd_logs.errors import ConfigError

        raise ConfigError(f"{label(change)}: each half of the perturbed episodes needs perturbed steps")
    fold_res = []
    for fit, ev in (folds, folds[::-1]):
        rr = np.concatenate([r1_p[i][pert[i].perturbed] for i in fit])
        c1 = (rr.T @ rr) / len(rr)
        sp = [window_sum(gauss_ll(r1_p[i], c1) - gauss_ll(r0_p[i], c0), w_p[i]["starts"], length) for i in ev]
        si = [window_sum(gauss_ll(r1, c1) - gauss_ll(r0, c0), w["starts"], length)
              for r0, r1, w in zip(r0_id, r1_id, w_id, strict=True)]
        fold_res.append(aurocs([w_p[i] for i in ev], w_id, sp, si, length))
    au = {"onestep": {k: float(np.mean([f[k] for f in fold_res])) for k in ("clean", "snippet_end")}}
    # ---- 2. EKF LR and GLR (nothing fitted: every episode)
    ll1_p, _ = ekf_loglik(o_p, a_p, p1, sigma)
    ll0_p, _ = ekf_loglik(o_p, a_p, p0, sigma)
    ll1_id, _ = ekf_loglik(o_id, a_id, p1, sigma)
    ekf_p, ekf_id = _split(ll1_p - ll0_p, n_p), _split(ll1_id - ck["ll0"], n_id)
    au["ekf"] = aurocs(w_p, w_id, ekf_p, ekf_id, length)
    ssr0_p, _ = glr_fit(o_p, a_p, p0)
    ssr1_p, _ = glr_fit(o_p, a_p, p1)
    ssr1_id, _ = glr_fit(o_id, a_id, p1)
    glr_p = _split((ssr0_p - ssr1_p) / (2 * sigma**2), n_p)
    glr_id = _split((ck["ssr0"] - ssr1_id) / (2 * sigma**2), n_id)
    au["glr"] = aurocs(w_p, w_id, glr_p, glr_id, length)
    # ---- 3. nominal physics only
    ssr_p = [window_sum(np.sum(r**2, 1), w["starts"], length) for r, w in zip(r0_p, w_p, strict=True)]
    ssr_id = [window_sum(np.sum(r**2, 1), w["starts"], length) for r, w in zip(r0_id, w_id, strict=True)]
    au["ssr"] = aurocs(w_p, w_id, ssr_p, ssr_id, length)
    au["nll"] = aurocs(w_p, w_id, _split(-ll0_p, n_p), _split(-ck["ll0"], n_id), length)
    res["auroc"] = au
    res["n_pos"], res["n_neg"] = au["ekf"]["n_pos"], au["ekf"]["n_neg"]
    # ---- the LR's separation against the Gaussian-shift theory, GLR against EKF
    lr_pos = np.concatenate([s[w["P"].all(1)] for w, s in zip(w_p, ekf_p, strict=True)])
    lr_neg = np.concatenate(ekf_id)
    res["lr"] = (float(lr_neg.mean()), float(lr_neg.std()), float(lr_pos.mean()), float(lr_pos.std()))
    res["lr_theory"] = (-float(np.mean(nc_id)) / 2, float(np.mean(nc)) / 2)
    res["corr_ekf_glr"] = float(np.corrcoef(np.concatenate(ekf_p + ekf_id), np.concatenate(glr_p + glr_id))[0, 1])
    res["straddle"] = (sum(int((~w["P"].all(1) & w["P"].any(1)).sum()) for w in w_p),
                       sum(int(w["P"].any(1).sum()) for w in w_p))
    # ---- the window-length sweep
    res["sweep"] = {n: sweep_auroc(pert, test_id, p0, p1, n, sigma) for n in sweep}
    return res


# ----------------------------------------------------------------------------- markdown
def _vec(v: np.ndarray, fmt: str = ".5f") -> str:
    return " / ".join(f"{x:{fmt}}" for x in v)


def _f(x: float, fmt: str = ".3f") -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:{fmt}}"


def markdown(args, ck: dict, results: dict, episodes: dict[str, int], seconds: float) -> str:
    sigma, length = args.noise, args.window
    names = list(results)
    sq2 = sigma * math.sqrt(2)
    ex = next(iter(results.values()))
    data = ("a tiny CartPole set recorded on the spot (`--smoke`)" if args.smoke else
            f"the CartPole family logs at σ = {sigma:g} (`noise{sigma:g}/` of `--work`, as "
            "`python -m benchmarks.experiments.onestep family` records them)")
    lines = [
        f"# CartPole: what a {length}-step window can show, knowing the true physics (σ = {sigma:g})",
        "",
        f"How well can any detector that looks at {length} observations ({length - 1} transitions) tell nominal "
        f"CartPole-v1 from {', '.join(f'**{n}**' for n in names)} at observation noise σ = {sigma:g}? Detectors that "
        "know the exact step function and the noise bound what a learned one can reach on these windows; detectors "
        "that know only the nominal physics show how much of that a model of nominal behaviour alone can keep. "
        f"Data: {data}: {episodes['train']} nominal training episodes, {episodes['test_id']} nominal test episodes "
        f"and {', '.join(f'{episodes[n]} episodes of {n}' for n in names)}, windows every {STRIDE} steps "
        "(the module docstring defines each detector).",
        "",
        "- **clean**: windows whose every transition is perturbed against windows with none (nominal test "
        "episodes and pre-onset windows); windows straddling the onset left out.",
        "- **snippet-end**: the project's per-step AUROC (`EvalReport.step_auroc`, as in "
        "[cartpole_family.md](cartpole_family.md)): a step's score is the largest of the windows ending there; "
        f"straddling windows count as positives ({ex['straddle'][0]} of the {ex['straddle'][1]} windows that hold a "
        "perturbed step).",
        "",
        "## Self-check of the step function",
        "",
        f"On the {ck['n']:,} nominal training transitions the residual `o[t+1] - f(o[t], a[t])` of the exact physics "
        f"should be two independent noise draws, std σ√2 = {sq2:.5f} per component (a little more for θ̇, whose "
        f"step amplifies the noise on θ). Largest difference of the step function from gymnasium's "
        f"`CartPoleEnv.step` over {CHECK_STATES * (1 + len(names))} random states (nominal and each change): "
        f"{ck['gym_max_diff']:.1e}.",
        "",
        "| | " + " | ".join(COMPONENTS) + " |",
        "|---|" + "---:|" * 4,
        "| residual mean | " + " | ".join(f"{x:+.1e}" for x in ck["mean"]) + " |",
        "| **residual std** | " + " | ".join(f"**{x:.5f}**" for x in ck["std"]) + " |",
        "| σ√2 | " + " | ".join(f"{sq2:.5f}" for _ in range(4)) + " |",
        "| predicted σ√(1 + ‖row of ∂f/∂s‖²), upright | " + " | ".join(f"{x:.5f}" for x in ck["pred_std"]) + " |",
        "| residual std, semi-implicit Euler instead | " + " | ".join(f"{x:.5f}" for x in ck["wrong_std"]) + " |",
        "| state std on nominal test episodes | " + " | ".join(f"{x:.4f}" for x in ck["state_std"]) + " |",
        "",
        f"Exact-physics least squares of the initial state on the {ck['n_windows']:,} nominal test windows leaves "
        f"SSR / (σ² · {4 * length - 4}) = {ck['ssr_ratio']:.4f} (1 = noise-free dynamics plus N(0, σ²) noise); "
        f"the nominal EKF's mean NIS per innovation is {ck['nis']:.3f} (4 expected).",
        "",
        f"## AUROC, {length}-observation windows",
        "",
        "| detector | " + " | ".join(f"{n} clean | {n} snippet-end" for n in names) + " |",
        "|---|" + "---:|---:|" * len(names),
    ]
    for key, title in DETECTORS.items():
        cells = [f"{_f(results[n]['auroc'][key]['clean'])} | {_f(results[n]['auroc'][key]['snippet_end'])}"
                 for n in names]
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Clean windows: " + "; ".join(f"{n} {r['n_pos']:,} positive / {r['n_neg']:,} negative" for n, r in results.items())
        + ". The one-step LR's H1 residual covariance is fitted on half of the perturbed episodes and scored on the "
        "other half, both ways; the other detectors fit nothing on the test logs.",
        "",
        "## Effect of each change against the noise",
        "",
        "Per step, the median `|f_H1(s, a) - f_H0(s, a)|` over the nominal test observations (only the velocities "
        f"change in one step), against the one-step residual std σ√2 = {sq2:.5f}; over a window, the noncentrality "
        "`d²` of the optimal test: the difference of the two hypotheses' noise-free trajectories from the window's "
        "denoised initial state, in units of σ², before and after the best nominal initial state absorbs what it can "
        "(\"projected\"), and the clean AUROC `Φ(d / √2)` a Gaussian shift of that size gives, averaged over the "
        "positive windows.",
        "",
        "| change | per step ẋ | per step θ̇ | ẋ / σ√2 | θ̇ / σ√2 | window d² raw (median) | window d² projected "
        "(median, 10-90 %) | Φ(d/√2) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n, r in results.items():
        e, nc = r["effect_noisy"], r["nc"]
        lines.append(f"| {n} | {e[1]:.2e} | {e[3]:.2e} | {e[1] / sq2:.3f} | {e[3] / sq2:.3f} | "
                     f"{np.median(r['nc_raw']):.1f} | {np.median(nc):.1f} ({np.percentile(nc, 10):.1f}-"
                     f"{np.percentile(nc, 90):.1f}) | {r['predicted']:.3f} |")
    lines += [""]
    for n, r in results.items():
        m_neg, s_neg, m_pos, s_pos = r["lr"]
        lines.append(f"- {n}: EKF LR on nominal windows {m_neg:.2f} ± {s_neg:.2f}, on perturbed windows {m_pos:.2f} ± "
                     f"{s_pos:.2f} (Gaussian-shift theory −d²/2 = {r['lr_theory'][0]:.2f}, +d²/2 = "
                     f"{r['lr_theory'][1]:.2f}); correlation of EKF LR and GLR over all windows "
                     f"{r['corr_ekf_glr']:.4f}; accumulated at the window's end, median |ΔF|: "
                     + ", ".join(f"{c} {v:.1e}" for c, v in zip(COMPONENTS, r["acc"], strict=True)) + ".")
    lines += [
        "",
        "## Window length",
        "",
        "EKF LR (true physics), windows entirely after the onset against every nominal test window, same stride:",
        "",
        "| change | " + " | ".join(f"{n} obs" for n in args.windows) + " |",
        "|---|" + "---:|" * len(args.windows),
    ]
    for n, r in results.items():
        lines.append(f"| {n} | " + " | ".join(_f(r["sweep"][w]) for w in args.windows) + " |")
    lines += [
        "",
        f"Machine: {machine()}; {seconds:.0f} s; {load_avg()}.",
        f"Command: `{command_line('benchmarks.experiments.ceiling')}`",
    ]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- main
def _smoke_logs(folder: str, noise: float, changes: Sequence[tuple[str, float]]) -> None:
    """A tiny CartPole set in ``folder/noiseS/``, the family's seeds, short episodes, an early onset."""
    from oodd_logs.recorders.scenarios import record_scenario

    gdir = os.path.join(folder, f"noise{noise:g}")
    os.makedirs(gdir, exist_ok=True)
    rec = {"noise": noise, "max_steps": SMOKE["steps"]}
    record_scenario("cartpole", os.path.join(gdir, "train.mcap"), episodes=SMOKE["train"], seed=SEED_TRAIN, **rec)
    record_scenario("cartpole", os.path.join(gdir, "test-id.mcap"), episodes=SMOKE["test_id"], seed=SEED_TEST_ID, **rec)
    for c in changes:
        record_scenario("cartpole", os.path.join(gdir, f"test-{label(c)}.mcap"), episodes=SMOKE["test_ood"],
                        seed=SEED_TEST_OOD, perturb=label(c), onset=SMOKE["onset"], **rec)


def _check_log(path: str, noise: float, work: str, changes: Sequence[str]) -> None:
    """ConfigError unless ``path`` is there and was recorded at ``noise`` on every component."""
    from oodd_logs.errors import ConfigError
    from oodd_logs.io.reader import EpisodeLog

    if not os.path.exists(path):
        make = (f"python -m benchmarks.experiments.onestep family --work {work} --noise {noise:g} "
                f"--perturb {' '.join(changes)} --methods onestep")
        raise ConfigError(f"{path} is missing; record it with `{make}`")
    md = EpisodeLog(path).header.metadata
    recorded = md.get("noise_std")
    if recorded is None or not math.isclose(float(recorded), noise) or md.get("noise_components", "all") != "all":
        raise ConfigError(f"{path} was recorded with noise {recorded} on components "
                          f"{md.get('noise_components')}, not σ = {noise:g} on all (--noise)")


def main(argv: Sequence[str] | None = None) -> int:
    """Score the windows of the family logs with the known-physics detectors and write the page."""
    from oodd_logs.errors import OoddError

    p = argparse.ArgumentParser(
        prog="python -m benchmarks.experiments.ceiling",
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--work", help="the family folder: noiseS/ holds train.mcap, test-id.mcap, test-CHANGE.mcap")
    p.add_argument("--noise", type=float, default=0.005, help="observation noise σ of the logs (default 0.005)")
    p.add_argument("--changes", nargs="+", default=list(DEFAULT_CHANGES), metavar="PARAM=FACTOR",
                   help=f"changes to score, PARAM one of {', '.join(PARAMS)} (default {' '.join(DEFAULT_CHANGES)})")
    p.add_argument("--windows", nargs="+", type=int, default=None, metavar="N",
                   help=f"window lengths of the sweep (default {' '.join(map(str, DEFAULT_WINDOWS))}; "
                        f"{' '.join(map(str, SMOKE['windows']))} with --smoke)")
    p.add_argument("--window", type=int, default=WINDOW, help=f"observations per window of the tables (default {WINDOW})")
    p.add_argument("--out", help="write the markdown page here")
    p.add_argument("--smoke", action="store_true", help="record a tiny CartPole set on the spot and run everything small")
    args = p.parse_args(argv)
    if args.windows is None:
        args.windows = list(SMOKE["windows"] if args.smoke else DEFAULT_WINDOWS)
    if args.window < 3 or min(args.windows) < 2:
        p.error("--window must be >= 3 and every --windows length >= 2")
    if not (args.noise > 0 and math.isfinite(args.noise)):
        p.error("--noise must be a number > 0")
    if not args.smoke and not args.work:
        p.error("--work is required (or --smoke)")
    t0 = time.perf_counter()
    tmp = None
    try:
        changes = [parse_change(c) for c in args.changes]
        if args.smoke:
            tmp = tempfile.TemporaryDirectory(prefix="ceiling-smoke-")
            _smoke_logs(tmp.name, args.noise, changes)
            work = tmp.name
        else:
            work = args.work
        gdir = os.path.join(work, f"noise{args.noise:g}")
        for name in ["train.mcap", "test-id.mcap", *(f"test-{label(c)}.mcap" for c in changes)]:
            _check_log(os.path.join(gdir, name), args.noise, args.work or work, [label(c) for c in changes])
        train, test_id = load(os.path.join(gdir, "train.mcap")), load(os.path.join(gdir, "test-id.mcap"))
        ck = self_check(train, test_id, changes, args.noise, args.window)
        _log(f"self-check: residual std {_vec(ck['std'])} against σ√2 = {args.noise * math.sqrt(2):.5f}; "
             f"gymnasium max diff {ck['gym_max_diff']:.1e}; SSR ratio {ck['ssr_ratio']:.4f}; NIS {ck['nis']:.3f} "
             f"[{time.perf_counter() - t0:.0f} s]")
        episodes = {"train": len(train), "test_id": len(test_id)}
        results: dict[str, Any] = {}
        for c in changes:
            pert = load(os.path.join(gdir, f"test-{label(c)}.mcap"))
            episodes[label(c)] = len(pert)
            r = analyse_change(c, pert, train, test_id, ck, args.noise, args.window, args.windows)
            results[label(c)] = r
            _log(f"{label(c)}: " + ", ".join(f"{k} {v['clean']:.3f}/{v['snippet_end']:.3f}" for k, v in r["auroc"].items())
                 + "; sweep " + " ".join(f"{n}:{_f(v)}" for n, v in r["sweep"].items())
                 + f" [{time.perf_counter() - t0:.0f} s]")
    except OoddError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        if tmp is not None:
            tmp.cleanup()
    emit(markdown(args, ck, results, episodes, time.perf_counter() - t0), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
