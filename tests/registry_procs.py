"""Bodies of the processes the registry concurrency tests spawn. Kept light on purpose: a
spawned child imports this module by name, so it imports only the registry (no pytest, no
numpy) and writes its safetensors files by hand."""
from __future__ import annotations

import json
import os
import struct

import adapter_registry.sqlalchemy_store  # noqa: F401
from adapter_registry.opening import open_store

BARRIER_TIMEOUT_S = 60.0


def warm(barrier) -> int:
    """Import the registry once per pool process (the slow part of a spawned child), then wait
    at ``barrier`` for the others: a process held there cannot take a second warm task, so the
    pool has to start all of its processes."""
    barrier.wait(BARRIER_TIMEOUT_S)
    return os.getpid()


def _wait_until(start) -> None:
    """Every task of one test waits at ``start`` (a barrier of all of them), so they really overlap."""
    start.wait(BARRIER_TIMEOUT_S)


def tiny_safetensors(seed: int) -> bytes:
    """A valid safetensors file: one float32 tensor [4] filled with ``seed``."""
    header = {"w": {"dtype": "F32", "shape": [4], "data_offsets": [0, 16]}, "__metadata__": {"seed": str(seed)}}
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)  # the format pads the header to 8 bytes
    return struct.pack("<Q", len(raw)) + raw + struct.pack("<4f", *([float(seed)] * 4))


def register_proc(url: str, artifact_root: str, robot_id: str, count: int, seed0: int,
                  start) -> tuple[int, list[int]]:
    """Open the store (possibly racing other processes through the first migration), create
    the robot (racing too), then register ``count`` versions -> (pid, version numbers got)."""
    _wait_until(start)
    with open_store(url, artifact_root) as s:
        s.ensure_robot(robot_id, "race")
        got = [s.register_version(robot_id, tiny_safetensors(seed0 + i), metrics={"adapted": {"map": 0.5}},
                                  config={"seed": seed0 + i}).version for i in range(count)]
    return os.getpid(), got


def claim_proc(url: str, artifact_root: str, worker_id: str, start) -> tuple[int, str, list[int]]:
    """Claim and complete jobs until none is left -> (pid, worker id, job ids it ran)."""
    _wait_until(start)
    done = []
    with open_store(url, artifact_root) as s:
        while (job := s.jobs.claim(worker_id, lease_seconds=60)) is not None:
            s.jobs.heartbeat(job.id, worker_id, progress=0.5, message="halfway")
            s.jobs.complete(job.id, worker_id, {"worker": worker_id})
            done.append(job.id)
    return os.getpid(), worker_id, done
