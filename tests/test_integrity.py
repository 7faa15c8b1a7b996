"""Episode integrity: steps lost, duplicated or out of order in a damaged file are put right where
they can be, and always counted and named; nothing goes missing with ``damaged: false``.

The logs are written by the project's own writer (and by the plain mcap writer for foreign logs)
and damaged at the chunk level (chunks swapped, removed, duplicated; the summary left stale) and at
the message level (a message repeated, dropped or changed inside a chunk).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from _mcap_surgery import OP_MESSAGE, McapParts, message_body, message_fields
from click.testing import CliRunner
from conftest import write_toy_log

from oodd_logs.cli.main import main
from oodd_logs.io.foreign import ForeignLog
from oodd_logs.io.loginfo import describe_log
from oodd_logs.io.logspec import LogSpec
from oodd_logs.io.reader import INTEGRITY_FIELDS, read_log
from oodd_logs.model.snippets import snippet_starts
from oodd_logs.testing.foreign import MS, T0, write_json_log

EPISODES, STEPS = 3, 80  # 81 messages per episode, 243 in the file
MESSAGES = EPISODES * (STEPS + 1)


@pytest.fixture(scope="module")
def small_chunks(tmp_path_factory):
    """A clean log whose chunks hold about five steps each, what was written, and its read."""
    path = tmp_path_factory.mktemp("logs") / "clean.mcap"
    written = write_toy_log(path, episodes=EPISODES, steps=STEPS, chunk_size=800)
    return path, written, read_log(path)


@pytest.fixture(scope="module")
def one_chunk_per_episode(tmp_path_factory):
    """A clean log with the writer's default chunk size: each episode is one chunk."""
    path = tmp_path_factory.mktemp("logs") / "episodes.mcap"
    written = write_toy_log(path, episodes=EPISODES, steps=STEPS)
    return path, written, read_log(path)


def _steps(parts: McapParts, i: int) -> list[tuple[int, int]]:
    """(episode_id, step) of each message in chunk ``i``."""
    return [(m["episode_id"], m["step"]) for m in (json.loads(message_fields(b)[4]) for b in parts.chunk_messages(i))]


def _chunk_of(parts: McapParts, eid: int, step: int) -> int:
    return next(i for i in range(len(parts.chunks)) if (eid, step) in _steps(parts, i))


def _damage(tmp_path, src, edit, *, summary: bool = True):
    """A damaged copy of ``src``: ``edit(parts)`` then written; returns (path, parts, its message count)."""
    parts = McapParts.read(src)
    edit(parts)
    out = tmp_path / "damaged.mcap"
    parts.write(out, summary=summary)
    return out, parts, parts.message_count()


def _kept(data) -> int:
    return sum(e.num_observations for e in data.episodes)


def _check_runs(data, written) -> None:
    """Every run holds consecutive steps in order, exactly as written, at increasing log times."""
    for ep in data.episodes:
        ref = written["obs"][ep.episode_id][ep.first_step : ep.first_step + ep.num_observations]
        np.testing.assert_array_equal(ep.observations, ref)
        np.testing.assert_array_equal(ep.actions, written["act"][ep.episode_id][ep.first_step : ep.first_step + ep.num_steps])
        assert np.all(np.diff(ep.log_times_ns) == written["header"].dt_ns)


def _same_episodes(data, clean) -> None:
    """The same runs with the same contents (in any order: an episode is handed out once complete)."""
    assert sorted((e.episode_id, e.first_step, e.num_observations) for e in data.episodes) == [
        (e.episode_id, e.first_step, e.num_observations) for e in clean.episodes
    ]
    by_id = {e.episode_id: e for e in data.episodes}
    for ref in clean.episodes:
        got = by_id[ref.episode_id]
        np.testing.assert_array_equal(got.observations, ref.observations)
        np.testing.assert_array_equal(got.actions, ref.actions)
        np.testing.assert_array_equal(got.log_times_ns, ref.log_times_ns)
        assert got.complete


def _text(data) -> str:
    return "\n".join(data.report.warnings)


