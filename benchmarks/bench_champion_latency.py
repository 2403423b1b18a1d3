"""Announcement to running: how long after a champion moves does the robot refine with it
(target: a new champion within 2 s of its announcement on a local link; a rollback within 5 s of
`fleet registry rollback`).

Set-up, on one host over loopback: a Zenoh router, a real orchestrator on a SQLite registry and
a real ``Agent`` (onnxruntime path, 1 thread) on a camera that repeats one frame at ``--fps``,
with a TaskNet that replays recorded proposals (the TaskNet is the cloud's, not what is
measured). Two versions of the pre-trained R2SNet as r2snet adapters, each with the ONNX the
worker exports and stores beside it (``fleet.services.onnx_artifact.export_onnx``; its time is
what each robot spent exporting on its own before the export moved to the worker).

Each round: a promotion as a worker makes it (alias moved, ``ChampionAnnouncement`` put) and
a rollback as `fleet registry rollback` makes it (alias moved in the database only; the
orchestrator's alias poll announces it). From the second round on both versions are still
loaded on the robot (robot_agent/adapter_updater.py swaps them without a fetch), so the
promotions to versions it never ran come after (``--new-versions``: new adapter bytes, v2's
ONNX): each a whole fetch, check and load. Measured: from the announcement (or the rollback's
commit) to the first published frame refined by the new champion (``Detections.adapter_version``).

    .venv/bin/python benchmarks/bench_champion_latency.py [--rounds 5] [--new-versions 4] [--fps 10]
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from adapter_registry.opening import open_store
from cloud_tasknet.inference import ProposalModel
from fleet.services.onnx_artifact import export_onnx
from fleet.services.orchestrator import Orchestrator, OrchestratorConfig
from fleet.sim.environment import load_environment
from perception_common.transport import keys, wire
from perception_common.transport.router import open_router
from perception_common.transport.zenoh_config import free_loopback_port, open_client
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig
from robot_agent.sources import Frame, FrameSource

ROOT = Path(__file__).resolve().parents[1]
PRETRAINED = ROOT / "weights" / "r2snet_pretrained.safetensors"
TASKNET = ROOT / "weights" / "tasknet_general.safetensors"
ROBOT = "bench-champion"


def _adapter(tag: str) -> bytes:
    from safetensors.numpy import load, save

    return save(load(PRETRAINED.read_bytes()), metadata={"tag": tag})


class _Replay:
    def __init__(self, proposals: np.ndarray):
        self.proposals = proposals

    def propose(self, image, k, deadline_s=None):
        return self.proposals[:k], None

    def close(self):
        pass


class _Camera(FrameSource):
    def __init__(self, image: np.ndarray, fps: float, stop: threading.Event):
        self.image, self.period, self.stop = image, 1.0 / fps, stop

    def __iter__(self):
        i = 0
        while not self.stop.is_set():
            yield Frame(i, self.image, "bench", None, time.time())
            i += 1
            time.sleep(self.period)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=5, help="promotions and rollbacks measured (each)")
    p.add_argument("--fps", type=float, default=10.0, help="the camera's frame rate (a frame boundary is where a swap happens)")
    p.add_argument("--new-versions", type=int, default=4,
                   help="then promotions to this many versions the robot never ran (sharing v2's ONNX): a fetch and load each")
    p.add_argument("--k", type=int, default=30)
    args = p.parse_args()
    import torch

    from fleet.sim.render import render_frame

    torch.set_num_threads(1)
    sample = render_frame(load_environment("house1"), 100_000)
    proposals = ProposalModel.from_weights(str(TASKNET)).propose_topk([sample.image], args.k)[0]
    router_ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = open_router(router_ep)
    stop = threading.Event()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        url = f"sqlite:///{work / 'registry.db'}"
        store = open_store(url, str(work / "artifacts"))
        store.ensure_robot(ROBOT)
        versions, export_s = [], []
        for tag in ("one", "two"):
            data = _adapter(tag)
            onnx = export_onnx(data, "r2snet", store.artifacts)
            if onnx is None:
                print("the ONNX export failed (see the log)")
                return 1
            export_s.append(onnx["seconds"])
            versions.append(store.register_version(ROBOT, data, metrics={}, config={"kind": "r2snet", "onnx": onnx}))
        v1, v2 = versions
        store.set_alias(ROBOT, "champion", v1.version)
        cfg = OrchestratorConfig(router=router_ep, registry_url=url, artifact_root=str(work / "artifacts"),
                                 upload_root=str(work / "uploads"), alias_poll_s=0.5)
        seen: list[tuple[float, int]] = []  # (received, adapter version) of each refined frame
        lock = threading.Lock()

        def on_detections(s) -> None:
            d = wire.decode(s.payload.to_bytes(), wire.Detections)
            if d.mode == "adapted":
                with lock:
                    seen.append((time.monotonic(), d.adapter_version))

        def running(version: int, since: float = 0.0, timeout_s: float = 60.0) -> float:
            """Seconds from ``since`` to the first frame refined by ``version`` after it."""
            t_end = time.monotonic() + timeout_s
            while time.monotonic() < t_end:
                with lock:
                    hits = [t for t, v in seen if v == version and t >= since]
                if hits:
                    return hits[0] - since
                time.sleep(0.01)
            raise TimeoutError(f"v{version} never ran")

        with open_client(router_ep, 5000) as orch_session, open_client(router_ep, 5000) as agent_session, \
                open_client(router_ep, 5000) as watcher:
            watcher.declare_subscriber(keys.detections(ROBOT), on_detections)
            worker_pub = watcher.declare_publisher(keys.adapter_champion(ROBOT))
            acfg = AgentConfig(robot_id=ROBOT, router=router_ep, k=args.k, cache_dir=str(work / "agents"), refiner="onnx",
                               precision="float32", tasknet_startup_wait_s=0, health_interval_s=1.0)
            with Orchestrator(cfg, orch_session):
                agent = Agent(acfg, agent_session, _Camera(sample.image, args.fps, stop), tasknet=_Replay(proposals)).start()
                loop = threading.Thread(target=agent.run, daemon=True)
                loop.start()
                try:
                    running(v1.version)
                    promote, rollback, fresh = [], [], []
                    for _ in range(args.rounds):
                        store.set_alias(ROBOT, "champion", v2.version, reason="bench: promote")
                        t0 = time.monotonic()
                        worker_pub.put(wire.encode(wire.ChampionAnnouncement(ROBOT, v2.version, v2.artifact_sha256,
                                                                             v2.artifact_size, None, time.time())))
                        promote.append(running(v2.version, t0))
                        t0 = time.monotonic()
                        store.rollback(ROBOT, reason="bench: rollback")  # what `fleet registry rollback` runs
                        rollback.append(running(v1.version, t0))
                    for i in range(args.new_versions):  # never loaded before: the whole fetch and load
                        ver = store.register_version(ROBOT, _adapter(f"new-{i}"), metrics={}, config=v2.config)
                        store.set_alias(ROBOT, "champion", ver.version, reason="bench: a new version")
                        t0 = time.monotonic()
                        worker_pub.put(wire.encode(wire.ChampionAnnouncement(ROBOT, ver.version, ver.artifact_sha256,
                                                                             ver.artifact_size, None, time.time())))
                        fresh.append(running(ver.version, t0))
                    ready = [e for e in agent.timeline.events() if e["event"] == "adapter_ready"]
                finally:
                    stop.set()
                    agent.stop()
                    loop.join(10)
        store.close()
    router.close()
    out = {"worker_onnx_export_s": export_s, "fps": args.fps, "rounds": args.rounds,
           "promotion_to_running_s": {"median": round(statistics.median(promote), 3), "max": round(max(promote), 3)},
           "rollback_to_running_s": {"median": round(statistics.median(rollback), 3), "max": round(max(rollback), 3)},
           "new_version_to_running_s": {"median": round(statistics.median(fresh), 3), "max": round(max(fresh), 3)}
           if fresh else None,
           "promotion_s": [round(x, 3) for x in promote], "rollback_s": [round(x, 3) for x in rollback],
           "new_version_s": [round(x, 3) for x in fresh],
           "agent_fetch_s": [e["fetch_s"] for e in ready], "agent_load_s": [e["load_s"] for e in ready],
           "onnx_mb": round(max(e["onnx_bytes"] for e in ready) / 2**20, 1) if ready else None}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
