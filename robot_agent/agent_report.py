"""What the robot agent reports about itself: the evaluation of its detectors on frames that
carry ground truth (the simulator), health on keys.health(robot) about once a second,
Prometheus metrics, the detections as ROS 2 Detection2DArray (robot_agent/rmw_zenoh.py), and
the summary (``summary()``, ``write_report()``) with its example frames.

Health and the summary also carry the drift signal (robot_agent/drift.py) and the recording's
counters (robot_agent/recorder.py) when the agent has them.

Evaluation: the agent accumulates the TaskNet baseline and the adapted detections of every
frame since the last swap, so it can report both metrics on frames it never uploaded.
"""
from __future__ import annotations

import json
import logging
import math
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from perception_common.private_files import private_dir, write_private
from perception_common.runtime import metrics
from perception_common.transport import keys, wire
from perception_common.transport.entities import undeclare_all
from r2snet.recalibrated import recalibrated_detections
from robot_agent.adapter_cache import Installed
from robot_agent.adapter_updater import AdapterUpdater
from robot_agent.agent_config import AgentConfig
from robot_agent.detection import DetectorEvaluation, adapted_threshold, threshold
from robot_agent.drift import DriftMonitor
from robot_agent.recorder import FrameRecorder
from robot_agent.rmw_zenoh import RosDetectionPublisher
from robot_agent.sources import Frame
from robot_agent.timeline import Timeline

__all__ = ["rss_mb", "AgentReport"]

log = logging.getLogger("robot_agent.agent")


def rss_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


