"""Shared tiny fixtures: small episode logs written with the real writer, one tiny trained model,
and a helper that runs the command line in-process."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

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


@dataclass(frozen=True)
class TinyModel:
    """Paths of the suite's tiny model and its logs; read-only: copy a file before changing it."""

    dir: Path
    train: str  #: toy log, 6 episodes of 40 steps (seed 1)
    val: str  #: toy log, 3 episodes of 40 steps (seed 2)
    model: str  #: trained (tiny preset, 3 epochs, seed 0), not fitted
    fitted: str  #: the same model with its masks and detectors fitted on ``val``

    def read(self):
        """``(train, val)`` as read by :func:`oodd_logs.io.reader.read_log`."""
        from oodd_logs.io.reader import read_log

        return read_log(self.train), read_log(self.val)


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory) -> TinyModel:
    """The one tiny model the suite trains: small toy logs, a few seconds on one thread."""
    from oodd_logs.detect.fitting import FitConfig, fit_inference
    from oodd_logs.train.loop import train_model
    from oodd_logs.train.presets import get_preset

    d = tmp_path_factory.mktemp("tiny-model")
    write_toy_log(d / "train.mcap", episodes=6, steps=40, seed=1)
    write_toy_log(d / "val.mcap", episodes=3, steps=40, seed=2)
    found = TinyModel(d, str(d / "train.mcap"), str(d / "val.mcap"), str(d / "model.pt"), str(d / "model.fitted.pt"))
    train, val = found.read()
    cfg = get_preset("tiny").train_config(epochs=3, seed=0, num_threads=1, device="cpu")
    art = train_model(train.episodes, val.episodes, train.header, cfg, preset="tiny")
    art.save(found.model)
    fit_inference(art, val.episodes, FitConfig.from_preset("tiny", num_threads=1, device="cpu"))
    art.save(found.fitted)
    return found


def run_cli(args: list, code: int = 0):
    """Run ``oodd-logs ARGS`` in this process; assert its exit code and return click's result."""
    from click.testing import CliRunner

    from oodd_logs.cli.main import main

    r = CliRunner().invoke(main, [str(a) for a in args])
    assert r.exit_code == code, f"{args[0]} exited {r.exit_code}: {r.output}\n{r.exception!r}"
    return r
