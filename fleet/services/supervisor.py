"""Start and stop the fleet's processes (`python -m fleet ...`) for the demo, tests and
benchmarks.

Every child is started with ``perception_common.runtime.child_processes.spawn`` (fork + exec,
never a bare fork after ``zenoh.open``: docs/zenoh.md#no-fork-after-open; the child is SIGKILLed
when the process that started it dies, even by SIGKILL) into one process group of its own, its
output in a log file. ``stop_all`` sends SIGTERM to the whole group (each fleet process closes
its Zenoh session and exits), waits, then SIGKILLs whatever is left. Use it as a context manager
so the processes are stopped on error and on Ctrl-C too.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from perception_common.runtime.child_processes import spawn

__all__ = ["ROOT", "Child", "Supervisor"]

ROOT = Path(__file__).resolve().parents[2]


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path

    def tail(self, n: int = 20) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


class Supervisor:
    """``child_threads``: OMP_NUM_THREADS of every child unless the environment sets it (the
    fleet shares a small machine); None leaves it to each child."""

    def __init__(self, log_dir: str | Path, env: dict | None = None, child_threads: int | None = 1):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children: list[Child] = []
        self.pgid: int | None = None
        self.env = dict(os.environ if env is None else env)
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        if child_threads is not None:
            self.env.setdefault("OMP_NUM_THREADS", str(child_threads))

    def start(self, name: str, args: list[str], env: dict | None = None, module: str = "fleet",
              prefix: list[str] | None = None) -> Child:
        """Start ``python -m MODULE ARGS`` as ``name`` (log: log_dir/name.log). ``prefix``: a
        command that execs the rest, e.g. ``["ip", "netns", "exec", NS]`` (tests/netns/)."""
        return self.start_command(name, [*(prefix or []), sys.executable, "-m", module, *args], env)

    def start_command(self, name: str, argv: list[str], env: dict | None = None) -> Child:
        """Start ``argv`` as ``name`` in the supervisor's process group (log: log_dir/name.log)."""
        log = self.log_dir / f"{name}.log"
        group = self._live_group()
        f = open(log, "w")
        try:
            proc = spawn(
                argv, cwd=ROOT, env={**self.env, **(env or {})},
                stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, process_group=group)
        finally:
            f.close()
        if group == 0:
            self.pgid = proc.pid
        child = Child(name, proc, log)
        self.children.append(child)
        return child

    def _live_group(self) -> int:
        """The group to start the next child in: the supervisor's, or 0 (a new one) when none
        was made yet or every process in it has exited (a group cannot be joined then)."""
        if self.pgid is not None:
            try:
                os.killpg(self.pgid, 0)
                return self.pgid
            except (ProcessLookupError, PermissionError):
                pass
        return 0

    def wait_for_line(self, child: Child, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in child.log.read_text(errors="replace"):
                return
            if child.proc.poll() is not None:
                raise RuntimeError(f"{child.name} exited with {child.proc.returncode}:\n{child.tail()}")
            time.sleep(0.1)
        raise TimeoutError(f"{child.name} did not print {text!r} within {timeout_s:.0f}s:\n{child.tail()}")

    def output(self, child: Child) -> str:
        """Everything the child has printed so far."""
        try:
            return child.log.read_text(errors="replace")
        except OSError:
            return ""

    def dead(self, names: set[str] | None = None) -> list[Child]:
        return [c for c in self.children if (names is None or c.name in names) and c.proc.poll() is not None]

    def stop(self, child: Child, timeout_s: float = 15.0) -> int | None:
        if child.proc.poll() is None:
            child.proc.send_signal(signal.SIGTERM)
            try:
                child.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait(5)
        return child.proc.returncode

    def stop_all(self, timeout_s: float = 15.0) -> None:
        """SIGTERM clients first, the router (the first child) last; then SIGKILL the group."""
        for c in reversed(self.children[1:]):
            if c.proc.poll() is None:
                try:
                    c.proc.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + timeout_s
        for c in self.children[1:]:
            try:
                c.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        if self.children:
            self.stop(self.children[0], 5.0)
        if self.pgid is not None:
            try:
                os.killpg(self.pgid, signal.SIGKILL)  # anything left in the group (or its children)
            except (ProcessLookupError, PermissionError):
                pass
        for c in self.children:
            try:
                c.proc.wait(5)
            except subprocess.TimeoutExpired:
                pass

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()
