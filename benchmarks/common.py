"""What the benchmark and experiment scripts share: the result emitter, machine facts, synthetic
logs, scans and foreign logs, and the tiny artifacts of every script's ``--smoke`` mode.

Scripts run as modules from the repository root (``python -m benchmarks.speed.scan_speed ...``),
so they import this as ``benchmarks.common``. Nothing here is part of the installed package.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
from collections.abc import Iterable

import numpy as np

# ----------------------------------------------------------------------------- reporting


def emit(text: str, out: str | None, *, append: bool = False, echo: bool = True) -> None:
    """Print ``text`` (unless ``echo`` is false); with ``out``, replace that file atomically
    (default) or, with ``append=True``, add the text under what the file holds."""
    if echo:
        print(text, flush=True)
    if not out:
        return
    folder = os.path.dirname(os.path.abspath(out))
    os.makedirs(folder, exist_ok=True)
    if append:
        with open(out, "a") as f:
            f.write(text + "\n")
        return
    with open(out + ".tmp", "w") as f:
        f.write(text if text.endswith("\n") else text + "\n")
    os.replace(out + ".tmp", out)


def load_avg() -> str:
    """The 1-, 5- and 15-minute load average: on a shared machine, the context of every timing."""
    a, b, c = os.getloadavg()
    return f"load {a:.2f} {b:.2f} {c:.2f}"


def machine() -> str:
    """One line naming the machine and the software that timed a table."""
    import torch

    return (f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
            f"torch {torch.__version__}")


def command_line(module: str) -> str:
    """The command that is running, as a reader would type it (``python -m MODULE ARGS``)."""
    return f"python -m {module} " + " ".join(shlex.quote(a) for a in sys.argv[1:])


# ------------------------------------------------------------------------ synthetic logs


def synth_log(path: str, like: str, episodes: int, steps: int, seed: int = 0) -> int:
    """A log with ``like``'s header (spaces) whose Box states follow a stable linear system with
    noise, ``episodes`` x ``steps`` steps, written with the real writer. Returns its steps."""
    from oodd_logs.io.logformat import EpisodeWriter
    from oodd_logs.io.reader import EpisodeLog

    header = EpisodeLog(like).header
    obs_shape = header.observation_space.shape
    dim = int(np.prod(obs_shape))
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(dim, dim)))
    a = 0.97 * q  # a rotation, slowly damped: bounded, never constant
    act_space = header.action_space
    w = EpisodeWriter(path, header)
    for _ in range(episodes):
        w.begin_episode({"onset_step": ""})
        x = rng.normal(scale=0.05, size=dim)
        for _t in range(steps):
            act = int(rng.integers(act_space.n)) if act_space is not None and act_space.kind == "discrete" else None
            w.add_step(x.reshape(obs_shape).astype(np.float32), act, 1.0, False, False, False)
            x = a @ x + rng.normal(scale=0.01, size=dim)
        w.end_episode(x.reshape(obs_shape).astype(np.float32), False)
    w.finish()
    return episodes * steps


# ---------------------------------------------------------------------- synthetic scans

#: first log time of a synthetic scan, and its step period (50 Hz)
START_NS = 1_767_225_600_000_000_000
DT_NS = 20_000_000


def _spans(ep, snippet_len: int) -> list:
    """The spans the scan builds from these flagged snippets (the any-detector rule)."""
    from oodd_logs.detect.alarms import events_any_detector

    names = [f"mask{j}" for j in range(ep.verdicts.shape[1])]
    return events_any_detector(ep.episode_id, ep.snippet_start, ep.flagged, ep.score, snippet_len, ep.first_step,
                               ep.log_times_ns, ep.verdicts, names)


def make_episode(rng: np.random.Generator, episode_id: int, n_obs: int, *, snippet_len: int = 8,
                 thresholds: tuple[float, ...] = (1.0, 2.0), onset: int | None = None, t0_ns: int = START_NS):
    """One scanned episode without a model: 3 observation columns, one action, random errors
    below the thresholds, three times larger for snippets that reach past ``onset``."""
    from oodd_logs.scan.results import EpisodeScan

    steps = np.arange(n_obs)
    obs = np.stack([np.sin(steps / 5.0), np.cos(steps / 7.0), steps * 0.01], axis=1)
    starts = np.arange(n_obs - snippet_len + 1, dtype=np.int64)
    thr = np.asarray(thresholds)
    errors = rng.uniform(0.1, 0.8, size=(len(starts), len(thr))) * thr
    if onset is not None:
        errors[starts + snippet_len - 1 >= onset] *= 3.0
    scores = errors / thr
    verdicts = scores >= 1.0
    ep = EpisodeScan(
        episode_id=episode_id, first_step=0, observations=obs,
        actions=rng.integers(0, 3, size=(n_obs - 1, 1)).astype(np.float64),
        log_times_ns=(t0_ns + steps * DT_NS).astype(np.int64), snippet_start=starts, errors=errors,
        verdicts=verdicts, scores=scores, flagged=verdicts.any(axis=1), score=scores.max(axis=1),
        observation_perturbed=None if onset is None else steps >= onset,
    )
    ep.spans = _spans(ep, snippet_len)
    return ep


def make_scan(thresholds: tuple[float, ...], *, snippet_len: int = 8, path: str = "bench.mcap", seed: int = 0):
    """A :class:`~oodd_logs.scan.results.FileScan` of one detector per threshold (random masks,
    one high-side interval each) and no episodes yet: the frame for :func:`make_episode`'s."""
    from oodd_logs.scan.results import FileScan

    rng = np.random.default_rng(seed)
    return FileScan(
        path=path, snippet_len=snippet_len, context_len=3,
        detector_names=[f"mask{j}" for j in range(len(thresholds))],
        masks=rng.random((len(thresholds), snippet_len)) < 0.5,
        intervals=[[(float(t), float("inf"))] for t in thresholds], thresholds=[float(t) for t in thresholds],
        threshold_method="intervals", episodes=[], unscanned=[], warnings=[],
        observation_names=["obs/x", "obs/v", "obs/t"], action_names=["action"],
        artifact_sha256="a" * 64, input_sha256="b" * 64,
    )


