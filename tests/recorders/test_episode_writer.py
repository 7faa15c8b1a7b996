"""EpisodeWriter builds its MCAP records itself: the file must equal what mcap's own Writer makes.

The reference below is the plain-``mcap`` way to write the documented format (``Writer`` with its
defaults, one ``add_message`` per step, messages from ``json.dumps``), i.e. what EpisodeWriter did
before it built chunks in bulk. Equal bytes mean equal messages, chunking, indexes, statistics,
summary and CRCs, so every mcap reader and the salvage logic see exactly the same file.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from oodd_logs.io.logformat import (
    EPISODE_METADATA,
    EPISODE_TOPIC,
    LOG_METADATA,
    STEP_SCHEMA,
    STEP_SCHEMA_NAME,
    EpisodeWriter,
    LogHeader,
    encode_value,
    value_text,
)
from oodd_logs.io.reader import read_log
from oodd_logs.io.spaces import SpaceSpec

DT = 20_000_000
START = 1_767_225_600_000_000_000


def _reference(path, header, episodes, chunk_size):
    """The format written with mcap's Writer, one add_message per step."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        w.start(profile="", library=f"oodd-logs {header.metadata.get('software_version', '')}".strip())
        sid = w.register_schema(name=STEP_SCHEMA_NAME, encoding="jsonschema", data=json.dumps(STEP_SCHEMA).encode())
        ch = w.register_channel(topic=EPISODE_TOPIC, message_encoding="json", schema_id=sid)
        w.add_metadata(LOG_METADATA, header.to_metadata())
        clock = START
        for eid, (md, steps, final, final_pert) in enumerate(episodes):
            w.add_metadata(EPISODE_METADATA, {**md, "episode_id": str(eid), "start_time_ns": str(clock)})
            rows = [(o, a, r, te, tr, p) for o, a, r, te, tr, p in steps] + [
                (final, None, None, False, False, final_pert)
            ]
            for step, (o, a, r, te, tr, p) in enumerate(rows):
                act = None if a is None or header.action_space is None else encode_value(header.action_space, a)
                msg = {
                    "episode_id": eid,
                    "step": step,
                    "observation": encode_value(header.observation_space, o),
                    "action": act,
                    "reward": None if r is None else float(r),
                    "terminated": te,
                    "truncated": tr,
                    "perturbed": p,
                }
                data = json.dumps(msg, separators=(",", ":")).encode()
                w.add_message(channel_id=ch, log_time=clock, data=data, publish_time=clock, sequence=step)
                clock += header.dt_ns
            w.flush()
        w.finish()


def _ours(path, header, episodes, chunk_size):
    w = EpisodeWriter(path, header, chunk_size=chunk_size, atomic=False)
    for md, steps, final, final_pert in episodes:
        w.begin_episode(md)
        for o, a, r, te, tr, p in steps:
            w.add_step(o, a, r, te, tr, p)
        w.end_episode(final, final_pert)
    w.finish()


def _episodes(rng, obs_fn, act_fn, n_episodes, max_len):
    eps = []
    for i in range(n_episodes):
        n = int(rng.integers(1, max_len))
        onset = int(rng.integers(0, n + 2))
        steps = [
            (obs_fn(), act_fn(), float(rng.normal()), False, t == n - 1 and i % 2 == 0, t >= onset) for t in range(n)
        ]
        eps.append(({"seed": str(i), "note": "é"}, steps, obs_fn(), n >= onset))
    return eps


def _box_obs(rng):
    specials = [np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-40, 3e38]

    def obs():
        x = (rng.standard_normal((2, 3)) * 10.0 ** rng.integers(-6, 6)).astype(np.float32)
        if rng.random() < 0.05:
            x[0, 0] = specials[int(rng.integers(len(specials)))]
        return x

    return obs


CASES = {
    "box-multidiscrete": (
        lambda: LogHeader(
            "Fake-v0",
            SpaceSpec.box(np.full((2, 3), -np.inf), np.full((2, 3), np.inf)),
            SpaceSpec.multi_discrete([3, 2]),
            DT,
            {"software_version": "9.9"},
        ),
        lambda rng: (_box_obs(rng), lambda: rng.integers(0, [3, 2])),
    ),
    "discrete-discrete": (
        lambda: LogHeader("Grid-v0", SpaceSpec.discrete(100), SpaceSpec.discrete(4), DT, {}),
        lambda rng: (lambda: int(rng.integers(100)), lambda: np.int64(rng.integers(4))),
    ),
    "no-actions": (
        lambda: LogHeader("Obs-v0", SpaceSpec.box([-1.0], [1.0]), None, DT, {"k": "v"}),
        lambda rng: (lambda: np.array([rng.random()], np.float64), lambda: None),
    ),
}


