"""Long commands that a test module needs the output of, started as soon as collection ends so
that they run beside the tests before it instead of on the critical path (the suite's wall time
on 2 cores; the command itself is unchanged and runs in full every time).

A test module lists them in ``EARLY_COMMANDS = {name: argv_builder}``; ``argv_builder(out_dir)``
-> the argv of a process that writes what it makes under ``out_dir``. conftest queues the
commands of every module that has a selected test marked ``integration`` (the tests that
need them); a test process runs them one at a time, in
that order, so that together they take one core at most. The module's fixture calls
``early_result(name)`` -> ``(returncode, stdout, stderr, out_dir)``, which waits for the process
(started at once if it is still queued, or was never queued).

Under pytest-xdist every worker collects every module, so the workers share one folder (``root``
below): the first worker to claim a command runs it and writes its exit status there; the
others wait for that file. At the end of the session a worker stops what it started, except,
under xdist, a command another worker may still be waiting for: it lets that one finish.
Outside xdist the folder is removed at the end of the session; under xdist it lives in the
run's base temp folder, and the controller removes it once every worker is done (conftest)."""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from perception_common.runtime.child_processes import spawn

ArgvBuilder = Callable[[Path], list[str]]

_lock = threading.Lock()
_queued: dict[str, ArgvBuilder] = {}  # in start order
_running: dict[str, tuple[subprocess.Popen, Path]] = {}  # the commands this process started
_elsewhere: set[str] = set()  # claimed by another xdist worker
_root: Path | None = None
_shared = False  # _root is shared with other xdist workers
_runner: threading.Thread | None = None
_stopping = threading.Event()


def configure(shared_root: Path | None) -> None:
    """Use ``shared_root`` (a folder every xdist worker of this run sees), or a private
    temporary folder when None. conftest calls this before queueing anything."""
    global _root, _shared
    _shared = shared_root is not None
    _root = shared_root
    if _root is not None:
        _root.mkdir(parents=True, exist_ok=True)


def _folder() -> Path:
    global _root
    if _root is None:
        _root = Path(tempfile.mkdtemp(prefix="fleet-tests-early-"))
    return _root


def _launch(name: str, builder: ArgvBuilder) -> None:
    """Start ``name``'s process now, unless another worker has claimed it (the caller holds
    ``_lock``)."""
    root = _folder()
    try:
        os.close(os.open(root / f"{name}.claim", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        _elsewhere.add(name)
        return
    out_dir = root / name
    out_dir.mkdir()
    argv = builder(out_dir)
    # output to files, not pipes: nobody reads a queued command's pipes until its test runs
    with open(root / f"{name}.stdout", "wb") as out, open(root / f"{name}.stderr", "wb") as err:
        proc = spawn(argv, stdout=out, stderr=err)  # goes with this process if the run is killed
    _running[name] = (proc, out_dir)


def _finish(name: str, timeout_s: float | None = None) -> int:
    """Wait for this process's command ``name`` -> its exit status, also written to the shared
    folder for the other workers."""
    proc, _ = _running[name]
    rc = proc.wait(timeout=timeout_s)
    status = _folder() / f"{name}.rc"
    if not status.exists():
        # per thread too: the queue's thread and stop_all may finish the same command at once
        tmp = status.with_name(f"{name}.rc.tmp{os.getpid()}.{threading.get_ident()}")
        tmp.write_text(str(rc))
        os.replace(tmp, status)
    return rc


def _run_queue() -> None:
    """Start the queued commands one after the other, each once the one before has exited."""
    while not _stopping.is_set():
        with _lock:
            if not _queued:
                return
            name = next(iter(_queued))
            _launch(name, _queued.pop(name))
            mine = name in _running
        if mine:
            _finish(name)


def start(name: str, builder: ArgvBuilder) -> None:
    """Queue ``name`` (a second call, or a call for one already started, is a no-op)."""
    global _runner
    with _lock:
        if name in _running or name in _queued or name in _elsewhere:
            return
        _queued[name] = builder
        if _runner is None or not _runner.is_alive():
            _runner = threading.Thread(target=_run_queue, name="early-commands", daemon=True)
            _runner.start()


def early_result(name: str, builder: ArgvBuilder, timeout_s: float = 600) -> tuple[int, str, str, Path]:
    """Wait for ``name`` (starting it now if it is queued or was never queued) -> its exit
    status, output and folder."""
    with _lock:
        if name not in _running and name not in _elsewhere:
            _queued.pop(name, None)
            _launch(name, builder)
        mine = name in _running
    root = _folder()
    if mine:
        rc = _finish(name, timeout_s)
    else:  # another worker runs it: its exit status file says when it is done
        status, deadline = root / f"{name}.rc", time.monotonic() + timeout_s
        while not status.exists():
            if time.monotonic() > deadline:
                raise TimeoutError(f"early command {name} not done within {timeout_s:.0f} s")
            time.sleep(0.05)
        rc = int(status.read_text())
    out, err = (root / f"{name}.{stream}" for stream in ("stdout", "stderr"))
    return rc, out.read_text(errors="replace"), err.read_text(errors="replace"), root / name


def stop_all(let_others_finish: bool = False) -> None:
    """Stop the queue and the commands this process started; with ``let_others_finish`` (an
    xdist worker whose session was not cut short) wait for those instead, since another worker
    may still need them."""
    global _root
    _stopping.set()
    with _lock:
        _queued.clear()
        names = list(_running)
    for name in names:
        proc = _running[name][0]
        if proc.poll() is None and not (let_others_finish and _shared):
            proc.kill()
        _finish(name, 600)
    if _runner is not None:
        _runner.join(10)
    _running.clear()
    _elsewhere.clear()
    _stopping.clear()  # a later session (pytester) queues afresh
    if _root is not None and not _shared:
        shutil.rmtree(_root, ignore_errors=True)
    _root = None
