"""Child processes that die with the process that started them.

A run that is killed (a CI timeout's SIGTERM or SIGKILL, a SIGKILLed pytest or xdist worker)
runs no teardown, so whatever it started (a router, a TaskNet responder, an agent) would keep
running, reparented to init. Every process the project starts goes through ``spawn`` / ``run``
here, or, for multiprocessing workers, calls ``die_with_parent`` first: on Linux the kernel then
sends the child SIGKILL when its parent goes (``prctl(PR_SET_PDEATHSIG)``). Elsewhere the
children are plain ones (the callers' own teardown still stops them).

How the setting is made: the child runs a few lines of Python (``-I -S``: no site, no
environment) that call prctl, check that the parent is still the one that started it (it may
have died between the fork and the prctl, and then no signal comes), and exec the real command,
same pid. The setting survives exec; nothing runs between fork and exec in the parent's image,
so Popen keeps its fork + exec (docs/zenoh.md#no-fork-after-open); a ``preexec_fn`` would run
Python in a forked copy of a process with Zenoh and torch threads.

Which parent: the kernel sends the signal when the *thread* that forked the child exits, not the
process. So every child is forked by one thread of this module, started on first use and never
ended (a daemon: it goes only with the process), whatever thread calls ``spawn``. A short-lived
thread that starts a child (tests/early_commands.py's queue runner, a worker's job thread) does
not take the child with it.

A child's own children are not covered unless the child started them through this module too
(the project's processes do; ``pip wheel``'s build backends do not, and they end on their own).
"""
from __future__ import annotations

import concurrent.futures
import ctypes
import os
import queue
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["PR_SET_PDEATHSIG", "PR_GET_PDEATHSIG", "SUPPORTED", "die_with_parent", "parent_death_signal",
           "spawn", "run"]

PR_SET_PDEATHSIG = 1
PR_GET_PDEATHSIG = 2
SUPPORTED = sys.platform.startswith("linux")

# argv of the prelude: [PARENT_PID, COMMAND...]. Exit 127 when the command cannot be executed (a
# shell's code), and SIGKILL itself when the parent is already gone (as if the signal had come).
_PRELUDE = (
    "import ctypes, os, signal, sys\n"
    f"if ctypes.CDLL(None, use_errno=True).prctl({PR_SET_PDEATHSIG}, signal.SIGKILL, 0, 0, 0) != 0:\n"
    "    sys.exit('prctl(PR_SET_PDEATHSIG) failed: ' + os.strerror(ctypes.get_errno()))\n"
    "if os.getppid() != int(sys.argv[1]):\n"
    "    os.kill(os.getpid(), signal.SIGKILL)\n"
    "try:\n"
    "    os.execvp(sys.argv[2], sys.argv[2:])\n"
    "except OSError as e:\n"
    "    sys.stderr.write(f'cannot execute {sys.argv[2]}: {e}\\n')\n"
    "    os._exit(127)\n"
)


def die_with_parent(parent_pid: int) -> None:
    """In a child process (a multiprocessing initializer): SIGKILL this process when its parent
    goes; exits at once if ``parent_pid`` is no longer its parent. No-op off Linux."""
    if not SUPPORTED:
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGKILL)


def parent_death_signal() -> int:
    """The signal this process gets when its parent goes (0: none)."""
    if not SUPPORTED:
        return 0
    value = ctypes.c_int(0)
    if ctypes.CDLL(None, use_errno=True).prctl(PR_GET_PDEATHSIG, ctypes.byref(value), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_GET_PDEATHSIG) failed")
    return value.value


class _ForkingThread:
    """The one thread that forks every child (see the module docstring), fed through a queue."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None

    def call(self, fn: Callable[[], Any]) -> Any:
        if threading.current_thread() is self._thread:
            return fn()
        with self._lock:
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._serve, name="child-processes", daemon=True)
                self._thread.start()
        future: concurrent.futures.Future = concurrent.futures.Future()
        self._requests.put((fn, future))
        return future.result()

    def _serve(self) -> None:
        while True:
            fn, future = self._requests.get()
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(fn())
                except BaseException as e:  # handed to the caller, which re-raises it
                    future.set_exception(e)

    def forget(self) -> None:
        """In a forked child: the parent's thread does not exist here."""
        self._lock = threading.Lock()
        self._requests = queue.SimpleQueue()
        self._thread = None


_forker = _ForkingThread()
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forker.forget)


def spawn(argv: Sequence[str | os.PathLike], **popen_kwargs: Any) -> subprocess.Popen:
    """``subprocess.Popen(argv, **popen_kwargs)`` whose process is SIGKILLed when this process
    goes. ``argv`` is a list (no shell); a command that cannot be executed exits with 127.
    ``popen.args`` is ``argv``, the command the caller asked for."""
    if popen_kwargs.get("shell") or "executable" in popen_kwargs or "preexec_fn" in popen_kwargs:
        raise TypeError("spawn takes an argv list: no shell, executable or preexec_fn")
    argv = [os.fspath(a) for a in argv]
    if not SUPPORTED:
        return _forker.call(lambda: subprocess.Popen(argv, **popen_kwargs))
    wrapped = [sys.executable, "-I", "-S", "-c", _PRELUDE, str(os.getpid()), *argv]
    proc = _forker.call(lambda: subprocess.Popen(wrapped, **popen_kwargs))
    proc.args = argv
    return proc


def run(argv: Sequence[str | os.PathLike], *, input: Any = None, timeout: float | None = None, check: bool = False,
        capture_output: bool = False, **popen_kwargs: Any) -> subprocess.CompletedProcess:
    """``subprocess.run`` through ``spawn``: the same arguments, result and exceptions (on a
    timeout the child is killed and ``subprocess.TimeoutExpired`` raised)."""
    if input is not None:
        if "stdin" in popen_kwargs:
            raise ValueError("stdin and input arguments may not both be used")
        popen_kwargs["stdin"] = subprocess.PIPE
    if capture_output:
        if "stdout" in popen_kwargs or "stderr" in popen_kwargs:
            raise ValueError("stdout and stderr arguments may not be used with capture_output")
        popen_kwargs["stdout"] = popen_kwargs["stderr"] = subprocess.PIPE
    with spawn(argv, **popen_kwargs) as proc:
        try:
            stdout, stderr = proc.communicate(input, timeout=timeout)
        except subprocess.TimeoutExpired as e:
            proc.kill()
            e.stdout, e.stderr = proc.communicate()
            raise
        except BaseException:
            proc.kill()
            raise
        returncode = proc.wait()  # communicate() returned: it has exited
    if check and returncode:
        raise subprocess.CalledProcessError(returncode, proc.args, output=stdout, stderr=stderr)
    return subprocess.CompletedProcess(proc.args, returncode, stdout, stderr)
