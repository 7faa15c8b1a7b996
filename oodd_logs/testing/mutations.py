"""Seeded mutations of MCAP logs, for testing readers against damaged and hostile files.

:func:`mutants` turns a valid log into damaged copies, one mutation class at a time: raw damage
(truncation, bit flips, random byte runs), chunk-level damage (swapped, removed, duplicated chunks,
an impossible uncompressed size) and record-level damage made through a rebuilt, well-formed file
(bogus metadata, NaN/inf and out-of-range values, wrong JSON types, deeply nested JSON, huge
integers, a log time of 2^64-1), so that each reaches the layer it is aimed at.
Every mutant is a pure function of (seed file, class, seed).
"""

from __future__ import annotations

import json
import math
import random
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass

__all__ = ["Mutant", "CLASSES", "mutate", "mutants", "McapRecords", "record", "open_chunk", "close_chunk"]

_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_MESSAGE, _OP_CHUNK, _OP_METADATA = 0x02, 0x05, 0x06, 0x0C


@dataclass(frozen=True)
class Mutant:
    """One damaged copy of a seed file: its bytes, the class and seed that made it, and what changed."""

    kind: str
    seed: int
    data: bytes
    note: str

    @property
    def name(self) -> str:
        return f"{self.kind}-{self.seed}"


# ------------------------------------------------------------------------------------ MCAP records
def _split(data: bytes, start: int) -> tuple[list[tuple[int, bytes]], bytes]:
    """The records from ``start`` as (opcode, body), and whatever bytes follow the last whole one."""
    out, pos = [], start
    while pos + 9 <= len(data):
        op = data[pos]
        (n,) = struct.unpack_from("<Q", data, pos + 1)
        if pos + 9 + n > len(data):
            break
        out.append((op, data[pos + 9 : pos + 9 + n]))
        pos += 9 + n
    return out, data[pos:]


def record(op: int, body: bytes) -> bytes:
    """One MCAP record: opcode, little-endian body length, body."""
    return bytes([op]) + struct.pack("<Q", len(body)) + body


def _string(s: bytes) -> bytes:
    return struct.pack("<I", len(s)) + s


class McapRecords:
    """A valid MCAP file as a list of top-level records, with chunks opened, for record-level edits.

    ``records`` holds ``[opcode, body]`` for top-level records and ``[0x06, [inner records]]`` for
    chunks; :meth:`to_bytes` writes them back, chunks uncompressed with correct sizes and CRCs
    (the summary's offsets go stale, as a reader that walks the data section does not use them).
    """

    def __init__(self, data: bytes) -> None:
        if not data.startswith(_MAGIC):
            raise ValueError("not an MCAP file")
        recs, tail = _split(data, len(_MAGIC))
        self.tail = tail
        self.records: list[list] = []
        for op, body in recs:
            if op == _OP_CHUNK:
                self.records.append([op, open_chunk(body)])
            else:
                self.records.append([op, body])

    def chunks(self) -> list[list]:
        return [r for r in self.records if r[0] == _OP_CHUNK]

    def messages(self) -> list[tuple[list, int]]:
        """(chunk's inner list, index) of every Message record."""
        return [(r[1], i) for r in self.chunks() for i, (op, _b) in enumerate(r[1]) if op == _OP_MESSAGE]

    def metadata(self) -> list[int]:
        """Indices of the top-level Metadata records."""
        return [i for i, r in enumerate(self.records) if r[0] == _OP_METADATA]

    def to_bytes(self) -> bytes:
        out = [_MAGIC]
        for op, body in self.records:
            out.append(record(op, close_chunk(body) if op == _OP_CHUNK else body))
        out.append(self.tail)
        return b"".join(out)


def open_chunk(body: bytes) -> list[tuple[int, bytes]]:
    """The (opcode, body) records inside a Chunk record's body, decompressed."""
    start, end, usize, _crc = struct.unpack_from("<QQQI", body, 0)
    p = 28
    (n,) = struct.unpack_from("<I", body, p)
    compression = body[p + 4 : p + 4 + n].decode()
    p += 4 + n
    (clen,) = struct.unpack_from("<Q", body, p)
    payload = body[p + 8 : p + 8 + clen]
    if compression == "zstd":
        import zstandard

        raw = zstandard.ZstdDecompressor().decompress(payload, max_output_size=usize)
    elif compression == "lz4":
        import lz4.frame

        raw = lz4.frame.decompress(payload)
    else:
        raw = bytes(payload)
    recs, _ = _split(raw, 0)
    return [(op, b) for op, b in recs]


