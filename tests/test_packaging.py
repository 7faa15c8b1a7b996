"""The installed layout: one top-level package, every subpackage declared, a fast CLI."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]


def _declared() -> tuple[list[str], dict[str, str]]:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    return cfg["packages"], cfg["package-dir"]


def test_only_oodd_logs_is_top_level():
    packages, _ = _declared()
    assert {p.split(".")[0] for p in packages} == {"oodd_logs"}


def test_every_subpackage_is_declared():
    packages, dirs = _declared()
    for pkg, folder in dirs.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            name = ".".join([pkg, *rel.parts]) if rel.parts else pkg
            if "__pycache__" in rel.parts:
                continue
            assert name in packages, f"{init.parent} is a package but {name} is not declared in pyproject.toml"


def test_mapped_packages_import_from_their_folders():
    import oodd_logs.cli
    import oodd_logs.recorders

    assert Path(oodd_logs.cli.__file__).parent == ROOT / "cli"
    assert Path(oodd_logs.recorders.__file__).parent == ROOT / "recorders"


def test_help_does_not_import_torch_rerun_or_rosbags():
    code = (
        "import sys; import oodd_logs, oodd_logs.io.foreign, oodd_logs.io.topics; from click.testing import CliRunner;"
        "from oodd_logs.cli.main import main;"
        "r = CliRunner().invoke(main, ['--help']); assert r.exit_code == 0, r.output;"
        "bad = [m for m in ('torch', 'rerun', 'matplotlib', 'rosbags') if m in sys.modules]; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_version():
    from click.testing import CliRunner

    from oodd_logs import __version__
    from oodd_logs.cli.main import main

    r = CliRunner().invoke(main, ["--version"])
    assert r.exit_code == 0 and __version__ in r.output
