"""File helpers shared by every writer: the output policy, temporary outputs renamed when
complete, and the removal of temporary files a stopped run left behind.

Every command that writes calls :func:`check_output` for each output before writing it:

* never over a file the same run reads (its logs, its model, its log spec: see
  :func:`run_inputs`) or another output of the same run, compared by resolved path and by
  device/inode, so symlinks and hardlinks count; ``force`` does not lift this;
* never over an existing file of another kind than the output (told by content, not by name:
  MCAP magic and the sidecar's ``oodd`` record, PyTorch's zip archive with the artifact marker,
  Rerun's ``RRF`` magic, a Foxglove layout's JSON, the report marker) unless ``force``; re-writing
  the command's own kind of output (a model over a model, the sidecar of the same log, an ``.rrd`` over an ``.rrd``) is allowed;
* the output's folder must accept the temporary file (a probe file is made and removed), else
  one ``PATH: cannot write: REASON`` error.

Temporary outputs (:func:`temp_beside`) hold an exclusive ``flock`` while open, so a later run
can tell a killed run's leftovers (unlocked) from a live writer's file (locked) and remove them.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import stat
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

from oodd_logs.errors import ConfigError
from oodd_logs.io.mcapread import MAGIC

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "temp_beside",
    "sha256_file",
    "check_output",
    "run_inputs",
    "identify_file",
    "FoundFile",
    "remove_stale_temps",
    "LOG",
    "MODEL",
    "SIDECAR",
    "RRD",
    "LAYOUT",
    "REPORT",
    "REPORT_MARKER",
    "STALE_AFTER_S",
]

#: Output kinds a writer declares to :func:`check_output`.
LOG, MODEL, SIDECAR, RRD, LAYOUT, REPORT = "log", "model", "sidecar", "rrd", "layout", "report"
_WHAT = {
    LOG: "an episode log",
    MODEL: "a model artifact",
    SIDECAR: "a sidecar",
    RRD: "a Rerun recording",
    LAYOUT: "a Foxglove layout",
    REPORT: "a report",
}
#: Every file ``oodd-logs report`` writes holds this text in its first kilobyte: in an opening
#: HTML / Markdown comment, or as a PNG's ``Software`` text, so a later report may replace it and
#: a document that merely mentions the command is not mistaken for one.
REPORT_MARKER = b"oodd-logs report"
_REPORT_TAGS = (b"<!-- " + REPORT_MARKER, b"tEXtSoftware\x00" + REPORT_MARKER)
_REPORT_HEAD = 1024
#: A temporary file of ours is removed by a later run once it is this old (s, since its last
#: write) and no process holds its lock.
STALE_AFTER_S = 60.0
#: Older writers named their temporary file ``NAME.tmp`` and held no lock: such a file is only
#: removed once untouched this long (s).
_UNLOCKED_STALE_AFTER_S = 600.0

_ZIP_MAGIC = b"PK\x03\x04"
_RRD_MAGIC = b"RRF"
_ARTIFACT_MARKER = b"oodd-logs/artifact"
#: ``tempfile.mkstemp``'s random part: 8 characters of this alphabet.
_RANDOM = r"[a-z0-9_]{8}"


def _cannot_write(path: str, exc: OSError) -> ConfigError:
    folder = os.path.dirname(os.path.abspath(path))
    if exc.errno == errno.ENAMETOOLONG:
        reason = "file name too long (its temporary name adds up to 15 characters to it)"
    elif exc.errno == errno.ENOENT and os.path.isdir(folder):
        reason = f"no file can be created in {folder}"
    else:
        reason = exc.strerror or type(exc).__name__
    return ConfigError(f"{path}: cannot write: {reason}")


def temp_beside(path: str, *, hidden: bool = False) -> tuple[int, str]:
    """Open a new temporary file in ``path``'s folder, for an output renamed onto ``path`` later.

    ``mkstemp`` creates files readable by the owner only; an output file should get the usual
    permissions (``0o666`` less the umask), as ``open()`` would give it. The file is locked
    (``flock``) for as long as the descriptor stays open, which marks it as in use for
    :func:`remove_stale_temps`.

    Returns:
        ``(fd, tmp_path)``.

    Raises:
        ConfigError: ``PATH: cannot write: REASON`` when the file cannot be created.
    """
    folder = os.path.dirname(os.path.abspath(path))
    prefix = ("." if hidden else "") + os.path.basename(path) + "."
    if not os.path.isdir(folder):
        raise ConfigError(f"{path}: cannot write: folder {folder} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=folder)
    except OSError as exc:
        raise _cannot_write(path, exc) from None
    if fcntl is not None:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            pass  # a file system without flock: the age rule alone protects it
    umask = os.umask(0)
    os.umask(umask)
    os.fchmod(fd, 0o666 & ~umask)
    return fd, tmp


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file, read in 1 MiB blocks."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ----------------------------------------------------------------------------- what a file is
@dataclass(frozen=True)
class FoundFile:
    """What an existing file holds, told by its content.

    Attributes:
        kind: ``folder``, ``empty``, ``log`` (an MCAP that is not a sidecar), ``sidecar``,
            ``model`` (an oodd-logs artifact), ``torch`` (another PyTorch file), ``zip``,
            ``pickle``, ``rrd``, ``layout`` (a Foxglove layout file), ``report`` (a file
            ``oodd-logs report`` wrote) or ``other``.
        input_path, input_file: for a sidecar, the log it annotates (as its ``oodd`` record says).
    """

    kind: str
    input_path: str = ""
    input_file: str = ""

    def describe(self) -> str:
        if self.kind == "sidecar":
            return f"the sidecar of {self.input_path or self.input_file or 'another log'}"
        return {
            "folder": "a folder",
            "empty": "an empty file",
            "log": "an MCAP log",
            "model": "an oodd-logs model artifact",
            "torch": "a PyTorch file (not an oodd-logs model)",
            "zip": "a zip archive",
            "pickle": "a pickle file",
            "rrd": "a Rerun recording",
            "layout": "a Foxglove layout",
            "report": "an oodd-logs report",
        }.get(self.kind, "a file oodd-logs did not write")


def _sidecar_record(path: str) -> dict[str, str] | None:
    """The ``oodd`` record of an MCAP: from its summary, else (a cut sidecar) what its
    ``/oodd/snippets`` channel record says of the scan, read before the first message; None if absent."""
    from oodd_logs.errors import LogFormatError
    from oodd_logs.io.logformat import SIDECAR_METADATA
    from oodd_logs.io.mcapread import Damage, check_mcap_file, read_summary, walk

    try:
        check_mcap_file(path, "an MCAP file")
    except LogFormatError:
        return None
    try:
        found = read_summary(path).metadata(SIDECAR_METADATA)
        if found:
            return {k: v for rec in found for k, v in rec.items()}
    except (ValueError, OSError, LogFormatError):
        pass
    try:
        for i, (kind, value) in enumerate(walk(path, Damage(path))):
            if kind == "metadata" and value[0] == SIDECAR_METADATA:
                return dict(value[1])
            if kind == "channel" and value.topic.startswith("/oodd/") and "sidecar_format_version" in value.metadata:
                return dict(value.metadata)
            if kind == "message" or i > 64:
                return None
    except (LogFormatError, OSError, ValueError):  # a damaged MCAP: whatever it is, not a readable sidecar
        return None
    return None


def _torch_kind(path: str) -> str:
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            pkl = [n for n in z.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
            if not pkl:
                return "zip"
            with z.open(pkl[0]) as f:
                head = f.read(16 << 20)
    except (zipfile.BadZipFile, OSError, ValueError, RuntimeError, EOFError):
        return "zip"
    return "model" if _ARTIFACT_MARKER in head else "torch"


def identify_file(path: str) -> FoundFile:
    """What the existing file at ``path`` holds (see :class:`FoundFile`), by its content."""
    if os.path.isdir(path):
        return FoundFile("folder")
    try:
        with open(path, "rb") as f:
            head = f.read(_REPORT_HEAD)
    except OSError:
        return FoundFile("other")
    if not head:
        return FoundFile("empty")
    if head.startswith(MAGIC):
        md = _sidecar_record(path)
        if md is None:
            return FoundFile("log")
        return FoundFile("sidecar", input_path=md.get("input_path", ""), input_file=md.get("input_file", ""))
    if head.startswith(_ZIP_MAGIC):
        return FoundFile(_torch_kind(path))
    if head[:1] == b"\x80" and len(head) > 1 and 2 <= head[1] <= 5:
        return FoundFile("pickle")
    if head.startswith(_RRD_MAGIC):
        return FoundFile("rrd")
    if any(tag in head for tag in _REPORT_TAGS):
        return FoundFile("report")
    if head.lstrip()[:1] == b"{" and _is_layout(path):
        return FoundFile("layout")
    return FoundFile("other")


def _is_layout(path: str) -> bool:
    """Whether ``path`` is a Foxglove layout file: a JSON object with its panels and their tree."""
    import json

    try:
        if os.path.getsize(path) > 16 << 20:
            return False
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, ValueError, RecursionError):
        return False
    return isinstance(doc, dict) and "configById" in doc and "layout" in doc


def _same_file(a: str, b: str) -> bool:
    """Whether two paths name one file: same resolved path, or same device and inode."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _annotates(found: FoundFile, log: str) -> bool:
    """Whether a sidecar ``found`` is of the log ``log`` (it may have moved with its log)."""
    if found.input_path and os.path.exists(found.input_path) and os.path.exists(log):
        if _same_file(found.input_path, log):
            return True
        if os.path.isabs(found.input_path):
            return False  # that other log still exists where the sidecar says
    name = found.input_file or os.path.basename(found.input_path)
    return name == os.path.basename(log)


