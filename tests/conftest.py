"""Shared tiny fixtures: small episode logs written with the real writer."""

from __future__ import annotations

import numpy as np
import pytest

from oodd_logs.io.logformat import EpisodeWriter, LogHeader
from oodd_logs.io.spaces import SpaceSpec


def write_toy_log(
    path,
    *,
    episodes: int = 4,
    steps: int = 30,
    seed: int = 0,
    chunk_size: int = 1 << 20,
    onset: int | None = None,
    finish: bool = True,
    atomic: bool = True,
) -> dict:
    """A log of a damped 2-D oscillator with a Discrete(3) action; returns what was written."""
    rng = np.random.default_rng(seed)
    header = LogHeader(
        "Toy-v0",
        SpaceSpec.box([-np.inf, -np.inf], [np.inf, np.inf]),
        SpaceSpec.discrete(3),
        20_000_000,
        {"seed": str(seed), "scenario": "toy"},
    )
    w = EpisodeWriter(path, header, chunk_size=chunk_size, atomic=atomic)
    written = {"obs": [], "act": [], "pert": []}
    for _ in range(episodes):
        w.begin_episode({"onset_step": "" if onset is None else str(onset)})
        x = rng.normal(size=2).astype(np.float32)
        obs, act, pert = [x], [], []
        for t in range(steps):
            a = int(rng.integers(3))
            p = onset is not None and t >= onset
            w.add_step(obs[-1], a, 1.0, False, t == steps - 1, p)
            k = 0.3 if p else 0.1
            nxt = np.array([obs[-1][0] + 0.1 * obs[-1][1], obs[-1][1] - k * obs[-1][0] + 0.01 * (a - 1)], np.float32)
            obs.append(nxt)
            act.append(a)
            pert.append(p)
        w.end_episode(obs[-1], pert[-1])
        written["obs"].append(np.stack(obs))
        written["act"].append(np.array(act))
        written["pert"].append(np.array(pert))
    if finish:
        w.finish()
    else:
        w._stream.close()  # simulate a writer that died before finish()
    written["header"] = header
    return written


@pytest.fixture
def toy_log(tmp_path):
    path = tmp_path / "toy.mcap"
    written = write_toy_log(path)
    return path, written
