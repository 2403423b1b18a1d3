"""The robot agent's settings (``AgentConfig``): one field per ``fleet agent`` flag
(perception_common/config.py), checked when built so a bad value fails before the first frame."""
from __future__ import annotations

from dataclasses import dataclass

from perception_common.config import check_types, require, require_valid, setting
from perception_common.transport import keys
from perception_common.transport.zenoh_config import DEFAULT_ROUTER_ENDPOINT
from robot_agent.rmw_zenoh import ROS_DISTROS, check_topic

__all__ = ["REFINERS", "AgentConfig"]

REFINERS = ("auto", "onnx", "torch")


@dataclass
class AgentConfig:
    robot_id: str = setting("", "robot id (A-Z a-z 0-9 _ -); required to run", flag="--robot")
    router: str = setting(DEFAULT_ROUTER_ENDPOINT, "Zenoh router endpoint(s), comma-separated: failover order", repeatable=True)
    source: str = setting("sim", "sim | folder:PATH | video:PATH | camera:INDEX | rosbag:PATH[:TOPIC] | ros:TOPIC (a bare path: folder or video)")
    loop: bool = setting(False, "loop a folder source (benchmarks)")
    environment: str = setting("", "simulated environment (source sim, and the onboarding metadata)")
    seed: int = setting(100_000, "first simulated frame seed (keep it apart from the onboarding seeds)")
    frames: int | None = setting(None, "stop after this many frames (None: until stopped / source ends)")
    fps: float | None = setting(None, "pace of the source (None: as fast as processed)")
    k: int = setting(30, "TaskNet proposals per frame (the adapter was trained with this k)")
    cache_dir: str = setting("fleet-data/agents", "last good adapter: <cache_dir>/<robot>/")
    champion_resolve_s: float = setting(3.0, "at start: wait this long for the registry's champion; the cached adapter runs "
                                             "only if it is the champion or none can be had (robot_agent/adapter_updater.py)")
    tasknet_timeout_s: float = setting(5.0, "per frame: wait this long for the TaskNet's proposals")
    tasknet_deadline_s: float | None = setting(
        None, "per frame: an answer not in by then and the frame goes out no-TaskNet (\"deadline\"); "
              "none: 3/4 of the frame period (1/fps), at least 0.1 s, else tasknet_timeout_s; never above tasknet_timeout_s")
    tasknet_startup_wait_s: float = setting(2.0, "once, at start: wait this long for a first TaskNet responder")
    tasknet_discovery_wait_s: float = setting(0.0, 'per frame, with no responder announced (0: mark it "no TaskNet" at once)')
    tasknet_threshold: float = setting(0.75, "paper's rho_c for the TaskNet baseline")
    r2snet_threshold: float = setting(0.5, "paper's rho_c after refinement")
    nms_iou: float = setting(0.5, "IoU above which non-maximum suppression drops the lower-scored box")
    precision: str = setting(
        "auto",
        "BFNet arithmetic: float32 | bfloat16 | auto = bfloat16 where the CPU does it natively (r2snet.refine.RefineConfig)")
    publish_detections: bool = setting(True, "publish each frame's detections on the robot's Zenoh key")
    health_interval_s: float = setting(1.0, "publish the agent's health this often")
    onboard: str | None = setting(None, 'upload these samples first: a COCO/VOC/YOLO folder, or "sim:N"')
    onboard_seed: int = setting(0, 'seed of "sim:N" onboarding samples')
    onboard_convert: bool = setting(True, "convert VOC/YOLO to COCO here (False: the orchestrator does)")
    orchestrator_wait_s: float = setting(30.0, "with --onboard: wait this long for an orchestrator on the network, then give up")
    wait_champion_s: float = setting(0.0, "> 0: wait up to this long for the onboarding job's new adapter (or its end), then count `frames`")
    waiting_fps: float | None = setting(2.0, "pace while waiting for the adapter (leaves CPU to the worker)")
    report: str | None = setting(None, "write summary() as JSON here at exit")
    examples: int = setting(0, "keep this many example frames (image + both detections) for the report")
    torch_threads: int | None = setting(1, "threads of the refiner (torch or onnxruntime)")
    connect_timeout_ms: int = setting(10_000, "how long to wait for the router at start")
    credentials: str = setting(
        "",
        'identity folder (fleet credentials issue robot ID): mutual TLS + signed adapters only; "" = plain TCP (tests only)')
    refiner: str = setting(
        "auto",
        "R2SNet on onnx (onnxruntime, torch never imported; docs/onnx.md) | torch | auto = onnx where onnxruntime is installed (faster, docs/results.md)")
    ros_topic: str = setting("", 'also publish vision_msgs/msg/Detection2DArray on this ROS 2 topic over rmw_zenoh keys ("" = off; docs/ros2.md)')
    ros_domain: int = setting(0, "ROS_DOMAIN_ID of the ROS 2 graph (ros_topic and the ros: source)")
    ros_frame_id: str = setting("camera", "header.frame_id of the detections when the frame source gives none")
    ros_distro: str = setting("jazzy", "rmw_zenoh key and token formats of this ROS 2 distribution (jazzy: Jazzy and later; docs/ros2.md)",
                              choices=ROS_DISTROS)
    record: str = setting("", 'keep a bounded recording of the frames (image, TaskNet proposals, detections) in this folder, '
                              'for labelling ("" = off; perception_common/recording.py, docs/operations.md)')
    record_max_frames: int = setting(2000, "the recording holds at most this many frames (the oldest leave first)")
    record_max_bytes: int = setting(512 * 2**20, "the recording holds at most this many bytes (the oldest frames leave first)")
    record_every: int = setting(1, "record every N-th frame")
    record_queue: int = setting(16, "frames waiting for the recording's writer; more are dropped from the recording, never waited for")
    record_compress: bool = setting(False, "compress the recorded PNGs (OpenCV's default: about 5 ms of CPU a 320x240 frame, against 0.4 ms uncompressed, for about half the bytes)")
    record_nice: int = setting(10, "the recording's writer thread runs this many nice steps below the agent (Linux; 0: at the agent's priority)")
    record_on_drift: bool = setting(False, "with --record: start recording only once the drift signal recommends re-adaptation")
    drift_window: int = setting(200, "frames in the drift score's sliding window (robot_agent/drift.py)")
    drift_threshold: float = setting(0.25, 'drift score (largest PSI) from which "re-adaptation recommended" is reported')
    drift_pool_frames: int = setting(200, "onboarding frames whose TaskNet proposals are the drift reference (0: no drift signal)")

    def __post_init__(self) -> None:
        from r2snet.refine import PRECISIONS

        check_types(self)
        if self.robot_id:  # "" until the command line names it (fleet agent --robot)
            require_valid(self, "robot_id", lambda v: keys.check_id(v, "robot id"))
        require(self, "k", self.k >= 1, "must be >= 1")
        for name in ("tasknet_threshold", "r2snet_threshold", "nms_iou"):
            require(self, name, 0.0 <= getattr(self, name) <= 1.0, "must lie in [0, 1]")
        require(self, "tasknet_timeout_s", self.tasknet_timeout_s > 0, "must be > 0")
        for name in ("champion_resolve_s", "orchestrator_wait_s"):
            require(self, name, getattr(self, name) > 0, "must be > 0")
        require(self, "tasknet_deadline_s", self.tasknet_deadline_s is None or self.tasknet_deadline_s > 0, "must be > 0 or none")
        for name in ("tasknet_startup_wait_s", "tasknet_discovery_wait_s", "wait_champion_s",
                     "connect_timeout_ms", "examples", "onboard_seed"):
            require(self, name, getattr(self, name) >= 0, "must be >= 0")
        for name in ("fps", "waiting_fps"):
            require(self, name, getattr(self, name) is None or getattr(self, name) > 0, "must be > 0 or none")
        require(self, "health_interval_s", self.health_interval_s > 0, "must be > 0")
        require(self, "frames", self.frames is None or self.frames >= 0, "must be >= 0 or none")
        require(self, "torch_threads", self.torch_threads is None or self.torch_threads >= 1, "must be >= 1 or none")
        # fail at start, not when the first adapter arrives
        require(self, "precision", self.precision in PRECISIONS, f"must be one of {', '.join(PRECISIONS)}")
        require(self, "refiner", self.refiner in REFINERS, f"must be one of {', '.join(REFINERS)}")
        require(self, "ros_domain", 0 <= self.ros_domain <= 232, "must lie in [0, 232] (ROS_DOMAIN_ID)")
        if self.ros_topic:
            require_valid(self, "ros_topic", check_topic)
        if self.ros_topic and self.credentials and self.robot_id:  # the router grants only these ROS keys
            require(self, "ros_topic", keys.ros_name_of(self.robot_id) is not None and self.ros_topic.startswith(f"/{self.robot_id}/"),
                    "in a secured fleet must lie in the robot's namespace /<robot>/..., the robot id being a ROS 2 name (docs/ros2.md)")
        for name in ("record_max_frames", "record_max_bytes", "record_every", "record_queue", "drift_window"):
            require(self, name, getattr(self, name) >= 1, "must be >= 1")
        require(self, "drift_pool_frames", self.drift_pool_frames >= 0, "must be >= 0")
        require(self, "drift_threshold", self.drift_threshold > 0, "must be > 0")
        require(self, "record_nice", 0 <= self.record_nice <= 19, "must lie in [0, 19]")
        require(self, "record_on_drift", not self.record_on_drift or bool(self.record), "needs record (a folder)")

    def tasknet_deadline(self) -> float:
        """Seconds a frame waits for the TaskNet at most. Tied to the frame period, with room
        left in it for refining and publishing, so a cloud that answers late (or not at all: a
        link down, a flooded responder) costs frames their TaskNet answer, never the frame rate."""
        if self.tasknet_deadline_s is not None:
            return min(self.tasknet_deadline_s, self.tasknet_timeout_s)
        if self.fps:
            return min(max(0.75 / self.fps, 0.1), self.tasknet_timeout_s)
        return self.tasknet_timeout_s
