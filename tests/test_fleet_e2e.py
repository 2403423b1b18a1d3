"""A small simulated fleet end to end over real Zenoh and a real SQLite registry file, secured:
mutual TLS with one identity per component, the router's generated access control, signed
adapters (conftest ``secure_fleet``).

Router (conftest), TaskNet responder (the real ``Responder`` serving the shifted test double
of tests/fleet_oracle.py), orchestrator, one adaptation worker and three robot agents run in
this process, each with its own Zenoh session, talking only through Zenoh and the registry:

- r1 and r2 onboard at once, the worker adapts both, the gate moves their champion, each agent
  fetches its champion (chunked, sha256-verified), swaps it in and reports metrics on frames
  it never uploaded;
- r3 joins late, after the others are done;
- r1 onboards a second time: version 2 is registered (champion or not, as the gate decides)
  and the agent ends on whatever the registry's champion is;
- a bad upload is refused with a clear error and nothing is registered;
- with the orchestrator gone, a restarted agent works with its cached adapter.
"""
from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from fleet_oracle import OracleTaskNet

N_UPLOAD = 12  # per robot: 9 training + 3 held-out samples
N_EVAL = 4  # unseen frames each robot evaluates


@pytest.fixture(scope="module")
def base_r2snet(tmp_path_factory):
    """A seeded, untrained R2SNet as the 'pre-trained' base (pre-training takes minutes)."""
    import torch

    from r2snet.model import R2SNet, save_weights

    path = tmp_path_factory.mktemp("r2s") / "base.safetensors"
    torch.manual_seed(0)
    save_weights(R2SNet(), path)
    return path


def _robot(rid, env, upload, frames, fleet, secure_session, cache, wait_s=120.0, onboard=True):
    from perception_common.samples import Sample  # noqa: F401
    from robot_agent.agent import Agent, AgentConfig
    from robot_agent.onboarding import OnboardingClient
    from robot_agent.sources import SampleStream

    cfg = AgentConfig(robot_id=rid, router=fleet.endpoint, environment=env, k=30, cache_dir=str(cache),
                      wait_champion_s=wait_s if onboard else 0.0, frames=N_EVAL if onboard else 2,
                      waiting_fps=4.0, examples=1, health_interval_s=0.5, credentials=fleet.identity("robot", rid),
                      refiner="torch")  # three in-process robots would run three ONNX exports (tests/test_onnx_refiner.py covers that path)
    session = secure_session("robot", rid)
    agent = Agent(cfg, session, SampleStream(lambda i: frames[i % len(frames)], start=0))
    agent.start()
    if onboard:
        res = OnboardingClient(session, rid).upload_samples(upload, env, chunk_size=256 * 1024)
        agent.follow_job(res.job_id)
        agent.onboard_result = res
    agent.run()
    agent.stop()
    return agent


