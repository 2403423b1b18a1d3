"""The robot agent (`fleet agent --robot ID`): frames in, door detections out.

Three collaborators, composed here:
- ``FrameLoop`` (robot_agent/frame_loop.py): source -> TaskNet query -> refine -> publish on
  keys.detections(robot); the adapter in force changes only between two frames;
- ``AdapterUpdater`` (robot_agent/adapter_updater.py): the cached adapter at start, then fetch,
  trust check, cache and hot swap of each new champion, on a background thread;
- ``AgentReport`` (robot_agent/agent_report.py): evaluation on frames with ground truth, health
  on keys.health(robot) about once a second, Prometheus metrics, ROS 2 output, the summary.

Around them: a liveliness token on keys.robot_presence(robot) while the agent runs, and the
timeline of what happened (robot_agent/timeline.py).

Threads: the caller's thread runs ``start``, ``run`` (every frame), ``stop`` and ``summary``;
the frame loop and the report's evaluation, counters and health are touched only there. The
fetch thread (AdapterUpdater) loads adapters and offers them to the ``AdapterSlot``; the frame
loop takes the offered one at the start of a frame (``AdapterSlot.for_frame``, under the slot's
lock), so a swap happens between two frames and a frame never sees half of one. Zenoh's
callback threads only queue fetches, record events and mark the followed job done. What they
share is locked where it lives: the slot, the timeline, the fetch errors and the followed job.
``stop_event`` (set by ``stop`` or by the entry point's signal handler) ends the frame loop and
cancels a fetch under way.

robot_agent never imports fleet: the frame source (e.g. the simulated stream) is passed in.
"""
from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cloud_tasknet.client import TaskNetClient
from perception_common.transport import keys, wire
from perception_common.transport.entities import undeclare_all
from robot_agent.adapter_updater import AdapterUpdater
from robot_agent.agent_config import AgentConfig
from robot_agent.agent_report import AgentReport
from robot_agent.frame_loop import FrameLoop
from robot_agent.sources import Frame, FrameSource
from robot_agent.timeline import Timeline

__all__ = ["Agent"]


class Agent:
    """One robot: builds its frame loop, adapter updater and report, and starts and stops them
    in order. ``frame_loop``, ``adapters``, ``report`` and ``timeline`` are public: the CLI and
    the tests read the counters, the slot and the events there."""

    def __init__(self, config: AgentConfig, session: Any, source: FrameSource, tasknet: Any | None = None,
                 refiner_loader: Callable[[bytes], Any] | None = None):
        self.config = config
        self.robot_id = keys.check_id(config.robot_id, "robot id")
        self.session = session
        self.stop_event = threading.Event()
        self.timeline = Timeline()
        owns_tasknet = tasknet is None
        if tasknet is None:
            tasknet = TaskNetClient(session, timeout_s=config.tasknet_timeout_s, client_id=self.robot_id,
                                    discovery_wait_s=config.tasknet_discovery_wait_s)
        self.adapters = AdapterUpdater(config, self.robot_id, session, self.timeline, self.stop_event, refiner_loader)
        self.report = AgentReport(config, self.robot_id, self.adapters, self.timeline)
        self.frame_loop = FrameLoop(config, self.robot_id, source, tasknet, owns_tasknet, self.adapters, self.report,
                                    self.stop_event)
        self._presence = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Agent:
        self.timeline.record("start")
        self.adapters.load_cached()
        self.frame_loop.start(self.session)
        self.report.start(self.session)
        self.adapters.start()
        self._presence = self.session.liveliness().declare_token(keys.robot_presence(self.robot_id))
        self.frame_loop.wait_for_tasknet()
        return self

    def stop(self) -> None:
        self.stop_event.set()
        self.adapters.stop()
        undeclare_all([self._presence])
        self._presence = None
        self.report.stop()
        self.frame_loop.stop()

    def __enter__(self) -> Agent:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def follow_job(self, job_id: int) -> None:
        """``run`` waits for this onboarding job's adapter (AdapterUpdater.follow_job)."""
        self.adapters.follow_job(job_id)

    def process(self, frame: Frame) -> wire.Detections:
        return self.frame_loop.process(frame)

    def run(self) -> int:
        return self.frame_loop.run()

    def summary(self) -> dict:
        return self.report.summary(self.frame_loop.run_s)

    def write_report(self, path: str | Path) -> Path:
        return self.report.write_report(path, self.frame_loop.run_s)
