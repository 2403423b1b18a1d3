"""A small simulated fleet end to end over real Zenoh and a real SQLite registry file, secured:
mutual TLS with one identity per component, the router's generated access control, signed
adapters (conftest ``secure_fleet``).

Router (conftest), TaskNet responder (the real ``Responder`` serving the shifted test double
of tests/fleet_oracle.py), orchestrator and one adaptation worker run in this process for the
whole module (``fleet``), each with its own Zenoh session; robot agents, each with its own
session too, talk to them only through Zenoh and the registry. The scenarios below run in file
order on that one fleet (later ones build on the robots the earlier ones onboarded):

- a bad upload is refused with a clear error and nothing is registered;
- r1 and r2 onboard at once, the worker adapts both, the gate moves their champion, each agent
  fetches its champion (chunked, sha256- and signature-verified), swaps it in and reports metrics on frames
  it never uploaded;
- r3 joins late, after the others are done;
- r1 onboards a second time: version 2 is registered (champion or not, as the gate decides)
  and the agent ends on whatever the registry's champion is;
- with the orchestrator gone, a restarted agent works with its cached adapter.

A scenario that builds on an earlier one's robot onboards it first where that has not happened
(``_onboarded``): pytest-xdist's default ``--dist load`` (``-n 2`` without make's ``--dist
loadfile``) hands this module's tests to different workers, each with its own fleet.
"""
from __future__ import annotations

import json
import threading
from types import SimpleNamespace

import pytest
import torch
from conftest import wait_for_subscriber, wait_for_token, wait_until
from fleet_oracle import OracleTaskNet

from cloud_tasknet.responder import Responder, ResponderConfig
from fleet.services.orchestrator import Orchestrator, OrchestratorConfig
from fleet.services.worker import Worker, WorkerConfig
from fleet.sim.dataset import render_samples
from fleet.sim.environment import TARGET_ENVIRONMENTS
from perception_common.transport import keys, wire
from r2snet.model import R2SNet, R2SNetConfig, save_weights
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig
from robot_agent.onboarding import OnboardingClient, OnboardingError
from robot_agent.sources import SampleStream

# the services, three robots and four adaptation jobs end to end (~17 CPU-s); the parts have fast tests
# (tests/test_fleet_worker.py, tests/test_fleet_orchestrator.py, tests/test_agent_*.py)
pytestmark = pytest.mark.integration

N_UPLOAD = 12  # per robot: 9 training + 3 held-out samples
N_EVAL = 4  # unseen frames each robot evaluates
# The plumbing is under test, not the adapter's quality: smaller cross-validation grids and fewer
# bootstrap resamples than the defaults (~1 CPU-s less per job; on these uploads every job's
# held-out figures and so the gate's choices came out the same as with the defaults).
ADAPTATION = {"epochs": 4, "flip": False, "threads": 1, "n_boot": 200,
              "anchored": {"epoch_grid": (0, 2, 5), "folds": 2}, "image_branch": {"epoch_grid": (0, 2), "folds": 2}}


@pytest.fixture(scope="module")
def base_r2snet(tmp_path_factory):
    """A seeded, untrained R2SNet as the 'pre-trained' base (pre-training takes minutes), on a
    64 x 80 input: the fleet's plumbing is what this module tests, and every adapter and refiner
    takes its input size from the base (the shipped 120 x 160 one: tests/test_r2snet*.py)."""
    path = tmp_path_factory.mktemp("r2s") / "base.safetensors"
    torch.manual_seed(0)
    save_weights(R2SNet(R2SNetConfig(image_size=(64, 80))), path)
    return path


