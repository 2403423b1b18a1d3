"""Shared helpers of the Zenoh benchmarks: a router and TaskNet responders in subprocesses
(separate processes, as deployed, started by the fleet's one launcher
``fleet.services.supervisor.Supervisor``), the weights to use, a test frame."""
from __future__ import annotations

import atexit
import sys
import tempfile
from pathlib import Path

import numpy as np

from fleet.services.supervisor import Child, Supervisor

ROOT = Path(__file__).resolve().parents[1]
TRAINED = ROOT / "weights" / "tasknet_general.safetensors"
_supervisor: Supervisor | None = None


def weights_spec() -> tuple[str, str]:
    """(weights argument, human description): the trained TaskNet if present, else random init."""
    if TRAINED.is_file():
        return str(TRAINED), f"trained weights {TRAINED.relative_to(ROOT)}"
    return "random:0", "RANDOM-INIT TaskNet (no trained weights yet; same architecture and cost)"


def supervisor() -> Supervisor:
    """The benchmark's one supervisor (logs in a temporary folder); everything it started is
    stopped at exit at the latest. Children keep torch's own thread setting."""
    global _supervisor
    if _supervisor is None:
        _supervisor = Supervisor(tempfile.mkdtemp(prefix="bench-procs-"), child_threads=None)
        atexit.register(_supervisor.stop_all)
    return _supervisor


def start_router(endpoint: str, *flags: str) -> Child:
    """`fleet router --listen endpoint FLAGS` (e.g. ``--credentials ROOT``), once it listens."""
    sup = supervisor()
    child = sup.start("router", ["router", "--listen", endpoint, *flags])
    sup.wait_for_line(child, "listening", 30)
    return child


def start_responder(endpoint: str, responder_id: str, weights: str, *flags: str) -> Child:
    sup = supervisor()
    child = sup.start(f"responder-{responder_id}", ["--router", endpoint, "--responder-id", responder_id, "--weights", weights, *flags],
                      module="cloud_tasknet")
    sup.wait_for_line(child, "serving", 120)
    return child


ECHO_SCRIPT = r"""
import signal, sys, threading, zenoh
from perception_common.transport.zenoh_config import open_client
endpoint, key, size = sys.argv[1], sys.argv[2], int(sys.argv[3])
reply = bytes(size)
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
with open_client(endpoint) as s:
    def on_query(q):
        q.reply(key, reply)
        q.drop()
    qa = s.declare_queryable(key, zenoh.handlers.Callback(on_query), complete=True)
    print("serving", flush=True)
    stop.wait()
    qa.undeclare()
"""


def start_echo(endpoint: str, key: str, reply_bytes: int) -> Child:
    """A bare Zenoh queryable answering ``reply_bytes`` zero bytes: the floor of a query."""
    sup = supervisor()
    child = sup.start_command("echo", [sys.executable, "-c", ECHO_SCRIPT, endpoint, key, str(reply_bytes)])
    sup.wait_for_line(child, "serving", 30)
    return child


def stop(child: Child) -> str:
    """SIGTERM, wait, return the child's output (the responder prints its stats on exit)."""
    sup = supervisor()
    sup.stop(child, timeout_s=20)
    return sup.output(child)


def bench_frame(seed: int = 0) -> np.ndarray:
    """A 320x240 BGR frame: the simulated door world if fleet.sim renders one, else a drawing."""
    # lazy: loads OpenCV and fleet.sim, which only the benchmarks that send a frame need
    import cv2

    try:  # lazy: as OpenCV above
        from fleet.sim.environment import list_environments, load_environment
        from fleet.sim.render import render_frame

        names = list_environments()
        return render_frame(load_environment("house1" if "house1" in names else names[0]), seed).image
    except ImportError:
        pass
    rng = np.random.default_rng(seed)
    img = np.full((240, 320, 3), rng.integers(60, 200, 3), np.uint8)
    cv2.rectangle(img, (120, 40), (190, 235), (40, 60, 90), -1)
    cv2.circle(img, (180, 140), 4, (200, 200, 200), -1)
    noise = rng.normal(0, 6, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if values else float("nan")
