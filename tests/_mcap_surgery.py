"""Damage MCAP files the way broken copies, bad merges and flaky storage do: at the chunk level.

The file is parsed into its top-level record stream; each Chunk travels with the MessageIndex
records that follow it. Chunks can then be swapped, removed or duplicated, and messages inside
a chunk duplicated or dropped (the chunk is re-encoded without compression, with a fresh CRC).
The summary section is kept as it was, stale, as a real damaged copy would be; the readers walk
the data section and must not trust it.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

from oodd_logs.io.mcapread import MAGIC, OP_CHUNK, OP_DATA_END, OP_FOOTER, OP_MESSAGE, OP_MESSAGE_INDEX
from oodd_logs.testing.mutations import close_chunk, open_chunk, record


def _records(data: bytes, pos: int = 0) -> list[tuple[int, bytes]]:
    """(opcode, body) of each record of a byte string, up to and including a Footer."""
    out = []
    while pos + 9 <= len(data):
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        out.append((op, bytes(data[pos + 9 : pos + 9 + length])))
        pos += 9 + length
        if op == OP_FOOTER:
            break
    return out


@dataclass
class McapParts:
    """A file as: the records before the first chunk, the chunks (each with its indexes), the rest."""

    head: list[tuple[int, bytes]] = field(default_factory=list)
    # each item: the records of one chunk group: the Chunk, its MessageIndexes, and any
    # non-chunk records (metadata) between it and the next chunk
    chunks: list[list[tuple[int, bytes]]] = field(default_factory=list)
    tail: list[tuple[int, bytes]] = field(default_factory=list)

    @classmethod
    def read(cls, path) -> McapParts:
        data = open(path, "rb").read()
        assert data[:8] == MAGIC
        parts = cls()
        in_tail = False
        for op, body in _records(data, 8):
            if in_tail or op in (OP_DATA_END, OP_FOOTER):
                in_tail = True
                parts.tail.append((op, body))
            elif op == OP_CHUNK:
                parts.chunks.append([(op, body)])
            elif parts.chunks:
                parts.chunks[-1].append((op, body))
            else:
                parts.head.append((op, body))
        return parts

    def write(self, path, *, summary: bool = True) -> None:
        """Write the file; ``summary=False`` ends it right after the data (a cut footer)."""
        out = [MAGIC]
        out += [record(op, b) for op, b in self.head]
        for group in self.chunks:
            out += [record(op, b) for op, b in group]
        if summary:
            out += [record(op, b) for op, b in self.tail]
            out.append(MAGIC)
        with open(path, "wb") as f:
            f.write(b"".join(out))

    # ------------------------------------------------------------ chunk-level damage
    def chunk_messages(self, i: int) -> list[bytes]:
        """The Message record bodies of chunk ``i`` (none once it was removed)."""
        return [b for op, b in self.chunk_inner(i) if op == OP_MESSAGE]

    def chunk_inner(self, i: int) -> list[tuple[int, bytes]]:
        """The records inside chunk ``i`` (none once it was removed)."""
        body = next((b for op, b in self.chunks[i] if op == OP_CHUNK), None)
        return [] if body is None else open_chunk(body)

    def message_count(self) -> int:
        return sum(len(self.chunk_messages(i)) for i in range(len(self.chunks)))

    def swap(self, i: int, j: int) -> None:
        """Swap the Chunk records (and their indexes) ``i`` and ``j``; other records stay put."""
        a, b = self.chunks[i], self.chunks[j]
        ca = [r for r in a if r[0] in (OP_CHUNK, OP_MESSAGE_INDEX)]
        cb = [r for r in b if r[0] in (OP_CHUNK, OP_MESSAGE_INDEX)]
        self.chunks[i] = cb + [r for r in a if r[0] not in (OP_CHUNK, OP_MESSAGE_INDEX)]
        self.chunks[j] = ca + [r for r in b if r[0] not in (OP_CHUNK, OP_MESSAGE_INDEX)]

    def remove(self, i: int) -> None:
        """Drop chunk ``i``'s records (metadata after it is kept; the other chunks keep their numbers)."""
        self.chunks[i] = [r for r in self.chunks[i] if r[0] not in (OP_CHUNK, OP_MESSAGE_INDEX)]

    def duplicate(self, i: int, after: int | None = None) -> None:
        """Insert a copy of chunk ``i`` (Chunk and indexes) after chunk group ``after`` (default: right after it)."""
        copy = [r for r in self.chunks[i] if r[0] in (OP_CHUNK, OP_MESSAGE_INDEX)]
        self.chunks.insert((i if after is None else after) + 1, copy)

    # ------------------------------------------------------------ message-level damage
    def edit_chunk(self, i: int, edit) -> None:
        """Replace chunk ``i``'s inner records by ``edit(records)``; its MessageIndexes are dropped."""
        inner = edit(self.chunk_inner(i))
        rest = [r for r in self.chunks[i][1:] if r[0] != OP_MESSAGE_INDEX]
        self.chunks[i] = [(OP_CHUNK, close_chunk(inner))] + rest


def message_fields(body: bytes) -> tuple[int, int, int, int, bytes]:
    """(channel_id, sequence, log_time, publish_time, data) of a Message record body."""
    cid, seq, lt, pt = struct.unpack_from("<HIQQ", body, 0)
    return cid, seq, lt, pt, body[22:]


def message_body(cid: int, seq: int, log_time: int, publish_time: int, data: bytes) -> bytes:
    return struct.pack("<HIQQ", cid, seq, log_time, publish_time) + data
