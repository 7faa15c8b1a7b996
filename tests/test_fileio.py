"""Temporary outputs get ordinary permissions; hashing matches hashlib."""

from __future__ import annotations

import hashlib
import os
import stat

from oodd_logs.io.fileio import sha256_file, temp_beside


def test_temp_file_gets_umask_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        fd, tmp = temp_beside(str(tmp_path / "out.mcap"), hidden=True)
        os.close(fd)
    finally:
        os.umask(old)
    assert os.path.dirname(tmp) == str(tmp_path)
    assert os.path.basename(tmp).startswith(".out.mcap.") and tmp.endswith(".tmp")
    assert stat.S_IMODE(os.stat(tmp).st_mode) == 0o644


def test_sha256_file(tmp_path):
    p = tmp_path / "x.bin"
    data = os.urandom(3 << 20)
    p.write_bytes(data)
    assert sha256_file(p) == hashlib.sha256(data).hexdigest()