# -------------------------------------------------------------------------------- the policy
#: Files the running command reads that its writers are not told of (see :func:`run_inputs`).
_RUN_INPUTS: list[str] = []


@contextlib.contextmanager
def run_inputs(*paths: str | os.PathLike[str] | None) -> Iterator[None]:
    """Count ``paths`` among the inputs of every :func:`check_output` call in this process while
    the block runs: files a command reads beside its logs and model, such as a ``--spec`` file."""
    added = [os.fspath(p) for p in paths if p]
    _RUN_INPUTS.extend(added)
    try:
        yield
    finally:
        for p in added:
            _RUN_INPUTS.remove(p)


def check_output(
    path: str,
    kind: str,
    *,
    inputs: Iterable[str | None] = (),
    outputs: Iterable[str | None] = (),
    replaces: Iterable[str | None] = (),
    source: str | None = None,
    force: bool = False,
    keep_existing: bool = False,
    writing: bool = True,
    warn: Callable[[str], None] | None = None,
) -> None:
    """Refuse to write ``path`` where it would destroy data; call before writing each output.

    Args:
        path: the output file.
        kind: what the command writes there: :data:`LOG`, :data:`MODEL`, :data:`SIDECAR`, :data:`RRD`.
        inputs: files the run reads; ``path`` may be none of them (``force`` or not), nor any
            file registered with :func:`run_inputs`.
        outputs: the run's other outputs; ``path`` may be none of them either.
        replaces: inputs the command may rewrite in place (``fit -o MODEL``).
        source: for a sidecar, the log it annotates: only that log's sidecar may be replaced.
        force: allow replacing an existing file of another kind.
        keep_existing: refuse any existing file without ``force`` (``record``).
        writing: also probe that the folder takes the temporary file and remove stale
            temporary files of this output; False checks what can be checked without writing.
        warn: receives one line per stale temporary file that could not be removed.

    Raises:
        ConfigError: one line naming ``path``, what it is, and whether ``--force`` overrides.
    """
    path = os.fspath(path)
    what = _WHAT[kind]
    if os.path.isdir(path):
        raise ConfigError(f"{path}: cannot write: is a folder")
    allowed = {os.path.realpath(p) for p in replaces if p}
    for other in [*inputs, *_RUN_INPUTS]:
        if other and _same_file(path, other) and os.path.realpath(other) not in allowed:
            raise ConfigError(
                f"{path}: is {_describe_input(other)} this run reads; refusing to write {what} over it"
            )
    for other in outputs:
        if other and _same_file(path, other):
            raise ConfigError(f"{path}: is also another output of this run; choose another path")
    if os.path.lexists(path) and os.path.exists(path):
        found = identify_file(path)
        if keep_existing and not force:
            raise ConfigError(f"{path}: already exists ({found.describe()}); pass --force to overwrite")
        ok = found.kind == "empty" or found.kind == kind
        if kind == SIDECAR and found.kind == "sidecar" and source is not None:
            ok = _annotates(found, source)
        if not ok and not force:
            own = f"{what} of {source}" if kind == SIDECAR and source else what
            raise ConfigError(
                f"{path}: exists and is {found.describe()}, not {own}; pass --force to overwrite it"
            )
    if not writing:
        return
    fd, tmp = temp_beside(path, hidden=True)  # the probe: raises "cannot write" where it fails
    try:
        os.close(fd)
    finally:  # an interrupt here must not leave the probe behind
        os.remove(tmp)
    remove_stale_temps(path, warn=warn)


