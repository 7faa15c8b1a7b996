"""Run the CLI on mutated logs in-process and check that every run ends cleanly.

A clean run exits 0 or 1 (one ``error: FILE: problem`` line), within a time limit, leaves its input
bytes unchanged and no temporary file behind, and any sidecar it writes reads back whole. The test
suite and ``benchmarks.robustness.fuzz_inputs`` share this code, so both check the same things.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Outcome", "write_seed_log", "write_foreign_seed_log", "run_cli", "check_run", "UNEXPECTED_MARK"]

#: What the CLI's last-resort handler prints for an exception no parsing layer turned into an
#: OoddError; a harness counts it as a failure.
UNEXPECTED_MARK = "this is a bug in oodd-logs"


class Hang(BaseException):
    """The watchdog's signal: a run took longer than its limit (a BaseException, so that no
    ``except Exception`` in the code under test swallows it)."""


@contextlib.contextmanager
def watchdog(seconds: float) -> Iterator[None]:
    """Raise :class:`Hang` in the main thread after ``seconds`` (SIGALRM; POSIX main thread only)."""

    def fire(signum, frame):  # noqa: ANN001
        raise Hang()

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@dataclass
class Outcome:
    """How one command ended on one input."""

    command: str
    exit_code: int | None
    output: str
    traceback: str | None = None  #: an exception escaped the CLI (or its last-resort handler ran)
    hang: bool = False
    seconds: float = 0.0
    problems: list[str] = field(default_factory=list)  #: input changed, temporary file left, bad sidecar

    @property
    def clean(self) -> bool:
        return self.traceback is None and not self.hang and self.exit_code in (0, 1) and not self.problems


def _sha(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def run_cli(args: Sequence[str], timeout_s: float = 10.0) -> Outcome:
    """``oodd-logs ARGS`` in this process (click's test runner), under a watchdog."""
    import time

    from click.testing import CliRunner

    from oodd_logs.cli.main import main

    runner = CliRunner()
    t0 = time.perf_counter()
    try:
        with watchdog(timeout_s):
            r = runner.invoke(main, list(args), catch_exceptions=True)
    except Hang:
        return Outcome(args[0], None, "", hang=True, seconds=time.perf_counter() - t0)
    out = Outcome(args[0], r.exit_code, r.output, seconds=time.perf_counter() - t0)
    exc = r.exception
    if exc is not None and not isinstance(exc, SystemExit):
        out.traceback = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    elif UNEXPECTED_MARK in r.output:
        out.traceback = r.output
    return out


def check_run(args: Sequence[str], inputs: Sequence[str], folder: str, *, timeout_s: float = 10.0,
              sidecars: Sequence[str] = ()) -> Outcome:
    """:func:`run_cli`, then: ``inputs`` unchanged, no temporary file left in ``folder``, and each
    of ``sidecars`` that exists reads back whole (annotations reader, footer and summary)."""
    before = {p: _sha(p) for p in inputs if os.path.isfile(p)}
    listing = set(os.listdir(folder))
    out = run_cli(args, timeout_s)
    for p, h in before.items():
        if _sha(p) != h:
            out.problems.append(f"input {os.path.basename(p)} changed")
    for name in sorted(set(os.listdir(folder)) - listing):
        if name.endswith(".tmp") or name.startswith("."):
            out.problems.append(f"temporary file {name} left")
    for sc in sidecars:
        if os.path.exists(sc):
            why = _sidecar_problem(sc)
            if why:
                out.problems.append(f"sidecar {os.path.basename(sc)}: {why}")
    return out


def _sidecar_problem(path: str) -> str | None:
    from oodd_logs.errors import OoddError
    from oodd_logs.view.sidecar import read_sidecar, read_sidecar_metadata

    try:
        md, _topics = read_sidecar_metadata(path)  # needs the footer and summary
        data = read_sidecar(path)
    except OoddError as exc:
        return str(exc)
    if md.get("complete") != "true":
        return "not marked complete"
    if data.num_snippets != int(md.get("num_snippets", -1)):
        return f"{data.num_snippets} snippets read, metadata says {md.get('num_snippets')}"
    return None


# ------------------------------------------------------------------------------------ seed logs
def write_seed_log(path: str, *, episodes: int = 3, steps: int = 24, seed: int = 0, chunk_size: int = 700) -> None:
    """A small episode log (a damped 2-D oscillator, Discrete(3) actions) in many small chunks, so
    chunk-level mutations have several chunks to work on."""
    from oodd_logs.io.logformat import EpisodeWriter, LogHeader
    from oodd_logs.io.spaces import SpaceSpec

    rng = np.random.default_rng(seed)
    header = LogHeader("Seed-v0", SpaceSpec.box([-np.inf] * 2, [np.inf] * 2), SpaceSpec.discrete(3), 20_000_000,
                       {"seed": str(seed), "scenario": "seed"})
    with EpisodeWriter(path, header, chunk_size=chunk_size) as w:
        for e in range(episodes):
            w.begin_episode({"onset_step": ""})
            x = rng.normal(size=2)
            for t in range(steps):
                a = int(rng.integers(3))
                w.add_step(x.astype(np.float32), a, 1.0, False, t == steps - 1, False)
                x = np.array([x[0] + 0.1 * x[1], x[1] - 0.1 * x[0] + 0.01 * (a - 1)]) + rng.normal(scale=0.01, size=2)
            w.end_episode(x.astype(np.float32), False)
            del e


def write_foreign_seed_log(path: str, *, seconds: float = 2.0, seed: int = 0) -> list[str]:
    """A small log as another tool writes it (JSON ``/odom`` at 50 Hz, ``/cmd`` at 10 Hz, mcap's own
    writer); returns the ``--state``/``--action`` arguments that read it."""
    from mcap.writer import Writer

    rng = np.random.default_rng(seed)
    t0 = 1_763_100_000_000_000_000
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=600)
        w.start(profile="", library="seed-logger")
        sid = w.register_schema(name="robot.Odom", encoding="jsonschema", data=b'{"type":"object"}')
        odom = w.register_channel(topic="/odom", message_encoding="json", schema_id=sid)
        cmd = w.register_channel(topic="/cmd", message_encoding="json", schema_id=sid)
        n = int(seconds * 50)
        for k in range(n):
            t = t0 + k * 20_000_000
            msg = {"pose": {"x": float(np.sin(k / 10)), "y": float(rng.normal())}, "v": [float(k % 7), 0.5]}
            w.add_message(channel_id=odom, log_time=t, data=json.dumps(msg).encode(), publish_time=t, sequence=k)
            if k % 5 == 0:
                w.add_message(channel_id=cmd, log_time=t, data=json.dumps({"u": float(rng.normal())}).encode(),
                              publish_time=t, sequence=k)
        w.finish()
    return ["--state", "/odom:pose.x", "--state", "/odom:v", "--action", "/cmd:u"]