@pytest.mark.parametrize("chunk_size", [64, 3000, 1 << 20])
@pytest.mark.parametrize("case", list(CASES))
def test_bytes_equal_mcap_writer(tmp_path, case, chunk_size):
    make_header, make_fns = CASES[case]
    rng = np.random.default_rng([3, chunk_size])
    obs_fn, act_fn = make_fns(rng)
    episodes = _episodes(rng, obs_fn, act_fn, n_episodes=6, max_len=60)
    header = make_header()
    ref, ours = tmp_path / "ref.mcap", tmp_path / "ours.mcap"
    _reference(str(ref), header, episodes, chunk_size)
    _ours(str(ours), header, episodes, chunk_size)
    assert ours.read_bytes() == ref.read_bytes()
    # And the file is a good MCAP: plain mcap reads every message back, summary included.
    with open(ours, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        n = sum(1 for _ in reader.iter_messages())
    assert n == summary.statistics.message_count == sum(len(s) + 1 for _, s, _, _ in episodes)
    assert read_log(ours).report.messages_read == n  # (non-finite observations split episodes there)


def test_empty_file_equals_mcap_writer(tmp_path):
    header = CASES["discrete-discrete"][0]()
    _reference(str(tmp_path / "ref.mcap"), header, [], 1 << 20)
    _ours(str(tmp_path / "ours.mcap"), header, [], 1 << 20)
    assert (tmp_path / "ours.mcap").read_bytes() == (tmp_path / "ref.mcap").read_bytes()


def test_long_episode_is_written_in_chunks_before_it_ends(tmp_path):
    """A chunk closes once past chunk_size: an endless episode neither piles up in memory nor, if
    the process dies in it, loses more than its last chunk."""
    from mcap.exceptions import EndOfFile
    from mcap.stream_reader import StreamReader

    header = CASES["discrete-discrete"][0]()
    path = tmp_path / "long.mcap"
    w = EpisodeWriter(path, header, chunk_size=4096, atomic=False)
    w.begin_episode()
    for t in range(2000):
        w.add_step(t % 100, t % 4, 0.0, False, False, False)
    w._stream.flush()  # what the OS has if the process died now
    steps = []
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if type(rec).__name__ == "Message":
                    steps.append(json.loads(rec.data)["step"])
        except EndOfFile:  # no summary or footer yet: that is the point
            pass
    assert len(steps) > 1900 and steps == list(range(len(steps)))
    w.end_episode(5)
    w.finish()
    assert read_log(path).episodes[0].num_steps == 2000


@pytest.mark.parametrize(
    "space",
    [
        SpaceSpec.discrete(7),
        SpaceSpec.box(np.full(5, -np.inf), np.full(5, np.inf)),
        SpaceSpec.box(np.zeros((2, 2)), np.ones((2, 2)), dtype="float64"),
        SpaceSpec.multi_discrete([4, 9, 2]),
        None,
    ],
    ids=["discrete", "box32", "box64", "multi_discrete", "none"],
)
def test_value_text_is_json_dumps(space):
    rng = np.random.default_rng(5)
    specials = [np.nan, np.inf, -np.inf, -0.0, 5e-324, 1e300, 123456789.0, 1e16]
    for i in range(200):
        if space is None:
            v = None
        elif space.kind == "discrete":
            v = [int(rng.integers(7)), np.int64(rng.integers(7)), np.int32(3)][i % 3]
        elif space.kind == "multi_discrete":
            v = rng.integers(0, [4, 9, 2]) if i % 2 else rng.integers(0, [4, 9, 2]).tolist()
        else:
            x = rng.standard_normal(space.shape) * 10.0 ** rng.integers(-9, 9)
            if i % 3 == 0:
                x.flat[0] = specials[i % len(specials)]
            with np.errstate(over="ignore"):
                v = x.astype(space.dtype)
        want = "null" if space is None else json.dumps(encode_value(space, v), separators=(",", ":"))
        assert value_text(space)(v) == want
