"""The drift signal (robot_agent/drift.py): the score stays put while the input looks like the
onboarding pool and moves when it does not, on hand-built proposals and on a simulated
environment switch through the real TaskNet; past its threshold the agent says "re-adaptation
recommended" once (log, timeline, health, summary, the Prometheus gauge) and starts recording
when told to."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from perception_common.recording import read_recording
from perception_common.runtime import metrics
from robot_agent.agent import DRIFT_REFERENCE, Agent
from robot_agent.agent_config import AgentConfig
from robot_agent.drift import DriftMonitor, DriftReference, frame_statistics, population_stability
from robot_agent.sources import Frame

ROOT = Path(__file__).resolve().parents[1]


def _proposals(rng: np.random.Generator, conf_scale: float, open_bias: float, size: float, k: int = 30) -> np.ndarray:
    """A frame's proposals: confidences (sorted) from a beta law stretched by ``conf_scale``, the
    class balance leaning to open by ``open_bias``, boxes around ``size``."""
    p = np.zeros((k, 7), np.float32)
    p[:, 0:2] = rng.random((k, 2))
    p[:, 2:4] = np.clip(rng.normal(size, 0.05, (k, 2)), 0.01, 1.0)
    p[:, 4] = np.sort(np.clip(rng.beta(0.6, 3.0, k) * conf_scale, 0, 1))[::-1]
    p_open = np.clip(rng.normal(0.5 + open_bias, 0.15, k), 0, 1)
    p[:, 5], p[:, 6] = 1 - p_open, p_open
    return p


def _frames(seed: int, n: int, **law) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [_proposals(rng, **law) for _ in range(n)]


POOL = {"conf_scale": 1.0, "open_bias": 0.0, "size": 0.3}


def test_the_score_stays_put_on_the_pool_law_and_moves_on_another():
    ref = DriftReference.from_proposals(_frames(0, 200, **POOL), 0.75)
    assert ref.frames == 200 and all(np.isclose(s.sum(), 1) for s in ref.shares.values())
    mon = DriftMonitor(ref, window=200, threshold=0.25)
    assert not any(mon.observe(p) for p in _frames(1, 199, **POOL)) and mon.score is None  # window not full yet
    assert not any(mon.observe(p) for p in _frames(2, 201, **POOL))
    calm = mon.score
    assert calm is not None and calm < 0.1 and not mon.recommended
    for name, law in (("conf", {"conf_scale": 1.6}), ("open_share", {"open_bias": 0.25}), ("box_size", {"size": 0.45})):
        moved = DriftMonitor(ref, window=200, threshold=0.25)
        flags = [moved.observe(p) for p in _frames(3, 400, **(POOL | law))]
        assert flags.count(True) == 1 and moved.recommended, name  # said once, then latched
        assert moved.score >= moved.psi[name] >= 0.25, (name, moved.psi)


def test_the_window_slides_back_when_the_input_returns():
    ref = DriftReference.from_proposals(_frames(0, 200, **POOL), 0.75)
    mon = DriftMonitor(ref, window=100, threshold=0.25)
    for p in _frames(1, 100, **(POOL | {"conf_scale": 1.6})):
        mon.observe(p)
    high = mon.score
    for p in _frames(2, 100, **POOL):
        mon.observe(p)
    assert high >= 0.25 > 0.1 > mon.score and mon.recommended  # the recommendation stays until a new pool


def test_statistics_and_psi_by_hand():
    p = np.array([[0.5, 0.5, 0.04, 0.25, 0.9, 0.2, 0.6], [0.5, 0.5, 0.16, 0.25, 0.1, 0.5, 0.5]], np.float32)
    s = frame_statistics(p, 0.75)
    assert s["above"] == 1 and np.isclose(s["conf"], 0.5) and np.isclose(s["box_size"], (0.1 + 0.2) / 2)
    assert np.isclose(s["open_share"], (0.9 * 0.75 + 0.1 * 0.5) / 1.0)
    assert frame_statistics(np.zeros((0, 7), np.float32), 0.75) == dict.fromkeys(s, 0.0)
    assert population_stability(np.array([10, 10]), np.array([0.5, 0.5])) == 0.0
    assert population_stability(np.array([20, 0]), np.array([0.5, 0.5])) > population_stability(np.array([15, 5]), np.array([0.5, 0.5])) > 0


def test_the_reference_survives_a_restart_and_a_bad_file_is_ignored(tmp_path, caplog):
    ref = DriftReference.from_proposals(_frames(0, 50, **POOL), 0.75)
    ref.save(tmp_path / "ref.json")
    back = DriftReference.load(tmp_path / "ref.json")
    assert back.frames == 50 and all(np.array_equal(back.edges[k], ref.edges[k]) for k in ref.edges)
    assert DriftReference.load(tmp_path / "none.json") is None
    (tmp_path / "bad.json").write_text('{"frames": 3, "edges": {}}')
    with caplog.at_level(logging.WARNING, "robot_agent.drift"):
        assert DriftReference.load(tmp_path / "bad.json") is None
    assert "unreadable" in caplog.text


class _Replay:
    """The TaskNet's answers, one list per call (a test double of the cloud TaskNet)."""

    def __init__(self, proposals: list[np.ndarray]):
        self.proposals, self.calls = proposals, 0

    def propose(self, image, k, deadline_s=None):
        p = self.proposals[self.calls % len(self.proposals)]
        self.calls += 1
        return p, None


