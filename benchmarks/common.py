"""What the benchmark and experiment scripts share: the result emitter, machine facts, synthetic
logs, and the tiny artifacts of every script's ``--smoke`` mode. Synthetic scans and foreign logs
come from :mod:`oodd_logs.testing`, which the tests use too.

Scripts run as modules from the repository root (``python -m benchmarks.speed.scan_speed ...``),
so they import this as ``benchmarks.common``. Nothing here is part of the installed package.
"""

from __future__ import annotations

import os
import platform
import shlex
import sys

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
    """The command that is running, as a reader would type it (``python -m MODULE ARGS``); paths
    under the scratch folder ``$WORK`` (when that variable is set) are written as ``$WORK/...``,
    so a table names no folder of the machine it ran on."""
    work = os.environ.get("WORK", "").rstrip("/")

    def esc(text: str) -> str:  # for the inside of a double-quoted shell word
        return "".join("\\" + c if c in '"\\$`' else c for c in text)

    def show(arg: str) -> str:
        # the path may follow any "=": OPTION=PATH, or LABEL=PATH with "=" inside the label
        for prefix in ("", *(arg[: i + 1] for i, c in enumerate(arg) if c == "=")):
            if work and (arg == prefix + work or arg.startswith(prefix + work + "/")):
                rest = arg[len(prefix) + len(work):]
                if not prefix + rest or shlex.quote(prefix + rest) == prefix + rest:
                    return prefix + "$WORK" + rest
                return f'"{esc(prefix)}$WORK{esc(rest)}"'
        return shlex.quote(arg)

    return f"python -m {module} " + " ".join(show(a) for a in sys.argv[1:])


def labelled(item: str, default: str = "") -> tuple[str, str]:
    """``(label, path)`` of a ``LABEL=PATH`` argument; a bare ``PATH`` gets ``default``."""
    label, sep, path = item.rpartition("=")
    return (label, path) if sep else (default, item)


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


# ------------------------------------------------------------------------ smoke artifacts


def smoke_folder(out: str | None) -> str:
    """Where a ``--smoke`` run keeps its tiny model and logs: beside its ``--out`` file, so the
    scripts of one test run share them, else a fresh temporary folder."""
    import tempfile

    return os.path.join(os.path.dirname(os.path.abspath(out)) if out else tempfile.mkdtemp(), "smoke-artifacts")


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
