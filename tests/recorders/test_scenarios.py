"""record_scenario and ``oodd-logs record``: reproducible bytes, ground truth, refusals, interruption."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from click.testing import CliRunner

from oodd_logs.cli.main import main
from oodd_logs.errors import ConfigError
from oodd_logs.io.reader import read_log
from oodd_logs.recorders import episode_seed, make_scenario_env, record_scenario


@pytest.mark.parametrize(
    "scenario,kw",
    [
        ("cartpole", dict(noise=0.01, perturb="length=1.4", onset=(20, 40), max_steps=60)),
        ("mountaincar", dict(noise=0.01, perturb="force=0.5")),
        ("gridworld", dict(stochasticity=0.2, perturb="rotation=90")),
    ],
)
def test_same_seed_gives_identical_bytes(tmp_path, scenario, kw):
    a, b, c = (str(tmp_path / f"{n}.mcap") for n in "abc")
    record_scenario(scenario, a, episodes=3, seed=11, **kw)
    record_scenario(scenario, b, episodes=3, seed=11, **kw)
    record_scenario(scenario, c, episodes=3, seed=12, **kw)
    with open(a, "rb") as fa, open(b, "rb") as fb, open(c, "rb") as fc:
        da, db, dc = fa.read(), fb.read(), fc.read()
    assert da == db
    assert da != dc


def test_log_content_and_ground_truth(tmp_path):
    out = str(tmp_path / "mc.mcap")
    s = record_scenario("mountaincar", out, episodes=4, seed=3, noise=0.005, perturb="gravity=1.25", onset=(20, 70))
    log = read_log(out)
    md = log.header.metadata
    assert md["scenario"] == "mountaincar" and md["env_id"] == "MountainCar-v0"
    assert md["noise_std"] == "0.005" and md["noise_components"] == "0"
    assert md["perturbation"] == "gravity=1.25" and md["perturbation_onset"] == "20:70"
    assert md["perturbation_multiplier"] == "1.25" and md["seed"] == "3"
    assert md["policy"].startswith("mountaincar-energy") and md["software_version"]
    assert len(log.episodes) == s.episodes == 4
    assert sum(e.num_steps for e in log.episodes) == s.steps
    for i, ep in enumerate(log.episodes):
        assert ep.metadata["seed"] == str(episode_seed(3, i))
        onset = int(ep.metadata["perturbation_onset_scheduled"])
        assert 20 <= onset <= 70
        np.testing.assert_array_equal(ep.perturbed, np.arange(ep.num_steps) >= onset)
        assert ep.onset_step == (onset if onset < ep.num_steps else None)
    assert s.perturbed_episodes == sum(e.onset_step is not None for e in log.episodes)


def test_episodes_independent_of_count(tmp_path):
    a, b = str(tmp_path / "a.mcap"), str(tmp_path / "b.mcap")
    record_scenario("gridworld", a, episodes=2, seed=5)
    record_scenario("gridworld", b, episodes=4, seed=5)
    ea, eb = read_log(a).episodes, read_log(b).episodes
    for x, y in zip(ea, eb[:2], strict=True):
        np.testing.assert_array_equal(x.observations, y.observations)
        np.testing.assert_array_equal(x.actions, y.actions)


def test_onset_beyond_end_is_unperturbed(tmp_path):
    out = str(tmp_path / "late.mcap")
    s = record_scenario("cartpole", out, episodes=2, seed=0, perturb="length=1.4", onset=(150, 250), max_steps=100)
    assert s.perturbed_episodes == 0 and s.perturbed_steps == 0
    assert all(not e.perturbed.any() for e in read_log(out).episodes)


def test_refuses_to_overwrite(tmp_path):
    out = tmp_path / "x.mcap"
    out.write_bytes(b"keep me")
    with pytest.raises(ConfigError, match="already exists"):
        record_scenario("gridworld", str(out), episodes=1, seed=0)
    assert out.read_bytes() == b"keep me"
    record_scenario("gridworld", str(out), episodes=1, seed=0, force=True)
    assert len(read_log(out).episodes) == 1


def test_interrupted_run_leaves_no_file(tmp_path):
    out = str(tmp_path / "int.mcap")
    calls = {"n": 0}

    def flaky(obs):
        calls["n"] += 1
        if calls["n"] > 15:  # inside the second episode (pushing right fells the pole in ~10 steps)
            raise KeyboardInterrupt
        return 1

    with pytest.raises(KeyboardInterrupt):
        record_scenario("cartpole", out, episodes=3, seed=0, policy=flaky)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(perturb="lenght=1.4"), "valid: .*length"),
        (dict(stochasticity=0.2), "gridworld scenario only"),
        (dict(onset=(3, 5)), "needs --perturb"),
        (dict(policy="nosuchmodule_xyz:fn"), "cannot import"),
        (dict(policy="sb3:/nonexistent/model.zip"), "sb3"),
        (dict(noise=-1.0), "noise"),
    ],
)
def test_bad_options(tmp_path, kw, match):
    with pytest.raises(ConfigError, match=match):
        record_scenario("cartpole", str(tmp_path / "bad.mcap"), episodes=1, seed=0, **kw)
    assert os.listdir(tmp_path) == []


def test_unknown_scenario(tmp_path):
    with pytest.raises(ConfigError, match="unknown scenario"):
        make_scenario_env("nosuch")


def test_other_gym_env_as_scenario(tmp_path):
    out = str(tmp_path / "pend.mcap")
    s = record_scenario(
        "Pendulum-v1", out, episodes=1, seed=0, noise=0.01, perturb="g=1.5", onset=(10, 10), max_steps=30
    )
    ep = read_log(out).episodes[0]
    assert s.env_id == "Pendulum-v1" and ep.num_steps == 30 and ep.onset_step == 10
    assert ep.actions.shape == (30, 1)


def test_user_policy_module_callable(tmp_path, monkeypatch):
    (tmp_path / "my_policy_mod.py").write_text(
        "calls = []\ndef act(obs):\n    return 1 if obs[2] + 0.5 * obs[3] > 0 else 0\nact.reset = calls.append\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    out = str(tmp_path / "user.mcap")
    s = record_scenario("cartpole", out, episodes=2, seed=0, policy="my_policy_mod:act", max_steps=80)
    import my_policy_mod

    assert s.policy == "my_policy_mod:act"
    assert my_policy_mod.calls == [episode_seed(0, 0), episode_seed(0, 1)]  # reset(seed) called per episode
    for ep in read_log(out).episodes:
        want = [my_policy_mod.act(o) for o in ep.observations[:-1]]
        np.testing.assert_array_equal(ep.actions, want)


def test_cli_record(tmp_path):
    out = str(tmp_path / "cli.mcap")
    args = [
        "record",
        "gridworld",
        "-o",
        out,
        "--episodes",
        "3",
        "--seed",
        "2",
        "--perturb",
        "rotation=90",
        "--onset",
        "5:9",
    ]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    assert "3 gridworld episode(s)" in res.stdout and "KiB" in res.stdout
    log = read_log(out)
    assert len(log.episodes) == 3 and log.header.metadata["perturbation"] == "rotation=90"
    again = CliRunner().invoke(main, args)
    assert again.exit_code == 1
    assert "already exists" in again.stderr and "Traceback" not in again.output
    forced = CliRunner().invoke(main, [*args, "--force", "--json"])
    assert forced.exit_code == 0
    doc = json.loads(forced.stdout)
    assert doc["episodes"] == 3 and doc["file_size"] == os.path.getsize(out)
    bad = CliRunner().invoke(main, ["record", "gridworld", "-o", out, "--force", "--onset", "x"])
    assert bad.exit_code == 1 and "--onset" in bad.stderr
