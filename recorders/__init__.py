"""Gymnasium wrappers and scenario environments that write episodes to MCAP.

:class:`McapRecorder` records any env; :class:`GaussianObservationNoise` and
:class:`PerturbationWrapper` add the thesis's observation noise and perturbation schedules;
:mod:`~oodd_logs.recorders.gridworld` registers ``oodd/GridWorld-v0``; :func:`record_scenario`
runs a whole scenario with its policy (``oodd-logs record``).
"""

from .gridworld import GRIDWORLD_ID, GridWorldEnv
from .policies import (
    CartPoleLQRPolicy,
    GridWorldShortestPathPolicy,
    MountainCarEnergyPolicy,
    Policy,
    RandomPolicy,
    load_policy,
)
from .recorder import McapRecorder, env_dt_ns, make_header
from .scenarios import SCENARIOS, RecordSummary, Scenario, episode_seed, make_scenario_env, record_scenario
from .wrappers import (
    EPISODE_INFO_KEY,
    PERTURBED_INFO_KEY,
    GaussianObservationNoise,
    Perturbation,
    PerturbationWrapper,
    numeric_parameters,
    parse_onset,
    parse_perturbation,
)

__all__ = [
    "McapRecorder",
    "make_header",
    "env_dt_ns",
    "GaussianObservationNoise",
    "PerturbationWrapper",
    "Perturbation",
    "numeric_parameters",
    "parse_perturbation",
    "parse_onset",
    "PERTURBED_INFO_KEY",
    "EPISODE_INFO_KEY",
    "GridWorldEnv",
    "GRIDWORLD_ID",
    "Policy",
    "CartPoleLQRPolicy",
    "MountainCarEnergyPolicy",
    "GridWorldShortestPathPolicy",
    "RandomPolicy",
    "load_policy",
    "Scenario",
    "SCENARIOS",
    "RecordSummary",
    "make_scenario_env",
    "record_scenario",
    "episode_seed",
]