@pytest.fixture(scope="module")
def fleet(tmp_path_factory, secure_fleet, module_secure_sessions, base_r2snet, migrated_registry):
    """Responder, orchestrator and worker for the module, plus the frames every scenario uses
    (on one torch thread, as each would run in its own process: conftest's pytest_configure)."""
    tmp = tmp_path_factory.mktemp("fleet")
    # e2 (doors camouflaged in wood walls) is left out: 9 samples are too few for the untrained
    # stand-in R2SNet to learn the oracle's label swap there, so its gate would keep the TaskNet
    envs = dict(zip(("r1", "r2", "r3"), [TARGET_ENVIRONMENTS[i] for i in (0, 2, 3)]))
    uploads = {r: render_samples(e, N_UPLOAD, 100 * i) for i, (r, e) in enumerate(envs.items())}
    evals = {r: render_samples(e, N_EVAL, 50_000 + 100 * i) for i, (r, e) in enumerate(envs.items())}
    second = render_samples(envs["r1"], N_UPLOAD, 7_000)
    oracle = OracleTaskNet()
    for group in (*uploads.values(), *evals.values(), second):
        oracle.register(group)

    registry = migrated_registry(tmp / "registry.db")
    art = str(tmp / "artifacts")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("R2SNET_PRETRAINED", str(base_r2snet))
        session = module_secure_sessions
        responder = Responder(session("responder", "oracle-0"), oracle,
                              ResponderConfig(responder_id="oracle-0", workers=1)).start()
        orch = Orchestrator(OrchestratorConfig(router=secure_fleet.endpoint, registry_url=registry, artifact_root=art,
                                               upload_root=str(tmp / "uploads"), min_samples=8, status_poll_s=0.5,
                                               adaptation=ADAPTATION,
                                               credentials=secure_fleet.identity("orchestrator", "main")),
                            session("orchestrator", "main")).start()
        stop = threading.Event()
        worker = Worker(WorkerConfig(router=secure_fleet.endpoint, registry_url=registry, artifact_root=art,
                                     worker_id="w1", lease_seconds=30, heartbeat_s=1.0, poll_s=0.2,
                                     credentials=secure_fleet.identity("worker", "w1")),
                        session("worker", "w1"))
        assert worker.signer is not None  # champions go out signed
        wt = threading.Thread(target=worker.run, args=(stop,), daemon=True)
        wt.start()
        probe = session("observer", "probe")
        try:
            wait_for_token(probe, keys.ORCHESTRATOR_PRESENCE)
            wait_for_token(probe, keys.tasknet_presence("oracle-0"))
            yield SimpleNamespace(orch=orch, probe=probe, envs=envs, uploads=uploads, evals=evals, second=second,
                                  secure=secure_fleet, session=session, cache=tmp / "agents", agents={})
        finally:
            stop.set()
            wt.join(30)
            worker.close()
            worker.tasknet.close()
            orch.stop()
            responder.stop()


def _robot(fleet, rid, upload, wait_s=120.0, onboard=True):
    frames = fleet.evals[rid]
    cfg = AgentConfig(robot_id=rid, router=fleet.secure.endpoint, environment=fleet.envs[rid], k=30,
                      cache_dir=str(fleet.cache), wait_champion_s=wait_s if onboard else 0.0,
                      frames=N_EVAL if onboard else 2, waiting_fps=4.0, examples=1, health_interval_s=0.5,
                      credentials=fleet.secure.identity("robot", rid),
                      refiner="torch")  # three in-process robots would run three ONNX exports (tests/test_onnx_refiner.py covers that path)
    session = fleet.session("robot", rid)
    agent = Agent(cfg, session, SampleStream(lambda i: frames[i % len(frames)], start=0))
    agent.start()
    if onboard:
        res = OnboardingClient(session, rid).upload_samples(upload, fleet.envs[rid], chunk_size=256 * 1024)
        agent.follow_job(res.job_id)
        agent.onboard_result = res
    agent.run()
    agent.stop()
    return agent


def _assert_onboarded(fleet, rid, agent):
    store = fleet.orch.store
    champ = store.get_alias(rid, "champion")
    assert champ.version == 1, f"{rid}: gate should have promoted v1 ({champ.metrics})"
    assert agent.adapters.slot.version == champ.version  # the agent ended on the registered champion
    assert agent.report.adapted_frames >= N_EVAL and agent.adapters.fetch_errors == []
    s = agent.summary()
    m = s["metrics"]
    assert m["frames"] >= N_EVAL and set(m) >= {"tasknet", "adapted"}
    for side in ("tasknet", "adapted"):
        assert {"map", "map_full", "tp", "fp", "bfd"} <= set(m[side])
    ev = [e["event"] for e in s["events"]]
    assert ev.index("adapter_ready") < ev.index("adapter_installed")
    job = store.jobs.get(agent.adapters.job_id)
    assert job.state == "succeeded" and job.result["outcome"] == "champion"
    assert job.result["metrics"]["adapted"]["map_full"] > job.result["metrics"]["tasknet"]["map_full"]
    assert (fleet.cache / rid / "current.json").is_file()
    assert json.loads((fleet.cache / rid / "current.json").read_text())["meta"]["signature"]  # cached with its signature


