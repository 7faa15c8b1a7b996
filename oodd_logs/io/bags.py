"""ROS 1 and ROS 2 bags read through ``rosbags`` (pure Python, no ROS install), as MCAP logs are.

:class:`BagSource` yields a bag's connections as schema and channel records and its messages
with the bag's own timestamps as log times, in the record shapes of
:func:`oodd_logs.io.mcapread.walk`; its decoders deserialize with the message definitions the bag
carries (ROS 1 definitions, ROS 2 ``message_definitions``), falling back to the ROS 2 Humble or
ROS 1 Noetic standard types for a bag written without them. ``rosbags`` is imported only when a
bag is opened. A bag that cannot be read (cut, unindexed, damaged database) is one
:class:`~oodd_logs.errors.LogFormatError` naming the file.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from oodd_logs.errors import LogFormatError, OoddError

__all__ = ["ROS1", "ROS2", "BagSource", "bag_folder", "bag_sha256", "bag_sidecar_base"]

ROS1, ROS2 = "ros1", "ros2"
#: The file that makes a folder a ROS 2 bag.
ROS2_METADATA = "metadata.yaml"


def bag_folder(path: str | os.PathLike[str]) -> str | None:
    """The ROS 2 bag folder ``path`` is or lies in (a folder holding ``metadata.yaml``), else None."""
    p = os.fspath(path).rstrip("/\\") or os.fspath(path)
    folder = p if os.path.isdir(p) else os.path.dirname(os.path.abspath(p))
    return folder if os.path.isfile(os.path.join(folder, ROS2_METADATA)) else None

#: Encodings a bag's channels are listed with (MCAP's registry names, so listings read alike).
_ENCODINGS = {ROS1: ("ros1", "ros1msg"), ROS2: ("cdr", "ros2msg")}


def _rosbags() -> Any:
    try:
        import rosbags.highlevel
        import rosbags.typesys
    except ImportError:
        raise OoddError("reading ROS bags needs the rosbags package (pip install rosbags)") from None
    return rosbags


def _bag_error(path: str, exc: BaseException) -> LogFormatError:
    text = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    if len(text) > 200:
        text = text[:200] + "..."
    return LogFormatError(f"{path}: cannot read this ROS bag ({text})")


class BagSource:
    """One ROS bag (a ``.bag`` file, a ROS 2 bag folder, or its ``.db3`` file) as a log source.

    Args:
        path: the bag.
        kind: :data:`ROS1` or :data:`ROS2`.
    """

    def __init__(self, path: str, kind: str) -> None:
        self.path = path.rstrip("/\\") or path if os.path.isdir(path) else path
        self.kind = kind
        self._typestore: Any = None
        self._topics: list[Any] | None = None

    def _reader(self) -> Any:
        rb = _rosbags()
        stores = rb.typesys.Stores
        default = rb.typesys.get_typestore(stores.ROS1_NOETIC if self.kind == ROS1 else stores.ROS2_HUMBLE)
        try:
            return rb.highlevel.AnyReader([Path(self.path)], default_typestore=default)
        except Exception as exc:  # noqa: BLE001 - rosbags raises its own and OS/sqlite errors on bad bags
            raise _bag_error(self.path, exc) from None

    def _schemas(self, reader: Any) -> Iterator[tuple[str, Any]]:
        from oodd_logs.io.mcapread import ChannelRecord, SchemaRecord

        enc, schema_enc = _ENCODINGS[self.kind]
        for c in reader.connections:
            fmt = getattr(getattr(c.msgdef, "format", None), "name", "")
            senc = "ros2idl" if fmt == "IDL" else schema_enc
            data = c.msgdef.data.encode() if isinstance(c.msgdef.data, str) else bytes(c.msgdef.data or b"")
            yield "schema", SchemaRecord(c.id, c.msgtype, senc, data)
            yield "channel", ChannelRecord(c.id, c.id, c.topic, enc, {})

    def records(self, damage: Any) -> Iterator[tuple[str, Any]]:
        """The bag's schemas and channels, then its messages in time order as
        ``("message", (channel_id, log_time_ns, raw bytes))``; ``damage`` is left untouched (a bag
        rosbags cannot read raises instead)."""
        reader = self._reader()
        try:
            reader.open()
        except Exception as exc:  # noqa: BLE001
            raise _bag_error(self.path, exc) from None
        try:
            self._typestore = reader.typestore
            yield from self._schemas(reader)
            messages = reader.messages()
            while True:
                try:
                    conn, t, raw = next(messages)
                except StopIteration:
                    break
                except Exception as exc:  # noqa: BLE001
                    raise _bag_error(self.path, exc) from None
                yield "message", (conn.id, int(t), raw)
        finally:
            try:
                reader.close()
            except Exception:  # noqa: BLE001, S110 - closing a reader that failed mid-read
                pass

    def decoder(self, channel: Any, schema: Any) -> Callable[[bytes], Any]:
        """Deserializes one message of ``channel`` (call while :meth:`records` runs)."""
        store = self._typestore
        msgtype = getattr(schema, "name", "")
        if store is None or msgtype not in store.fielddefs:
            raise LogFormatError(
                f"{self.path}: topic {channel.topic!r}: message type {msgtype!r} has no definition in the bag "
                "and is not a standard type"
            )
        if self.kind == ROS1:
            return lambda raw: store.deserialize_ros1(raw, msgtype)
        return lambda raw: store.deserialize_cdr(raw, msgtype)

    def topics(self) -> list[Any]:
        """One :class:`~oodd_logs.io.mcapread.TopicInfo` per connection, with message counts from the bag's index."""
        if self._topics is None:
            from oodd_logs.io.mcapread import TopicInfo

            enc, schema_enc = _ENCODINGS[self.kind]
            reader = self._reader()
            try:
                with reader:
                    self._topics = [TopicInfo(c.topic, enc, c.msgtype, schema_enc, int(c.msgcount)) for c in reader.connections]
            except LogFormatError:
                raise
            except Exception as exc:  # noqa: BLE001
                raise _bag_error(self.path, exc) from None
        return list(self._topics)

    def declared_topics(self) -> set[str] | None:
        return {t.topic for t in self.topics()} or None


def bag_sha256(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a log: of the file, or of a ROS 2 bag folder's files (names and bytes, sorted)."""
    from oodd_logs.io.fileio import sha256_file

    p = os.fspath(path)
    if not os.path.isdir(p):
        return sha256_file(p)
    h = hashlib.sha256()
    for root, dirs, names in os.walk(p):
        dirs.sort()
        for n in sorted(names):
            full = os.path.join(root, n)
            h.update(os.path.relpath(full, p).encode() + b"\0" + sha256_file(full).encode())
    return h.hexdigest()


def bag_sidecar_base(path: str | os.PathLike[str]) -> str | None:
    """Where a bag's outputs go, without suffix: ``run.bag`` -> ``run``; a ROS 2 bag folder ``run/``
    -> ``run`` beside it; a file inside a bag folder -> its stem beside the folder (never inside
    it). None for a log that is no bag (its sidecar is named as for MCAP)."""
    p = os.fspath(path).rstrip("/\\") or os.fspath(path)
    folder = bag_folder(p)
    if folder is not None:
        if os.path.isdir(p):
            return p
        stem = os.path.splitext(os.path.basename(p))[0]
        parent = os.path.dirname(folder)  # absolute; as relative as the path given
        return os.path.join(parent if os.path.isabs(p) else os.path.relpath(parent), stem)
    for suffix in (".bag", ".db3"):
        if p.endswith(suffix):
            return p[: -len(suffix)]
    return None
