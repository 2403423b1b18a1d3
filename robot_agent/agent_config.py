"""The robot agent's settings (``AgentConfig``): one field per ``fleet agent`` flag
(fleet/cli/config_flags.py), checked at start so a bad value fails before the first frame."""
from __future__ import annotations

from dataclasses import dataclass

from perception_common.transport.zenoh_config import DEFAULT_ROUTER_ENDPOINT
from robot_agent.rmw_zenoh import check_topic

REFINERS = ("auto", "onnx", "torch")


@dataclass
class AgentConfig:
    robot_id: str = ""
    router: str = DEFAULT_ROUTER_ENDPOINT
    source: str = "sim"  # sim | folder:PATH | video:PATH | camera:INDEX | rosbag:PATH[:TOPIC] | ros:TOPIC (a bare path: folder or video)
    loop: bool = False  # loop a folder source (benchmarks)
    environment: str = ""  # simulated environment (source sim, and the onboarding metadata)
    seed: int = 100_000  # first simulated frame seed (keep it apart from the onboarding seeds)
    frames: int | None = None  # stop after this many frames (None: until stopped / source ends)
    fps: float | None = None  # pace of the source (None: as fast as processed)
    k: int = 30  # TaskNet proposals per frame (the adapter was trained with this k)
    cache_dir: str = "fleet-data/agents"  # last good adapter: <cache_dir>/<robot>/
    tasknet_timeout_s: float = 5.0
    tasknet_startup_wait_s: float = 2.0  # once, at start: wait this long for a first TaskNet responder
    tasknet_discovery_wait_s: float = 0.0  # per frame, with no responder announced (0: mark it "no TaskNet" at once)
    tasknet_threshold: float = 0.75  # paper's rho_c for the TaskNet baseline
    r2snet_threshold: float = 0.5  # paper's rho_c after refinement
    nms_iou: float = 0.5
    precision: str = "auto"  # BFNet arithmetic: float32 | bfloat16 | auto = bfloat16 where the CPU does it natively (r2snet.refine.RefineConfig)
    publish_detections: bool = True
    health_interval_s: float = 1.0
    onboard: str | None = None  # upload these samples first: a COCO/VOC/YOLO folder, or "sim:N"
    onboard_seed: int = 0  # seed of "sim:N" onboarding samples
    onboard_convert: bool = True  # convert VOC/YOLO to COCO here (False: the orchestrator does)
    wait_champion_s: float = 0.0  # > 0: wait up to this long for the onboarding job's new adapter (or its end), then count `frames`
    waiting_fps: float | None = 2.0  # pace while waiting for the adapter (leaves CPU to the worker)
    report: str | None = None  # write summary() as JSON here at exit
    examples: int = 0  # keep this many example frames (image + both detections) for the report
    torch_threads: int | None = 1  # threads of the refiner (torch or onnxruntime)
    connect_timeout_ms: int = 10_000
    credentials: str = ""  # identity folder (fleet credentials issue robot ID): mutual TLS + signed adapters only; "" = plain TCP (tests only)
    refiner: str = "auto"  # R2SNet on onnx (onnxruntime, torch never imported; docs/onnx.md) | torch | auto = onnx where onnxruntime is installed (faster, docs/results.md)
    ros_topic: str = ""  # also publish vision_msgs/msg/Detection2DArray on this ROS 2 topic over rmw_zenoh keys ("" = off; docs/ros2.md)
    ros_domain: int = 0  # ROS_DOMAIN_ID of the ROS 2 graph (ros_topic and the ros: source)
    ros_frame_id: str = "camera"  # header.frame_id of the detections when the frame source gives none

    def __post_init__(self) -> None:
        # lazy: loads numpy, which importing this module does not
        from r2snet.refine import PRECISIONS

        if self.precision not in PRECISIONS:  # fail at start, not when the first adapter arrives
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.refiner not in REFINERS:
            raise ValueError(f"refiner must be one of {REFINERS}, got {self.refiner!r}")
        if self.ros_topic:
            check_topic(self.ros_topic)