# ------------------------------------------------------------------------------------ a campaign
@dataclass
class Result:
    """One command on one mutant."""

    source: str  #: which seed file was mutated: "log", "foreign" or "sidecar"
    kind: str
    seed: int
    note: str
    outcome: Outcome

    def describe(self) -> str:
        o = self.outcome
        why = "hang" if o.hang else (o.traceback or "").strip().splitlines()[-1:] or o.problems or [f"exit {o.exit_code}"]
        return f"{self.source} mutant {self.kind} seed {self.seed} ({self.note}): {o.command}: {why}"


def _output_problems(out: Outcome, path: str) -> list[str]:
    """What is wrong with a run's text: exit 1 needs exactly one ``error:`` line, naming ``path``;
    no raw Python warning (``RuntimeWarning`` with source lines) may be printed."""
    problems = []
    if "Warning:" in out.output or "Traceback" in out.output:
        problems.append("a raw Python warning or traceback was printed")
    if out.exit_code == 1:
        lines = [ln for ln in out.output.splitlines() if ln.startswith("error:")]
        if len(lines) != 1:
            problems.append(f"exit 1 with {len(lines)} error lines")
        elif os.path.basename(path) not in lines[0]:
            problems.append(f"error line does not name the file: {lines[0][:120]}")
    return problems


