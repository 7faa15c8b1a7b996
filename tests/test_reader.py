"""The log format round trip and every damaged-input case, on real files the tests make."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import write_toy_log

from oodd_logs.errors import LogFormatError
from oodd_logs.io.logformat import EpisodeWriter, LogHeader
from oodd_logs.io.reader import EpisodeLog, read_log
from oodd_logs.io.spaces import SpaceSpec


def test_round_trip_is_exact(toy_log):
    path, written = toy_log
    data = read_log(path)
    assert data.header.observation_space == written["header"].observation_space
    assert data.header.action_space == written["header"].action_space
    assert data.header.dt_ns == 20_000_000
    assert data.header.metadata["scenario"] == "toy"
    assert len(data.episodes) == 4
    for ep, obs, act in zip(data.episodes, written["obs"], written["act"], strict=True):
        np.testing.assert_array_equal(ep.observations, obs)
        assert ep.observations.dtype == np.float32
        np.testing.assert_array_equal(ep.actions, act)
        assert ep.complete and ep.num_steps == 30
        assert np.all(np.diff(ep.log_times_ns) == 20_000_000)
    assert data.episodes[1].log_times_ns[0] == data.episodes[0].log_times_ns[-1] + 20_000_000
    assert not data.report.damaged and data.report.warnings == []


def test_round_trip_multidimensional_and_multidiscrete(tmp_path):
    obs_space = SpaceSpec.multi_discrete([3, 5])
    act_space = SpaceSpec.box(np.full((2, 3), -1.0), np.full((2, 3), 1.0))
    header = LogHeader("Multi-v0", obs_space, act_space, 10_000_000, {})
    rng = np.random.default_rng(1)
    obs = rng.integers(0, [3, 5], size=(11, 2))
    acts = rng.uniform(-1, 1, size=(10, 2, 3)).astype(np.float32)
    with EpisodeWriter(tmp_path / "m.mcap", header) as w:
        w.begin_episode()
        for t in range(10):
            w.add_step(obs[t], acts[t], 0.5, False, False, False)
        w.end_episode(obs[10])
    ep = read_log(tmp_path / "m.mcap").episodes[0]
    np.testing.assert_array_equal(ep.observations, obs)
    np.testing.assert_array_equal(ep.actions, acts)
    assert ep.actions.shape == (10, 2, 3)
    assert read_log(tmp_path / "m.mcap").header.action_space == act_space


def test_labels_and_onset(tmp_path):
    path = tmp_path / "p.mcap"
    written = write_toy_log(path, onset=12)
    ep = read_log(path).episodes[0]
    np.testing.assert_array_equal(ep.perturbed, written["pert"][0])
    assert ep.onset_step == 12
    assert not ep.observation_perturbed[12] and ep.observation_perturbed[13]


def test_log_written_with_plain_mcap_reads_back(tmp_path):
    """A compatible log written from docs/log-format.md with the mcap library alone."""
    from mcap.writer import Writer

    path = tmp_path / "plain.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(name="oodd_logs.EpisodeStep", encoding="jsonschema", data=b'{"type":"object"}')
        cid = w.register_channel(topic="/episode", message_encoding="json", schema_id=sid)
        space = {"type": "box", "shape": [1], "dtype": "float32", "low": ["-inf"], "high": ["inf"]}
        w.add_metadata("oodd.log", {
            "env_id": "Plain-v0", "observation_space": json.dumps(space),
            "action_space": json.dumps({"type": "discrete", "n": 2}), "dt_ns": "100000000",
        })
        for ep in range(2):
            w.add_metadata("oodd.episode", {"episode_id": str(ep)})
            for step in range(6):
                t = (ep * 6 + step) * 100_000_000
                last = step == 5
                msg = {"episode_id": ep, "step": step, "observation": [step * 0.5], "action": None if last else step % 2,
                       "reward": None if last else 1.0, "terminated": False, "truncated": step == 4, "perturbed": False}
                w.add_message(channel_id=cid, log_time=t, data=json.dumps(msg).encode(), publish_time=t, sequence=step)
        w.finish()
    data = read_log(path)
    assert data.header.env_id == "Plain-v0"
    assert [e.num_steps for e in data.episodes] == [5, 5]
    np.testing.assert_array_equal(data.episodes[1].observations[:, 0], np.arange(6) * 0.5)
    np.testing.assert_array_equal(data.episodes[0].actions, [0, 1, 0, 1, 0])
    assert data.episodes[0].truncations[4]


def test_empty_file(tmp_path):
    p = tmp_path / "empty.mcap"
    p.write_bytes(b"")
    with pytest.raises(LogFormatError, match="empty.mcap: file is empty"):
        read_log(p)


def test_not_mcap(tmp_path):
    p = tmp_path / "notes.mcap"
    p.write_text("these are not the logs you are looking for")
    with pytest.raises(LogFormatError, match="notes.mcap: not an MCAP file"):
        read_log(p)


def test_missing_file(tmp_path):
    with pytest.raises(LogFormatError, match="no such file"):
        read_log(tmp_path / "nope.mcap")


def test_mcap_without_episode_topic_names_its_topics(tmp_path):
    from mcap.writer import Writer

    p = tmp_path / "other.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel(topic="/odom", message_encoding="json", schema_id=0)
        w.add_message(channel_id=cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    with pytest.raises(LogFormatError, match=r"other.mcap: .*topics in file: /odom"):
        read_log(p)


def test_truncated_mid_chunk_salvages_complete_chunks(tmp_path):
    path = tmp_path / "full.mcap"
    # Small chunks so one episode spans several: the cut lands inside an episode.
    write_toy_log(path, episodes=6, steps=200, chunk_size=2000)
    full = read_log(path)
    raw = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: int(len(raw) * 0.6)])
    data = read_log(cut)
    rep = data.report
    assert rep.truncated and rep.damaged
    assert 0 < rep.messages_read < sum(e.num_observations for e in full.episodes)
    assert len(rep.cut_episodes) == 1
    cut_id = rep.cut_episodes[0]
    # Complete episodes before the cut are exact; the cut one is a prefix.
    for ep in data.episodes:
        ref = full.episodes[ep.episode_id]
        if ep.episode_id == cut_id:
            assert not ep.complete
            np.testing.assert_array_equal(ep.observations, ref.observations[: ep.num_observations])
        else:
            np.testing.assert_array_equal(ep.observations, ref.observations)
    text = " ".join(rep.warnings)
    assert f"episode {cut_id} was cut" in text and "recovered" in text and "cut.mcap" in text


def test_writer_that_never_finished(tmp_path):
    path = tmp_path / "crashed.mcap"
    write_toy_log(path, episodes=3, finish=False, atomic=False)
    data = read_log(path)
    assert data.report.truncated
    # every episode was flushed at its end, so all three survive
    assert len(data.episodes) == 3 and all(e.complete for e in data.episodes)


def test_corrupt_chunk_is_skipped_and_named(tmp_path):
    path = tmp_path / "c.mcap"
    write_toy_log(path, episodes=5, steps=40)
    raw = bytearray(path.read_bytes())
    # Find the chunks (opcode 0x06) by walking the records, and damage the third one's data.
    import struct

    pos, chunks = 8, []
    while pos + 9 <= len(raw):
        op = raw[pos]
        (length,) = struct.unpack_from("<Q", raw, pos + 1)
        if op == 0x06:
            chunks.append((pos + 9, pos + 9 + length))
        if op == 0x02:
            break
        pos += 9 + length
    body, end = chunks[2]
    mid = (body + end) // 2
    raw[mid : mid + 16] = bytes(16)
    bad = tmp_path / "c_bad.mcap"
    bad.write_bytes(bytes(raw))
    data = read_log(bad)
    assert data.report.corrupt_chunks == 1
    assert sorted(e.episode_id for e in data.episodes) == [0, 1, 3, 4]
    assert any("chunk 3" in w and "corrupt" in w for w in data.report.warnings)
    assert path.read_bytes() != bytes(raw)  # input file itself untouched


def _write_steps(path, steps_obs):
    header = LogHeader("Toy-v0", SpaceSpec.box([-np.inf], [np.inf]), SpaceSpec.discrete(2), 1_000_000, {})
    with EpisodeWriter(path, header) as w:
        w.begin_episode()
        for step, o in steps_obs[:-1]:
            w._step = step
            w.add_step(np.array([o], np.float32), 0, 0.0, False, False, False)
        w._step = steps_obs[-1][0]
        w.end_episode(np.array([steps_obs[-1][1]], np.float32))


def test_missing_steps_split_the_episode(tmp_path):
    p = tmp_path / "gap.mcap"
    _write_steps(p, [(s, float(s)) for s in list(range(0, 10)) + list(range(15, 25))])
    data = read_log(p)
    assert [(e.first_step, e.num_observations) for e in data.episodes] == [(0, 10), (15, 10)]
    assert any("steps 10-14 missing" in w for w in data.report.warnings)


def test_nonfinite_observations_split_around_them(tmp_path):
    p = tmp_path / "nan.mcap"
    vals = [float(s) for s in range(20)]
    vals[7] = float("nan")
    vals[8] = float("inf")
    _write_steps(p, list(enumerate(vals)))
    data = read_log(p)
    assert [(e.first_step, e.num_observations) for e in data.episodes] == [(0, 7), (9, 11)]
    assert all(np.isfinite(e.observations).all() for e in data.episodes)
    assert any("non-finite observation at step(s) 7-8" in w for w in data.report.warnings)


def test_streaming_yields_before_the_file_ends(tmp_path):
    path = tmp_path / "s.mcap"
    write_toy_log(path, episodes=3)
    it = EpisodeLog(path).iter_episodes()
    first = next(it)
    assert first.episode_id == 0 and first.complete