# --------------------------------------------------------------------------- foreign logs

#: a plausible wall-clock start of a foreign log
FOREIGN_T0 = 1_763_100_000_000_000_000

TWIST_MSGDEF = """geometry_msgs/Vector3 linear
geometry_msgs/Vector3 angular
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""


def odometry(seconds: float, *, seed: int) -> list[tuple[str, int, dict]]:
    """A robot's ``/odom`` (50 Hz) and ``/cmd_vel`` (10 Hz) as nav_msgs / geometry_msgs-shaped
    JSON: a damped oscillator driven by a commanded velocity that changes every second."""
    rng = np.random.default_rng(seed)
    dt, w = 0.02, 2 * np.pi * 0.5
    x = v = u = 0.0
    out: list[tuple[str, int, dict]] = []
    for k in range(int(round(seconds / dt))):
        if k % 50 == 0:
            u = float(rng.uniform(-1.0, 1.0))
        v += dt * (-w * w * x - 2 * 0.15 * w * v + w * w * u)
        x += dt * v
        ns = FOREIGN_T0 + int(round(k * dt * 1e9))
        out.append(("/odom", ns, {
            "header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "odom"},
            "pose": {"pose": {"position": {"x": x + float(rng.normal(0, 1e-3)), "y": 0.0, "z": 0.0}},
                     "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": {"x": v + float(rng.normal(0, 1e-3)), "y": 0.0, "z": 0.0}}},
        }))
        if k % 5 == 2:  # 10 Hz, 40 ms out of phase with /odom
            out.append(("/cmd_vel", ns, {"linear": {"x": u, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}}))
    return out


def write_json_log(path: str, messages: Iterable[tuple[str, int, object]]) -> None:
    """Write ``(topic, log_time_ns, message)`` as JSON with the plain mcap writer and a
    ``jsonschema`` schema per topic, as Foxglove's tools do."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="some-robot-logger 2.1")
        channels: dict[str, int] = {}
        for seq, (topic, t, msg) in enumerate(messages):
            if topic not in channels:
                sid = w.register_schema(name=f"robot.{topic.strip('/')}", encoding="jsonschema", data=b'{"type":"object"}')
                channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            w.add_message(channel_id=channels[topic], log_time=int(t), data=json.dumps(msg).encode(),
                          publish_time=int(t), sequence=seq)
        w.finish()


def protobuf_classes():
    """``(Vector3, Odom)`` protobuf classes built from a descriptor (no generated code):
    ``Odom`` has ``position``, ``velocity`` (Vector3), ``covariance`` (repeated double), ``status``."""
    from google.protobuf import descriptor_pb2, descriptor_pool
    from google.protobuf.message_factory import GetMessageClass

    F = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(name="robot/odom.proto", package="robot", syntax="proto3")
    v = fdp.message_type.add(name="Vector3")
    for i, n in enumerate("xyz"):
        v.field.add(name=n, number=i + 1, type=F.TYPE_DOUBLE, label=F.LABEL_OPTIONAL)
    o = fdp.message_type.add(name="Odom")
    o.field.add(name="position", number=1, type=F.TYPE_MESSAGE, type_name=".robot.Vector3", label=F.LABEL_OPTIONAL)
    o.field.add(name="velocity", number=2, type=F.TYPE_MESSAGE, type_name=".robot.Vector3", label=F.LABEL_OPTIONAL)
    o.field.add(name="covariance", number=3, type=F.TYPE_DOUBLE, label=F.LABEL_REPEATED)
    o.field.add(name="status", number=4, type=F.TYPE_INT32, label=F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return (GetMessageClass(pool.FindMessageTypeByName("robot.Vector3")),
            GetMessageClass(pool.FindMessageTypeByName("robot.Odom")))


# ------------------------------------------------------------------------ smoke artifacts


def smoke_artifacts(folder: str) -> tuple[str, str]:
    """A tiny fitted CartPole model and a short log to scan, for the ``--smoke`` modes:
    ``(model, log)`` under ``folder``, made once (seeded) and reused by later calls."""
    os.makedirs(folder, exist_ok=True)
    train, val, log = (os.path.join(folder, f"smoke-{n}.mcap") for n in ("train", "val", "scan"))
    model, fitted = os.path.join(folder, "smoke.pt"), os.path.join(folder, "smoke.fitted.pt")
    for path, seed, episodes in ((train, 0, 4), (val, 1, 2), (log, 2, 2)):
        if not os.path.exists(path):
            from oodd_logs.recorders.scenarios import record_scenario

            record_scenario("cartpole", path, episodes=episodes, seed=seed, noise=0.001, max_steps=60)
    if not os.path.exists(fitted):  # imported here: torch only when a model is to be made
        from oodd_logs.detect.fitting import fit_from_files
        from oodd_logs.train.loop import train_from_files

        art = train_from_files([train], [val], preset="tiny", overrides={"epochs": 1, "num_threads": 1})
        art.save(model)
        fit_from_files(model, [val], fitted, overrides={"num_threads": 1})
    return fitted, log


# ------------------------------------------------------------------------- subprocesses

#: the repository root: the working folder of every ``python -m benchmarks...`` child process
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def module_command(module: str, *args: str) -> list[str]:
    """``python -m MODULE ARGS`` with this interpreter; run it with ``cwd=REPO``."""
    return [sys.executable, "-m", module, *args]
