"""kill ends a scan like Ctrl-C: nothing half-written left, no worker left running."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from _scanjob_data import write_toy_log

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="signals, prctl and /proc")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return "\nState:\tZ" not in f.read()  # a zombie has exited
    except FileNotFoundError:
        return False


def _children(pid: int) -> list[int]:
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{task}/children") as f:
                out += [int(x) for x in f.read().split()]
        except FileNotFoundError:  # a thread that ended while listed
            continue
    return out


def _cmdline(pid: int) -> str:
    """A process's command line, or "" for one that has already gone."""
    try:
        with open(f"/proc/{pid}/cmdline") as f:
            return f.read()
    except (FileNotFoundError, ProcessLookupError):
        return ""


def _scan_with_workers(tmp_path, model):
    """A scan of a log large enough to be split over 2 worker processes, once both are up."""
    log = str(tmp_path / "big.mcap")
    write_toy_log(log, episodes=100, steps=1000, seed=4)
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "oodd_logs.cli.main", "scan", log, "--model", model, "--out-dir", str(out), "--workers", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    deadline = time.time() + 60
    workers: list[int] = []
    while time.time() < deadline and len(workers) < 2:
        time.sleep(0.05)
        if proc.poll() is not None:
            break
        workers = [p for p in _children(proc.pid) if "spawn_main" in _cmdline(p)]
    assert proc.poll() is None, "the scan ended before it could be interrupted"
    assert len(workers) == 2
    return proc, workers, out


def _gone(pids: list[int], seconds: float = 10) -> bool:
    deadline = time.time() + seconds
    while time.time() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.1)
    return not any(_alive(p) for p in pids)


def test_sigterm_stops_a_scan_with_workers_cleanly(tmp_path, tiny_model):
    proc, workers, out = _scan_with_workers(tmp_path, tiny_model.fitted)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM
    assert "terminated (SIGTERM)" in err and "Traceback" not in err
    assert sorted(os.listdir(out)) == []  # no sidecar, no .rrd, no temporary file
    assert _gone(workers)


def test_a_scan_killed_with_sigkill_leaves_no_worker_running(tmp_path, tiny_model):
    """No cleanup runs in the parent; the kernel ends the workers, even those still starting."""
    proc, workers, _ = _scan_with_workers(tmp_path, tiny_model.fitted)
    proc.kill()
    proc.wait()
    assert _gone(workers)


def test_workers_die_with_their_parent_even_on_sigkill(tmp_path):
    """A parent killed with -9 runs no cleanup; the kernel still ends its workers."""
    code = (
        "import subprocess, sys, time\n"
        "child = subprocess.Popen([sys.executable, '-c', "
        "'from oodd_logs.runtime.termination import die_with_parent; import time; "
        "assert die_with_parent(); print(1, flush=True); time.sleep(60)'], stdout=subprocess.PIPE)\n"
        "child.stdout.readline()\n"
        "print(child.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    assert _alive(child)
    parent.kill()
    parent.wait()
    deadline = time.time() + 10
    while _alive(child) and time.time() < deadline:
        time.sleep(0.1)
    assert not _alive(child)


def test_sigterm_becomes_terminated_in_the_main_thread():
    code = (
        "import os, signal\n"
        "from oodd_logs.runtime.termination import Terminated, terminate_as_interrupt\n"
        "terminate_as_interrupt()\n"
        "try:\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    import time; time.sleep(5)\n"
        "except Terminated as e:\n"
        "    print('caught', e.signum, isinstance(e, KeyboardInterrupt))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert out.stdout.strip() == f"caught {int(signal.SIGTERM)} True"


def test_a_signal_while_workers_start_is_held_until_they_have_started():
    code = (
        "import os, signal, time\n"
        "from oodd_logs.runtime.termination import Terminated, signals_deferred, terminate_as_interrupt\n"
        "terminate_as_interrupt()\n"
        "try:\n"
        "    with signals_deferred():\n"
        "        os.kill(os.getpid(), signal.SIGTERM)\n"
        "        time.sleep(0.2)\n"
        "        print('block finished')\n"
        "    time.sleep(5)\n"
        "except Terminated as e:\n"
        "    print('caught', e.signum)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert out.stdout.split("\n")[:2] == ["block finished", f"caught {int(signal.SIGTERM)}"]
