"""``--policy sb3:PATH``: a saved Stable-Baselines3 model drives ``oodd-logs record``, deterministically."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from click.testing import CliRunner

sb3 = pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from oodd_logs.cli.main import main  # noqa: E402
from oodd_logs.errors import ConfigError  # noqa: E402
from oodd_logs.io.reader import read_log  # noqa: E402
from oodd_logs.recorders import load_policy, make_scenario_env  # noqa: E402

torch.set_num_threads(1)  # the machine is shared


@pytest.fixture(scope="module")
def ppo_path(tmp_path_factory):
    """A PPO trained for 256 CartPole steps (a fraction of a second once torch is warm), seeded."""
    path = tmp_path_factory.mktemp("sb3") / "ppo.zip"
    model = sb3.PPO(
        "MlpPolicy",
        "CartPole-v1",
        n_steps=128,
        batch_size=64,
        n_epochs=2,
        policy_kwargs=dict(net_arch=[32]),
        seed=0,
        device="cpu",
    )
    model.learn(total_timesteps=256)
    model.save(path)
    return path


def _record(out, policy, *extra):
    args = [
        "record",
        "cartpole",
        "-o",
        str(out),
        "--episodes",
        "2",
        "--seed",
        "4",
        "--noise",
        "0.01",
        "--policy",
        policy,
    ]
    return CliRunner().invoke(main, [*args, *extra])


def test_recorded_actions_are_the_models_deterministic_predictions(tmp_path, ppo_path):
    out = tmp_path / "sb3.mcap"
    res = _record(out, f"sb3:{ppo_path}")
    assert res.exit_code == 0, res.output
    log = read_log(out)
    assert log.header.metadata["policy"] == "sb3:PPO:ppo.zip"
    assert len(log.episodes) == 2
    model = sb3.PPO.load(ppo_path, device="cpu")
    actions = []
    for ep in log.episodes:
        want = [int(model.predict(o, deterministic=True)[0]) for o in ep.observations[:-1]]
        np.testing.assert_array_equal(ep.actions, want)
        actions += want
    assert set(actions) == {0, 1}  # the model really chooses: a constant action would prove little
    # Byte-identical on a second run, also with the algorithm named explicitly.
    again = tmp_path / "again.mcap"
    assert _record(again, f"sb3:PPO:{ppo_path}").exit_code == 0
    assert again.read_bytes() == out.read_bytes()


@pytest.mark.parametrize("algo", ["PPO", "A2C", "DQN"])
def test_algorithm_is_read_from_the_file(tmp_path, algo):
    """PPO and A2C share SB3's common policy module; the loader tells them apart."""
    path = tmp_path / f"{algo.lower()}.zip"
    kw = dict(n_steps=8, batch_size=8) if algo == "PPO" else dict(n_steps=8) if algo == "A2C" else dict(buffer_size=10)
    getattr(sb3, algo)("MlpPolicy", "CartPole-v1", seed=1, device="cpu", **kw).save(path)
    env, _ = make_scenario_env("cartpole")
    pol = load_policy(f"sb3:{path}", env, default="lqr")
    assert pol.name == f"sb3:{algo}:{path.name}"
    obs, _ = env.reset(seed=0)
    assert pol(obs) in (0, 1) and isinstance(pol(obs), int)


def _error(tmp_path, policy):
    res = _record(tmp_path / "x.mcap", policy)
    assert res.exit_code == 1, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --policy sb3:"), res.stderr
    assert "Traceback" not in res.output and not (tmp_path / "x.mcap").exists()
    return lines[0]


def test_bad_model_files_are_one_line_errors(tmp_path, ppo_path):
    assert "no such file" in _error(tmp_path, f"sb3:{tmp_path / 'missing.zip'}")
    text = tmp_path / "notes.zip"
    text.write_text("not a model")
    msg = _error(tmp_path, f"sb3:{text}")
    assert "not a Stable-Baselines3 model" in msg and str(text) in msg
    other = tmp_path / "other.zip"
    with zipfile.ZipFile(other, "w") as z:
        z.writestr("readme.txt", "hello")
    assert "no 'data' entry" in _error(tmp_path, f"sb3:{other}")
    # explicit algorithm, but the file is no model of it
    assert "cannot load as PPO" in _error(tmp_path, f"sb3:PPO:{text}")


def test_unknown_algorithm_is_a_one_line_error(tmp_path, ppo_path):
    msg = _error(tmp_path, f"sb3:FOO:{ppo_path}")
    assert "unknown algorithm 'FOO'" in msg and "PPO" in msg
    contrib = tmp_path / "qrdqn.zip"  # what an sb3-contrib model says about itself
    with zipfile.ZipFile(contrib, "w") as z:
        z.writestr("data", json.dumps({"policy_class": {"__module__": "sb3_contrib.qrdqn.policies"}}))
    msg = _error(tmp_path, f"sb3:{contrib}")
    assert "unknown algorithm" in msg and "sb3_contrib.qrdqn.policies" in msg and "sb3:ALGO:PATH" in msg


def test_model_for_another_env_is_refused(tmp_path):
    path = tmp_path / "mc.zip"
    sb3.DQN("MlpPolicy", "MountainCar-v0", buffer_size=10, seed=0, device="cpu").save(path)
    msg = _error(tmp_path, f"sb3:{path}")
    assert "observation space" in msg and "does not fit" in msg
    env, _ = make_scenario_env("mountaincar")
    assert load_policy(f"sb3:{path}", env, default="energy").name == "sb3:DQN:mc.zip"
    with pytest.raises(ConfigError, match="does not fit"):
        load_policy(f"sb3:{path}", make_scenario_env("gridworld")[0], default="shortest-path")