# ------------------------------------------------------------------------------------ clean
def test_a_clean_log_reports_no_damage_and_zero_counts(small_chunks, one_chunk_per_episode):
    for path, _written, data in (small_chunks, one_chunk_per_episode):
        assert not data.report.damaged and data.report.warnings == []
        assert data.report.integrity() == dict.fromkeys(INTEGRITY_FIELDS, 0)
        assert _kept(data) == MESSAGES == data.report.messages_read
        info = describe_log(path)
        assert info["damaged"] is False and info["damage"] is None
        assert info["lost_steps"] == 0 and info["duplicate_steps"] == 0 and info["out_of_order_steps"] == 0
        assert info["episodes"] == EPISODES and info["steps"] == EPISODES * STEPS


# ------------------------------------------------------------------------------------ chunks swapped
def test_swapped_chunks_inside_an_episode_are_put_back_in_order(tmp_path, small_chunks):
    path, written, clean = small_chunks
    parts = McapParts.read(path)
    i = _chunk_of(parts, 0, 30)
    moved = [s for _e, s in _steps(parts, i)]  # read after the next chunk's later steps
    out, _p, n = _damage(tmp_path, path, lambda p: p.swap(i, i + 1))
    data = read_log(out)
    rep = data.report
    assert rep.damaged and n == MESSAGES
    assert rep.out_of_order_steps == len(moved) and rep.lost_steps == 0 and rep.duplicate_steps == 0
    assert f"episode 0: step(s) {moved[0]}-{moved[-1]} read out of order; put back in step order" in _text(data)
    _same_episodes(data, clean)
    _check_runs(data, written)


def test_a_final_observation_read_before_its_episode_ends_it_no_sooner(tmp_path, small_chunks):
    """The chunk with episode 0's final observation swapped with one from its middle: the episode
    is handed out once every step is in, not split into a short complete part and a headless rest."""
    path, written, clean = small_chunks
    parts = McapParts.read(path)
    final, middle = _chunk_of(parts, 0, STEPS), _chunk_of(parts, 0, 40)
    out, _p, _n = _damage(tmp_path, path, lambda p: p.swap(middle, final))
    data = read_log(out)
    assert data.report.damaged and data.report.lost_steps == 0 and data.report.duplicate_steps == 0
    assert data.report.out_of_order_steps > 0 and data.report.cut_episodes == []
    _same_episodes(data, clean)
    info = describe_log(out)
    assert (info["episodes"], info["segments"], info["steps"]) == (EPISODES, EPISODES, EPISODES * STEPS)


def test_the_chunk_holding_the_channel_record_swapped_loses_nothing(tmp_path, one_chunk_per_episode):
    """Episode 0's chunk also holds the channel record: swapped behind episode 2's, the messages of
    episodes 2 and 1 come before the channel is declared. They used to vanish, without a word."""
    path, written, clean = one_chunk_per_episode
    out, _p, n = _damage(tmp_path, path, lambda p: p.swap(0, 2))
    data = read_log(out)
    assert n == MESSAGES and _kept(data) == MESSAGES
    assert data.report.damaged and data.report.orphan_messages == 2 * (STEPS + 1)
    assert f"{2 * (STEPS + 1)} message(s) on '/episode' came before its channel record" in _text(data)
    _same_episodes(data, clean)
    info = describe_log(out)
    assert (info["episodes"], info["steps"]) == (EPISODES, EPISODES * STEPS)


# ------------------------------------------------------------------------------------ chunks removed
def test_a_removed_chunk_is_counted_lost_and_splits_the_episode(tmp_path, small_chunks):
    path, written, _clean = small_chunks
    parts = McapParts.read(path)
    i = _chunk_of(parts, 1, 30)
    gone = [s for _e, s in _steps(parts, i)]
    out, _p, n = _damage(tmp_path, path, lambda p: p.remove(i), summary=False)
    data = read_log(out)
    rep = data.report
    assert rep.damaged and rep.lost_steps == len(gone) and rep.duplicate_steps == 0 and rep.out_of_order_steps == 0
    assert _kept(data) + rep.lost_steps == MESSAGES and _kept(data) == n
    assert f"episode 1: steps {gone[0]}-{gone[-1]} missing ({len(gone)} lost); split there" in _text(data)
    runs = [(e.first_step, e.num_observations) for e in data.episodes if e.episode_id == 1]
    assert runs == [(0, gone[0]), (gone[-1] + 1, STEPS - gone[-1])]
    _check_runs(data, written)
    # no snippet spans the gap: every snippet's steps are consecutive and none is a lost step
    for ep in data.episodes:
        for s in snippet_starts(ep.num_observations, 8):
            steps = np.arange(ep.first_step + s, ep.first_step + s + 8)
            assert not np.isin(steps, gone).any() if ep.episode_id == 1 else True


