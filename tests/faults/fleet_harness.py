"""A real fleet on loopback for the fault-injection tests: every component a `python -m fleet`
(or `cloud_tasknet`) process started by the project's supervisor (fleet/services/supervisor.py),
sharing one SQLite registry, so a test can SIGKILL any of them and watch the others recover.

Every wait here is bounded (``until`` polls a condition up to a timeout), and every Zenoh
config comes from perception_common.transport.zenoh_config (loopback, no scouting).
"""
from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh
from conditions import wait_for

from adapter_registry.opening import open_store
from fleet.services.supervisor import ROOT, Child, Supervisor
from fleet.sim.dataset import render_samples
from perception_common.transport.zenoh_config import client_config, free_loopback_port
from robot_agent.onboarding import OnboardingClient

TASKNET_WEIGHTS = ROOT / "weights" / "tasknet_general.safetensors"
R2SNET_WEIGHTS = ROOT / "weights" / "r2snet_pretrained.safetensors"
# A small, fast adaptation: these tests are about faults, not about the adapter's quality.
FAST_ADAPTATION = {"epochs": 1, "flip": False, "threads": 1, "proposal_batch": 4}
ENVIRONMENT = "e1_dark_corridor"


def until(cond: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """``cond``'s first truthy value within ``timeout_s``; AssertionError naming ``what`` after it."""
    value = wait_for(cond, timeout_s, poll_s=0.1)
    if not value:
        raise AssertionError(f"timed out after {timeout_s:.0f}s waiting for {what}")
    return value


class Fleet:
    def __init__(self, out: Path, min_samples: int = 8):
        self.out = Path(out)
        self.router = f"tcp/127.0.0.1:{free_loopback_port()}"
        self.registry_url = f"sqlite:///{self.out / 'registry.db'}"
        self.artifact_root = str(self.out / "artifacts")
        self.upload_root = self.out / "uploads"
        self.min_samples = min_samples
        self.sup = Supervisor(self.out / "logs", env={**os.environ, "R2SNET_PRETRAINED": str(R2SNET_WEIGHTS)})
        self._store = None
        self._sessions: list = []

    # -- components ---------------------------------------------------------------------------
    def _start(self, name: str, args: list[str], ready: str, timeout_s: float = 120.0, module: str = "fleet",
               env: dict | None = None) -> Child:
        child = self.sup.start(name, args, env=env, module=module)
        self.sup.wait_for_line(child, ready, timeout_s)
        return child

    def start_router(self, name: str = "router") -> Child:
        return self._start(name, ["router", "--listen", self.router], "listening", 30)

    def start_responder(self, name: str = "tasknet", workers: int = 1) -> Child:
        return self._start(name, ["--router", self.router, "--weights", str(TASKNET_WEIGHTS), "--responder-id", name,
                                  "--workers", str(workers), "--torch-threads", "1"], "serving", module="cloud_tasknet")

    def start_orchestrator(self, name: str = "orchestrator") -> Child:
        return self._start(name, ["orchestrator", "--router", self.router, "--registry-url", self.registry_url,
                                  "--artifact-root", self.artifact_root, "--upload-root", str(self.upload_root),
                                  "--min-samples", str(self.min_samples), "--status-poll-s", "0.5",
                                  "--adaptation", json.dumps(FAST_ADAPTATION)], "orchestrator ready")

    def start_worker(self, name: str, pause_at: str | None = None, lease_s: float = 4.0, *flags: str) -> Child:
        env = {"FLEET_FAULT_PAUSE": pause_at} if pause_at else {"FLEET_FAULT_PAUSE": ""}
        return self._start(name, ["worker", "--router", self.router, "--registry-url", self.registry_url,
                                  "--artifact-root", self.artifact_root, "--worker-id", name, "--lease-seconds",
                                  str(lease_s), "--heartbeat-s", "1", "--poll-s", "0.3", "--torch-threads", "1", *flags],
                           "ready", env=env)

    def start_agent(self, name: str, robot: str | None = None, fps: float = 4.0, ready: str = "running on") -> Child:
        """`fleet agent --robot ROBOT` (default: NAME) on a simulated camera, until stopped."""
        child = self.sup.start(name, ["agent", "--robot", robot or name, "--router", self.router, "--source", "sim",
                                      "--environment", ENVIRONMENT, "--fps", str(fps), "--k", "30",
                                      "--cache-dir", str(self.out / "agents"), "--tasknet-timeout-s", "3"])
        if ready:
            self.sup.wait_for_line(child, ready, 120)
        return child

    @staticmethod
    def kill(child: Child) -> None:
        """SIGKILL: no clean-up runs in the process."""
        child.proc.kill()
        child.proc.wait(10)

    def log(self, child: Child) -> str:
        return child.log.read_text(errors="replace")

    # -- clients ------------------------------------------------------------------------------
    def session(self) -> Any:
        s = zenoh.open(client_config(self.router, connect_timeout_ms=10_000))
        self._sessions.append(s)
        return s

    @property
    def store(self) -> Any:
        if self._store is None:
            self._store = open_store(self.registry_url, self.artifact_root)
        return self._store

    def samples(self, n: int = 12, seed: int = 0) -> list:
        return render_samples(ENVIRONMENT, n, seed)

    def onboard(self, session: Any, robot: str, samples: list | None = None, **kw: Any) -> Any:
        return OnboardingClient(session, robot, timeout_s=10.0).upload_samples(
            samples if samples is not None else self.samples(), ENVIRONMENT, **kw)

    def jobs(self, robot: str) -> list:
        try:
            return self.store.jobs.list(robot_id=robot).items
        except LookupError:
            return []

    def wait_job_done(self, robot: str, timeout_s: float = 240.0) -> Any:
        def done():
            jobs = self.jobs(robot)
            return jobs and jobs[0].state in ("succeeded", "failed", "cancelled") and jobs[0]

        return until(done, timeout_s, f"{robot}'s job to end")

    def versions(self, robot: str) -> list:
        try:
            return self.store.list_versions(robot, page_size=100).items
        except LookupError:
            return []

    def presence(self, session: Any, key: str) -> bool:
        return bool(list(session.liveliness().get(key, timeout=2)))

    def close(self) -> None:
        for s in reversed(self._sessions):
            try:
                s.close()
            except Exception:
                pass
        self.sup.stop_all()
        if self._store is not None:
            self._store.close()
