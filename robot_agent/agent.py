"""The robot agent (`fleet agent --robot ID`): frames in, door detections out.

Three collaborators, composed here:
- ``FrameLoop`` (robot_agent/frame_loop.py): source -> TaskNet query -> refine -> publish on
  keys.detections(robot); the adapter in force changes only between two frames;
- ``AdapterUpdater`` (robot_agent/adapter_updater.py): the cached adapter at start, then fetch,
  trust check, cache and hot swap of each new champion, on a background thread;
- ``AgentReport`` (robot_agent/agent_report.py): evaluation on frames with ground truth, health
  on keys.health(robot) about once a second, Prometheus metrics, ROS 2 output, the summary.

Around them: a liveliness token on keys.robot_presence(robot) while the agent runs, the
timeline of what happened (robot_agent/timeline.py), and, after each published frame, the drift
signal (``DriftMonitor``, robot_agent/drift.py: the TaskNet's proposals against those of the
onboarding pool) and, with ``--record DIR``, the recording (``FrameRecorder``,
robot_agent/recorder.py: a bounded store, written on its own thread).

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

import logging
import threading
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from cloud_tasknet.client import TaskNetClient
from perception_common.lifecycle import Service
from perception_common.transport import keys, wire
from perception_common.transport.entities import undeclare_all
from robot_agent.adapter_updater import AdapterUpdater
from robot_agent.agent_config import AgentConfig
from robot_agent.agent_report import AgentReport
from robot_agent.drift import DriftMonitor, DriftReference, pool_reference
from robot_agent.frame_loop import FrameLoop
from robot_agent.recorder import FrameRecorder, RecordingStore
from robot_agent.sources import Frame, FrameSource
from robot_agent.timeline import Timeline

__all__ = ["DRIFT_REFERENCE", "Agent"]

log = logging.getLogger("robot_agent.agent")

DRIFT_REFERENCE = "drift_reference.json"  # beside the adapter cache: <cache_dir>/<robot>/


class Agent(Service):
    """One robot: builds its frame loop, adapter updater and report, and starts and stops them
    in order. ``frame_loop``, ``adapters``, ``report``, ``timeline``, ``drift`` and ``recorder``
    (None without ``record``) are public: the CLI and the tests read the counters, the slot and
    the events there."""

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
        self._drift_path = Path(config.cache_dir) / self.robot_id / DRIFT_REFERENCE
        self.drift = DriftMonitor(DriftReference.load(self._drift_path), config.drift_window, config.drift_threshold)
        self.recorder = None if not config.record else FrameRecorder(
            RecordingStore(config.record, config.record_max_frames, config.record_max_bytes), config.record_every,
            config.record_queue, armed=not config.record_on_drift, compress=config.record_compress,
            nice=config.record_nice)
        self.report = AgentReport(config, self.robot_id, self.adapters, self.timeline, self.drift, self.recorder)
        self.frame_loop = FrameLoop(config, self.robot_id, source, tasknet, owns_tasknet, self.adapters, self.report,
                                    self.stop_event, self._published)
        self._presence = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Agent:
        self.timeline.record("start")
        if self.recorder is not None:
            self.recorder.start()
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
        if self.recorder is not None:
            self.recorder.stop()

    def follow_job(self, job_id: int) -> None:
        """``run`` waits for this onboarding job's adapter (AdapterUpdater.follow_job)."""
        self.adapters.follow_job(job_id)

    def learn_drift_reference(self, images: Iterable[np.ndarray]) -> bool:
        """The drift signal's reference from the onboarding pool's ``images`` (up to
        ``drift_pool_frames`` of them, asked of the TaskNet as live frames are), kept beside the
        adapter cache for the next start; False when there is none (no TaskNet answer, or off)."""
        if self.config.drift_pool_frames <= 0:
            return False
        ref = pool_reference(self.frame_loop.tasknet, images, self.config.k, self.config.tasknet_threshold,
                             self.config.drift_pool_frames)
        if ref is None:
            return False
        try:
            ref.save(self._drift_path)
        except OSError as e:  # the signal still runs; only a restart loses it
            log.warning("drift reference not saved (%s)", e)
        self.drift.set_reference(ref)
        self.timeline.record("drift_reference", frames=ref.frames)
        return True

    def _published(self, frame: Frame, proposals: np.ndarray | None, msg: wire.Detections) -> None:
        """After each published frame (the frame loop's thread): the drift signal, then the recording."""
        if proposals is not None and self.drift.observe(proposals):  # True once: the threshold was just reached
            self.report.drift_recommended(frame.index)
            if self.recorder is not None:
                self.recorder.arm()
        if self.recorder is not None:
            self.recorder.offer(frame, proposals, msg)

    def process(self, frame: Frame) -> wire.Detections:
        return self.frame_loop.process(frame)

    def run(self) -> int:
        return self.frame_loop.run()

    def summary(self) -> dict:
        return self.report.summary(self.frame_loop.run_s)

    def write_report(self, path: str | Path) -> Path:
        return self.report.write_report(path, self.frame_loop.run_s)
