"""Shared helpers of the Zenoh benchmarks: a router and TaskNet responders in subprocesses
(separate processes, as deployed), the weights to use, a test frame."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TRAINED = ROOT / "weights" / "tasknet_general.safetensors"


def weights_spec() -> tuple[str, str]:
    """(weights argument, human description): the trained TaskNet if present, else random init."""
    if TRAINED.is_file():
        return str(TRAINED), f"trained weights {TRAINED.relative_to(ROOT)}"
    return "random:0", "RANDOM-INIT TaskNet (no trained weights yet; same architecture and cost)"


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _wait_line(proc: subprocess.Popen, needle: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()  # type: ignore[union-attr]
        if needle in line:
            return
        if not line and proc.poll() is not None:
            break
    raise RuntimeError(f"subprocess {proc.args} did not print {needle!r} (rc={proc.poll()})")


def start_router(endpoint: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "fleet", "router", "--listen", endpoint], cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    _wait_line(proc, "listening", 30)
    return proc


def start_responder(endpoint: str, responder_id: str, weights: str, *flags: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "cloud_tasknet", "--router", endpoint, "--responder-id", responder_id, "--weights", weights, *flags]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    _wait_line(proc, "serving", 120)
    return proc


ECHO_SCRIPT = r"""
import signal, sys, threading, zenoh
from perception_common.transport.zenoh_config import client_config
endpoint, key, size = sys.argv[1], sys.argv[2], int(sys.argv[3])
reply = bytes(size)
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
# Loopback rule: the config comes from perception_common.transport.zenoh_config (multicast scouting and gossip off, explicit tcp/127.0.0.1 endpoints).
with zenoh.open(client_config(endpoint)) as s:
    def on_query(q):
        q.reply(key, reply)
        q.drop()
    qa = s.declare_queryable(key, zenoh.handlers.Callback(on_query), complete=True)
    print("serving", flush=True)
    stop.wait()
    qa.undeclare()
"""


def start_echo(endpoint: str, key: str, reply_bytes: int) -> subprocess.Popen:
    """A bare Zenoh queryable answering ``reply_bytes`` zero bytes: the floor of a query."""
    proc = subprocess.Popen([sys.executable, "-c", ECHO_SCRIPT, endpoint, key, str(reply_bytes)], cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    _wait_line(proc, "serving", 30)
    return proc


def stop(proc: subprocess.Popen) -> str:
    """SIGTERM, wait, return the remaining output (the responder prints its stats on exit)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            out, _ = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        return out or ""
    return proc.stdout.read() if proc.stdout else ""  # type: ignore[union-attr]


def bench_frame(seed: int = 0) -> np.ndarray:
    """A 320x240 BGR frame: the simulated door world if fleet.sim renders one, else a drawing."""
    import cv2

    try:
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
