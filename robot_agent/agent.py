"""The robot agent (`fleet agent --robot ID`): frames in, door detections out.

Per frame::

    source -> image --TaskNetClient.propose(image, k)--> proposals [k, 7]
           adapter installed?  yes: R2SNet refine + NMS + conf >= r2snet_threshold   (mode "adapted")
                               no:  TaskNet NMS + conf >= tasknet_threshold          (mode "tasknet")
           -> Detections on keys.detections(robot)

Around it:
- presence: a liveliness token on keys.robot_presence(robot) while it runs;
- adapters: on a ChampionAnnouncement (keys.adapter_champion(robot)), and once at start, a
  background thread fetches the adapter in chunks from the orchestrator
  (keys.adapter_fetch(robot)), verifies its sha256 and, with credentials, its fleet signature
  and registry listing (robot_agent/adapter_trust.py), loads it, stores it as the last good
  adapter on disk (``AdapterCache``) and offers it to the ``AdapterSlot``; the frame loop
  swaps it in between two frames, so no frame waits and none is lost;
- start-up: the cached adapter is loaded first, so a robot restarts working with its last good
  adapter even while the orchestrator is unreachable;
- no responder: TaskNet discovery runs in the background (liveliness), so during a responder
  outage a frame does not wait for one: it is published at once with mode "none" and
  ``tasknet_error`` "no_responder", and the frame rate holds (benchmarks/bench_agent_outage.py);
  only start-up waits once, up to ``tasknet_startup_wait_s``, for a first responder;
- health on keys.health(robot) about once a second;
- evaluation: when frames carry ground truth (the simulator), the agent also accumulates the
  TaskNet baseline and the adapted detections of every frame since the last swap, so it can
  report both metrics on frames it never uploaded (``summary()``).

robot_agent never imports fleet: the frame source (e.g. the simulated stream) is passed in.
"""
from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cloud_tasknet.client import TaskNetClient
from perception_common.runtime import metrics
from perception_common.transport import keys, wire
from r2snet.recalibrated import recalibrated_detections
from r2snet.refine import check_proposals
from robot_agent.adapter_cache import AdapterCache, AdapterSlot, Installed
from robot_agent.adapter_fetch import AdapterFetchError, fetch_adapter
from robot_agent.adapter_trust import UntrustedAdapter, trust_from_credentials
from robot_agent.agent_config import AgentConfig
from robot_agent.cloud_rejoin import CloudRejoin
from robot_agent.detection import (DetectorEvaluation, adapted_threshold, default_refiner_loader, tasknet_detections,
                                   threshold)
from robot_agent.onnx_refiner import agent_onnx_refiner
from robot_agent.rmw_zenoh import RosDetectionPublisher
from robot_agent.sources import Frame, FrameSource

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


