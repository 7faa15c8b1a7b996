"""Which reader a log path needs: MCAP, a ROS 1 bag or a ROS 2 bag, told by content and name.

:func:`log_kind` is the one place a log's format is decided; :func:`open_source` gives a reader
for it with one interface (:class:`McapSource` here, :class:`~oodd_logs.io.bags.BagSource` for
bags): ``records(damage)`` yields the records of :func:`oodd_logs.io.mcapread.walk` (schemas,
channels, messages with their log times), ``decoder(channel, schema)`` turns a channel's payloads
into messages, and ``topics()`` lists the channels. The foreign-log reader, the topic listing and
``info`` read every format through it, so a log spec works on any of them unchanged.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Callable, Iterator
from typing import Any

from oodd_logs.errors import LogFormatError
from oodd_logs.io.bags import ROS1, ROS2, ROS2_METADATA, BagSource, bag_folder
from oodd_logs.io.mcapread import MAGIC as _MCAP_MAGIC
from oodd_logs.io.mcapread import READABLE_LOGS as READABLE

__all__ = ["READABLE", "MCAP", "ROS1", "ROS2", "log_kind", "is_bag", "open_source", "McapSource", "bag_folder"]

MCAP = "mcap"
_ROS1_MAGIC = b"#ROSBAG V2.0\n"
_SQLITE_MAGIC = b"SQLite format 3\x00"


def log_kind(path: str | os.PathLike[str]) -> str:
    """:data:`MCAP`, :data:`ROS1` or :data:`ROS2` for the log at ``path``, by its content (and name).

    Raises:
        LogFormatError: one line naming the file, why it is not a readable log, and what is.
    """
    p = os.fspath(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise LogFormatError(f"{p}: no such file or folder") from None
    except OSError as exc:
        raise LogFormatError(f"{p}: cannot read it ({exc.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        if bag_folder(p) is not None:
            return ROS2
        raise LogFormatError(f"{p}: is a folder without {ROS2_METADATA}, not a log; {READABLE}")
    if not stat.S_ISREG(st.st_mode):
        from oodd_logs.io.mcapread import check_mcap_file

        check_mcap_file(p)  # names what it is (a FIFO, a device) and refuses it
    try:
        with open(p, "rb") as f:
            head = f.read(16)
    except OSError as exc:
        raise LogFormatError(f"{p}: cannot read it ({exc.strerror})") from None
    if not head:
        raise LogFormatError(f"{p}: file is empty")
    if head.startswith(_MCAP_MAGIC):
        return MCAP
    if head.startswith(_ROS1_MAGIC):
        if not p.endswith(".bag"):
            raise LogFormatError(f"{p}: is a ROS 1 bag; name it *.bag to read it")
        return ROS1
    if head.startswith(_SQLITE_MAGIC):
        if not p.endswith(".db3"):
            raise LogFormatError(f"{p}: is an SQLite file; a ROS 2 bag's database is named *.db3 ({READABLE})")
        return ROS2
    if head.startswith(b"#ROSBAG"):
        version = head.split(b"\n")[0].decode(errors="replace")
        raise LogFormatError(f"{p}: is a ROS bag of an old version ({version}); only ROS 1 bags of version 2.0 are read")
    from oodd_logs.io.fileio import identify_file

    found = identify_file(p)
    if found.kind in ("model", "torch", "rrd", "zip", "pickle"):
        hint = f" (describe it with `oodd-logs info {p}`)" if found.kind == "model" else ""
        raise LogFormatError(f"{p}: is {found.describe()}, not a log{hint}; {READABLE}")
    raise LogFormatError(f"{p}: not an MCAP file or a ROS bag (unknown leading bytes); {READABLE}")


def is_bag(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` names a ROS bag that :func:`open_source` reads through rosbags (not MCAP)."""
    try:
        return log_kind(path) != MCAP
    except LogFormatError:
        return False


class McapSource:
    """An MCAP log through the :func:`open_source` interface."""

    kind = MCAP

    def __init__(self, path: str) -> None:
        from oodd_logs.io.mcapread import check_mcap_file

        self.path = path
        check_mcap_file(path)

    def records(self, damage: Any) -> Iterator[tuple[str, Any]]:
        from oodd_logs.io.mcapread import walk

        return walk(self.path, damage)

    def decoder(self, channel: Any, schema: Any) -> Callable[[bytes], Any]:
        from oodd_logs.io.decode import make_decoder

        return make_decoder(channel.message_encoding, schema, channel.topic, self.path)

    def topics(self) -> list[Any]:
        from oodd_logs.io.mcapread import file_topics

        return file_topics(self.path)

    def declared_topics(self) -> set[str] | None:
        """The topics the file's summary declares (no chunk is read); None without a readable summary."""
        from oodd_logs.io.mcapread import read_summary

        try:
            summary = read_summary(self.path)
        except (ValueError, OSError):
            return None
        return {ch.topic for ch in summary.channels.values()} or None


def open_source(path: str | os.PathLike[str]) -> Any:
    """A reader for the log at ``path`` (see the module text); raises :class:`LogFormatError` for
    a path that is no readable log, naming the formats that are."""
    p = os.fspath(path)
    kind = log_kind(p)
    if kind == MCAP:
        return McapSource(p)
    return BagSource(p, kind)
