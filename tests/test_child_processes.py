"""A killed run leaves no process behind (perception_common/runtime/child_processes.py): a real
`fleet router` started by the supervisor goes when the process that started it is SIGKILLed;
a child outlives the short-lived thread that asked for it; ``run`` behaves as subprocess.run."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest
from conditions import wait_for

from perception_common.runtime import child_processes
from perception_common.runtime.child_processes import run, spawn
from perception_common.transport.zenoh_config import free_loopback_port

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not child_processes.SUPPORTED, reason="parent-death signal is Linux only")


def _start_time(pid: int) -> str | None:
    """The process's start time (field 22 of /proc/PID/stat), None when it is gone or a zombie
    (an orphan waits there for init to reap it); a reused pid has another start time."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) "
    return None if fields[0] in ("Z", "X") else fields[19]


PARENT = textwrap.dedent("""
    import sys
    from fleet.services.supervisor import Supervisor
    sup = Supervisor(sys.argv[1])
    router = sup.start("router", ["router", "--listen", sys.argv[2]])
    sup.wait_for_line(router, "listening", 60)
    print(router.proc.pid, flush=True)
    sys.stdin.read()  # until the test closes stdin (it SIGKILLs this process first)
""")


def test_router_goes_when_the_process_that_started_it_is_killed(tmp_path):
    parent = spawn([sys.executable, "-c", PARENT, str(tmp_path / "logs"), f"tcp/127.0.0.1:{free_loopback_port()}"],
                   cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    router_pid, started = None, None
    try:
        line = parent.stdout.readline()  # bounded: the parent prints the pid or exits within 60 s
        assert line.strip().isdigit(), f"parent printed {line!r}; router log: {list((tmp_path / 'logs').glob('*'))}"
        router_pid = int(line)
        started = _start_time(router_pid)
        assert started is not None
        parent.kill()
        parent.wait(30)
        assert wait_for(lambda: _start_time(router_pid) != started, timeout_s=30, poll_s=0.05), \
            f"router {router_pid} still running after its parent was SIGKILLed"
    finally:
        parent.kill()
        parent.communicate(timeout=30)
        if router_pid is not None and started is not None and _start_time(router_pid) == started:
            os.kill(router_pid, signal.SIGKILL)  # the failing case: leave nothing behind either


def test_the_child_gets_sigkill_as_its_parent_death_signal():
    code = "from perception_common.runtime.child_processes import parent_death_signal; print(parent_death_signal())"
    res = run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert int(res.stdout) == signal.SIGKILL
    assert res.args == [sys.executable, "-c", code]  # the command asked for, not the prelude


def test_a_child_outlives_the_thread_that_started_it():
    """The signal follows the thread that forked: a thread that starts a child and ends must not
    take the child with it."""
    started: list[subprocess.Popen] = []
    thread_id: list[int] = []

    def start() -> None:
        thread_id.append(threading.get_native_id())
        started.append(spawn([sys.executable, "-c", "print(input() + ' alive')"],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True))

    t = threading.Thread(target=start)
    t.start()
    t.join()
    # the kernel sends the parent-death signal as the thread exits: wait until it has
    assert wait_for(lambda: not Path(f"/proc/self/task/{thread_id[0]}").exists(), timeout_s=10)
    out, _ = started[0].communicate("still", timeout=60)
    assert (out.strip(), started[0].returncode) == ("still alive", 0)


def test_run_is_subprocess_run():
    res = run([sys.executable, "-c", "import sys; print(sys.stdin.read().upper()); sys.exit(3)"],
              input="door", capture_output=True, text=True, timeout=60)
    assert (res.returncode, res.stdout.strip()) == (3, "DOOR")
    with pytest.raises(subprocess.CalledProcessError):
        run([sys.executable, "-c", "raise SystemExit(2)"], check=True, timeout=60)
    with pytest.raises(subprocess.TimeoutExpired):
        run([sys.executable, "-c", "import time; time.sleep(60)"], timeout=0.5)
    missing = run(["no-such-command-here"], capture_output=True, text=True, timeout=60)
    assert missing.returncode == 127 and "no-such-command-here" in missing.stderr


def test_a_multiprocessing_child_whose_parent_is_already_gone_exits():
    """``die_with_parent`` in a child whose parent changed since it was asked for (the parent died
    before the prctl, so no signal would come) ends the child."""
    code = "from perception_common.runtime.child_processes import die_with_parent; die_with_parent(1); print('ran on')"
    res = run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == -signal.SIGKILL and "ran on" not in res.stdout


def test_an_xdist_worker_dies_with_its_controller(request):
    """conftest asks for it in every xdist worker (the controller's death takes the worker, and
    the worker's the processes it started)."""
    if not hasattr(request.config, "workerinput"):
        pytest.skip("not an xdist worker")
    assert child_processes.parent_death_signal() == signal.SIGKILL
