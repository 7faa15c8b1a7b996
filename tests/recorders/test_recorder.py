"""McapRecorder: transparent, exact round trip through the reader, finishes the file however it ends."""

from __future__ import annotations

import gc
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from oodd_logs.io.logformat import EpisodeWriter
from oodd_logs.io.reader import read_log
from oodd_logs.recorders import McapRecorder, PerturbationWrapper, env_dt_ns, make_header


class FakeEnv(gym.Env):
    """Box(3,) observations, MultiDiscrete([3, 2]) actions, random episode lengths, a ``push`` parameter."""

    metadata = {"render_fps": 10}

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-10.0, 10.0, shape=(3,), dtype=np.float32)
        self.action_space = spaces.MultiDiscrete([3, 2])
        self.push = 1.0
        self.x = np.zeros(3)
        self.t = 0
        self.length = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.normal(size=3)
        self.t = 0
        self.length = int(self.np_random.integers(5, 15))
        return self.x.astype(np.float32), {"t": 0}

    def step(self, action):
        a = np.asarray(action)
        self.x = 0.9 * self.x + self.push * 0.1 * (a[0] - 1) + 0.01 * self.np_random.normal(size=3)
        self.t += 1
        terminated = bool(self.t >= self.length and a[1] == 1)
        truncated = bool(self.t >= 2 * self.length)
        return self.x.astype(np.float32), float(self.x.sum()), terminated, truncated, {"t": self.t}


def _rollout(env, seeds, action_seed=0):
    """Run one episode per seed with seeded random actions; return everything the env returned."""
    act_rng = np.random.default_rng(action_seed)
    trace = []
    for s in seeds:
        obs, info = env.reset(seed=s)
        ep = {"obs": [obs], "act": [], "rew": [], "term": [], "trunc": [], "info": [info], "pert": []}
        done = False
        while not done:
            a = act_rng.integers([0, 0], [3, 2])
            obs, r, te, tr, info = env.step(a)
            ep["obs"].append(obs)
            ep["act"].append(a)
            ep["rew"].append(r)
            ep["term"].append(te)
            ep["trunc"].append(tr)
            ep["info"].append(info)
            ep["pert"].append(info.get("oodd_perturbed", False))
            done = te or tr
        trace.append(ep)
    return trace


def test_wrapper_is_transparent(tmp_path):
    seeds = [1, 2, 3, 4]
    plain = _rollout(PerturbationWrapper(FakeEnv(), "push", 3.0, onset=(2, 6)), seeds)
    rec = McapRecorder(PerturbationWrapper(FakeEnv(), "push", 3.0, onset=(2, 6)), str(tmp_path / "a.mcap"))
    recorded = _rollout(rec, seeds)
    rec.close()
    assert len(plain) == len(recorded)
    for p, r in zip(plain, recorded, strict=True):
        assert len(p["obs"]) == len(r["obs"])
        for a, b in zip(p["obs"], r["obs"], strict=True):
            assert a.dtype == b.dtype and np.array_equal(a, b)
        assert p["rew"] == r["rew"] and p["term"] == r["term"] and p["trunc"] == r["trunc"]
        assert [set(i) for i in p["info"]] == [set(i) for i in r["info"]]


def test_recorded_file_reads_back_exactly(tmp_path):
    path = tmp_path / "round.mcap"
    env = PerturbationWrapper(FakeEnv(), "push", 3.0, onset=(2, 6))
    rec = McapRecorder(env, str(path), scenario_metadata={"scenario": "fake", "seed": 7})
    trace = _rollout(rec, [10, 11, 12])
    rec.close()
    log = read_log(path)
    assert not log.report.damaged
    assert log.header.metadata["scenario"] == "fake" and log.header.metadata["seed"] == "7"
    assert log.header.metadata["software_version"]
    assert log.header.dt_ns == 100_000_000  # render_fps 10
    assert len(log.episodes) == 3
    for ep, tr in zip(log.episodes, trace, strict=True):
        np.testing.assert_array_equal(ep.observations, np.stack(tr["obs"]))
        np.testing.assert_array_equal(ep.actions, np.stack(tr["act"]))
        np.testing.assert_array_equal(ep.rewards, np.asarray(tr["rew"]))
        np.testing.assert_array_equal(ep.terminations, tr["term"])
        np.testing.assert_array_equal(ep.truncations, tr["trunc"])
        np.testing.assert_array_equal(ep.perturbed, tr["pert"])
        assert ep.metadata["seed"] == str([10, 11, 12][ep.episode_id])
        onset = int(ep.metadata["perturbation_onset_scheduled"])
        assert 2 <= onset <= 6
        # ground truth: transition t perturbed iff t >= onset
        np.testing.assert_array_equal(ep.perturbed, np.arange(ep.num_steps) >= onset)


def test_writer_given_is_used_and_finished(tmp_path):
    env = FakeEnv()
    path = str(tmp_path / "w.mcap")
    writer = EpisodeWriter(path, make_header(env, {"scenario": "given"}), atomic=True)
    rec = McapRecorder(env, writer)
    _rollout(rec, [0])
    assert not os.path.exists(path)  # atomic: still under the temporary name
    rec.close()
    assert os.path.exists(path) and not os.path.exists(path + ".tmp")
    assert read_log(path).header.metadata["scenario"] == "given"


