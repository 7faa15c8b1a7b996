"""glibc allocator tuning: applied once, switchable off, and it stops the page faults of a CPU
forward pass (each chunk's 1-4 MiB activations were fresh mmaps)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

CODE = """
import resource, torch
from oodd_logs.runtime import allocator
from oodd_logs.model.gmlp import GMLP
torch.set_num_threads(1)
print(allocator.tune_allocator(), allocator.tune_allocator())
net = GMLP(d_in=5, d_out=4, seq_len=32, n_blocks=2, d_model=32, d_ffn=128, generator=torch.Generator().manual_seed(0))
tokens = torch.randn(25, 32, 4, generator=torch.Generator().manual_seed(1))
masks = torch.rand(10, 32, generator=torch.Generator().manual_seed(2)) < 0.7
with torch.inference_mode():
    for _ in range(3):  # warm up: the heap grows once
        net.forward_masked(tokens, masks)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        net.forward_masked(tokens, masks)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _run(env_value: str) -> tuple[str, int]:
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, check=True,
                         env={**os.environ, "OODD_MALLOC_TUNING": env_value}).stdout.split("\n")
    return out[0], int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_tuned_allocator_reuses_heap_blocks_instead_of_faulting_new_pages():
    flags_on, faults_on = _run("1")
    flags_off, faults_off = _run("0")
    assert flags_on == "True True"  # set once; the second call reports the same
    assert flags_off == "False False"  # OODD_MALLOC_TUNING=0 leaves glibc's defaults
    # 20 forward passes of 250 (snippet, mask) rows: untuned, every 1-4 MiB activation is a fresh
    # mapping (~30k faults measured); tuned, the freed heap blocks are reused
    assert faults_off > 5_000
    assert faults_on < faults_off / 20
