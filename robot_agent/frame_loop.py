"""The robot agent's frame loop: source -> TaskNet query -> refine -> publish.

Per frame::

    source -> image --TaskNetClient.propose(image, k)--> proposals [k, 7]
           adapter installed?  yes: R2SNet refine + NMS + conf >= r2snet_threshold   (mode "adapted")
                               no:  TaskNet NMS + conf >= tasknet_threshold          (mode "tasknet")
           -> Detections on keys.detections(robot)

The adapter in force is taken from the ``AdapterSlot`` at the start of each frame
(robot_agent/adapter_updater.py), so a new one takes over between two frames. With no
responder, TaskNet discovery runs in the background (liveliness), so during a responder outage
a frame does not wait for one: it is published at once with mode "none" and ``tasknet_error``
"no_responder", and the frame rate holds (benchmarks/bench_agent_outage.py); only start-up
waits once, up to ``tasknet_startup_wait_s``, for a first responder.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from perception_common.transport import keys, wire
from r2snet.refine import check_proposals
from robot_agent.adapter_cache import Installed
from robot_agent.adapter_updater import AdapterUpdater
from robot_agent.agent_config import AgentConfig
from robot_agent.agent_report import AgentReport
from robot_agent.detection import adapted_threshold, tasknet_detections, threshold
from robot_agent.sources import Frame, FrameSource

__all__ = ["FrameLoop"]

log = logging.getLogger("robot_agent.agent")  # the agent's logger, as before the split (log filters keep working)


class FrameLoop:
    """Runs on the caller's thread; ``current`` is the adapter in force for the frame under way."""

    def __init__(self, config: AgentConfig, robot_id: str, source: FrameSource, tasknet: Any, owns_tasknet: bool,
                 adapters: AdapterUpdater, report: AgentReport, stop_event: threading.Event,
                 on_published: Callable[[Frame, np.ndarray | None, wire.Detections], None] | None = None):
        self.config = config
        self.robot_id = robot_id
        self.source = source
        self.tasknet = tasknet
        self._owns_tasknet = owns_tasknet
        self.adapters = adapters
        self.report = report
        self.stop_event = stop_event
        self.on_published = on_published  # after each frame: the drift signal and the recording (robot_agent/agent.py)
        self.run_s = 0.0
        self.current: Installed | None = None
        self._det_pub = None
        self._last_tasknet_error: str | None = None  # the running outage's cause (logged once)
        self._tasknet_deadline_s = config.tasknet_deadline()

    # ------------------------------------------------------------------ lifecycle
    def start(self, session: Any) -> None:
        self._det_pub = session.declare_publisher(keys.detections(self.robot_id))  # DROP: a slow viewer must not stall frames

    def wait_for_tasknet(self) -> None:
        """Give discovery a moment at start, so the first frames are not "no TaskNet" only
        because the responders' liveliness tokens have not arrived yet."""
        wait = getattr(self.tasknet, "wait_for_responders", None)
        if wait is None or self.config.tasknet_startup_wait_s <= 0:
            return
        try:
            wait(1, timeout_s=self.config.tasknet_startup_wait_s)
        except Exception as e:  # no responder yet: frames go out marked "no TaskNet" until one comes
            log.warning("no TaskNet responder at start: %s", e)

    def stop(self) -> None:
        try:
            if self._det_pub is not None:
                self._det_pub.undeclare()
        except Exception:
            pass
        self.source.close()
        if self._owns_tasknet:
            self.tasknet.close()

    # ------------------------------------------------------------------ frames
    def process(self, frame: Frame) -> wire.Detections:
        """One frame: proposals, refinement or baseline, publication."""
        t = time.monotonic()
        adapter = self.adapters.slot.for_frame()  # the only place a new adapter takes over
        if adapter is not self.current:
            self.current = adapter
            self.report.adapter_installed(adapter, frame.index)
        h, w = frame.image.shape[:2]
        mode, boxes = "none", np.zeros((0, 6), np.float32)
        refine_failed = False
        proposals, tasknet_error = self._tasknet_proposals(frame)  # None + a code: no usable answer (logged)
        if proposals is not None:
            self._last_tasknet_error = None
            base = tasknet_detections(proposals, w, h, self.config.nms_iou)
            refined = None if adapter is None else self._refine(adapter, frame, proposals)
            if refined is not None:
                mode, boxes = "adapted", threshold(refined, adapted_threshold(adapter.refiner, self.config.r2snet_threshold))
            else:  # no adapter, or it failed on this frame: the TaskNet baseline
                mode, boxes = "tasknet", threshold(base, self.config.tasknet_threshold)
                refine_failed = adapter is not None
            self.report.evaluate(frame, adapter, proposals, base, refined)
        dt = (time.monotonic() - t) * 1000
        stamp = frame.stamp or time.time()  # the capture stamp travels with the detections
        msg = wire.Detections(self.robot_id, frame.index, frame.source_id[:256], mode, w, h, dt,
                              None if adapter is None else adapter.version, stamp, boxes, tasknet_error)
        if self.config.publish_detections:
            self._det_pub.put(wire.encode(msg))
        self.report.frame_done(msg, boxes, frame, refine_failed)
        if self.on_published is not None:
            self.on_published(frame, proposals, msg)
        return msg

    def _tasknet_proposals(self, frame: Frame) -> tuple[np.ndarray | None, str | None]:
        """(the TaskNet's proposals float32 [n, 7], None) for this frame, or (None, a short code)
        when there is no answer or it is unusable (wrong shape, NaN, out of range: a rogue
        responder); an outage is logged once, not per frame. The query is the frame's own and
        ends at its deadline (``deadline`` when the answer is late): one query in flight at most,
        none left waiting behind the frame."""
        try:
            proposals, _meta = self.tasknet.propose(frame.image, self.config.k, deadline_s=self._tasknet_deadline_s)
            return check_proposals(proposals, "TaskNet reply"), None
        except Exception as e:
            code = str(getattr(e, "code", None) or ("bad_reply" if isinstance(e, ValueError) else "error"))[:64]
            self._warn_no_tasknet(frame.index, code, e)
            return None, code

    def _refine(self, adapter: Installed, frame: Frame, proposals: np.ndarray):
        """R2SNet's (boxes, scores, labels) for this frame, or None (logged) if the refinement
        failed or gave non-finite values: the frame then falls back to the TaskNet baseline."""
        try:
            boxes, scores, labels = adapter.refiner.detect(frame.image, proposals)
            if not (np.isfinite(boxes).all() and np.isfinite(scores).all()):
                raise ValueError("non-finite detections")
            return boxes, scores, labels
        except Exception as e:
            log.warning("frame %d: adapter v%s failed (%s); TaskNet baseline used", frame.index, adapter.version, e)
            return None

    def _warn_no_tasknet(self, index: int, code: str, error: Exception) -> None:
        """Log the first frame of each outage (and its cause), not every frame of it."""
        if code != self._last_tasknet_error:
            log.warning("frame %d: no TaskNet answer (%s): %s; frames go out marked no-TaskNet", index, code, error)
        self._last_tasknet_error = code

    def run(self) -> int:
        """Process frames until the source ends, ``frames`` are done or stop() is called.

        With ``wait_champion_s`` > 0 (the demo), frames are paced at ``waiting_fps`` until an
        adapter is installed, the job ends without a new champion, or the wait runs out; only
        then are ``frames`` counted (so they are all processed with the final adapter)."""
        cfg = self.config
        waiting = cfg.wait_champion_s > 0
        deadline = time.monotonic() + cfg.wait_champion_s
        counted = 0
        t_run = time.monotonic()
        for frame in self.source:
            if self.stop_event.is_set():
                break
            t = time.monotonic()
            before = self.current
            self.process(frame)
            if waiting:
                if not self.adapters.wait_over(self.current) and t < deadline:
                    if cfg.waiting_fps:
                        self.stop_event.wait(max(0.0, 1.0 / cfg.waiting_fps - (time.monotonic() - t)))
                    continue
                waiting = False
                self.report.evaluation_starts(self.current)
                if self.current is None:  # the baseline's evaluation starts with the next frame
                    continue
            if self.current is not before:
                counted = 0
            counted += 1
            if cfg.frames is not None and counted >= cfg.frames:
                break
        self.run_s = time.monotonic() - t_run
        return 0