def test_default_is_non_atomic_and_salvageable_while_open(tmp_path):
    path = str(tmp_path / "live.mcap")
    rec = McapRecorder(FakeEnv(), path)
    _rollout(rec, [0])  # one complete episode: flushed
    rec.reset(seed=1)
    rec.step(np.array([1, 0]))  # an episode in progress, not flushed
    live = read_log(path)
    assert live.report.truncated and len(live.episodes) == 1
    rec.close()
    done = read_log(path)
    assert not done.report.damaged and len(done.episodes) == 2
    assert done.episodes[1].num_steps == 1  # ended at its last observation by close()


def test_reset_mid_episode_ends_it(tmp_path):
    path = str(tmp_path / "mid.mcap")
    rec = McapRecorder(FakeEnv(), path)
    rec.reset(seed=0)
    for _ in range(3):
        rec.step(np.array([2, 0]))
    rec.reset(seed=1)
    rec.step(np.array([0, 0]))
    rec.close()
    eps = read_log(path).episodes
    assert [e.num_steps for e in eps] == [3, 1]
    assert not eps[0].terminations.any() and not eps[0].truncations.any()


def test_finishes_on_garbage_collection(tmp_path):
    path = str(tmp_path / "gc.mcap")
    rec = McapRecorder(FakeEnv(), path)
    _rollout(rec, [0, 1])
    del rec
    gc.collect()
    log = read_log(path)
    assert not log.report.damaged and len(log.episodes) == 2


def test_finishes_at_interpreter_exit(tmp_path):
    path = str(tmp_path / "exit.mcap")
    code = (
        "import gymnasium as gym\n"
        "from oodd_logs.recorders import McapRecorder\n"
        f"env = McapRecorder(gym.make('CartPole-v1'), {path!r})\n"
        "env.reset(seed=0)\n"
        "for _ in range(5): env.step(0)\n"
        "_keep = env  # never closed\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    log = read_log(path)
    assert not log.report.damaged
    assert [e.num_steps for e in log.episodes] == [5]


def test_step_before_reset_and_after_close_are_errors(tmp_path):
    rec = McapRecorder(FakeEnv(), str(tmp_path / "e.mcap"))
    with pytest.raises(RuntimeError):
        rec.step(np.array([0, 0]))
    rec.close()
    with pytest.raises(RuntimeError):
        rec.reset(seed=0)


def test_abort_removes_atomic_file(tmp_path):
    path = str(tmp_path / "ab.mcap")
    rec = McapRecorder(FakeEnv(), path, atomic=True)
    _rollout(rec, [0])
    rec.abort()
    assert not os.path.exists(path) and not os.path.exists(path + ".tmp")


def test_dt_from_env():
    assert env_dt_ns(gym.make("CartPole-v1")) == 20_000_000  # tau
    assert env_dt_ns(gym.make("Pendulum-v1")) == 50_000_000  # dt
    assert env_dt_ns(gym.make("MountainCar-v0")) == round(1e9 / 30)  # render_fps

    class Bare(FakeEnv):
        metadata = {}

    assert env_dt_ns(Bare()) == 20_000_000


def test_fast_step_encoding_matches_json_dumps():
    import json

    from oodd_logs.io.logformat import encode_step

    rng = np.random.default_rng(0)
    specials = [0.0, -0.0, 1e-300, 5e-324, 1.5e300, 1e16, 123456789.0, float("nan"), float("inf"), -float("inf")]
    for i in range(300):
        obs = (rng.standard_normal(int(rng.integers(1, 6))) * 10.0 ** rng.integers(-8, 8)).tolist()
        if i % 3 == 0:
            obs[0] = specials[i % len(specials)]
        with np.errstate(over="ignore"):  # huge values become float32 inf: also a case to cover
            obs_f32 = np.asarray(obs, dtype=np.float32).tolist()
        action = [None, int(rng.integers(-5, 5)), rng.integers(0, 9, size=2).tolist(), [float(rng.normal())]][i % 4]
        reward = [None, float(rng.normal()), specials[i % len(specials)], 1.0][i % 4]
        flags = [bool(b) for b in rng.integers(0, 2, size=3)]
        for o in (obs, obs_f32, int(rng.integers(0, 100))):
            msg = {
                "episode_id": i,
                "step": i * 7,
                "observation": o,
                "action": action,
                "reward": reward,
                "terminated": flags[0],
                "truncated": flags[1],
                "perturbed": flags[2],
            }
            want = json.dumps(msg, separators=(",", ":")).encode()
            assert encode_step(i, i * 7, o, action, reward, *flags) == want


def test_unsupported_space_is_a_clear_error(tmp_path):
    from oodd_logs.errors import ConfigError

    class DictEnv(FakeEnv):
        def __init__(self) -> None:
            super().__init__()
            self.observation_space = spaces.Dict({"a": spaces.Discrete(2)})

    path = str(tmp_path / "dict.mcap")
    with pytest.raises(ConfigError, match="dict.mcap.*Dict"):
        McapRecorder(DictEnv(), path)
    assert not os.path.exists(path)


def test_writer_aborted_by_its_owner_is_left_alone(tmp_path):
    env = FakeEnv()
    path = str(tmp_path / "own.mcap")
    writer = EpisodeWriter(path, make_header(env), atomic=True)
    rec = McapRecorder(env, writer)
    rec.reset(seed=0)
    rec.step(np.array([1, 0]))
    writer.abort()
    rec.close()  # must not write to the aborted writer
    assert not os.path.exists(path) and not os.path.exists(path + ".tmp")