def _describe_input(path: str) -> str:
    found = identify_file(path) if os.path.exists(path) else FoundFile("other")
    text = {"log": "the log", "sidecar": "the sidecar", "model": "the model", "torch": "the model"}.get(found.kind)
    return f"{text} {path}" if text else f"the input {path}"


# ------------------------------------------------------------------------ stale temporary files
def _temp_pattern(base: str) -> re.Pattern[str]:
    """Names :func:`temp_beside` gives ``base``'s temporary files, and the older fixed
    ``base.tmp`` (unlocked) of earlier writers."""
    b = re.escape(base)
    return re.compile(rf"(?:\.?{b}\.(?P<rand>{_RANDOM})|{b})\.tmp")


def remove_stale_temps(
    path: str, *, now: float | None = None, warn: Callable[[str], None] | None = None
) -> list[str]:
    """Remove temporary files of the output ``path`` that a stopped run left in its folder.

    Only files named as our writers name ``path``'s temporary files, regular files of this
    user, untouched for :data:`STALE_AFTER_S` (unlocked fixed-name ones: ten minutes) and not
    locked by a live writer. A concurrent run's file is locked, so it is left alone.

    Returns:
        The files removed.
    """
    folder = os.path.dirname(os.path.abspath(path))
    pattern = _temp_pattern(os.path.basename(path))
    now = time.time() if now is None else now
    removed: list[str] = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        m = pattern.fullmatch(entry.name)
        if m is None:
            continue
        cand = entry.path
        try:
            st = os.lstat(cand)
        except OSError:
            continue
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.geteuid():
            continue
        limit = STALE_AFTER_S if m.group("rand") else _UNLOCKED_STALE_AFTER_S
        if now - st.st_mtime < limit:
            continue  # maybe a concurrent writer between creating and locking its file
        if _remove_if_unlocked(cand, st, warn):
            removed.append(cand)
    return removed


def _remove_if_unlocked(path: str, st: os.stat_result, warn: Callable[[str], None] | None) -> bool:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        fst = os.fstat(fd)
        if (fst.st_dev, fst.st_ino) != (st.st_dev, st.st_ino):
            return False
        if fcntl is None:
            raise OSError(errno.ENOLCK, "no file locks here")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False  # a live writer holds it
        try:
            now = os.lstat(path)
        except OSError:
            return False
        if (now.st_dev, now.st_ino) != (st.st_dev, st.st_ino):
            return False
        os.remove(path)
        return True
    except OSError as exc:
        if warn is not None:
            warn(f"{path}: temporary file of a stopped run left in place ({exc.strerror or exc}); remove it by hand")
        return False
    finally:
        os.close(fd)