class Campaign:
    """Seed files (a log, a foreign log, a tiny fitted model and its sidecar) in ``folder``, and the
    runs of the CLI on mutants of them."""

    def __init__(self, folder: str, *, timeout_s: float = 20.0) -> None:
        self.folder = folder
        self.timeout_s = timeout_s
        self.seeds = os.path.join(folder, "seeds")
        self.work = os.path.join(folder, "work")
        os.makedirs(self.seeds, exist_ok=True)
        os.makedirs(self.work, exist_ok=True)
        self.log = os.path.join(self.seeds, "seed.mcap")
        self.val = os.path.join(self.seeds, "val.mcap")
        self.foreign = os.path.join(self.seeds, "foreign.mcap")
        write_seed_log(self.log, seed=0)
        write_seed_log(self.val, seed=1, episodes=2)
        self.spec_args = write_foreign_seed_log(self.foreign)
        self.model = os.path.join(self.seeds, "model.pt")
        self.fitted = os.path.join(self.seeds, "model.fitted.pt")
        self._setup(["train", self.log, "--val", self.val, "-o", self.model, "--preset", "tiny", "--epochs", "1",
                     "--seed", "0", "--num-threads", "1", "--device", "cpu", "-q"])
        self._setup(["fit", self.model, self.val, "-o", self.fitted, "--device", "cpu"])
        self.sidecar = os.path.join(self.seeds, "seed.oodd.mcap")
        self._setup(["scan", self.log, "--model", self.fitted, "-o", self.sidecar, "--rerun", "none", "--workers", "1",
                     "--threads", "1", "--device", "cpu"])
        self.results: list[Result] = []

    def _setup(self, args: list[str]) -> None:
        out = run_cli(args, timeout_s=300)
        if out.exit_code != 0:
            raise RuntimeError(f"seed step {' '.join(args[:2])} failed: {out.output[-2000:]} {out.traceback or ''}")

    def commands(self, source: str, path: str, k: int, *, scan_every: int, train_every: int) -> list[tuple[list[str], list[str]]]:
        """(argv, sidecars to check) of the commands run on mutant ``k`` of ``source`` at ``path``."""
        out_dir = os.path.join(self.work, "out")
        if source == "sidecar":
            return [(["annotations", path, *(["--json"] if k % 2 else [])], [])]
        spec = self.spec_args if source == "foreign" else []
        cmds: list[tuple[list[str], list[str]]] = [(["info", path, *spec, *(["--json"] if k % 2 else [])], [])]
        if k % 3 == 0:
            cmds.append((["topics", path], []))
        if source == "log" and k % scan_every == 0:
            os.makedirs(out_dir, exist_ok=True)
            sidecar = os.path.join(out_dir, os.path.basename(path)[: -len(".mcap")] + ".oodd.mcap")
            cmds.append((["scan", path, "--model", self.fitted, "--out-dir", out_dir, "--rerun", "none", "--workers", "1",
                          "--threads", "1", "--device", "cpu", "--force"], [sidecar]))
        if source == "log" and k % (4 * scan_every) == scan_every // 2:
            cmds.append((["evaluate", path, "--model", self.fitted, "--device", "cpu", "--json"], []))
        if k % train_every in (13, 16):  # one foreign, one log mutant (5 sources in turn)
            model = os.path.join(self.work, "m.pt")
            cmds.append((["train", path, "--val", path, "-o", model, "--preset", "tiny", "--epochs", "1", "--seed", "0",
                          "--num-threads", "1", "--device", "cpu", "-q", *spec], []))
            if source == "log":
                cmds.append((["fit", self.model, path, "-o", os.path.join(self.work, "f.pt"), "--device", "cpu"], []))
        return cmds

    def run(self, count: int, seed: int = 0, *, scan_every: int = 8, train_every: int = 50,
            on_result: Callable[[Result], None] | None = None) -> list[Result]:
        """``count`` mutants, the seed files in turn (log 3 : foreign 1 : sidecar 1), each through its commands."""
        from oodd_logs.testing.mutations import CLASSES, mutate

        sources = [("log", self.log), ("log", self.log), ("log", self.log), ("foreign", self.foreign), ("sidecar", self.sidecar)]
        blobs = {name: open(p, "rb").read() for name, p in sources}
        names = list(CLASSES)
        for k in range(count):
            source, _ = sources[k % len(sources)]
            kind = names[(k // len(sources)) % len(names)]
            m = mutate(blobs[source], kind, seed + k)
            path = os.path.join(self.work, f"{source}-{m.name}.mcap")
            with open(path, "wb") as f:
                f.write(m.data)
            for argv, sidecars in self.commands(source, path, k, scan_every=scan_every, train_every=train_every):
                out = check_run(argv, [path], self.work, timeout_s=self.timeout_s, sidecars=sidecars)
                if not out.hang and out.traceback is None:
                    out.problems.extend(_output_problems(out, path))
                r = Result(source, m.kind, m.seed, m.note, out)
                self.results.append(r)
                if on_result is not None:
                    on_result(r)
                for sc in sidecars:
                    _remove(sc)
                    _remove(sc[: -len(".mcap")] + ".rrd")
            os.remove(path)
        return self.results


def _remove(path: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.remove(path)
