"""Helpers for the tests that drive outside programs (Prometheus, podman, compose clients).

A missing tool skips the test with the reason on a developer's machine; in CI (``CI=true``), where
``.ci/run`` installs every tool, it fails the test instead, so a broken install step cannot pass as a skip.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import pytest

ROOT = Path(__file__).resolve().parent.parent
T = TypeVar("T")


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def unavailable(reason: str) -> None:
    """Skips (developer machine) or fails (CI) with ``reason``; never returns."""
    if in_ci():
        pytest.fail(f"{reason} (CI=true: .ci/run installs this, so its absence is a failure)", pytrace=False)
    pytest.skip(reason)


def free_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago (for programs that cannot report port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_ports(n: int) -> list[int]:
    ports: set[int] = set()
    while len(ports) < n:
        ports.add(free_port())
    return sorted(ports)


def wait_until(what: str, probe: Callable[[], T | None], timeout: float, interval: float = 0.5,
               alive: Callable[[], str | None] = lambda: None) -> T:
    """Calls ``probe`` until it returns something other than None (or raises nothing); fails after ``timeout``
    seconds, or as soon as ``alive`` returns a reason (e.g. a process that died)."""
    deadline = time.monotonic() + timeout
    last: object = None
    while True:
        dead = alive()
        if dead:
            pytest.fail(f"while waiting for {what}: {dead}", pytrace=False)
        try:
            result = probe()
            if result is not None:
                return result
        except Exception as exc:  # the probe's errors are the reason we keep waiting
            last = exc
        if time.monotonic() >= deadline:
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what} (last: {last!r})", pytrace=False)
        time.sleep(interval)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except (ProcessLookupError, PermissionError):
        return False
    return True


def stop_process(proc: subprocess.Popen, grace: float = 10.0) -> None:
    """SIGINT, then SIGTERM, then SIGKILL to the process group of ``proc`` (a start_new_session child), until
    neither it nor anything it started in its group is left."""
    for sig, wait in ((signal.SIGINT, grace), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        if proc.poll() is not None and not _group_alive(proc.pid):
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline and (proc.poll() is None or _group_alive(proc.pid)):
            time.sleep(0.1)


def tail(path: Path, n: int = 30) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no output)"
