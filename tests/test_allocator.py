"""glibc allocator tuning: the thresholds it sets, once per process, the opt-out, and who applies it
(the command and its workers, never a library call)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from oodd_logs.runtime import allocator


class _FakeMallopt:
    """Stands in for glibc's ``mallopt``: records ``(param, value)`` and reports success."""

    def __init__(self) -> None:
        self.calls: list[tuple[int, int]] = []
        self.argtypes = self.restype = None

    def __call__(self, param: int, value: int) -> int:
        self.calls.append((param, value))
        return 1


@pytest.fixture
def mallopt(monkeypatch):
    """A fresh, untuned process state with a recording ``mallopt`` in place of the C library's."""
    fake = _FakeMallopt()
    monkeypatch.setattr(allocator, "_state", None)
    monkeypatch.setattr(allocator, "linux_libc_function", lambda name: fake if name == "mallopt" else None)
    monkeypatch.delenv(allocator.ENV_VAR, raising=False)
    return fake


def test_tuning_sets_the_mmap_and_trim_thresholds_once(mallopt):
    assert allocator.tune_allocator() is True
    assert allocator.tune_allocator() is True  # the second call only reports
    assert mallopt.calls == [(-3, allocator.MMAP_THRESHOLD), (-1, allocator.TRIM_THRESHOLD)]  # M_MMAP, M_TRIM


def test_the_environment_variable_turns_it_off(mallopt, monkeypatch):
    monkeypatch.setenv(allocator.ENV_VAR, "0")
    assert allocator.tune_allocator() is False
    assert mallopt.calls == []


def test_no_glibc_is_a_no_op(monkeypatch):
    monkeypatch.setattr(allocator, "_state", None)
    monkeypatch.setattr(allocator, "linux_libc_function", lambda name: None)
    monkeypatch.delenv(allocator.ENV_VAR, raising=False)
    assert allocator.tune_allocator() is False


def test_library_calls_leave_the_allocator_alone(mallopt, tiny_model):
    from oodd_logs.model.artifact import Artifact
    from oodd_logs.model.dynamics import snippet_errors
    from oodd_logs.train.loop import train_model
    from oodd_logs.train.presets import get_preset

    art = Artifact.load(tiny_model.fitted)
    masks = np.asarray(art.inference.masks, dtype=bool)
    tokens = np.zeros((4, art.model.snippet_len, art.model.layout.token_width), dtype=np.float32)
    assert snippet_errors(art.model, tokens, masks, device="cpu").shape == (4, len(masks))
    with torch.inference_mode():
        art.model.masked_errors(torch.from_numpy(tokens), torch.from_numpy(masks))
    train, val = tiny_model.read()
    train_model(train.episodes[:2], val.episodes[:1], train.header,
                get_preset("tiny").train_config(epochs=1, num_threads=1, device="cpu"))
    assert mallopt.calls == [] and allocator._state is None


def test_the_command_tunes_its_own_process(mallopt):
    from oodd_logs.cli.main import main

    r = CliRunner().invoke(main, ["--help"])
    assert r.exit_code == 0, r.output
    assert mallopt.calls == []  # --help is answered before any command runs
    CliRunner().invoke(main, ["info", os.devnull])  # fails on the input; the process was tuned first
    assert mallopt.calls == [(-3, allocator.MMAP_THRESHOLD), (-1, allocator.TRIM_THRESHOLD)]


@pytest.mark.skipif(allocator.linux_libc_function("mallopt") is None, reason="needs glibc's mallopt")
def test_the_real_mallopt_accepts_the_thresholds():
    code = "from oodd_logs.runtime import allocator; print(allocator.tune_allocator(), allocator.tune_allocator())"
    for value, want in (("1", "True True"), ("0", "False False")):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             env={**os.environ, allocator.ENV_VAR: value}).stdout.strip()
        assert out == want
