"""Golden recordings: the exact content each scenario records for a fixed seed is pinned.

A refactor that changes what a scenario records (its dynamics, noise, onset draw, policy, or how a
step is encoded) changes a hash below and fails here, where no property test would notice. The
hash covers what a reader sees, not the file's bytes: every ``/episode`` message in file order
(topic, log/publish time, sequence, data) and every metadata record except the version-dependent
``software_version``. Chunking, compression and the MCAP library's header are left out, so the
writer may change how it lays out the file without touching these.

Platform note: the values are repr()s of floats computed by gymnasium's classic-control physics:
CartPole calls ``np.cos``/``np.sin`` (NumPy's own SIMD kernels, chosen by CPU features, e.g.
AVX-512), MountainCar ``math.cos`` (the C library's). A platform that rounds those differently in
the last bit changes the cartpole or mountaincar hash; these were recorded on x86-64 with AVX-512,
glibc 2.36, NumPy 2. The grid world is integer arithmetic on NumPy's PCG64 stream and does not
depend on the platform. Float *formatting* does not depend on it either: CPython's float repr is
the shortest round-trip string everywhere.

If a change to the recorded content is intended, rerun with ``OODD_PRINT_GOLDEN=1 pytest -s`` and
paste the printed hashes, saying in the commit what changed.
"""

from __future__ import annotations

import hashlib
import os

import pytest
from mcap.reader import make_reader

from oodd_logs.io.reader import read_log
from oodd_logs.recorders import record_scenario

#: Metadata keys whose value depends on the installed version, not on what was recorded.
_VERSION_KEYS = frozenset({"software_version"})

#: scenario -> (record_scenario options, episodes): noise/stochasticity on, a perturbation whose
#: onset falls inside the short episodes, so nominal and perturbed steps are both pinned.
CASES = {
    "cartpole": (dict(noise=0.01, perturb="length=1.4", onset=(8, 20), max_steps=30), 3),
    "mountaincar": (dict(noise=0.01, perturb="force=0.5", onset=(8, 20), max_steps=30), 3),
    "gridworld": (dict(stochasticity=0.2, noise=0.1, perturb="rotation=90", onset=(5, 9), max_steps=30), 3),
}

#: scenario -> (messages, sha256 of the decoded content), recorded with seed 7.
GOLDEN = {
    "cartpole": (93, "630cd803f8c5b1f5473b4d95eb691bd281ed6b8cdd63f5e804af38d7e3c12967"),
    "mountaincar": (93, "4a12d50a210a7a0622719e63ad0a508aacd5b98cd1c7694f1395f578fccabfbd"),
    "gridworld": (93, "8ab2c7364cce754693963e2b6b3817ac5dbad267bb1a8792b64b93d8306b711d"),
}


def content_hash(path: str) -> tuple[int, str]:
    """(number of messages, sha256 hex) of a log's messages and metadata, in file order."""
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, msg in reader.iter_messages(log_time_order=False):
            h.update(
                b"M%s\0%d\0%d\0%d\0%d\0"
                % (channel.topic.encode(), msg.log_time, msg.publish_time, msg.sequence, len(msg.data))
            )
            h.update(msg.data)
            n += 1
        f.seek(0)
        for rec in make_reader(f).iter_metadata():
            h.update(b"D%s\0" % rec.name.encode())
            for k in sorted(rec.metadata):
                if k not in _VERSION_KEYS:
                    h.update(b"%s=%s\0" % (k.encode(), rec.metadata[k].encode()))
    return n, h.hexdigest()


def _record(tmp_path, scenario: str, name: str) -> str:
    kw, episodes = CASES[scenario]
    out = str(tmp_path / f"{scenario}-{name}.mcap")
    record_scenario(scenario, out, episodes=episodes, seed=7, **kw)
    return out


@pytest.mark.parametrize("scenario", list(CASES))
def test_recording_matches_golden_hash_and_is_deterministic(tmp_path, scenario):
    a = _record(tmp_path, scenario, "a")
    got = content_hash(a)
    if os.environ.get("OODD_PRINT_GOLDEN"):
        print(f"\n    {scenario!r}: {got!r},")
    assert content_hash(_record(tmp_path, scenario, "b")) == got  # determinism: same seed, same content
    # The golden episodes really cover an onset: nominal steps, then perturbed ones.
    log = read_log(a)
    assert len(log.episodes) == CASES[scenario][1]
    assert any(ep.onset_step is not None and ep.onset_step > 0 for ep in log.episodes)
    n, digest = GOLDEN[scenario]
    assert got[0] == n, f"{scenario}: {got[0]} messages recorded, golden has {n}"
    assert got[1] == digest, f"{scenario}: recorded content changed (see this module's docstring)"


def test_hash_sees_one_changed_value(tmp_path):
    """The hash is not blind: the same log with one step's reward changed hashes differently."""
    import numpy as np

    from oodd_logs.io.logformat import EpisodeWriter, LogHeader
    from oodd_logs.io.spaces import SpaceSpec

    header = LogHeader(
        "Toy-v0", SpaceSpec.box([-1.0], [1.0]), SpaceSpec.discrete(2), 1_000_000, {"software_version": "x"}
    )
    hashes = []
    for reward, version in ((1.0, "a"), (1.0, "b"), (0.5, "a")):
        path = str(tmp_path / f"t{reward}{version}.mcap")
        w = EpisodeWriter(path, LogHeader(**{**header.__dict__, "metadata": {"software_version": version}}))
        w.begin_episode()
        w.add_step(np.array([0.25], np.float32), 1, reward, False, False, False)
        w.end_episode(np.array([0.5], np.float32))
        w.finish()
        hashes.append(content_hash(path))
    assert hashes[0] == hashes[1]  # software_version is left out
    assert hashes[0] != hashes[2]
