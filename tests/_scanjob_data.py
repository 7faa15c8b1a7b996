"""A tiny fitted artifact and small logs for the scan-job and parallel tests (seconds to build)."""

from __future__ import annotations

import os

import numpy as np
from conftest import write_toy_log

from oodd_logs.io.logformat import EpisodeWriter, LogHeader
from oodd_logs.io.reader import read_log
from oodd_logs.io.spaces import SpaceSpec

__all__ = ["fitted_artifact", "write_toy_log", "write_wild_log", "write_cut_log"]


def fitted_artifact(folder: str) -> str:
    """Train (tiny preset, 3 epochs, 1 thread) and fit a model on toy logs; returns its path."""
    from oodd_logs.detect.fitting import FitConfig, fit_inference
    from oodd_logs.train.presets import get_preset
    from oodd_logs.train.loop import train_model

    train_p, val_p = os.path.join(folder, "train.mcap"), os.path.join(folder, "val.mcap")
    write_toy_log(train_p, episodes=6, steps=40, seed=1)
    write_toy_log(val_p, episodes=3, steps=40, seed=2)
    train, val = read_log(train_p), read_log(val_p)
    cfg = get_preset("tiny").train_config(epochs=3, seed=0, num_threads=1, device="cpu")
    art = train_model(train.episodes, val.episodes, train.header, cfg, preset="tiny")
    fit_inference(art, val.episodes, FitConfig.from_preset("tiny", num_threads=1, device="cpu"))
    path = os.path.join(folder, "model.fitted.pt")
    art.save(path)
    return path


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
