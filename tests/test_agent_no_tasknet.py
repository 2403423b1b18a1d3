"""During a TaskNet responder outage the agent keeps publishing every frame, marked
"no TaskNet" (mode 'none', tasknet_error 'no_responder'), instead of waiting for discovery on
each one; it uses the responder again as soon as one is back, and marks frames again when it
goes (real Zenoh, real responder with a stand-in model). The frame rate itself is measured by
benchmarks/bench_agent_outage.py."""
from __future__ import annotations

import threading

import numpy as np
from conditions import wait_for as _until

from cloud_tasknet.responder import Responder, ResponderConfig
from perception_common.samples import Sample
from perception_common.transport import keys, wire
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig
from robot_agent.sources import SampleStream


class TinyModel:
    model_id = "tiny"
    model_version = "0"

    def propose(self, images):
        p = np.zeros((5, 7), np.float32)
        p[:, 0:2], p[:, 2:4], p[:, 4], p[:, 5] = 0.5, 0.2, np.linspace(0.95, 0.1, 5), 0.9
        return [p.copy() for _ in images]


def _frames(n: int, start: int = 0) -> SampleStream:
    def render(i: int) -> Sample:
        rng = np.random.default_rng(i)
        return Sample(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8), np.array([[5, 5, 40, 50]], np.float32),
                      np.array([0]), f"f{i}")

    return SampleStream(render, limit=n, start=start)


def test_frames_keep_coming_marked_no_tasknet_without_a_responder(tmp_path, open_session, no_champion_yet):
    no_champion_yet("outage-bot")
    got: list[wire.Detections] = []
    lock = threading.Lock()

    def on_det(sample):
        with lock:
            got.append(wire.decode(sample.payload.to_bytes(), wire.Detections))

    watcher = open_session()
    sub = watcher.declare_subscriber(keys.detections("outage-bot"), on_det)
    cfg = AgentConfig(robot_id="outage-bot", k=5, cache_dir=str(tmp_path / "cache"), tasknet_timeout_s=3.0,
                      tasknet_startup_wait_s=0.2, health_interval_s=0.5)
    agent = Agent(cfg, open_session(), _frames(12)).start()
    try:
        # 1. no responder at all: 12 frames in, 12 out, each marked
        agent.run()
        assert _until(lambda: len(got) == 12), len(got)
        assert all(d.mode == "none" and d.tasknet_error == "no_responder" for d in got), [(d.mode, d.tasknet_error) for d in got]
        assert agent.report.frames == 12 and agent.report.tasknet_failures == 12
        # 2. a responder comes: the next frames use it
        responder = Responder(open_session(), TinyModel(), ResponderConfig(responder_id="tn-outage")).start()
        agent.frame_loop.tasknet.wait_for_responders(1, timeout_s=10)
        agent.frame_loop.source = _frames(6, start=100)
        agent.run()
        assert _until(lambda: len(got) == 18)
        assert all(d.mode == "tasknet" and d.tasknet_error is None for d in got[12:])
        # 3. it goes again: frames keep coming, marked, none waits for it
        responder.stop()
        assert _until(lambda: agent.frame_loop.tasknet.responders() == [])
        agent.frame_loop.source = _frames(6, start=200)
        agent.run()
        assert _until(lambda: len(got) == 24)
        assert all(d.mode == "none" and d.tasknet_error == "no_responder" for d in got[18:])
        assert [d.frame_index for d in got] == list(range(12)) + list(range(6)) + list(range(6))
    finally:
        agent.stop()
        sub.undeclare()


class StalledResponder:
    """Announces itself and takes every query, answering none (a responder behind a link that
    went down, or one lost in a flood): each query it got is held until ``close``."""

    def __init__(self, session, rid: str = "stalled"):
        self.held: list = []
        # the responder's key and every caller's under it (keys.tasknet_proposals_queryable)
        self.qa = session.declare_queryable(f"{keys.tasknet_proposals(rid)}/**", self.held.append, complete=True)
        self.token = session.liveliness().declare_token(keys.tasknet_presence(rid))

    def close(self) -> None:
        self.token.undeclare()
        self.qa.undeclare()
        for q in self.held:
            q.drop()


def test_a_frame_goes_out_at_its_deadline_when_the_cloud_does_not_answer(tmp_path, open_session, no_champion_yet):
    """The frames' TaskNet deadline is tied to the frame rate (3/4 of a 5 fps period here), not
    to the 5 s TaskNet timeout: with a responder that never answers, each frame goes out no-TaskNet,
    marked "deadline", after one query of its own (none retried, none left piling up)."""
    no_champion_yet("stall-bot")
    stalled = StalledResponder(open_session())
    got: list[wire.Detections] = []
    watcher = open_session()
    sub = watcher.declare_subscriber(keys.detections("stall-bot"), lambda s: got.append(wire.decode(s.payload.to_bytes(), wire.Detections)))
    cfg = AgentConfig(robot_id="stall-bot", k=5, cache_dir=str(tmp_path / "cache"), tasknet_timeout_s=5.0, fps=5.0,
                      tasknet_startup_wait_s=5.0, health_interval_s=0.5)
    source = _frames(4)
    source.fps = cfg.fps
    agent = Agent(cfg, open_session(), source).start()
    try:
        agent.run()
        assert _until(lambda: len(got) == 4), len(got)
        assert all(d.mode == "none" and d.tasknet_error == "deadline" for d in got), [(d.mode, d.tasknet_error) for d in got]
        assert len(stalled.held) == 4  # one query per frame
    finally:
        agent.stop()
        sub.undeclare()
        stalled.close()


def test_detections_carry_the_no_tasknet_mark_on_the_wire():
    d = wire.Detections("r1", 3, "sim:3", "none", 80, 60, 1.5, tasknet_error="no_responder")
    assert wire.decode(wire.encode(d)).tasknet_error == "no_responder"
    assert wire.decode(wire.encode(wire.Detections("r1", 3, "sim:3", "tasknet", 80, 60, 1.5))).tasknet_error is None
