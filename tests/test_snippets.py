"""Tokens and snippets: standardisation, one-hot groups, layout, windows that never cross episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _dynamics_data import grid_episodes, make_episode, oscillator_episodes

from oodd_logs.errors import ConfigError, LogFormatError
from oodd_logs.io.spaces import SpaceSpec
from oodd_logs.model.snippets import FeatureEncoder, build_snippets, make_snippets, snippet_starts

BOX2 = SpaceSpec.box([-10, -10], [10, 10])


def test_box_features_are_standardised_with_training_statistics():
    eps = oscillator_episodes(5, 40, seed=0)
    enc = FeatureEncoder(BOX2, None).fit(eps)
    tok = np.concatenate([enc.encode(e) for e in eps])
    assert tok.dtype == np.float32 and tok.shape == (5 * 41, 2)
    np.testing.assert_allclose(tok.mean(axis=0), 0.0, atol=1e-5)
    np.testing.assert_allclose(tok.std(axis=0), 1.0, atol=1e-5)
    raw = np.concatenate([e.observations for e in eps]).astype(np.float64)
    np.testing.assert_allclose(enc.obs_mean_, raw.mean(axis=0))


def test_constant_feature_is_centred_not_scaled():
    obs = np.stack([np.linspace(0, 1, 11), np.full(11, 3.0)], axis=1).astype(np.float32)
    enc = FeatureEncoder(BOX2, None).fit([make_episode(0, obs)])
    assert enc.obs_std_[1] == 1.0
    moved = obs.copy()
    moved[:, 1] = 5.0
    np.testing.assert_allclose(enc.encode(make_episode(0, moved))[:, 1], 2.0)


def test_discrete_state_and_action_are_one_hot_and_final_action_is_zero():
    eps = grid_episodes(2, 10, seed=1)
    enc = FeatureEncoder(SpaceSpec.discrete(16), SpaceSpec.discrete(4), use_actions=True).fit(eps)
    tok = enc.encode(eps[0])
    assert tok.shape == (11, 20)
    np.testing.assert_array_equal(tok[:, :16].argmax(1), eps[0].observations)
    np.testing.assert_array_equal(tok[:, :16].sum(1), 1.0)
    np.testing.assert_array_equal(tok[:-1, 16:].argmax(1), eps[0].actions)
    np.testing.assert_array_equal(tok[-1, 16:], 0.0)  # the final observation has no action
    lay = enc.layout
    assert lay.continuous == () and lay.groups == ((0, 16),)
    assert lay.state_width == 16 and lay.action_width == 4 and lay.output_width == 16  # actions are not targets


def test_discrete_start_offset_and_multi_discrete_groups():
    space = SpaceSpec.discrete(3, start=-1)
    enc = FeatureEncoder(space, None).fit([make_episode(0, np.array([-1, 0, 1, 0]))])
    np.testing.assert_array_equal(enc.encode(make_episode(0, np.array([-1, 1])))[:, :3], [[1, 0, 0], [0, 0, 1]])
    md = SpaceSpec.multi_discrete([2, 3])
    enc = FeatureEncoder(md, None).fit([make_episode(0, np.array([[0, 2], [1, 0]]))])
    np.testing.assert_array_equal(enc.encode(make_episode(0, np.array([[1, 2]]))), [[0, 1, 0, 0, 1]])
    assert enc.layout.groups == ((0, 2), (2, 3))
    np.testing.assert_array_equal(enc.decode_state(np.zeros((1, 0)), np.array([[1, 2]])), [[1.0, 2.0]])


def test_out_of_range_discrete_value_is_a_clear_error():
    enc = FeatureEncoder(SpaceSpec.discrete(4), None).fit([make_episode(0, np.array([0, 1]))])
    with pytest.raises(LogFormatError, match=r"episode 7: observation value 9 at step 1 is outside Discrete\(4\)"):
        enc.encode(make_episode(7, np.array([0, 9])))


def test_box_actions_are_standardised_and_use_actions_needs_actions():
    with pytest.raises(ConfigError, match="no actions"):
        FeatureEncoder(BOX2, None, use_actions=True)
    rng = np.random.default_rng(0)
    eps = [make_episode(i, rng.normal(size=(9, 2)).astype(np.float32), rng.normal(3, 2, size=(8, 1))) for i in range(20)]
    enc = FeatureEncoder(BOX2, SpaceSpec.box([-9], [9]), use_actions=True).fit(eps)
    act = np.concatenate([enc.encode(e)[:-1, 2] for e in eps])
    assert abs(act.mean()) < 1e-6 and abs(act.std() - 1) < 1e-6
    assert FeatureEncoder(BOX2, SpaceSpec.box([-9], [9]), use_actions=False).fit(eps).encode(eps[0]).shape == (9, 2)


def test_encoder_dict_is_plain_json_and_round_trips():
    eps = grid_episodes(3, 12, seed=2)
    enc = FeatureEncoder(SpaceSpec.discrete(16), SpaceSpec.discrete(4), use_actions=True).fit(eps)
    d = json.loads(json.dumps(enc.to_dict()))  # only plain types survive this
    back = FeatureEncoder.from_dict(d)
    np.testing.assert_array_equal(back.encode(eps[1]), enc.encode(eps[1]))
    box = FeatureEncoder(BOX2, None).fit(oscillator_episodes(2, 10, seed=3))
    back = FeatureEncoder.from_dict(json.loads(json.dumps(box.to_dict())))
    np.testing.assert_array_equal(back.obs_mean_, box.obs_mean_)
    np.testing.assert_array_equal(back.obs_std_, box.obs_std_)


def test_snippet_starts_and_windows():
    np.testing.assert_array_equal(snippet_starts(10, 4, 1), np.arange(7))
    np.testing.assert_array_equal(snippet_starts(10, 4, 3), [0, 3, 6])
    assert snippet_starts(3, 4, 1).size == 0
    tok = np.arange(30, dtype=np.float32).reshape(10, 3)
    snip = make_snippets(tok, 4, 2)
    assert snip.shape == (4, 4, 3) and snip.flags.c_contiguous
    for k, s in enumerate(snippet_starts(10, 4, 2)):
        np.testing.assert_array_equal(snip[k], tok[s : s + 4])
    assert make_snippets(tok[:3], 4).shape == (0, 4, 3)
    with pytest.raises(ConfigError):
        snippet_starts(10, 4, 0)


def test_build_snippets_never_crosses_episodes_and_reports_short_ones():
    eps = oscillator_episodes(3, 20, seed=4) + oscillator_episodes(1, 4, seed=5)  # last: 5 observations
    enc = FeatureEncoder(BOX2, None).fit(eps)
    ss = build_snippets(eps, enc, 8, stride=2)
    assert ss.too_short == [(3, 5)]
    assert len(ss) == 3 * len(snippet_starts(21, 8, 2))
    for k in range(len(ss)):
        tok = enc.encode(eps[ss.episode[k]])
        np.testing.assert_array_equal(ss.snippets[k], tok[ss.start[k] : ss.start[k] + 8])
    assert (ss.start + 8 <= 21).all()
