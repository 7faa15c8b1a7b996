"""How the benchmark scripts hand over their markdown: print it, and append it to (or replace)
the results file named by ``--out``."""

from __future__ import annotations

import os


def emit(text: str, out: str | None, *, append: bool = True) -> None:
    """Print ``text``; with ``out``, append it to that file (a new table under the old ones) or,
    with ``append=False``, replace the file atomically (a table rebuilt from all results)."""
    print(text)
    if not out:
        return
    if append:
        with open(out, "a") as f:
            f.write(text + "\n")
    else:
        with open(out + ".tmp", "w") as f:
            f.write(text)
        os.replace(out + ".tmp", out)