class Agent:
    EVAL_MAX_FRAMES = 5000  # ground-truth frames kept for the metrics (memory stays bounded)

    def __init__(self, config: AgentConfig, session: Any, source: FrameSource, tasknet: Any | None = None,
                 refiner_loader: Callable[[bytes], Any] | None = None):
        self.config = config
        self.robot_id = keys.check_id(config.robot_id, "robot id")
        self.session = session
        self.source = source
        self._owns_tasknet = tasknet is None
        if tasknet is None:
            tasknet = TaskNetClient(session, timeout_s=config.tasknet_timeout_s, client_id=self.robot_id,
                                    discovery_wait_s=config.tasknet_discovery_wait_s)
        self.tasknet = tasknet
        self.load_refiner = refiner_loader or self._load_refiner
        self.cache = AdapterCache(Path(config.cache_dir) / self.robot_id)
        self.trust = trust_from_credentials(config.credentials, self.robot_id)
        self.slot = AdapterSlot()
        self.eval = DetectorEvaluation()
        self.examples: list[dict] = []
        self.stop_event = threading.Event()
        self.job_done = threading.Event()  # our onboarding job ended without moving the champion
        self.job_id: int | None = None  # set after onboarding, to follow its status
        self.frames = 0
        self.adapted_frames = 0
        self.tasknet_failures = 0
        self.refine_failures = 0  # frames the adapter failed on (they got the TaskNet baseline)
        self.fetch_errors: list[str] = []
        self.events: list[dict] = []  # timeline: start, onboarded, champion announced/installed
        self.t0 = time.monotonic()
        self._fetch_q: queue.Queue = queue.Queue()
        self._entities: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._det_pub = None
        self._health_pub = None
        self._ros_pub = None  # vision_msgs Detection2DArray on config.ros_topic (robot_agent/rmw_zenoh.py)
        self._last_health = 0.0
        self._fps_window: list[float] = []
        self._frame_ms: list[float] = []
        self._current: Installed | None = None
        self._last_tasknet_error: str | None = None  # the running outage's cause (logged once)

    def _load_refiner(self, data: bytes) -> Any:
        if self.config.refiner != "torch":  # onnxruntime: this process never imports torch
            refiner = agent_onnx_refiner(data, self.cache.folder / "onnx", self.config)
            if refiner is not None:  # None: "auto" without onnxruntime, or its load failed (logged)
                return refiner
        # torch is imported only once there is an adapter: a robot on the TaskNet baseline
        # stays small (see benchmarks/bench_fleet_throughput.py for its RSS). Its thread count
        # is the entry point's (fleet/cli/agent.py sets OMP_NUM_THREADS before that import).
        refiner = default_refiner_loader(data, self.config.nms_iou, self.config.precision)
        log.info("adapter loaded: BFNet in %s, %s convolutions prepacked", getattr(refiner, "precision", "?"),
                 getattr(refiner, "packed_layers", "?"))
        return refiner

    def _event(self, name: str, **extra: Any) -> None:
        self.events.append({"event": name, "t": round(time.monotonic() - self.t0, 3), **extra})

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "Agent":
        self._event("start")
        cached = self.cache.load()
        if cached is not None:
            try:
                if self.trust is not None:  # re-verified at every start (adapter_trust.py)
                    self.trust.check_signature(cached.version, cached.sha256, cached.meta.get("signature"))
                self.slot.offer(Installed(cached.version, cached.sha256, self.load_refiner(cached.data)))
                self._event("cached_adapter", version=cached.version)
                log.info("agent %s: loaded cached adapter v%s", self.robot_id, cached.version,
                         extra={"event": "cached_adapter", "version": cached.version})
            except Exception as e:  # a cache that no longer loads is ignored, not fatal
                log.warning("cached adapter unusable: %s", e)
        s = self.session
        self._det_pub = s.declare_publisher(keys.detections(self.robot_id))  # DROP: a slow viewer must not stall frames
        self._health_pub = s.declare_publisher(keys.health(self.robot_id))
        if self.config.ros_topic:
            self._ros_pub = RosDetectionPublisher(s, self.config.ros_topic, f"door_agent_{self.robot_id.replace('-', '_')}",
                                                  self.config.ros_domain)
        self._entities.append(s.declare_subscriber(keys.adapter_champion(self.robot_id), self._on_champion))
        self._entities.append(s.declare_subscriber(keys.job_status(self.robot_id), self._on_job_status))
        t = threading.Thread(target=self._fetch_loop, name="adapter-fetch", daemon=True)
        t.start()
        self._threads.append(t)
        self._fetch_q.put(("champion", None))  # catch up on a champion announced while we were away
        self._entities.append(CloudRejoin(s, self._catch_up))  # ... and again whenever the cloud is back in view
        self._entities.append(s.liveliness().declare_token(keys.robot_presence(self.robot_id)))
        self._wait_for_tasknet()
        return self

    def _catch_up(self) -> None:
        self._event("orchestrator_seen")
        self._fetch_q.put(("champion", None))

    def _wait_for_tasknet(self) -> None:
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
        self.stop_event.set()
        self._fetch_q.put(None)
        for t in self._threads:
            t.join(timeout=15)
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception:
                pass
        self._entities.clear()
        self._publish_health("stopped")
        if self._ros_pub is not None:
            self._ros_pub.close()
        for p in (self._det_pub, self._health_pub):
            try:
                if p is not None:
                    p.undeclare()
            except Exception:
                pass
        self.source.close()
        if self._owns_tasknet:
            self.tasknet.close()

    def __enter__(self) -> "Agent":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # ------------------------------------------------------------------ adapters
    def _on_champion(self, sample: Any) -> None:
        try:
            ann = wire.decode(sample.payload.to_bytes(), wire.ChampionAnnouncement)
        except wire.WireError as e:
            log.warning("bad champion announcement: %s", e)
            return
        self._event("champion_announced", version=ann.version)
        if ann.robot_id == self.robot_id:
            self._fetch_q.put((str(ann.version), ann.sha256))

    def follow_job(self, job_id: int) -> None:
        """Wait (in ``run``) for this onboarding job: for an adapter newer than the current one,
        or for the job to end without a new champion."""
        self._baseline_version = self.slot.version
        self.job_id = job_id

    def _wait_over(self) -> bool:
        if self.job_done.is_set():
            return True
        cur = self._current
        if cur is None:
            return False
        base = getattr(self, "_baseline_version", None)
        return base is None or cur.version > base

    def _on_job_status(self, sample: Any) -> None:
        try:
            st = wire.decode(sample.payload.to_bytes(), wire.JobStatus)
        except wire.WireError:
            return
        if self.job_id is not None and st.job_id == self.job_id and st.state in ("succeeded", "failed", "cancelled"):
            self._event("job_" + st.state, job=st.job_id, outcome=st.outcome, version=st.version, error=st.error)
            if st.state != "succeeded" or st.outcome != "champion":
                self.job_done.set()

    def _fetch_loop(self) -> None:
        while True:
            item = self._fetch_q.get()
            if item is None or self.stop_event.is_set():
                return
            ref, sha = item
            current = self.slot.version
            if ref.isdigit() and current is not None and int(ref) <= current:
                continue
            try:
                t = time.monotonic()
                adapter = fetch_adapter(self.session, self.robot_id, ref, cancel=self.stop_event)
                if sha is not None and adapter.sha256 != sha:
                    raise AdapterFetchError("checksum", "fetched adapter differs from the announced one")
                if current is not None and adapter.version <= current:
                    continue
                if self.trust is not None:
                    self.trust.check(self.session, adapter.version, adapter.sha256, adapter.meta.get("signature"))
                refiner = self.load_refiner(adapter.data)
                self.cache.store(adapter)  # the last good adapter survives a restart
                if self.slot.offer(Installed(adapter.version, adapter.sha256, refiner)):
                    self._event("adapter_ready", version=adapter.version, fetch_s=round(time.monotonic() - t, 3),
                                bytes=len(adapter.data))
                    log.info("agent %s: adapter v%s fetched and verified (%.1f MiB, %.2fs)", self.robot_id, adapter.version,
                             len(adapter.data) / 2**20, time.monotonic() - t, extra={"event": "adapter_ready", "version": adapter.version})
            except UntrustedAdapter as e:  # not signed for us by the fleet, or not in the registry
                self.fetch_errors.append(f"refused: {e}")
                self._event("adapter_refused", ref=ref, reason=e.code)
                log.warning("adapter refused: %s", e)
            except AdapterFetchError as e:
                if e.code != "not_found":
                    self.fetch_errors.append(str(e))
                    log.warning("adapter fetch failed: %s", e)
            except Exception as e:
                self.fetch_errors.append(f"{type(e).__name__}: {e}")
                log.warning("adapter load failed: %s", e)

    # ------------------------------------------------------------------ frames
    def process(self, frame: Frame) -> wire.Detections:
        """One frame: proposals, refinement or baseline, publication."""
        t = time.monotonic()
        adapter = self.slot.for_frame()  # the only place a new adapter takes over
        if adapter is not self._current:
            self._current = adapter
            self.eval.reset()
            self.adapted_frames = 0
            if adapter is not None:
                self._event("adapter_installed", version=adapter.version, frame=frame.index)
        h, w = frame.image.shape[:2]
        mode, boxes = "none", np.zeros((0, 6), np.float32)
        proposals, tasknet_error = self._tasknet_proposals(frame)  # None + a code: no usable answer (logged)
        if proposals is not None:
            self._last_tasknet_error = None
            base = tasknet_detections(proposals, w, h, self.config.nms_iou)
            refined = None if adapter is None else self._refine(adapter, frame, proposals)
            if refined is not None:
                mode, boxes = "adapted", threshold(refined, adapted_threshold(adapter.refiner, self.config.r2snet_threshold))
                self.adapted_frames += 1
            else:  # no adapter, or it failed on this frame: the TaskNet baseline
                mode, boxes = "tasknet", threshold(base, self.config.tasknet_threshold)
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
        dt = (time.monotonic() - t) * 1000
        self._frame_ms.append(dt)
        stamp = frame.stamp or time.time()  # the capture stamp travels with the detections
        msg = wire.Detections(self.robot_id, frame.index, frame.source_id[:256], mode, w, h, dt,
                              None if adapter is None else adapter.version, stamp, boxes, tasknet_error)
        if self.config.publish_detections:
            self._det_pub.put(wire.encode(msg))
            if self._ros_pub is not None:
                self._ros_pub.publish(boxes, stamp, frame.frame_id or self.config.ros_frame_id)
        metrics.FRAMES.labels(mode).inc()
        metrics.REQUEST_SECONDS.labels("frame").observe(dt / 1000.0)
        if tasknet_error:
            metrics.ERROR_REPLIES.labels("proposals", tasknet_error).inc()
        self.frames += 1
        now = time.monotonic()
        self._fps_window = [x for x in self._fps_window if now - x < 5.0] + [now]
        if now - self._last_health >= self.config.health_interval_s:
            self._publish_health("running")
        return msg

    def _tasknet_proposals(self, frame: Frame) -> tuple[np.ndarray | None, str | None]:
        """(the TaskNet's proposals float32 [n, 7], None) for this frame, or (None, a short code)
        when there is no answer or it is unusable (wrong shape, NaN, out of range: a rogue
        responder); an outage is logged once, not per frame."""
        try:
            proposals, _meta = self.tasknet.propose(frame.image, self.config.k)
            return check_proposals(proposals, "TaskNet reply"), None
        except Exception as e:  # noqa: BLE001 - any bad answer costs this frame only
            self.tasknet_failures += 1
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
        except Exception as e:  # noqa: BLE001 - the frame loop goes on
            self.refine_failures += 1
            log.warning("frame %d: adapter v%s failed (%s); TaskNet baseline used", frame.index, adapter.version, e)
            return None

    def _warn_no_tasknet(self, index: int, code: str, error: Exception) -> None:
        """Log the first frame of each outage (and its cause), not every frame of it."""
        if code != self._last_tasknet_error:
            log.warning("frame %d: no TaskNet answer (%s): %s; frames go out marked no-TaskNet", index, code, error)
        self._last_tasknet_error = code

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
        msg = wire.Health(self.robot_id, state, self.frames, round(self.fps(), 2), self.slot.version,
                          self.tasknet_failures, round(rss_mb(), 1),
                          {"adapted_frames": self.adapted_frames, "fetch_errors": len(self.fetch_errors)}, time.time())
        try:
            self._health_pub.put(wire.encode(msg))
        except Exception:
            pass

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
            before = self._current
            self.process(frame)
            if waiting:
                if not self._wait_over() and t < deadline:
                    if cfg.waiting_fps:
                        self.stop_event.wait(max(0.0, 1.0 / cfg.waiting_fps - (time.monotonic() - t)))
                    continue
                waiting = False
                self._event("evaluating", adapter=None if self._current is None else self._current.version)
                if self._current is None:  # no adapter: evaluate the baseline from here on
                    self.eval.reset()
                    continue
            if self._current is not before:
                counted = 0
            counted += 1
            if cfg.frames is not None and counted >= cfg.frames:
                break
        self.run_s = time.monotonic() - t_run
        return 0

    # ------------------------------------------------------------------ results
    def _adapter_kind(self) -> str | None:
        current = self._current
        return None if current is None else getattr(current.refiner, "kind", None)

    def summary(self) -> dict:
        ft = np.asarray(self._frame_ms or [0.0])
        return {
            "robot_id": self.robot_id, "environment": self.config.environment or None,
            "adapter_version": self.slot.version, "adapter_kind": self._adapter_kind(),
            "frames": self.frames, "adapted_frames": self.adapted_frames,
            "tasknet_failures": self.tasknet_failures, "refine_failures": self.refine_failures,
            "fetch_errors": self.fetch_errors[-5:],
            "run_s": round(getattr(self, "run_s", 0.0), 3),
            "frame_ms_median": round(float(np.median(ft)), 2), "frame_ms_p95": round(float(np.percentile(ft, 95)), 2),
            "rss_mb": round(rss_mb(), 1), "events": self.events,
            "metrics": self.eval.metrics(self.config.tasknet_threshold, self.config.r2snet_threshold),
        }

    def write_report(self, path: str | Path) -> Path:
        """summary() as JSON, and the example frames as PNG + JSON beside it."""
        # lazy: loads OpenCV, which importing this module does not
        import cv2

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        out = self.summary()
        ex_dir = path.parent / f"{path.stem}_examples"
        examples = []
        for i, ex in enumerate(self.examples):
            ex_dir.mkdir(exist_ok=True)
            img_path = ex_dir / f"{i:02d}.png"
            cv2.imwrite(str(img_path), ex["image"])
            examples.append({k: v for k, v in ex.items() if k != "image"} | {"image": str(img_path)})
        out["examples"] = examples
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(out, indent=1, default=float))
        os.replace(tmp, path)
        return path