class AgentReport:
    """Fed by the frame loop, on its thread: each frame's detections (``evaluate``,
    ``frame_done``) and each swap (``adapter_installed``); reads the adapter updater's version
    and fetch errors for health and the summary."""

    EVAL_MAX_FRAMES = 5000  # ground-truth frames kept for the metrics (memory stays bounded)
    FRAME_MS_WINDOW = 10_000  # the frame latencies the median and p95 are taken over (the newest)

    def __init__(self, config: AgentConfig, robot_id: str, adapters: AdapterUpdater, timeline: Timeline,
                 drift: DriftMonitor | None = None, recorder: FrameRecorder | None = None):
        self.config = config
        self.drift, self.recorder = drift, recorder
        self.robot_id = robot_id
        self.adapters = adapters
        self.timeline = timeline
        self.eval = DetectorEvaluation()
        self.examples: list[dict] = []
        self.frames = 0
        self.adapted_frames = 0
        self.tasknet_failures = 0
        self.refine_failures = 0  # frames the adapter failed on (they got the TaskNet baseline)
        self.frame_ms: deque[float] = deque(maxlen=self.FRAME_MS_WINDOW)
        self._frame_ms_sum = 0.0  # over every frame: the mean stays exact past the window
        self._health_pub = None
        self._ros_pub = None  # vision_msgs Detection2DArray on config.ros_topic (robot_agent/rmw_zenoh.py)
        self._last_health = 0.0
        self.last_health: wire.Health | None = None  # the latest health message built
        self._fps_window: list[float] = []
        self._current: Installed | None = None  # the adapter in force, as the frame loop last installed it

    # ------------------------------------------------------------------ lifecycle
    def start(self, session: Any) -> None:
        self._health_pub = session.declare_publisher(keys.health(self.robot_id))
        if self.config.ros_topic:
            self._ros_pub = RosDetectionPublisher(session, self.config.ros_topic, keys.ros_node_name(self.robot_id),
                                                  self.config.ros_domain, self.config.ros_distro)
        drift, recorder = self.drift, self.recorder
        if drift is not None:
            metrics.DRIFT_SCORE.set_function(lambda: math.nan if drift.score is None else drift.score)
        if recorder is not None:
            metrics.RECORDING_BYTES.set_function(lambda: float(recorder.store.bytes))

    def stop(self) -> None:
        self._publish_health("stopped")
        if self._ros_pub is not None:
            self._ros_pub.close()
        undeclare_all([self._health_pub])

    # ------------------------------------------------------------------ frames
    def adapter_installed(self, adapter: Installed | None, frame_index: int) -> None:
        """A swap at frame ``frame_index``: the evaluation and the adapted count start afresh."""
        self._current = adapter
        self.eval.reset()
        self.adapted_frames = 0
        if adapter is not None:
            self.timeline.record("adapter_installed", version=adapter.version, frame=frame_index)

    def evaluation_starts(self, adapter: Installed | None) -> None:
        """The wait for an adapter is over: the frames from here on are the evaluated ones (with
        no adapter, the TaskNet baseline's evaluation starts afresh)."""
        self.timeline.record("evaluating", adapter=None if adapter is None else adapter.version)
        if adapter is None:
            self.eval.reset()

    def evaluate(self, frame: Frame, adapter: Installed | None, proposals: np.ndarray, base, refined) -> None:
        """One frame's TaskNet baseline and adapted detections (before their thresholds), kept
        for the metrics when the frame carries ground truth, and as an example frame."""
        h, w = frame.image.shape[:2]
        # A frame the adapter failed on is left out of the metrics (the lists stay aligned).
        if frame.truth is not None and len(self.eval.truth) < self.EVAL_MAX_FRAMES and (adapter is None or refined is not None):
            self.eval.truth.append(frame.truth)
            self.eval.tasknet.append(base)
            if refined is not None:
                self.eval.adapted.append(refined)
                self.eval.thresholds["adapted"] = adapted_threshold(adapter.refiner, self.config.r2snet_threshold)
                recal = getattr(adapter.refiner, "recalibration", None)
                if recal is not None:
                    self.eval.recalibrated.append(
                        recalibrated_detections([proposals], [(w, h)], recal.k, recal.nms_iou, recal.class_bias)[0])
                    self.eval.thresholds["recalibrated"] = recal.threshold
            if adapter is not None and len(self.examples) < self.config.examples:
                self._keep_example(frame, base, refined, adapter.version)

    def frame_done(self, msg: wire.Detections, boxes: np.ndarray, frame: Frame, refine_failed: bool) -> None:
        """A frame published as ``msg``: ROS 2 output, metrics, counters, and health when due."""
        self.frame_ms.append(msg.latency_ms)
        self._frame_ms_sum += msg.latency_ms
        if self.config.publish_detections and self._ros_pub is not None:
            # the frame's exact stamp (a ROS header's, to the nanosecond); the wire's float for the others
            stamp_ns = frame.stamp_ns or round(msg.stamp * 1e9)
            self._ros_pub.publish(boxes, stamp_ns, frame.frame_id or self.config.ros_frame_id)
        metrics.FRAMES.labels(msg.mode).inc()
        metrics.REQUEST_SECONDS.labels("frame").observe(msg.latency_ms / 1000.0)
        if msg.tasknet_error:
            metrics.ERROR_REPLIES.labels("proposals", msg.tasknet_error).inc()
            self.tasknet_failures += 1
        if msg.mode == "adapted":
            self.adapted_frames += 1
        if refine_failed:
            self.refine_failures += 1
        self.frames += 1
        now = time.monotonic()
        self._fps_window = [x for x in self._fps_window if now - x < 5.0] + [now]
        if now - self._last_health >= self.config.health_interval_s:
            self._publish_health("running")

    def drift_recommended(self, frame_index: int) -> None:
        """The drift score just reached its threshold: said once, in the log, the timeline and
        the next health message (which carries it from then on)."""
        status = self.drift.status() if self.drift is not None else {}
        self.timeline.record("drift", frame=frame_index, score=status.get("score"), psi=status.get("psi"))
        log.warning("agent %s: re-adaptation recommended: drift %.3f >= %.3f at frame %d (psi %s)%s", self.robot_id,
                    status.get("score") or 0.0, status.get("threshold") or 0.0, frame_index, status.get("psi"),
                    "; recording starts" if self.recorder is not None and not self.recorder.armed else "",
                    extra={"event": "drift"})
        self._last_health = 0.0  # published with the next frame

    def _keep_example(self, frame: Frame, base, refined, version: int) -> None:
        def rows(det, conf):
            return threshold(det, conf).tolist() if det is not None else []

        self.examples.append({"frame": frame.index, "source_id": frame.source_id, "image": frame.image,
                              "truth": np.concatenate([frame.truth.boxes, frame.truth.labels[:, None]], 1).tolist(),
                              "tasknet": rows(base, self.config.tasknet_threshold),
                              "adapted": rows(refined, self.eval.thresholds.get("adapted", self.config.r2snet_threshold)),
                              "adapter_version": version})

    def fps(self) -> float:
        w = self._fps_window
        return 0.0 if len(w) < 2 else (len(w) - 1) / max(w[-1] - w[0], 1e-6)

    def _publish_health(self, state: str) -> None:
        self._last_health = time.monotonic()
        if self._health_pub is None:
            return
        detail = {"adapted_frames": self.adapted_frames, "fetch_errors": self.adapters.fetch_error_count}
        if self.drift is not None:
            detail |= {"drift": self.drift.score, "drift_recommended": self.drift.recommended}
        if self.recorder is not None:
            detail |= {"recorded": self.recorder.recorded, "record_dropped": self.recorder.dropped}
        msg = wire.Health(self.robot_id, state, self.frames, round(self.fps(), 2), self.adapters.slot.version,
                          self.tasknet_failures, round(rss_mb(), 1), detail, time.time())
        self.last_health = msg
        try:
            self._health_pub.put(wire.encode(msg))
        except Exception:
            pass

    # ------------------------------------------------------------------ results
    def _adapter_kind(self) -> str | None:
        current = self._current
        return None if current is None else getattr(current.refiner, "kind", None)

    def summary(self, run_s: float) -> dict:
        ft = np.asarray(self.frame_ms or [0.0])  # the newest FRAME_MS_WINDOW frames
        return {
            "robot_id": self.robot_id, "environment": self.config.environment or None,
            "adapter_version": self.adapters.slot.version, "adapter_kind": self._adapter_kind(),
            "frames": self.frames, "adapted_frames": self.adapted_frames,
            "tasknet_failures": self.tasknet_failures, "refine_failures": self.refine_failures,
            "fetch_errors": self.adapters.fetch_errors[-5:], "fetch_error_count": self.adapters.fetch_error_count,
            "run_s": round(run_s, 3),
            "frame_ms_median": round(float(np.median(ft)), 2), "frame_ms_p95": round(float(np.percentile(ft, 95)), 2),
            "frame_ms_mean": round(self._frame_ms_sum / max(self.frames, 1), 2), "frame_ms_window": len(self.frame_ms),
            "rss_mb": round(rss_mb(), 1), "events": self.timeline.events(),
            "metrics": self.eval.metrics(self.config.tasknet_threshold, self.config.r2snet_threshold),
            "drift": None if self.drift is None else self.drift.status(),
            "recording": None if self.recorder is None else self.recorder.counters(),
        }

    def write_report(self, path: str | Path, run_s: float) -> Path:
        """summary() as JSON, and the example frames as PNG + JSON beside it."""
        import cv2

        path = Path(path)
        private_dir(path.parent, own_existing=False)  # the robot's camera frames: 0700 / 0600
        out = self.summary(run_s)
        ex_dir = path.parent / f"{path.stem}_examples"
        examples = []
        for i, ex in enumerate(self.examples):
            img_path = private_dir(ex_dir) / f"{i:02d}.png"
            write_private(img_path, cv2.imencode(".png", ex["image"])[1].tobytes(), fsync=False)
            examples.append({k: v for k, v in ex.items() if k != "image"} | {"image": str(img_path)})
        out["examples"] = examples
        return write_private(path, json.dumps(out, indent=1, default=float))
