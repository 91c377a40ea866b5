"""Processes by pid: is it still the one we started, has it exited, stop it.

A job's process may outlive the server that started it (it runs in its own session), so a later
server only knows its pid. A pid alone can be reused by an unrelated process; the start time in
`/proc/<pid>/stat` tells them apart where Linux provides it.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from pathlib import Path

PROC = Path("/proc")


def start_time(pid: int) -> int | None:
    """The process' start time in clock ticks since boot (Linux), or None when unknown."""
    stat = _stat_fields(pid)
    return int(stat[19]) if stat is not None and len(stat) > 19 else None


def _stat_fields(pid: int) -> list[str] | None:
    """Fields of /proc/<pid>/stat after the command name (which may hold spaces): [state, ...]."""
    try:
        text = (PROC / str(pid) / "stat").read_text()
    except OSError:
        return None
    return text[text.rfind(")") + 2 :].split()


def reap(pid: int) -> int | None:
    """The exit code of our own exited child `pid` (collecting it), else None.

    Negative for a signal (as subprocess reports it). None while it runs, and for a process that
    is not our child (started by a server that is gone): only its parent can read its exit code.
    Never use this on a pid a live `subprocess.Popen` owns: Popen would then report exit code 0.
    """
    try:
        done, status = os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return None
    if done == 0:
        return None
    return os.waitstatus_to_exitcode(status)


def alive(pid: int, expected_start: int | None = None) -> bool:
    """True while `pid` runs and (when known) is the process that started at `expected_start`.

    A zombie (exited, not yet collected by its parent) counts as gone.
    """
    stat = _stat_fields(pid)
    if stat is not None:
        reused = expected_start is not None and len(stat) > 19 and int(stat[19]) != expected_start
        return stat[0] != "Z" and not reused
    if PROC.is_dir():
        return False  # Linux without an entry: gone
    try:  # elsewhere: signal 0 tests existence only
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def signal_job(pid: int, sig: int) -> bool:
    """Send `sig` to the job's process group (it leads its own session); False if it is gone."""
    try:
        os.killpg(pid, sig)
    except ProcessLookupError:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)  # its group is gone but the leader may linger
            return True
        return False
    return True


def wait_gone(pid: int, expected_start: int | None, timeout_s: float, poll_s: float = 0.1) -> bool:
    """Poll until the process is gone (or a zombie); True if it went within `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while alive(pid, expected_start):
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)
    return True


def describe_exit(code: int | None) -> str:
    """'exit code 2', 'killed by SIGKILL', 'exit code unknown'."""
    if code is None:
        return "exit code unknown"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"
