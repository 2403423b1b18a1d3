"""Long commands that a test module needs the output of, started as soon as collection ends so
that they run beside the tests before it instead of on the critical path (the suite's wall time
on 2 cores; the command itself is unchanged and runs in full every time).

A test module lists them in ``EARLY_COMMANDS = {name: argv_builder}``; ``argv_builder(out_dir)``
-> the argv of a process that writes what it makes under ``out_dir``. conftest starts the
commands of every module that has a selected test; the module's fixture calls
``early_result(name)`` -> ``(returncode, stdout, stderr, out_dir)``, which waits for the process
(started on demand if collection did not start it). Whatever is left is stopped and removed at the
end of the session."""
from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Callable

ArgvBuilder = Callable[[Path], list[str]]

_builders: dict[str, ArgvBuilder] = {}
_running: dict[str, tuple[subprocess.Popen, Path]] = {}
_root: Path | None = None


def start(name: str, builder: ArgvBuilder) -> None:
    """Start ``name`` once (a second call is a no-op)."""
    global _root
    _builders.setdefault(name, builder)
    if name in _running:
        return
    if _root is None:
        _root = Path(tempfile.mkdtemp(prefix="fleet-tests-early-"))
    out_dir = _root / name
    out_dir.mkdir()
    proc = subprocess.Popen(builder(out_dir), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _running[name] = (proc, out_dir)


def early_result(name: str, builder: ArgvBuilder, timeout_s: float = 600) -> tuple[int, str, str, Path]:
    """Wait for ``name`` (starting it now if it was not started) -> its exit status, output and folder."""
    start(name, builder)
    proc, out_dir = _running[name]
    out, err = proc.communicate(timeout=timeout_s)
    return proc.returncode, out, err, out_dir


def stop_all() -> None:
    global _root
    for proc, _ in _running.values():
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    _running.clear()
    if _root is not None:
        shutil.rmtree(_root, ignore_errors=True)
        _root = None