def test_a_removed_final_chunk_is_lost_by_the_log_clock(tmp_path, small_chunks):
    """Episode 0 without its last chunk: the next episode's start says how long it was."""
    path, written, _clean = small_chunks
    parts = McapParts.read(path)
    i = _chunk_of(parts, 0, STEPS)
    gone = [s for _e, s in _steps(parts, i)]
    out, _p, n = _damage(tmp_path, path, lambda p: p.remove(i))
    data = read_log(out)
    rep = data.report
    assert rep.lost_steps == len(gone) and rep.cut_episodes == [0] and rep.damaged
    assert _kept(data) + rep.lost_steps == MESSAGES
    assert f"episode 0 was cut after step {gone[0] - 1}: steps {gone[0]}-{STEPS} missing ({len(gone)} lost" in _text(data)
    _check_runs(data, written)


def test_the_last_episode_without_its_final_chunk_is_cut(tmp_path, small_chunks):
    path, _written, _clean = small_chunks
    parts = McapParts.read(path)
    i = _chunk_of(parts, EPISODES - 1, STEPS)
    out, _p, _n = _damage(tmp_path, path, lambda p: p.remove(i))
    data = read_log(out)
    # nothing follows it on the clock: at least its final observation is lost
    assert data.report.cut_episodes == [EPISODES - 1] and data.report.lost_steps == 1 and data.report.damaged
    assert f"episode {EPISODES - 1} was cut after" in _text(data) and "at least 1 step lost" in _text(data)


def test_a_missing_start_and_a_missing_episode_are_lost(tmp_path, small_chunks):
    path, written, _clean = small_chunks
    parts = McapParts.read(path)
    first = _chunk_of(parts, 0, 0)  # holds the schema and channel records too
    head = [s for e, s in _steps(parts, first)] + [s for e, s in _steps(parts, first + 1)]
    ep1 = [i for i in range(len(parts.chunks)) if any(e == 1 for e, _s in _steps(parts, i))]

    def edit(p):
        p.remove(first)
        p.remove(first + 1)
        for i in ep1:
            p.remove(i)

    out, _p, n = _damage(tmp_path, path, edit)
    data = read_log(out)
    rep = data.report
    assert rep.lost_steps == len(head) + STEPS + 1 and _kept(data) + rep.lost_steps == MESSAGES
    text = _text(data)
    assert f"episode 0: steps 0-{head[-1]} missing (its start is lost)" in text
    assert f"episode 1 was cut before its first step: no step read (its {STEPS + 1} steps are lost)" in text
    # episode 2 is complete at once; episode 0 waits for the end of the file (its start may come later)
    assert [(e.episode_id, e.first_step) for e in data.episodes] == [(2, 0), (0, head[-1] + 1)]
    _check_runs(data, written)


# ------------------------------------------------------------------------------------ chunks duplicated
@pytest.mark.parametrize("where", ["next to it", "after the episode ended"])
def test_a_duplicated_chunk_is_dropped_and_counted(tmp_path, small_chunks, where):
    path, written, clean = small_chunks
    parts = McapParts.read(path)
    i = _chunk_of(parts, 0, 30)
    copied = [s for _e, s in _steps(parts, i)]
    after = None if where == "next to it" else _chunk_of(parts, 2, 40)
    out, _p, n = _damage(tmp_path, path, lambda p: p.duplicate(i, after=after))
    data = read_log(out)
    rep = data.report
    assert rep.damaged and rep.duplicate_steps == len(copied) and rep.conflicting_steps == 0
    assert rep.lost_steps == 0 and rep.out_of_order_steps == 0
    assert _kept(data) + rep.duplicate_steps == n == MESSAGES + len(copied)
    assert f"episode 0: step(s) {copied[0]}-{copied[-1]} read more than once; {len(copied)} extra copies dropped" in _text(data)
    _same_episodes(data, clean)


