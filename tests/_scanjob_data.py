"""Small logs for the scan-job and parallel tests: a wild one the tiny model must flag, a cut one."""

from __future__ import annotations

import os

import numpy as np
from conftest import write_toy_log

from oodd_logs.io.logformat import EpisodeWriter, LogHeader
from oodd_logs.io.spaces import SpaceSpec

__all__ = ["write_toy_log", "write_wild_log", "write_cut_log"]


def write_wild_log(path, *, episodes: int = 2, steps: int = 30, seed: int = 9) -> None:
    """A log with the toy header whose states jump around at 100x the training scale: every
    snippet's error lies far above all validation errors, so the scan must flag it."""
    rng = np.random.default_rng(seed)
    header = LogHeader("Toy-v0", SpaceSpec.box([-np.inf] * 2, [np.inf] * 2), SpaceSpec.discrete(3), 20_000_000, {})
    w = EpisodeWriter(path, header)
    for _ in range(episodes):
        w.begin_episode({"onset_step": ""})
        for _ in range(steps):
            w.add_step(rng.normal(scale=100.0, size=2).astype(np.float32), int(rng.integers(3)), 0.0, False, False, False)
        w.end_episode(rng.normal(scale=100.0, size=2).astype(np.float32), False)
    w.finish()


def write_cut_log(path) -> None:
    """An MCAP cut before its first complete chunk: nothing to salvage, the scan of it fails."""
    full = os.fspath(path) + ".full"
    write_toy_log(full, episodes=2, steps=30, seed=5)
    with open(full, "rb") as f:
        head = f.read(600)
    os.remove(full)
    with open(path, "wb") as f:
        f.write(head)
