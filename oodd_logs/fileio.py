"""Small file helpers shared by every writer: temporary outputs that are renamed when complete."""

from __future__ import annotations

import os
import tempfile

__all__ = ["temp_beside", "sha256_file"]


def temp_beside(path: str, *, hidden: bool = False) -> tuple[int, str]:
    """Open a new temporary file in ``path``'s folder, for an output renamed onto ``path`` later.

    ``mkstemp`` creates files readable by the owner only; an output file should get the usual
    permissions (``0o666`` less the umask), as ``open()`` would give it.

    Returns:
        ``(fd, tmp_path)``.
    """
    folder = os.path.dirname(os.path.abspath(path))
    prefix = ("." if hidden else "") + os.path.basename(path) + "."
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=folder)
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
