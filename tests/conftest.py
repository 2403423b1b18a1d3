"""Project-wide test fixtures, and the guard against Zenoh's hang at exit.

A Zenoh session with Python callbacks that is still open when the interpreter shuts down hangs
the process forever (docs/zenoh.md#close-every-session), even after a failed test. So every session opened
during the tests through ``zenoh.open`` is recorded here, and whatever a test left open is
closed at ``pytest_unconfigure`` (with a warning naming how many were left).

Fixtures:
- ``router_endpoint`` (session scope): a real Zenoh router (mode router, in this process) on a
  free loopback port; its ``tcp/127.0.0.1:<port>`` endpoint.
- ``zenoh_session``: a client session connected to ``router_endpoint``, closed after the test.
- ``open_session``: factory ``open_session() -> session`` for tests needing several clients;
  all closed after the test.
- ``router_process``: factory starting `python -m fleet router` in a subprocess on a free
  port -> (endpoint, Popen); terminated after the test.
"""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

_opened: list = []
_opened_lock = threading.Lock()
_original_open = None


def _install_session_recorder() -> None:
    """Wrap zenoh.open so every session is recorded (modules call ``zenoh.open`` through the
    module attribute, so the wrapper sees them all)."""
    global _original_open
    try:
        import zenoh
    except ImportError:
        return
    if _original_open is not None:
        return
    _original_open = zenoh.open

    def recording_open(*args, **kwargs):
        session = _original_open(*args, **kwargs)
        with _opened_lock:
            _opened.append(session)
        return session

    zenoh.open = recording_open


def open_zenoh_sessions() -> list:
    """Sessions opened during the tests and not closed yet."""
    with _opened_lock:
        return [s for s in _opened if not s.is_closed()]


def pytest_configure(config) -> None:
    _install_session_recorder()


def pytest_unconfigure(config) -> None:
    leftovers = open_zenoh_sessions()
    # Clients before routers, so clients do not wait on a router that is already gone.
    for session in reversed(leftovers):
        try:
            session.close()
        except Exception:
            pass
    if leftovers:
        print(f"\nconftest: closed {len(leftovers)} zenoh session(s) left open by tests", file=sys.stderr)


@pytest.fixture(scope="session")
def router_endpoint():
    """A real Zenoh router on a free loopback port, for the whole test session."""
    from perception_common.transport.router import open_router
    from perception_common.transport.zenoh_config import free_loopback_port

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = open_router(endpoint)
    try:
        yield endpoint
    finally:
        router.close()


@pytest.fixture
def open_session(router_endpoint):
    """Factory of client sessions on ``router_endpoint``; all closed after the test."""
    import zenoh

    from perception_common.transport.zenoh_config import client_config

    sessions = []

    def make(endpoint: str | None = None):
        s = zenoh.open(client_config(endpoint or router_endpoint, connect_timeout_ms=5000))
        sessions.append(s)
        return s

    yield make
    for s in reversed(sessions):
        try:
            s.close()
        except Exception:
            pass


@pytest.fixture
def zenoh_session(open_session):
    """One client session connected to ``router_endpoint``."""
    return open_session()


def _subprocess_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


@pytest.fixture
def router_process():
    """Factory: start `python -m fleet router` on a free loopback port -> (endpoint, Popen).
    Waits until the router prints that it listens; terminated (then killed) after the test."""
    from perception_common.transport.zenoh_config import free_loopback_port

    procs: list[subprocess.Popen] = []

    def start(timeout_s: float = 20.0):
        endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        proc = subprocess.Popen(
            [sys.executable, "-m", "fleet", "router", "--listen", endpoint],
            cwd=ROOT, env=_subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )
        procs.append(proc)
        deadline = time.monotonic() + timeout_s
        line = proc.stdout.readline()  # type: ignore[union-attr]
        while "listening" not in line:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"router did not start: {line!r} rc={proc.poll()}")
            line = proc.stdout.readline()  # type: ignore[union-attr]
        return endpoint, proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