def test_a_duplicated_episode_is_read_once(tmp_path, one_chunk_per_episode):
    """A whole episode's chunk twice used to read as 320 steps of 240."""
    path, _written, clean = one_chunk_per_episode
    out, _p, n = _damage(tmp_path, path, lambda p: p.duplicate(1, after=2))
    data = read_log(out)
    assert data.report.duplicate_steps == STEPS + 1 and _kept(data) + data.report.duplicate_steps == n
    assert "episode 1: step(s) 0-80 read more than once" in _text(data)
    _same_episodes(data, clean)
    info = describe_log(out)
    assert info["steps"] == EPISODES * STEPS and info["duplicate_steps"] == STEPS + 1 and info["damaged"] is True


# ------------------------------------------------------------------------------------ messages
def _edit_messages(parts: McapParts, chunk: int, edit) -> None:
    def inner(records):
        msgs = [b for op, b in records if op == OP_MESSAGE]
        others = [(op, b) for op, b in records if op != OP_MESSAGE]
        return others + [(OP_MESSAGE, b) for b in edit(msgs)]

    parts.edit_chunk(chunk, inner)


def test_a_message_repeated_inside_a_chunk(tmp_path, small_chunks):
    path, _written, clean = small_chunks
    parts = McapParts.read(path)
    i = _chunk_of(parts, 2, 50)
    out, _p, n = _damage(tmp_path, path, lambda p: _edit_messages(p, i, lambda m: m[:2] + [m[1]] + m[2:]))
    data = read_log(out)
    step = _steps(McapParts.read(path), i)[1][1]
    assert data.report.duplicate_steps == 1 and data.report.conflicting_steps == 0 and n == MESSAGES + 1
    assert f"episode 2: step(s) {step} read more than once; 1 extra copy dropped, the first kept" in _text(data)
    _same_episodes(data, clean)


def test_copies_that_disagree_are_named_and_the_first_is_kept(tmp_path, small_chunks):
    path, _written, clean = small_chunks
    parts = McapParts.read(path)
    i = _chunk_of(parts, 1, 20)

    def changed(msgs):
        cid, seq, t, pt, raw = message_fields(msgs[0])
        m = json.loads(raw)
        m["observation"] = [9.0, 9.0]
        return msgs + [message_body(cid, seq, t, pt, json.dumps(m).encode())]

    out, _p, _n = _damage(tmp_path, path, lambda p: _edit_messages(p, i, changed))
    data = read_log(out)
    step = _steps(parts, i)[0][1]
    assert data.report.duplicate_steps == 1 and data.report.conflicting_steps == 1
    assert f"episode 1: the copies of step(s) {step} disagree" in _text(data) and "the first read was kept" in _text(data)
    _same_episodes(data, clean)


def test_a_dropped_message_is_one_lost_step(tmp_path, small_chunks):
    path, written, _clean = small_chunks
    parts = McapParts.read(path)
    i = _chunk_of(parts, 0, 60)
    step = _steps(parts, i)[2][1]
    out, _p, n = _damage(tmp_path, path, lambda p: _edit_messages(p, i, lambda m: m[:2] + m[3:]))
    data = read_log(out)
    assert data.report.lost_steps == 1 and n == MESSAGES - 1 and _kept(data) == n
    assert f"episode 0: step {step} missing (1 lost); split there" in _text(data)
    assert [(e.first_step, e.num_observations) for e in data.episodes if e.episode_id == 0] == [(0, step), (step + 1, STEPS - step)]
    _check_runs(data, written)


def test_a_step_whose_log_time_goes_back_splits_the_episode(tmp_path, small_chunks):
    path, _written, _clean = small_chunks
    parts = McapParts.read(path)
    i = _chunk_of(parts, 0, 60)
    step = _steps(parts, i)[2][1]

    def back(msgs):
        cid, seq, t, pt, raw = message_fields(msgs[2])
        return msgs[:2] + [message_body(cid, seq, t - 10 * 20_000_000, pt, raw)] + msgs[3:]

    out, _p, _n = _damage(tmp_path, path, lambda p: _edit_messages(p, i, back))
    data = read_log(out)
    assert data.report.time_errors == 1 and data.report.damaged and data.report.lost_steps == 0
    assert f"episode 0: the log time of step(s) {step} is not after the previous step's; split there" in _text(data)
    assert [e.first_step for e in data.episodes if e.episode_id == 0] == [0, step]


