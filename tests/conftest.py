"""Shared fixtures: real `rover` processes on loopback, and a bus session for the test."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

# Rerun never phones home from tests: its analytics stay off under CI, its performance
# telemetry unless TELEMETRY_ENABLED is true (RERUN_TELEMETRY for older releases).
for _name, _value in (("CI", "1"), ("TELEMETRY_ENABLED", "false"), ("RERUN_TELEMETRY", "0")):
    os.environ.setdefault(_name, _value)

from services.lab.trials import free_port  # noqa: E402,F401  (the tests' free ports)

ROOT = Path(__file__).resolve().parent.parent


def terminal_sigint() -> None:
    """A ``preexec_fn``: the child gets SIGINT as from a terminal (the default action, so
    Python raises KeyboardInterrupt), whatever this test run inherited; a shell runs a
    background job, a CI started with ``&`` for one, with SIGINT ignored, and an ignored
    signal stays ignored across exec."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)




class Processes:
    """Starts `rover <command>` subprocesses (logs in ``tmp_path``, run in ``cwd``, default
    ``tmp_path``) and always stops them, SIGKILL after ``stop_timeout`` [s]."""

    def __init__(self, tmp_path: Path, cwd: Path | None = None, stop_timeout: float = 10.0):
        self.tmp_path = tmp_path
        self.cwd = cwd or tmp_path
        self.stop_timeout = stop_timeout
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []

    def start(self, *argv: str, name: str | None = None) -> subprocess.Popen:
        name = name or argv[0]
        log = self.tmp_path / f"{name}-{len(self.procs)}.log"
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", *argv], cwd=self.cwd,
                                stdout=log.open("w"), stderr=subprocess.STDOUT, env=env)
        self.procs.append((name, proc, log))
        return proc

    def output(self, proc: subprocess.Popen) -> str:
        return next(log.read_text() for _, p, log in self.procs if p is proc)

    def stop(self, proc: subprocess.Popen, sig: int = signal.SIGINT, timeout: float | None = None) -> int:
        if proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(self.stop_timeout if timeout is None else timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return proc.returncode

    def stop_all(self) -> None:
        for _, proc, _ in reversed(self.procs):
            self.stop(proc)


@pytest.fixture
def procs(tmp_path):
    processes = Processes(tmp_path)
    try:
        yield processes
    finally:
        processes.stop_all()


def accepts(port: int) -> bool:
    """Whether a server accepts connections on 127.0.0.1:``port`` (a router is up)."""
    try:
        with socket.create_connection(("127.0.0.1", port), 0.2):
            return True
    except OSError:
        return False


@pytest.fixture
def router(procs):
    """A `rover router` on a free loopback port; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs.start("router", "--listen", endpoint)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # the router is up when its port accepts
        if accepts(int(endpoint.rsplit(":", 1)[1])):
            return endpoint
        time.sleep(0.05)
    raise RuntimeError("router did not come up")


@pytest.fixture
def bus(router):
    """A client session of the test itself, closed at the end."""
    from services.bus import Bus, BusConfig

    with Bus(BusConfig(connect=[router]), "test") as session:
        yield session


def wait_alive(bus, services: set[str], timeout: float = 15.0) -> None:
    """Block until every named service holds its liveliness token."""
    if not bus.wait_alive(services, timeout):
        raise TimeoutError(f"services not alive after {timeout} s: {sorted(services)}")


def wait_until(predicate, timeout: float = 5.0, poll: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll)
    return predicate()
