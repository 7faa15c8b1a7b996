"""The thesis's three experiments (thesis chapter 4) as data: cells, sizes, thesis values.

A *group* is one trained model: (env, noise level) for classic control, (env, slip p) for the grid
world. A *cell* is a group plus one perturbation, evaluated on its own test set; all cells of a
group share the model, the fit and the unperturbed test episodes.

Every reduction from the thesis's scale is a field here with a comment saying why, and
``docs/experiments.md`` lists them. Thesis values are what the text of chapter 4 states (its
figures 4.3, 4.4 and 4.6 are missing from the text we have); ``None`` where it gives no number.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["EnvSpec", "ThesisValue", "ENVS", "GRIDS", "cells_of_grid", "thesis_value", "level_label"]


@dataclass(frozen=True)
class ThesisValue:
    """A number the thesis's text gives for one metric of one cell.

    Attributes:
        text: how the thesis states it (``"≈0.97"``, ``">0.97"``, ``"low"``).
        value: a number to plot and compare against (the stated value, or the bound), or None.
        where: the sentence's place in the thesis.
    """

    text: str
    value: float | None
    where: str


@dataclass(frozen=True)
class EnvSpec:
    """One experiment: which scenario, which levels and perturbations, how much data, which settings.

    Attributes:
        name: ``oodd-logs record`` scenario.
        level_name: what distinguishes the groups: ``noise`` (Gaussian σ) or ``stochasticity`` (slip p).
        levels: every level the thesis ran; ``minimal`` the required ones.
        perturbations: every perturbation the experiment grid knows; ``minimal`` the required ones.
        onset: perturbation onset range, steps (inclusive), as in the thesis.
        n_train, n_val: episodes (thesis: 200 / 50 everywhere).
        n_test_ood: perturbed test episodes per cell.
        n_test_id: unperturbed test episodes per group (shared by its cells).
        n_calib: more nominal episodes per group, another seed, that fit the alarm rule's
            false-alarm budget (``fit --calibrate``); 0 = a held-out share of the validation ones.
        n_nominal_hour: unperturbed episodes of the group's nominal-hour log (another seed),
            enough for over an hour at the log's step rate at every level, so that a false-alarm
            rate near 1 per hour can be measured; 0 = none.
        pool_id_in_snippet_metrics: the thesis's test set holds the unperturbed episodes too
            (MountainCar, grid world), so they enter the snippet metrics; for CartPole the thesis's
            test set is perturbed episodes only, so the unperturbed ones give the false-alarm
            rates and nothing else.
        preset: training preset (``oodd_logs.train.presets``).
        train_overrides: TrainConfig fields over the preset.
        fit_overrides: FitConfig fields over the preset's fit defaults.
        scan_stride: steps between test snippet starts.
        pedm: PEDMConfig fields (besides Δ and C, which come from the model).
        pedm_train_episodes: training episodes PEDM uses (the first ones of the training log).
        train_budget: most training snippet passes (snippets per epoch x epochs) per model; the
            epochs are cut to fit it (never below 3), so a model trains in a few minutes on the
            shared 2-core machine whatever its episode lengths. None = the preset's epochs.
    """

    name: str
    level_name: str
    levels: tuple[float, ...]
    minimal: tuple[float, ...]
    perturbations: tuple[str, ...]
    minimal_perturbations: tuple[str, ...]
    onset: tuple[int, int]
    n_train: int
    n_val: int
    n_test_ood: int
    n_test_id: int
    pool_id_in_snippet_metrics: bool
    preset: str
    train_overrides: dict[str, Any] = field(default_factory=dict)
    fit_overrides: dict[str, Any] = field(default_factory=dict)
    scan_stride: int = 1
    pedm: dict[str, Any] = field(default_factory=dict)
    pedm_train_episodes: int | None = None
    train_budget: int | None = None
    n_calib: int = 200
    n_nominal_hour: int = 0


ENVS: dict[str, EnvSpec] = {
    "gridworld": EnvSpec(
        name="gridworld",
        level_name="stochasticity",
        levels=(0.1, 0.2, 0.3, 0.4),
        minimal=(0.1, 0.2, 0.3, 0.4),
        perturbations=("rotation=90",),
        minimal_perturbations=("rotation=90",),
        onset=(5, 9),
        n_train=200,
        n_val=50,
        n_test_ood=50,
        n_test_id=50,
        pool_id_in_snippet_metrics=True,
        # 4 steps per second; the shortest episodes (p = 0.1, ~26 observations, 6.5 s) make 650
        # episodes 1.2 h, p = 0.4 (~71 observations) 3.3 h.
        n_nominal_hour=650,
        preset="cpu-grid",
        # 250k snippet passes: all of cpu-grid's 30 epochs (early stopping after 8 without a better
        # validation loss) at every p (p = 0.4 has ~3x longer episodes, ~8k snippets an epoch).
        # A 40k budget (14 / 9 / 5 / 3 epochs for p = 0.1 / 0.2 / 0.3 / 0.4) stopped the p >= 0.2
        # models while their validation loss still fell (docs/experiments.md).
        train_budget=250_000,
        scan_stride=1,
        # 20 epochs (PEDM's default 50 with patience 8): the shared 2-core machine; benchmarks/results/pedm.md
        # shows 50 epochs take ~100 s here for one grid world.
        pedm={"epochs": 20},
    ),
    "mountaincar": EnvSpec(
        name="mountaincar",
        level_name="noise",
        levels=(0.001, 0.005, 0.01, 0.02, 0.05),
        minimal=(0.01, 0.001, 0.05),  # budget order: σ=0.01 first
        perturbations=(
            "force=0.5", "force=1.5", "gravity=1.25",
            "force=0.75", "force=1.25", "force=2", "gravity=0.5", "gravity=0.75", "gravity=1.5", "gravity=2",
        ),
        minimal_perturbations=("force=0.5", "force=1.5", "gravity=1.25"),
        onset=(20, 70),
        n_train=200,
        n_val=50,
        n_test_ood=50,
        n_test_id=50,
        pool_id_in_snippet_metrics=True,
        # 30 steps per second, ~122 observations (4.1 s) an episode at every σ: 1000 episodes, 1.1 h
        n_nominal_hour=1000,
        preset="cpu-classic",
        # 480k snippet passes: 40 epochs of 12k snippets each (a fresh random subset per epoch;
        # the thesis trained 100 epochs over all ~18k): a few minutes on 1 idle thread; with
        # 100k (8 epochs) the models' validation loss was still falling.
        train_overrides={"epochs": 40},
        train_budget=480_000,
        # stride 1: the scan a user runs, so the alarms' rates and delays are the default
        # command's (a coarser scan judges with its own fitted threshold, whose tail fit differs)
        scan_stride=1,
        pedm={"epochs": 20},
    ),
    "cartpole": EnvSpec(
        name="cartpole",
        level_name="noise",
        levels=(0.001, 0.005, 0.01, 0.02, 0.05),
        minimal=(0.001, 0.01),
        perturbations=("length=1.4", "length=0.2", "gravity=2", "length=1.8", "length=0.5", "gravity=0.5"),
        minimal_perturbations=("length=1.4", "length=0.2", "gravity=2"),
        onset=(150, 250),
        n_train=200,
        n_val=50,
        # 40 of the thesis's 200 perturbed test episodes: a 500-step episode gives ~470 snippets x 10
        # masks through the model, and 200 per cell x 3 cells x 2 noise levels would take hours on
        # the shared 2-core machine. 40 episodes at stride 4 still give ~2.5k OOD and ~1.8k ID
        # snippets per cell.
        n_test_ood=40,
        n_test_id=20,
        pool_id_in_snippet_metrics=False,
        # 50 steps per second, 501 observations (10 s) an episode: 400 episodes, 1.1 h
        n_nominal_hour=400,
        preset="cpu-classic",
        # 600k snippet passes: 50 epochs of 12k snippets, each epoch a fresh random subset of the
        # ~100k stride-1 windows (the thesis: 30 epochs of all of them, 3M passes). A 100k budget
        # (12 epochs at stride 12) left the model undertrained: validation loss still falling
        # at the last epoch and length x1.4 at F1 0.79 (docs/experiments.md). ~7 min idle.
        train_overrides={"stride": 1, "epochs": 50},
        train_budget=600_000,
        # stride 1: the scan a user runs, so the alarms' rates and delays are the default
        # command's (a coarser scan judges with its own fitted threshold, whose tail fit differs)
        scan_stride=1,
        # CartPole has 100k training transitions; PEDM (5 x 3x200 MLPs) on all of them for 20 epochs
        # would take ~10 min here, so it trains on the first 100 episodes for 10 epochs.
        pedm={"epochs": 10},
        pedm_train_episodes=100,
    ),
}

#: Named grids of (env, level, perturbation) cells, in the order they run.
GRIDS: dict[str, list[tuple[str, str]]] = {
    # the required cells, cheapest and most informative first (the compute-budget order)
    "minimal": [("gridworld", "minimal"), ("mountaincar", "minimal"), ("cartpole", "minimal")],
    "full": [("gridworld", "full"), ("mountaincar", "full"), ("cartpole", "full")],
}


def level_label(env: str, level: float) -> str:
    """``σ=0.01`` or ``p=0.1``."""
    return f"p={level:g}" if ENVS[env].level_name == "stochasticity" else f"σ={level:g}"


def cells_of_grid(grid: str, only: set[str] | None = None) -> list[tuple[str, float, str]]:
    """The ``(env, level, perturbation)`` cells of a named grid, grouped by model, in run order."""
    out = []
    for env, which in GRIDS[grid]:
        if only and env not in only:
            continue
        spec = ENVS[env]
        levels = spec.minimal if which == "minimal" else spec.levels
        perts = spec.minimal_perturbations if which == "minimal" else spec.perturbations
        out.extend((env, lv, p) for lv in levels for p in perts)
    return out


_MC = "thesis 4.1.2.1"
_CP = "thesis 4.1.2.2"
_GW = "thesis 4.2.2"


def _mc(level: float, pert: str) -> dict[str, ThesisValue]:
    low_noise = level <= 0.01
    if pert == "force=0.5":
        if low_noise:
            return {
                "ood_f1": ThesisValue("≈0.97", 0.97, f"{_MC}: F1 around 0.97 for σ ≤ 0.01 and force reduced by > 25%"),
                "id_precision": ThesisValue("≈0.97", 0.97, f"{_MC}: ID precision around 0.97 for lower noise, changes ≥ 25%"),
            }
        if level == 0.05:
            return {
                "ood_f1": ThesisValue("≈0.4", 0.4, f"{_MC}: maximal F1 for σ = 0.05 around 0.4, when the force was small"),
                "id_precision": ThesisValue("≈0.53", 0.53, f"{_MC}: ID precision around 0.53 for σ = 0.05, small force"),
            }
    if pert == "force=1.5":
        if low_noise:
            return {
                "ood_f1": ThesisValue("≈0.85", 0.85, f"{_MC}: F1 averaged around 0.85 for force increased > 25%"),
                "id_precision": ThesisValue(">0.9", 0.9, f"{_MC}: ID precision above 0.9 for bigger changes"),
            }
        if level == 0.05:
            return {"ood_f1": ThesisValue("<0.4", 0.4, f"{_MC}: σ = 0.05 reaches at most ≈0.4 (at small force)")}
    if pert == "gravity=1.25":
        if level == 0.05:
            return {"ood_f1": ThesisValue("<0.4", 0.4, f"{_MC}: σ = 0.05 reaches at most ≈0.4")}
        return {}  # the gravity panel of Fig 4.3 is missing; the text gives only trends
    return {}


def _cp(level: float, pert: str) -> dict[str, ThesisValue]:
    if pert == "length=1.4":
        if level <= 0.005:
            return {"ood_f1": ThesisValue(">0.97", 0.97, f"{_CP}: F1 above 0.97 for σ 0.001 and 0.005 at +40% length")}
        return {"ood_f1": ThesisValue("<0.97", None, f"{_CP}: 'the F1-score for the other environments is lower'")}
    if pert == "length=0.2":
        return {
            "ood_f1": ThesisValue("≈0.99", 0.99, f"{_CP}: both high (around 0.99) when the length is 20%"),
            "id_precision": ThesisValue("≈0.99", 0.99, f"{_CP}: both high (around 0.99) when the length is 20%"),
        }
    if pert.startswith("gravity="):
        return {
            "ood_f1": ThesisValue("low", None, f"{_CP}: gravity: 'in all cases ... low'"),
            "id_precision": ThesisValue("low", None, f"{_CP}: gravity: 'in all cases ... low'"),
        }
    return {}


_GW_F1 = {0.1: 0.98, 0.2: 0.79, 0.3: 0.90, 0.4: 0.36}


def _gw(level: float, pert: str) -> dict[str, ThesisValue]:
    out = {"id_recall": ThesisValue("0.99", 0.99, f"{_GW}: recall of 0.99 for ID trajectories")}
    if level in _GW_F1:
        out["ood_f1"] = ThesisValue(f"{_GW_F1[level]:.2f}", _GW_F1[level], f"{_GW}: F1 0.98 / 0.79 / 0.90 / 0.36")
    return out


def thesis_value(env: str, level: float, pert: str) -> dict[str, ThesisValue]:
    """What the thesis's text says about a cell, metric -> value (empty if nothing)."""
    return {"mountaincar": _mc, "cartpole": _cp, "gridworld": _gw}[env](level, pert)