def test_a_log_without_actions_is_checked_by_the_log_clock(tmp_path):
    """No final marker: an episode's length comes from the next one's start on the log clock."""
    from oodd_logs.io.logformat import EpisodeWriter, LogHeader
    from oodd_logs.io.spaces import SpaceSpec

    path = tmp_path / "no_actions.mcap"
    header = LogHeader("Toy-v0", SpaceSpec.box([-np.inf], [np.inf]), None, 1_000_000, {})
    with EpisodeWriter(path, header, chunk_size=400) as w:
        for _ in range(3):
            w.begin_episode()
            for k in range(40):
                w.add_step(np.array([k], np.float32), None, 0.0, False, False, False)
            w.end_episode(np.array([40], np.float32))
    clean = read_log(path)
    assert not clean.report.damaged and _kept(clean) == 3 * 41
    parts = McapParts.read(path)
    tail = sorted({_chunk_of(parts, 0, k) for k in range(30, 41)})  # the chunks from step 30 to the end
    gone = [s for i in tail for _e, s in _steps(parts, i)]
    assert len(gone) > 5 and gone[-1] == 40

    def edit(p):
        for i in tail:
            p.remove(i)

    out, _p, _n = _damage(tmp_path, path, edit)
    data = read_log(out)
    assert data.report.lost_steps == len(gone) and data.report.cut_episodes == [] and data.report.damaged
    assert f"episode 0: steps {gone[0]}-40 missing at its end ({len(gone)} lost, by the log clock)" in _text(data)
    assert _kept(data) + data.report.lost_steps == 3 * 41


# ------------------------------------------------------------------------------------ JSON output
def test_info_json_has_the_counts(tmp_path, small_chunks):
    path, _written, _clean = small_chunks
    parts = McapParts.read(path)
    a, b = _chunk_of(parts, 0, 30), _chunk_of(parts, 1, 30)

    def edit(p):
        p.duplicate(a, after=b)
        p.remove(b)

    out, _p, _n = _damage(tmp_path, path, edit)
    r = CliRunner().invoke(main, ["info", str(out), str(path), "--json"])
    assert r.exit_code == 0, r.output
    damaged, clean = json.loads(r.stdout)["files"]
    assert damaged["damaged"] is True and damaged["lost_steps"] == len(_steps(parts, b))
    assert damaged["duplicate_steps"] == len(_steps(parts, a)) and damaged["out_of_order_steps"] == 0
    assert "step(s) lost" in damaged["damage"] and "duplicate step(s) dropped" in damaged["damage"]
    assert clean["damaged"] is False and all(clean[k] == 0 for k in INTEGRITY_FIELDS)


def test_scan_json_has_the_counts_per_file(tmp_path, tiny_model):
    model = tiny_model.fitted
    log = tmp_path / "a.mcap"
    write_toy_log(log, episodes=2, steps=40, chunk_size=800)
    out, parts, _n = _damage(tmp_path, log, lambda p: p.duplicate(3))
    copied = len(_steps(parts, 3))
    base = ["scan", "--model", model, "--rerun", "none", "--device", "cpu", "--json"]
    r = CliRunner().invoke(main, [*base, str(out), str(log)])
    assert r.exit_code == 0, r.output
    damaged, clean = json.loads(r.stdout)["files"]
    assert damaged["damaged"] is True and damaged["duplicate_steps"] == copied and damaged["lost_steps"] == 0
    assert clean["damaged"] is False and all(clean[k] == 0 for k in INTEGRITY_FIELDS)
    r = CliRunner().invoke(main, [*base, str(log)])  # up to date: skipped, the counts not known
    (skipped,) = json.loads(r.stdout)["files"]
    assert skipped["status"] == "skipped" and all(skipped[k] is None for k in INTEGRITY_FIELDS)


# ------------------------------------------------------------------------------------ foreign logs
def _odometry_log(path, seconds: float = 4.0):
    """/odom at 50 Hz and /cmd at 10 Hz, in small chunks (about 14 messages each)."""
    msgs = [("/odom", T0 + k * 20 * MS, {"x": float(k), "v": float(k % 7)}) for k in range(int(seconds * 50))]
    msgs += [("/cmd", T0 + k * 100 * MS, {"u": float(k % 3)}) for k in range(int(seconds * 10))]
    write_json_log(path, sorted(msgs, key=lambda m: m[1]), chunk_size=600)