def test_small_fleet_end_to_end(tmp_path, secure_fleet, secure_session, monkeypatch, base_r2snet):
    from cloud_tasknet.responder import Responder, ResponderConfig
    from fleet.services.orchestrator import Orchestrator, OrchestratorConfig
    from fleet.sim.dataset import render_samples
    from fleet.sim.environment import TARGET_ENVIRONMENTS
    from fleet.services.worker import Worker, WorkerConfig
    from perception_common.transport import keys, wire
    from robot_agent.onboarding import OnboardingClient, OnboardingError

    monkeypatch.setenv("R2SNET_PRETRAINED", str(base_r2snet))
    t0 = time.monotonic()
    # e2 (doors camouflaged in wood walls) is left out: 9 samples are too few for the untrained
    # stand-in R2SNet to learn the oracle's label swap there, so its gate would keep the TaskNet
    envs = dict(zip(("r1", "r2", "r3"), [TARGET_ENVIRONMENTS[i] for i in (0, 2, 3)]))
    uploads = {r: render_samples(e, N_UPLOAD, 100 * i) for i, (r, e) in enumerate(envs.items())}
    evals = {r: render_samples(e, N_EVAL, 50_000 + 100 * i) for i, (r, e) in enumerate(envs.items())}
    second = render_samples(envs["r1"], N_UPLOAD, 7_000)
    oracle = OracleTaskNet()
    for group in (*uploads.values(), *evals.values(), second):
        oracle.register(group)

    registry = f"sqlite:///{tmp_path / 'registry.db'}"
    art = str(tmp_path / "artifacts")
    cache = tmp_path / "agents"
    fleet = secure_fleet
    responder = Responder(secure_session("responder", "oracle-0"), oracle, ResponderConfig(responder_id="oracle-0", workers=1)).start()
    orch = Orchestrator(OrchestratorConfig(router=fleet.endpoint, registry_url=registry, artifact_root=art,
                                           upload_root=str(tmp_path / "uploads"), min_samples=8, status_poll_s=0.5,
                                           adaptation={"epochs": 4, "flip": False, "threads": 1},
                                           credentials=fleet.identity("orchestrator", "main")),
                        secure_session("orchestrator", "main")).start()
    stop = threading.Event()
    worker = Worker(WorkerConfig(router=fleet.endpoint, registry_url=registry, artifact_root=art, worker_id="w1",
                                 lease_seconds=30, heartbeat_s=1.0, poll_s=0.2,
                                 credentials=fleet.identity("worker", "w1")),
                    secure_session("worker", "w1"))
    assert worker.signer is not None  # champions go out signed
    wt = threading.Thread(target=worker.run, args=(stop,), daemon=True)
    wt.start()
    try:
        probe = secure_session("observer", "probe")
        deadline = time.monotonic() + 10
        while not list(probe.liveliness().get(keys.ORCHESTRATOR_PRESENCE, timeout=1)):
            assert time.monotonic() < deadline, "orchestrator never announced itself"
            time.sleep(0.1)

        # --- a bad upload: refused with a clear error, nothing registered
        bad = [s for s in uploads["r1"]]
        bad = [type(s)(s.image, s.boxes.copy(), s.labels, s.image_id) for s in bad]
        bad[4].boxes[0] = [10, 10, 900, 60]
        with pytest.raises(OnboardingError) as e:
            OnboardingClient(secure_session("robot", "rbad"), "rbad").upload_samples(bad)
        assert e.value.code == "bad_samples" and "outside the 320x240 image" in e.value.message
        assert orch.store.list_robots().total == 0 and orch.store.list_jobs().total == 0

        # --- r1 and r2 onboard together (r1's published detections are recorded)
        seen = []
        det_sub = probe.declare_subscriber(keys.detections("r1"), lambda s: seen.append(
            wire.decode(s.payload.to_bytes(), wire.Detections)))
        agents = {}
        threads = [threading.Thread(target=lambda r=r: agents.__setitem__(
            r, _robot(r, envs[r], uploads[r], evals[r], fleet, secure_session, cache))) for r in ("r1", "r2")]
        for t in threads:
            t.start()
        for t in threads:
            t.join(150)
        # --- r3 joins late
        agents["r3"] = _robot("r3", envs["r3"], uploads["r3"], evals["r3"], fleet, secure_session, cache)

        for rid, agent in agents.items():
            champ = orch.store.get_alias(rid, "champion")
            assert champ.version == 1, f"{rid}: gate should have promoted v1 ({champ.metrics})"
            assert agent.slot.version == champ.version  # the agent ended on the registered champion
            assert agent.adapted_frames >= N_EVAL and agent.fetch_errors == []
            s = agent.summary()
            m = s["metrics"]
            assert m["frames"] >= N_EVAL and set(m) >= {"tasknet", "adapted"}
            for side in ("tasknet", "adapted"):
                assert {"map", "map_full", "tp", "fp", "bfd"} <= set(m[side])
            ev = [e["event"] for e in s["events"]]
            assert ev.index("adapter_ready") < ev.index("adapter_installed")
            job = orch.store.get_job(agent.job_id)
            assert job.state == "succeeded" and job.result["outcome"] == "champion"
            assert job.result["metrics"]["adapted"]["map_full"] > job.result["metrics"]["tasknet"]["map_full"]
            assert (cache / rid / "current.json").is_file()
            assert json.loads((cache / rid / "current.json").read_text())["meta"]["signature"]  # cached with its signature

        # every frame published, in order, TaskNet baseline until the swap, adapted after it
        det_sub.undeclare()
        idx = [d.frame_index for d in seen]
        assert idx == list(range(len(idx))) and len(idx) == agents["r1"].frames
        modes = [d.mode for d in seen]
        swap = modes.index("adapted")
        assert set(modes[:swap]) <= {"tasknet"} and set(modes[swap:]) == {"adapted"}
        assert {d.adapter_version for d in seen[swap:]} == {1}

        # --- second onboarding of r1: version 2
        again = _robot("r1", envs["r1"], second, evals["r1"], fleet, secure_session, cache)
        assert any(e["event"] == "cached_adapter" and e["version"] == 1 for e in again.events)
        versions = orch.store.list_versions("r1").items
        assert sorted(v.version for v in versions) == [1, 2]
        job2 = orch.store.get_job(again.job_id)
        assert job2.state == "succeeded" and job2.result["version"] == 2
        champ = orch.store.get_alias("r1", "champion").version
        assert champ == (2 if job2.result["outcome"] == "champion" else 1)
        assert again.slot.version == champ
        assert orch.store.list_robots().total == 3  # still nothing registered for the bad upload

        # --- orchestrator unreachable: a restarted robot works with its cached adapter
        orch.stop()
        offline = _robot("r2", envs["r2"], None, evals["r2"], fleet, secure_session, cache, onboard=False)
        assert offline.slot.version == 1 and offline.adapted_frames >= 1
        assert time.monotonic() - t0 < 170, f"fleet test took {time.monotonic() - t0:.0f}s"
    finally:
        stop.set()
        wt.join(30)
        worker.close()
        worker.tasknet.close()
        orch.stop()
        responder.stop()
        worker.store.close()
        orch.store.close()
