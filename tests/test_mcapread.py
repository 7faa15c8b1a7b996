"""The MCAP record walker: every reader (episode logs, foreign logs, sidecars) reports the same
damage, with the same counters and warning texts, for the same damaged bytes."""

from __future__ import annotations

import struct

import pytest
from _mcap_surgery import OP_MESSAGE, McapParts
from conftest import write_toy_log

from oodd_logs.io.foreign import ForeignLog
from oodd_logs.io.logformat import EPISODE_TOPIC, LOG_METADATA
from oodd_logs.io.mcapread import OP_METADATA, Damage, file_topics, read_summary, walk
from oodd_logs.io.reader import EpisodeLog
from oodd_logs.view.sidecar import SIDECAR_FORMAT_VERSION, SIDECAR_METADATA, read_sidecar


def _string(s: str) -> bytes:
    return struct.pack("<I", len(s.encode())) + s.encode()


def _metadata_body(name: str, entries: dict[str, str]) -> bytes:
    kv = b"".join(_string(k) + _string(v) for k, v in entries.items())
    return _string(name) + struct.pack("<I", len(kv)) + kv


@pytest.fixture
def shared_log(tmp_path):
    """An episode log that also carries a sidecar's ``oodd`` record, so all three readers take it;
    small chunks, so damage lands in the middle of the data."""
    path = tmp_path / "log.mcap"
    write_toy_log(path, episodes=5, steps=40, chunk_size=1500)
    parts = McapParts.read(path)
    md = {"sidecar_format_version": SIDECAR_FORMAT_VERSION, "detectors": "[]"}
    parts.head.append((OP_METADATA, _metadata_body(SIDECAR_METADATA, md)))
    parts.write(path)
    return path, parts


def _three_readers(path) -> dict[str, tuple[Damage, list[str]]]:
    """Each reader's damage counters and warnings for one file."""
    p = str(path)
    log = EpisodeLog(p)
    list(log.iter_episodes())
    foreign = ForeignLog(p, {"state": [f"{EPISODE_TOPIC}:observation"], "rate": 50})
    list(foreign.iter_episodes())
    sc = read_sidecar(p)
    return {"episodes": (log.report, log.report.warnings), "foreign": (foreign.report, foreign.report.warnings),
            "sidecar": (sc.damage, sc.warnings)}


def _same_damage(path) -> Damage:
    walked = Damage(str(path))
    for _ in walk(str(path), walked):
        pass
    assert walked.damaged
    for name, (dmg, warnings) in _three_readers(path).items():
        got = (dmg.truncated, dmg.corrupt_chunks, dmg.bad_records)
        assert got == (walked.truncated, walked.corrupt_chunks, walked.bad_records), name
        missing = [w for w in walked.warnings if w not in warnings]
        assert not missing, (name, missing)
    return walked


def test_a_cut_file_reads_the_same_everywhere(shared_log, tmp_path):
    path, _parts = shared_log
    raw = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: int(len(raw) * 0.6)])
    d = _same_damage(cut)
    assert d.truncated and d.corrupt_chunks == 0 and d.bad_records == 0
    assert len(d.warnings) == 1 and "without an MCAP footer" in d.warnings[0]


def test_a_corrupt_chunk_reads_the_same_everywhere(shared_log, tmp_path):
    path, parts = shared_log
    body = bytearray(parts.chunks[2][0][1])
    mid = len(body) // 2
    body[mid : mid + 16] = bytes(16)
    parts.chunks[2][0] = (parts.chunks[2][0][0], bytes(body))
    bad = tmp_path / "bad.mcap"
    parts.write(bad)
    d = _same_damage(bad)
    assert not d.truncated and d.corrupt_chunks == 1 and d.bad_records == 0
    assert len(d.warnings) == 1 and "chunk 3 " in d.warnings[0] and "corrupt" in d.warnings[0]


def test_a_damaged_record_reads_the_same_everywhere(shared_log, tmp_path):
    path, parts = shared_log

    def bad_time(records):
        out = list(records)
        i = next(k for k, (op, _b) in enumerate(out) if op == OP_MESSAGE)
        b = bytearray(out[i][1])
        b[6:14] = struct.pack("<Q", 1 << 63)  # log time past int64
        out[i] = (OP_MESSAGE, bytes(b))
        return out

    parts.edit_chunk(1, bad_time)
    bad = tmp_path / "badrec.mcap"
    parts.write(bad, summary=False)
    d = _same_damage(bad)
    assert d.truncated and d.bad_records == 1 and d.corrupt_chunks == 0
    assert any("opcode 0x05" in w and "out of range" in w for w in d.warnings)


def test_the_summary_lists_what_the_walk_finds(tmp_path, shared_log):
    path = tmp_path / "plain.mcap"
    write_toy_log(path, episodes=5, steps=40, chunk_size=1500)
    summary = read_summary(str(path))
    assert [c.topic for c in summary.channels.values()] == [EPISODE_TOPIC]
    walked = {k: 0 for k in ("header", "schema", "channel", "message", "metadata")}
    for kind, _rec in walk(str(path), Damage(str(path))):
        walked[kind] += 1
    assert sum((summary.message_counts or {}).values()) == walked["message"] == 5 * 41
    assert walked["header"] == 1 and walked["metadata"] == 1 + 5  # oodd.log, one per episode
    assert [(t.topic, t.messages) for t in file_topics(str(path))] == [(EPISODE_TOPIC, 5 * 41)]
    assert summary.metadata(LOG_METADATA)[0]["env_id"] == "Toy-v0"
    # a record inserted before the data shifts it: the footer's summary offset is stale, and refused
    shifted, _parts = shared_log
    with pytest.raises(ValueError, match="CRC"):
        read_summary(str(shifted))


def test_no_summary_is_a_reason_not_a_crash(shared_log, tmp_path):
    _path, parts = shared_log
    cut = tmp_path / "nosummary.mcap"
    parts.write(cut, summary=False)
    with pytest.raises(ValueError, match="no MCAP footer"):
        read_summary(str(cut))
    # the walk still lists the topics
    assert [(t.topic, t.messages) for t in file_topics(str(cut))] == [(EPISODE_TOPIC, 5 * 41)]