_SPEC = LogSpec(state=("/odom:x", "/odom:v"), action=("/cmd:u",), episode_gap_s=1.0)


def _foreign(tmp_path, edit=None):
    src = tmp_path / "robot.mcap"
    if not src.exists():
        _odometry_log(src)
    path = src
    parts = McapParts.read(src)
    if edit is not None:
        path, parts, _n = _damage(tmp_path, src, edit)
    log = ForeignLog(path, _SPEC)
    return log, list(log.iter_episodes()), parts


def _odom_times(parts: McapParts, i: int) -> list[int]:
    """Log times of the /odom messages in chunk ``i``."""
    fields = [message_fields(b) for b in parts.chunk_messages(i)]
    return [f[2] for f in fields if "x" in json.loads(f[4])]


def test_foreign_clean_log_has_zero_counts(tmp_path):
    log, eps, parts = _foreign(tmp_path)
    assert not log.report.damaged and log.report.integrity() == dict.fromkeys(INTEGRITY_FIELDS, 0)
    assert len(parts.chunks) > 10 and [e.num_observations for e in eps] == [200]  # 4 s of /odom at 50 Hz
    info = describe_log(tmp_path / "robot.mcap", _SPEC.to_dict())
    assert info["damaged"] is False and info["lost_steps"] == 0 and info["duplicate_steps"] == 0


@pytest.mark.parametrize("first", [False, True])
def test_foreign_swapped_chunks_are_sorted_and_counted(tmp_path, first):
    """Two chunks swapped in the middle, or the first (which holds the channel records) with the next."""
    _clean_log, clean, parts = _foreign(tmp_path)
    i = 0 if first else len(parts.chunks) // 2
    moved = len(parts.chunk_messages(i))
    log, eps, _p = _foreign(tmp_path, lambda p: p.swap(i, i + 1))
    rep = log.report
    assert rep.damaged and rep.out_of_order_steps == moved and rep.duplicate_steps == 0 and rep.lost_steps == 0
    assert rep.orphan_messages == (len(parts.chunk_messages(1)) if first else 0)
    assert "read out of time order; put back in order" in "\n".join(rep.warnings) and "episode 0: topic '/odom'" in "\n".join(rep.warnings)
    assert len(eps) == len(clean)
    for a, b in zip(eps, clean, strict=True):
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.actions, b.actions)


@pytest.mark.parametrize("far", [False, True])
def test_foreign_duplicated_chunk_is_dropped_and_counted(tmp_path, far):
    _clean_log, clean, parts = _foreign(tmp_path)
    i = 4
    copied = len(parts.chunk_messages(i))
    log, eps, damaged = _foreign(tmp_path, lambda p: p.duplicate(i, after=len(p.chunks) - 2 if far else None))
    rep = log.report
    assert rep.damaged and rep.duplicate_steps == copied and rep.conflicting_steps == 0 and rep.lost_steps == 0
    assert rep.out_of_order_steps == 0
    assert rep.messages_read == damaged.message_count() == parts.message_count() + copied
    assert "read more than once; the extra copies dropped, the first kept" in "\n".join(rep.warnings)
    for a, b in zip(eps, clean, strict=True):
        np.testing.assert_array_equal(a.observations, b.observations)


def test_foreign_removed_chunk_is_lost_steps_and_splits(tmp_path):
    _clean_log, clean, parts = _foreign(tmp_path)
    i = len(parts.chunks) // 2
    odom = _odom_times(parts, i)
    log, eps, _p = _foreign(tmp_path, lambda p: p.remove(i))
    rep = log.report
    # the grid is /odom's (50 Hz, anchored at its first message): one lost step per /odom message gone
    lost_steps = [(t - T0) // (20 * MS) for t in odom]
    assert rep.damaged and rep.lost_steps == len(lost_steps) and rep.duplicate_steps == 0
    assert f"step(s) {lost_steps[0]}-{lost_steps[-1]} ({len(lost_steps)} step(s) lost); split there" in "\n".join(rep.warnings)
    # split there: no run holds a lost step, so no snippet spans the silence
    for e in eps:
        assert not set(range(e.first_step, e.first_step + e.num_observations)) & set(lost_steps)
    assert sum(e.num_observations for e in eps) + rep.lost_steps == sum(e.num_observations for e in clean)