def close_chunk(inner: list[tuple[int, bytes]]) -> bytes:
    """A Chunk record body holding ``inner``, uncompressed, with its time range, size and CRC."""
    raw = b"".join(record(op, b) for op, b in inner)
    times = [struct.unpack_from("<Q", b, 6)[0] for op, b in inner if op == _OP_MESSAGE]
    start, end = (min(times), max(times)) if times else (0, 0)
    return struct.pack("<QQQI", start, end, len(raw), zlib.crc32(raw)) + _string(b"") + struct.pack("<Q", len(raw)) + raw


def _parse_metadata(body: bytes) -> tuple[bytes, list[tuple[bytes, bytes]]]:
    (n,) = struct.unpack_from("<I", body, 0)
    name, p = body[4 : 4 + n], 4 + n
    (maplen,) = struct.unpack_from("<I", body, p)
    p += 4
    end, pairs = p + maplen, []
    while p < end:
        (n,) = struct.unpack_from("<I", body, p)
        k = body[p + 4 : p + 4 + n]
        p += 4 + n
        (n,) = struct.unpack_from("<I", body, p)
        pairs.append((k, body[p + 4 : p + 4 + n]))
        p += 4 + n
    return name, pairs


def _build_metadata(name: bytes, pairs: list[tuple[bytes, bytes]]) -> bytes:
    m = b"".join(_string(k) + _string(v) for k, v in pairs)
    return _string(name) + struct.pack("<I", len(m)) + m


# ------------------------------------------------------------------------------------ JSON values
def _deep(depth: int) -> str:
    return "[" * depth + "1" + "]" * depth


#: Values that replace a JSON field: wrong types, non-finite and out-of-range numbers.
_WRONG_TYPES = [None, [], [[1, 2]], {"a": 1}, "text", True, [None], ["x", "y"], [True, False]]
_NONFINITE = [math.nan, math.inf, -math.inf, 1e308, -1e308, 3.5e38, -3.5e38, 1e39]
_OUT_OF_RANGE = [-1, -(2**63), 2**63, 2**64, 10**30, 1e300, -1e300, 5e-324]
_HUGE_INTS = [10**400, -(10**400), 2**64 - 1, 10**30]


def _dump(v: object) -> bytes:
    return json.dumps(v, separators=(",", ":"), allow_nan=True).encode()


def _edit_json(payload: bytes, rng: random.Random, values: list, key: str | None = None) -> tuple[bytes, str]:
    """``payload`` with one field (``key``, else a random one, or one array element) set to a value of ``values``."""
    try:
        doc = json.loads(payload)
    except ValueError:
        return payload, "payload not JSON; unchanged"
    v = rng.choice(values)
    if isinstance(doc, dict) and doc:
        k = key if key in doc or key is not None else rng.choice(sorted(doc))
        if isinstance(doc.get(k), list) and doc[k] and rng.random() < 0.5:
            i = rng.randrange(len(doc[k]))
            doc[k][i] = v
            return _dump(doc), f"{k}[{i}] = {_short(v)}"
        doc[k] = v
        return _dump(doc), f"{k} = {_short(v)}"
    return _dump(v), f"payload = {_short(v)}"


def _short(v: object) -> str:
    text = repr(v)
    return text if len(text) < 40 else text[:37] + "..."


# ------------------------------------------------------------------------------------ mutation classes
def _truncate(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    n = rng.randrange(len(_MAGIC), len(data))
    return data[:n], f"cut at byte {n} of {len(data)}"


def _byte_flip(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    b = bytearray(data)
    k = rng.randint(1, 8)
    where = []
    for _ in range(k):
        i = rng.randrange(len(_MAGIC), len(b))
        b[i] ^= 1 << rng.randrange(8)
        where.append(i)
    return bytes(b), f"{k} bit(s) flipped at {sorted(where)}"


def _random_damage(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    b = bytearray(data)
    runs = rng.randint(1, 4)
    for _ in range(runs):
        i = rng.randrange(len(_MAGIC), len(b))
        n = rng.randint(1, 64)
        b[i : i + n] = bytes(rng.randrange(256) for _ in range(min(n, len(b) - i)))
    if rng.random() < 0.3:  # inserted garbage shifts everything after it
        i = rng.randrange(len(_MAGIC), len(b))
        b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 32)))
    return bytes(b), f"{runs} random byte run(s)"