def _agent(tmp_path, tasknet, window: int = 100, pool: int = 200, **kw) -> Agent:
    cfg = AgentConfig(robot_id="r1", cache_dir=str(tmp_path / "cache"), publish_detections=False,
                      drift_window=window, drift_pool_frames=pool, **kw)
    return Agent(cfg, None, iter(()), tasknet=tasknet)


def _gauge() -> float:
    from prometheus_client import REGISTRY

    return REGISTRY.get_sample_value("fleet_drift_score")


def _run(agent: Agent, start: int, n: int) -> None:
    image = np.zeros((48, 64, 3), np.uint8)
    for i in range(start, start + n):
        agent.process(Frame(i, image, f"test:{i}", stamp=1765778400.0 + i))


def test_the_agent_recommends_readaptation_once_and_starts_recording(tmp_path, caplog):
    pool, calm, moved = _frames(0, 200, **POOL), _frames(1, 100, **POOL), _frames(2, 100, **(POOL | {"conf_scale": 1.6}))
    tasknet = _Replay(pool + calm + moved)
    # a queue with room for every frame offered: on a busy machine the writer may lag, and a full
    # queue drops frames by design (tests/test_recorder.py tests the dropping)
    agent = _agent(tmp_path, tasknet, record=str(tmp_path / "rec"), record_on_drift=True, record_queue=128)
    metrics.enable()
    agent.report.start(_NullSession())
    agent.recorder.start()
    assert np.isnan(_gauge())  # nothing known yet
    assert agent.learn_drift_reference(np.zeros((48, 64, 3), np.uint8) for _ in range(500))
    assert tasknet.calls == 200 and (tmp_path / "cache" / "r1" / DRIFT_REFERENCE).is_file()
    _run(agent, 0, 100)
    calm_score = _gauge()
    assert calm_score < 0.1 and not agent.drift.recommended and agent.recorder.recorded == 0
    with caplog.at_level(logging.WARNING, "robot_agent.agent"):
        _run(agent, 100, 100)
    agent.recorder.stop()
    assert _gauge() >= 0.25 > calm_score
    assert caplog.text.count("re-adaptation recommended") == 1
    drift_events = [e for e in agent.timeline.events() if e["event"] == "drift"]
    assert len(drift_events) == 1 and 100 < drift_events[0]["frame"] < 200
    recorded = read_recording(tmp_path / "rec")
    assert recorded[0].frame == drift_events[0]["frame"] and recorded[-1].frame == 199  # from the drift on
    s = agent.summary()["drift"]
    assert s["recommended"] and s["score"] >= 0.25 and s["reference_frames"] == 200
    health = agent.report.last_health
    assert health.detail["drift_recommended"] and health.detail["drift"] >= 0.25
    # a restart keeps the reference; a new one is needed for nothing
    again = _agent(tmp_path, _Replay(moved))
    assert again.drift.reference is not None and again.drift.reference.frames == 200


class _NullSession:
    """A session whose publishers keep nothing (the report's health goes nowhere)."""

    def declare_publisher(self, key):
        return _NullPublisher()


class _NullPublisher:
    def put(self, payload) -> None:
        pass

    def undeclare(self) -> None:
        pass


class _InProcessTaskNet:
    """The real TaskNet, in this process instead of behind a responder."""

    def __init__(self, model):
        self.model = model

    def propose(self, image, k, deadline_s=None):
        return self.model.propose_topk([image], k)[0], None


@pytest.fixture(scope="module")
def tasknet():
    from cloud_tasknet.inference import ProposalModel

    weights = ROOT / "weights" / "tasknet_general.safetensors"
    if not weights.is_file():
        pytest.skip("no trained TaskNet weights")
    return _InProcessTaskNet(ProposalModel.from_weights(str(weights)))


def _sim_frames(env_name: str, start: int, n: int):
    from fleet.sim.environment import load_environment
    from fleet.sim.render import render_frame

    env = load_environment(env_name)
    return (Frame(i, render_frame(env, seed).image, f"sim:{seed}") for i, seed in enumerate(range(start, start + n), start))


@pytest.mark.integration  # 250 renders and TaskNet passes (~10 CPU-s)
def test_a_simulated_environment_switch_moves_the_gauge(tmp_path, tasknet):
    """Onboarded in a dark corridor, the robot sees more of it (the gauge stays low), then a
    wooden apartment (the gauge passes the threshold)."""
    from fleet.sim.dataset import render_samples

    # half the default pool and window (each frame is a render and a TaskNet pass): by chance
    # the same corridor scores ~8 / 50 = 0.16 (measured 0.14), the apartment ~1.0
    agent = _agent(tmp_path, tasknet, window=50, pool=100)
    metrics.enable()
    agent.report.start(_NullSession())
    assert agent.learn_drift_reference(s.image for s in render_samples("e1_dark_corridor", 100, 0))
    for frame in _sim_frames("e1_dark_corridor", 100_000, 50):
        agent.process(frame)
    same = _gauge()
    assert same < 0.25 and not agent.drift.recommended, agent.drift.psi
    for frame in _sim_frames("e2_wood_apartment", 100_000, 50):
        agent.process(frame)
    assert _gauge() >= 0.25 and agent.drift.recommended, agent.drift.psi
