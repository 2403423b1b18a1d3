"""The agent's collaborators, in-process (no router): the frame loop takes a new adapter only
between two frames and the report's evaluation restarts with it; the adapter updater follows
its onboarding job from job-status messages; the timeline hands out copies."""
from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np

from perception_common.samples import Sample
from perception_common.transport import wire
from robot_agent.adapter_cache import Installed
from robot_agent.adapter_updater import AdapterUpdater
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig
from robot_agent.sources import Frame
from robot_agent.timeline import Timeline

PROPOSALS = np.tile(np.array([[0.5, 0.5, 0.2, 0.5, 0.9, 0.8, 0.1]], np.float32), (4, 1))


class _Refiner:
    def detect(self, image, proposals):
        return np.array([[10, 10, 50, 90]], np.float32), np.array([0.9], np.float32), np.array([0])


class _TaskNet:
    """In-process proposals; while answering for frame ``offer_at`` it offers an adapter, i.e.
    in the middle of that frame."""

    def __init__(self, slot, offer_at: int):
        self.slot, self.offer_at, self.calls = slot, offer_at, 0

    def propose(self, image, k, deadline_s=None):
        if self.calls == self.offer_at:
            assert self.slot.offer(Installed(1, "ab" * 32, _Refiner()))
        self.calls += 1
        return PROPOSALS, None


def _frame(i: int) -> Frame:
    image = np.zeros((240, 320, 3), np.uint8)
    truth = Sample(image, np.array([[100, 60, 164, 180]], np.float32), np.array([0]))
    return Frame(i, image, f"test:{i}", truth)


def _config(tmp_path, **kw) -> AgentConfig:
    return AgentConfig(robot_id="r1", cache_dir=str(tmp_path / "cache"), publish_detections=False, **kw)


def test_an_adapter_offered_mid_frame_takes_over_at_the_next_one(tmp_path):
    agent = Agent(_config(tmp_path), None, iter(()), tasknet=SimpleNamespace())
    agent.frame_loop.tasknet = _TaskNet(agent.adapters.slot, offer_at=2)
    modes = [agent.process(_frame(i)).mode for i in range(5)]
    assert modes == ["tasknet", "tasknet", "tasknet", "adapted", "adapted"]
    report = agent.report
    assert report.frames == 5 and report.adapted_frames == 2 and report.refine_failures == 0
    # the evaluation holds only the frames since the swap, each with both detectors
    assert len(report.eval.truth) == len(report.eval.tasknet) == len(report.eval.adapted) == 2
    installed = [e for e in agent.timeline.events() if e["event"] == "adapter_installed"]
    assert [(e["version"], e["frame"]) for e in installed] == [(1, 3)]
    s = agent.summary()
    assert s["adapter_version"] == 1 and s["metrics"]["frames"] == 2 and "adapted" in s["metrics"]


def _status(job_id: int, state: str, outcome: str | None = None):
    payload = wire.encode(wire.JobStatus("r1", job_id, state, 1.0, outcome=outcome))
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload))


def test_the_updater_follows_its_onboarding_job(tmp_path):
    updater = AdapterUpdater(_config(tmp_path), "r1", None, Timeline(), threading.Event())
    old, new = Installed(1, "ab" * 32, None), Installed(2, "cd" * 32, None)
    assert updater.wait_over(old)  # no job followed: any adapter ends the wait
    assert not updater.wait_over(None)
    updater.slot.offer(old)
    updater.follow_job(7)
    assert updater.job_id == 7 and not updater.wait_over(old) and updater.wait_over(new)
    updater._on_job_status(_status(6, "failed"))  # another job's end
    updater._on_job_status(_status(7, "running"))
    updater._on_job_status(_status(7, "succeeded", "champion"))  # its adapter is on its way
    assert not updater.wait_over(old)
    updater._on_job_status(_status(7, "succeeded", "kept"))  # ended without a new champion
    assert updater.wait_over(old)
    assert [e["event"] for e in updater.timeline.events()] == ["job_succeeded", "job_succeeded"]


def test_the_timeline_hands_out_copies():
    timeline = Timeline()
    timeline.record("start")
    events = timeline.events()
    timeline.record("stop", why="test")
    assert [e["event"] for e in events] == ["start"]
    assert [e["event"] for e in timeline.events()] == ["start", "stop"] and timeline.events()[1]["why"] == "test"