def _raw_chunks(data: bytes) -> list[tuple[int, int]]:
    """(start, end) byte offsets of the top-level Chunk records."""
    out, pos = [], len(_MAGIC)
    while pos + 9 <= len(data):
        op = data[pos]
        (n,) = struct.unpack_from("<Q", data, pos + 1)
        if pos + 9 + n > len(data):
            break
        if op == _OP_CHUNK:
            out.append((pos, pos + 9 + n))
        pos += 9 + n
    return out


def _chunk_swap(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    ch = _raw_chunks(data)
    if len(ch) < 2:
        return _chunk_duplicate(data, rng)
    i, j = sorted(rng.sample(range(len(ch)), 2))
    (a0, a1), (b0, b1) = ch[i], ch[j]
    return data[:a0] + data[b0:b1] + data[a1:b0] + data[a0:a1] + data[b1:], f"chunks {i + 1} and {j + 1} swapped"


def _chunk_remove(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    ch = _raw_chunks(data)
    i = rng.randrange(len(ch))
    a, b = ch[i]
    return data[:a] + data[b:], f"chunk {i + 1} of {len(ch)} removed"


def _chunk_duplicate(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    ch = _raw_chunks(data)
    i = rng.randrange(len(ch))
    a, b = ch[i]
    return data[:b] + data[a:b] + data[b:], f"chunk {i + 1} of {len(ch)} duplicated"


def _chunk_usize(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    ch = _raw_chunks(data)
    i = rng.randrange(len(ch))
    a, _b = ch[i]
    value = rng.choice([2**64 - 1, 2**63, 2**40, 0])
    b = bytearray(data)
    struct.pack_into("<Q", b, a + 9 + 16, value)
    return bytes(b), f"chunk {i + 1} uncompressed_size = {value}"


def _with_records(edit: Callable[[McapRecords, random.Random], str]) -> Callable[[bytes, random.Random], tuple[bytes, str]]:
    def run(data: bytes, rng: random.Random) -> tuple[bytes, str]:
        m = McapRecords(data)
        note = edit(m, rng)
        return m.to_bytes(), note

    return run


def _message_edit(values: list, keys: list[str | None]) -> Callable[[McapRecords, random.Random], str]:
    def edit(m: McapRecords, rng: random.Random) -> str:
        msgs = m.messages()
        notes = []
        for _ in range(rng.randint(1, 3)):
            inner, i = rng.choice(msgs)
            op, body = inner[i]
            payload, note = _edit_json(body[22:], rng, values, rng.choice(keys))
            inner[i] = (op, body[:22] + payload)
            notes.append(note)
        return "; ".join(notes)

    return edit


_STEP_KEYS: list[str | None] = ["observation", "action", "reward", "step", "episode_id", "terminated", "truncated", "perturbed", None]


def _deep_json(m: McapRecords, rng: random.Random) -> str:
    inner, i = rng.choice(m.messages())
    op, body = inner[i]
    depth = rng.choice([1000, 20_000, 200_000])
    try:
        doc = json.loads(body[22:])
    except ValueError:
        doc = None
    if isinstance(doc, dict) and doc:
        key = rng.choice(sorted(doc))
        head = json.dumps({k: v for k, v in doc.items() if k != key}, allow_nan=True)[:-1]
        payload = (head + (", " if len(doc) > 1 else "") + json.dumps(key) + ":" + _deep(depth) + "}").encode()
    else:
        key, payload = "payload", _deep(depth).encode()
    inner[i] = (op, body[:22] + payload)
    return f"{key} nested {depth} deep"


def _log_time_max(m: McapRecords, rng: random.Random) -> str:
    inner, i = rng.choice(m.messages())
    op, body = inner[i]
    value = rng.choice([2**64 - 1, 2**63, 2**63 - 1])
    field = rng.choice([6, 14])  # log_time, publish_time
    b = bytearray(body)
    struct.pack_into("<Q", b, field, value)
    inner[i] = (op, bytes(b))
    return f"{'log' if field == 6 else 'publish'}_time = {value}"


#: Values a bogus metadata entry takes: broken JSON, wrong types, absurd sizes.
_BOGUS_META = [
    b"", b"null", b"{", b"[]", b"-5", b"0", b"1e400", b"nan", b"99999999999999999999999999",
    b'{"type":"box","shape":[1000000000],"dtype":"float32","low":[0],"high":[1]}',
    b'{"type":"box","shape":[2],"dtype":"float32","low":[0],"high":[1]}',
    b'{"type":"box","shape":[-3],"dtype":"float32","low":[],"high":[]}',
    b'{"type":"box","shape":[2],"dtype":"no-such-type","low":[0,0],"high":[1,1]}',
    b'{"type":"box","shape":"none","dtype":"float32","low":"none","high":"none"}',
    b'{"type":"discrete","n":1e400}', b'{"type":"discrete","n":1000000000000}', b'{"type":"discrete","n":-2}',
    b'{"type":"discrete","n":"none"}', b'{"type":"multi_discrete","nvec":"none"}',
    b'{"type":"multi_discrete","nvec":[1e9,1e9]}', b'{"type":"multi_discrete","nvec":[[1,2],[3]]}',
    b'{"type":"nope"}', b'"box"', b"\xff\xfe\xfd", b"[" * 5000,
]


def _bogus_metadata(m: McapRecords, rng: random.Random) -> str:
    idx = m.metadata()
    if not idx:  # a file without metadata gets a bogus one after its header
        m.records.insert(1, [_OP_METADATA, _build_metadata(b"oodd.log", [(b"observation_space", b"{}")])])
        idx = m.metadata()
    i = rng.choice(idx[:1] * 3 + idx)  # the log record most often
    name, pairs = _parse_metadata(m.records[i][1])
    how = rng.random()
    if how < 0.15:
        name = rng.choice([b"\xff\xfeoodd.log", name + b"\xc3", b""])
        note = f"record name = {name!r}"
    elif how < 0.25 and pairs:
        j = rng.randrange(len(pairs))
        del pairs[j]
        note = "an entry removed"
    elif how < 0.35 and pairs:
        j = rng.randrange(len(pairs))
        pairs[j] = (pairs[j][0] + b"\xff", pairs[j][1])
        note = "a key made invalid UTF-8"
    else:
        if not pairs:
            pairs = [(b"episode_id", b"0")]
        j = rng.randrange(len(pairs))
        value = rng.choice(_BOGUS_META)
        pairs[j] = (pairs[j][0], value)
        note = f"{pairs[j][0].decode(errors='replace')} = {value[:40]!r}"
    m.records[i][1] = _build_metadata(name, pairs)
    return note


CLASSES: dict[str, Callable[[bytes, random.Random], tuple[bytes, str]]] = {
    "truncate": _truncate,
    "byte_flip": _byte_flip,
    "random_damage": _random_damage,
    "chunk_swap": _chunk_swap,
    "chunk_remove": _chunk_remove,
    "chunk_duplicate": _chunk_duplicate,
    "chunk_usize": _chunk_usize,
    "bogus_metadata": _with_records(_bogus_metadata),
    "nonfinite": _with_records(_message_edit(_NONFINITE, _STEP_KEYS)),
    "out_of_range": _with_records(_message_edit(_OUT_OF_RANGE, _STEP_KEYS)),
    "wrong_type": _with_records(_message_edit(_WRONG_TYPES, _STEP_KEYS)),
    "huge_int": _with_records(_message_edit(_HUGE_INTS, _STEP_KEYS)),
    "deep_json": _with_records(_deep_json),
    "log_time_max": _with_records(_log_time_max),
}
"""Mutation classes by name: each takes the seed bytes and a seeded ``random.Random``."""


def mutate(data: bytes, kind: str, seed: int) -> Mutant:
    """One mutant of ``data``: class ``kind`` (a key of :data:`CLASSES`) with seed ``seed``."""
    rng = random.Random(f"{kind}:{seed}")
    out, note = CLASSES[kind](data, rng)
    return Mutant(kind, seed, out, note)


def mutants(data: bytes, count: int, seed: int = 0, classes: list[str] | None = None) -> Iterator[Mutant]:
    """``count`` mutants of ``data``, the classes taken in turn; mutant ``k`` has seed ``seed + k``."""
    names = list(classes or CLASSES)
    for k in range(count):
        yield mutate(data, names[k % len(names)], seed + k)
