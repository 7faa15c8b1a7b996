"""ChunkedWriter must write what mcap's own Writer writes for the same calls, byte for byte."""

from __future__ import annotations

import io
import random

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from oodd_logs.io.mcapwrite import ChunkedWriter


def _calls(seed: int, n: int) -> list[tuple]:
    """A random call sequence: schemas and channels registered along the way, messages on several
    channels with times that sometimes go back, metadata between messages, explicit flushes."""
    rng = random.Random(seed)
    calls: list[tuple] = [("schema", "s0", "jsonschema", b"{}"), ("channel", "/a", "json", 1, {})]
    n_schemas, n_channels = 1, 1
    t = 10**18
    for i in range(n):
        r = rng.random()
        if r < 0.03:
            n_schemas += 1
            calls.append(("schema", f"s{n_schemas}", "jsonschema", bytes(rng.randrange(256) for _ in range(rng.randrange(40)))))
        elif r < 0.06:
            n_channels += 1
            calls.append(("channel", f"/t{n_channels}", "json", rng.randint(0, n_schemas), {"k": str(i)} if rng.random() < 0.5 else {}))
        elif r < 0.09:
            calls.append(("metadata", "m", {"i": str(i), "é": "ü" * rng.randrange(5)}))
        elif r < 0.11:
            calls.append(("flush",))
        else:
            t += rng.choice([0, 1, 20_000_000, -5_000_000])
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(200)))
            calls.append(("message", rng.randint(1, n_channels), t, data, t + rng.randrange(3), rng.randrange(2**32)))
    return calls


def _play(w, calls) -> None:
    for c in calls:
        if c[0] == "schema":
            w.register_schema(name=c[1], encoding=c[2], data=c[3]) if isinstance(w, Writer) else w.register_schema(*c[1:])
        elif c[0] == "channel":
            if isinstance(w, Writer):
                w.register_channel(topic=c[1], message_encoding=c[2], schema_id=c[3], metadata=c[4])
            else:
                w.register_channel(c[1], c[2], c[3], c[4])
        elif c[0] == "metadata":
            w.add_metadata(c[1], c[2])
        elif c[0] == "flush":
            w.flush()
        else:
            _, ch, t, data, pub, seq = c
            w.add_message(channel_id=ch, log_time=t, data=data, publish_time=pub, sequence=seq)
    w.finish()


@pytest.mark.parametrize("chunk_size", [1, 500, 4096, 1 << 20])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bytes_equal_mcap_writer(seed, chunk_size):
    calls = _calls(seed, 400)
    ref = io.BytesIO()
    w = Writer(ref, chunk_size=chunk_size)
    w.start(profile="p", library="lib")
    _play(w, calls)
    ours = io.BytesIO()
    _play(ChunkedWriter(ours, chunk_size=chunk_size, profile="p", library="lib"), calls)
    assert ours.getvalue() == ref.getvalue()
    # and it reads back: every message, in order, through the index
    ours.seek(0)
    n = sum(1 for _ in make_reader(ours).iter_messages(log_time_order=False))
    assert n == sum(1 for c in calls if c[0] == "message")


def test_empty_and_schema_only_files_equal_mcap_writer():
    for calls in ([], [("schema", "s", "jsonschema", b"{}"), ("channel", "/a", "json", 1, {})],
                  [("metadata", "m", {"a": "b"})]):
        ref = io.BytesIO()
        w = Writer(ref)
        w.start(profile="", library="x")
        _play(w, calls)
        ours = io.BytesIO()
        _play(ChunkedWriter(ours, library="x"), calls)
        assert ours.getvalue() == ref.getvalue()


def test_a_changed_message_changes_the_file():
    calls = _calls(3, 50)
    a, b = io.BytesIO(), io.BytesIO()
    _play(ChunkedWriter(a), calls)
    i = next(k for k, c in enumerate(calls) if c[0] == "message")
    calls[i] = (*calls[i][:3], calls[i][3] + b"x", *calls[i][4:])
    _play(ChunkedWriter(b), calls)
    assert a.getvalue() != b.getvalue()