def _onboarded(fleet, rid):
    """``rid``'s agent after its first onboarding, which runs here if no earlier scenario on
    this worker's fleet ran it (see the module docstring)."""
    if rid not in fleet.agents:
        fleet.agents[rid] = _robot(fleet, rid, fleet.uploads[rid])
        _assert_onboarded(fleet, rid, fleet.agents[rid])
    return fleet.agents[rid]


def test_bad_upload_is_refused_and_nothing_registered(fleet):
    bad = [type(s)(s.image, s.boxes.copy(), s.labels, s.image_id) for s in fleet.uploads["r1"]]
    bad[4].boxes[0] = [10, 10, 900, 60]
    with pytest.raises(OnboardingError) as e:
        OnboardingClient(fleet.session("robot", "rbad"), "rbad").upload_samples(bad)
    assert e.value.code == "bad_samples" and "outside the 320x240 image" in e.value.message
    assert fleet.orch.store.list_robots().total == 0 and fleet.orch.store.jobs.list().total == 0


def test_two_robots_onboard_at_once(fleet):
    seen = []  # r1's published detections
    det_sub = fleet.probe.declare_subscriber(keys.detections("r1"), lambda s: seen.append(
        wire.decode(s.payload.to_bytes(), wire.Detections)))
    wait_for_subscriber(fleet.session("robot", "r1"), keys.detections("r1"))
    threads = [threading.Thread(target=lambda r=r: fleet.agents.__setitem__(r, _robot(fleet, r, fleet.uploads[r])))
               for r in ("r1", "r2")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(150)
    # the agent has published its last frame; the probe's copy may still be on its way
    wait_until(lambda: len(seen) >= fleet.agents["r1"].report.frames, what="r1's last detections at the probe")
    det_sub.undeclare()
    for rid in ("r1", "r2"):
        _assert_onboarded(fleet, rid, fleet.agents[rid])
    # every frame published, in order, TaskNet baseline until the swap, adapted after it
    idx = [d.frame_index for d in seen]
    assert idx == list(range(len(idx))) and len(idx) == fleet.agents["r1"].report.frames
    modes = [d.mode for d in seen]
    swap = modes.index("adapted")
    assert set(modes[:swap]) <= {"tasknet"} and set(modes[swap:]) == {"adapted"}
    assert {d.adapter_version for d in seen[swap:]} == {1}


def test_late_robot_joins(fleet):
    _assert_onboarded(fleet, "r3", _robot(fleet, "r3", fleet.uploads["r3"]))


def test_second_onboarding_registers_version_2(fleet):
    store = fleet.orch.store
    _onboarded(fleet, "r1")
    again = _robot(fleet, "r1", fleet.second)
    assert any(e["event"] == "cached_adapter" and e["version"] == 1 for e in again.timeline.events())
    assert sorted(v.version for v in store.list_versions("r1").items) == [1, 2]
    job2 = store.jobs.get(again.adapters.job_id)
    assert job2.state == "succeeded" and job2.result["version"] == 2
    champ = store.get_alias("r1", "champion").version
    assert champ == (2 if job2.result["outcome"] == "champion" else 1)
    assert again.adapters.slot.version == champ
    # the second upload is a dataset version, child of the first; version 2 trained on both
    first, second = store.datasets.of_robot("r1")
    assert second.parent_id == first.id and (first.n_images, second.n_images) == (N_UPLOAD, N_UPLOAD)
    assert store.datasets.of_version("r1", 2) == [first, second]
    assert job2.result["datasets"]["n_train"] == 2 * (N_UPLOAD - first.n_heldout)
    assert first.trusted_version == 1  # its champion made its held-out frames trusted
    assert "rbad" not in {r.id for r in store.list_robots().items}  # still nothing registered for the bad upload


def test_offline_robot_works_with_its_cached_adapter(fleet):
    _onboarded(fleet, "r2")
    fleet.orch.stop()  # the orchestrator is unreachable from here on
    offline = _robot(fleet, "r2", None, onboard=False)
    assert offline.adapters.slot.version == 1 and offline.report.adapted_frames >= 1
