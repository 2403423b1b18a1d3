"""Long commands that a test module needs the output of, started as soon as collection ends so
that they run beside the tests before it instead of on the critical path (the suite's wall time
on 2 cores; the command itself is unchanged and runs in full every time).

A test module lists them in ``EARLY_COMMANDS = {name: argv_builder}``; ``argv_builder(out_dir)``
-> the argv of a process that writes what it makes under ``out_dir``. conftest queues the
commands of every module that has a selected test; they run one at a time, in that order, so
that together they take one core and leave the other to the tests. The module's fixture calls
``early_result(name)`` -> ``(returncode, stdout, stderr, out_dir)``, which waits for the process
(started at once if it is still queued, or was never queued). Whatever is left is stopped and
removed at the end of the session."""
from __future__ import annotations

import shutil
import subprocess
import tempfile
import threading
from pathlib import Path
from typing import Callable

ArgvBuilder = Callable[[Path], list[str]]

_lock = threading.Lock()
_queued: dict[str, ArgvBuilder] = {}  # in start order
_running: dict[str, tuple[subprocess.Popen, Path]] = {}
_root: Path | None = None
_runner: threading.Thread | None = None
_stopping = threading.Event()


def _launch(name: str, builder: ArgvBuilder) -> None:
    """Start ``name``'s process now (the caller holds ``_lock``)."""
    global _root
    if _root is None:
        _root = Path(tempfile.mkdtemp(prefix="fleet-tests-early-"))
    out_dir = _root / name
    out_dir.mkdir()
    argv = builder(out_dir)
    # output to files, not pipes: nobody reads a queued command's pipes until its test runs
    with open(_root / f"{name}.stdout", "wb") as out, open(_root / f"{name}.stderr", "wb") as err:
        proc = subprocess.Popen(argv, stdout=out, stderr=err)
    _running[name] = (proc, out_dir)


def _run_queue() -> None:
    """Start the queued commands one after the other, each once the one before has exited."""
    while not _stopping.is_set():
        with _lock:
            if not _queued:
                return
            name = next(iter(_queued))
            _launch(name, _queued.pop(name))
            proc = _running[name][0]
        proc.wait()


def start(name: str, builder: ArgvBuilder) -> None:
    """Queue ``name`` (a second call, or a call for one already started, is a no-op)."""
    global _runner
    with _lock:
        if name in _running or name in _queued:
            return
        _queued[name] = builder
        if _runner is None or not _runner.is_alive():
            _runner = threading.Thread(target=_run_queue, name="early-commands", daemon=True)
            _runner.start()


def early_result(name: str, builder: ArgvBuilder, timeout_s: float = 600) -> tuple[int, str, str, Path]:
    """Wait for ``name`` (starting it now if it is queued or was never queued) -> its exit
    status, output and folder."""
    with _lock:
        if name not in _running:
            _queued.pop(name, None)
            _launch(name, builder)
        proc, out_dir = _running[name]
    proc.wait(timeout=timeout_s)
    out, err = (_root / f"{name}.{stream}" for stream in ("stdout", "stderr"))
    return proc.returncode, out.read_text(errors="replace"), err.read_text(errors="replace"), out_dir


def stop_all() -> None:
    global _root
    _stopping.set()
    with _lock:
        _queued.clear()
        procs = [proc for proc, _ in _running.values()]
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    if _runner is not None:
        _runner.join(10)
    _running.clear()
    _stopping.clear()  # a later session (pytester) queues afresh
    if _root is not None:
        shutil.rmtree(_root, ignore_errors=True)
        _root = None
