"""The snippet-error pool returns, in order, exactly what the model computes in this process."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _dynamics_data import oscillator_episodes

from oodd_logs.io.spaces import SpaceSpec
from oodd_logs.model.dynamics import MaskedDynamics, snippet_errors, training_masks
from oodd_logs.model.snippets import FeatureEncoder, build_snippets
from oodd_logs.scan.errorpool import ErrorPool


@pytest.fixture(scope="module")
def model_and_masks():
    eps = oscillator_episodes(3, 30, seed=0)
    enc = FeatureEncoder(SpaceSpec.box([-9, -9], [9, 9]), None).fit(eps)
    model = MaskedDynamics(enc, context_len=3, recon_len=6, n_blocks=2, d_model=16, d_ffn=32,
                           generator=torch.Generator().manual_seed(0)).eval()
    snippets = build_snippets(eps, enc, 9).snippets[:30]
    masks = training_masks(4, model.context_len, model.recon_len, [0.8], np.random.default_rng(3))
    return model, snippets, masks


def test_pool_errors_equal_in_process_errors_in_submission_order(model_and_masks):
    model, snippets, masks = model_and_masks
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the workers run one thread each: compare like with like
    try:
        ref = snippet_errors(model, snippets, masks)
    finally:
        torch.set_num_threads(threads)
    # small blocks and a window of 2: many tasks, finishing in any order, waited for on the way
    with ErrorPool(model, masks, workers=2, block=3, max_pending=2) as pool:
        cuts = [0, 5, 6, 17, len(snippets)]
        pending = [pool.submit(snippets[a:b]) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
        empty = pool.submit(snippets[:0])
        got = np.concatenate([p.get() for p in pending])
        assert empty.get().shape == (0, len(masks))
    assert got.shape == (len(snippets), len(masks))
    np.testing.assert_array_equal(got, ref)


def test_pool_per_variable_errors_equal_in_process_ones(model_and_masks):
    model, snippets, masks = model_and_masks
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ref, ref_var = snippet_errors(model, snippets, masks, per_variable=True)
    finally:
        torch.set_num_threads(threads)
    with ErrorPool(model, masks, workers=2, block=7, per_variable=True) as pool:
        pending = pool.submit(snippets)
        errors, per_var = pending.results()
        assert pool.submit(snippets[:0]).results()[1].shape == (0, 2)
        np.testing.assert_array_equal(pending.get(), errors)
    np.testing.assert_array_equal(errors, ref)
    np.testing.assert_array_equal(per_var, ref_var)


def test_a_failing_task_raises_in_the_caller(model_and_masks):
    model, snippets, masks = model_and_masks
    with pytest.raises(Exception, match="snippets must have shape"), ErrorPool(model, masks, workers=1) as pool:
        pool.submit(snippets[:4, :-1]).get()  # one step short: the worker refuses it


def test_a_worker_that_dies_is_a_clear_error_not_a_hang(model_and_masks):
    import os
    import signal

    from oodd_logs.scan.errorpool import WorkerDied

    model, snippets, masks = model_and_masks
    pool = ErrorPool(model, masks, workers=1, block=4)
    try:
        pool.submit(snippets[:4]).get()  # the worker is up
        (pid,) = list(pool._pool._processes)
        os.kill(pid, signal.SIGKILL)  # what the kernel's OOM killer does
        with pytest.raises(WorkerDied, match="died"):
            pool.submit(snippets).get()
    finally:
        pool.terminate()
