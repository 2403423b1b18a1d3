"""`fleet agent --robot ID`: run a robot agent (robot_agent/agent.py).

Frame sources (``--source``): ``sim`` (the simulated environment ``--environment``, built here
from fleet.sim and passed in, since robot_agent never imports fleet), ``folder:PATH``,
``video:PATH``, ``camera:INDEX``, ``rosbag:PATH[:TOPIC]`` (the Image / CompressedImage messages of
a ROS 2 bag), ``ros:TOPIC`` (a live ROS 2 topic over rmw_zenoh; docs/ros2.md), or a bare path
(a folder or a video file). ``--ros-topic /robot/doors`` also publishes the detections as
vision_msgs/msg/Detection2DArray for ROS 2 nodes.
``--onboard SAMPLES`` uploads labelled samples first: a COCO / Pascal VOC / YOLO folder, or
``sim:N`` (N frames rendered from the environment with ``--onboard-seed``); the agent then
keeps the TaskNet's proposals on that pool as its drift reference (robot_agent/drift.py).
``--record DIR`` keeps a bounded recording of the frames for labelling (robot_agent/recorder.py).

Exit codes: 0 ok, 1 runtime failure (no router, orchestrator unreachable), 2 bad input
(bad flags, samples refused by the orchestrator), 3 unknown environment or missing source.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from pathlib import Path

from fleet.sim.environment import load_environment
from perception_common.config import add_config_flags, config_from_args
from perception_common.runtime.service_cli import add_service_flags, service_runtime
from perception_common.runtime.signals import stop_on_signals
from perception_common.sample_formats import iter_samples
from perception_common.transport import keys
from perception_common.transport.zenoh_config import open_client
from robot_agent.agent_config import AgentConfig
from robot_agent.rmw_zenoh import check_topic

__all__ = ["register", "build_source", "onboarding_samples", "learn_drift_reference", "wait_for_orchestrator"]

_BAD_INPUT_CODES = {"bad_request", "bad_robot", "bad_manifest", "bad_format", "too_large", "bad_chunk",
                    "checksum", "bad_samples", "too_few_samples", "no_doors"}


def register(parser: argparse.ArgumentParser) -> None:
    add_config_flags(parser, AgentConfig)
    add_service_flags(parser)
    parser.set_defaults(func=_run)


def build_source(config, session=None):
    """The FrameSource for ``config.source`` (``ros:TOPIC`` needs the agent's open ``session``)."""
    from robot_agent.sources import FolderSource, RosbagSource, RosTopicSource, SampleStream, VideoSource

    spec = config.source
    if spec == "sim":
        from fleet.sim.render import render_frame

        if not config.environment:
            raise ValueError("--source sim needs --environment NAME")
        env = load_environment(config.environment)
        return SampleStream(lambda seed: render_frame(env, seed), limit=None, start=config.seed, fps=config.fps,
                            name=f"sim:{config.environment}")
    kind, _, rest = spec.partition(":")
    if kind == "ros":
        if session is None:
            raise ValueError("ros:TOPIC needs the agent's Zenoh session")
        return RosTopicSource(session, rest, config.ros_domain, distro=config.ros_distro)
    if kind == "rosbag":
        path, sep, topic = rest.rpartition(":/")  # rosbag:PATH[:TOPIC], TOPIC starting with /
        path, topic = (path, "/" + topic) if sep else (rest, "")
        if not Path(path).exists():
            raise FileNotFoundError(f"{path}: no such ROS 2 bag")
        return RosbagSource(path, topic)
    if kind in ("folder", "video") and not Path(rest).exists():
        raise FileNotFoundError(f"{rest}: no such {'folder of images' if kind == 'folder' else 'video file'}")
    if kind == "folder":
        return FolderSource(rest, loop=config.loop, fps=config.fps)
    if kind == "video":
        return VideoSource(rest)
    if kind == "camera":
        return VideoSource(int(rest or 0))
    p = Path(spec)
    if p.is_dir():
        return FolderSource(p, loop=config.loop, fps=config.fps)
    if p.is_file():
        return VideoSource(str(p))
    raise FileNotFoundError(f"frame source {spec!r}: not sim, folder:PATH, video:PATH, camera:N, rosbag:PATH[:TOPIC], "
                            "ros:TOPIC or an existing path")


def onboarding_samples(config):
    """``--onboard`` -> ('samples', list) or ('folder', path)."""
    spec = config.onboard
    if spec.startswith("sim:"):
        from fleet.sim.dataset import render_samples

        if not config.environment:
            raise ValueError("--onboard sim:N needs --environment NAME")
        return "samples", render_samples(config.environment, int(spec[4:]), config.onboard_seed)
    return "folder", spec


def learn_drift_reference(agent, kind: str, what) -> None:
    """The agent's drift reference from the pool it just uploaded (``onboarding_samples``'s
    result): its images, read lazily from a folder (the upload already checked them)."""
    images = (s.image for s in (what if kind == "samples" else iter_samples(what)))
    try:
        agent.learn_drift_reference(images)
    except (OSError, ValueError) as e:  # SampleError is a ValueError
        logging.getLogger("fleet.cli.agent").warning("no drift reference from the onboarding pool: %s", e)


def _drift_and_recording(summary: dict) -> str:
    """The summary line's tail: the drift recommendation and the recording, when there are any."""
    out = ""
    drift, rec = summary.get("drift") or {}, summary.get("recording")
    if drift.get("recommended"):
        out += f", re-adaptation recommended (drift {drift['score']:.2f})"
    if rec is not None:
        out += f", recorded {rec['recorded']} frames ({rec['dropped']} dropped, {rec['frames']} kept) in {rec['dir']}"
    return out


def wait_for_orchestrator(session, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if list(session.liveliness().get(keys.ORCHESTRATOR_PRESENCE, timeout=2.0)):
            return True
        time.sleep(0.3)
    return False


def _run(args: argparse.Namespace) -> int:
    try:
        with service_runtime(args, "agent", getattr(args, "robot_id", None)):
            return _run_agent(args)
    except OSError as e:  # e.g. the metrics port is taken
        print(f"error: {e}", file=sys.stderr)
        return 1


def _run_agent(args: argparse.Namespace) -> int:
    log = logging.getLogger("fleet.cli.agent")
    try:
        config = config_from_args(AgentConfig, args)
        if not config.robot_id:
            raise ValueError("--robot ID is required")
    except (OSError, ValueError) as e:  # ConfigError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        if config.source.startswith("ros:"):  # built once the session is open
            check_topic(config.source[4:])
        source = None if config.source.startswith("ros:") else build_source(config)
        onboard = onboarding_samples(config) if config.onboard else None
    except (FileNotFoundError, LookupError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 3 if "environment" in str(e).lower() else 2

    if config.torch_threads:
        # torch reads this when the first adapter imports it (the agent imports torch lazily)
        os.environ["OMP_NUM_THREADS"] = str(int(config.torch_threads))
    from robot_agent.agent import Agent
    from robot_agent.onboarding import OnboardingClient, OnboardingError

    stop = threading.Event()
    rc = 0
    try:
        with stop_on_signals(stop), open_client(config.router, config.connect_timeout_ms, config.credentials or None) as session:
            if source is None:
                source = build_source(config, session)
            agent = Agent(config, session, source)
            stopper = threading.Thread(target=lambda: (stop.wait(), agent.stop_event.set()), daemon=True)
            stopper.start()
            agent.start()
            try:
                if onboard is not None:
                    if not wait_for_orchestrator(session, config.orchestrator_wait_s):
                        print("error: no orchestrator on the network (fleet/presence/orchestrator); cannot onboard", file=sys.stderr)
                        return 1
                    client = OnboardingClient(session, config.robot_id)
                    kind, what = onboard
                    env = config.environment or None
                    try:
                        if kind == "samples":
                            res = client.upload_samples(what, env)
                        else:
                            res = client.upload_folder(what, env, convert=config.onboard_convert)
                    except OnboardingError as e:
                        print(f"error: onboarding refused: {e}", file=sys.stderr)
                        return 2 if e.code in _BAD_INPUT_CODES else 1
                    agent.follow_job(res.job_id)
                    learn_drift_reference(agent, kind, what)
                    onboard = what = None  # the uploaded samples are not needed any more (memory)
                    agent.timeline.record("onboarded", job=res.job_id, samples=res.n_samples, bytes=res.bytes_sent,
                                          upload_s=round(res.seconds, 3))
                    log.info("agent %s: onboarded %d samples (%.1f MiB in %.2fs), job %s", config.robot_id, res.n_samples,
                             res.bytes_sent / 2**20, res.seconds, res.job_id, extra={"event": "onboarded", "job_id": res.job_id})
                log.info("agent %s: running on %s", config.robot_id, config.source, extra={"event": "running"})
                rc = agent.run()
            finally:
                agent.stop()
                if config.report:
                    agent.write_report(config.report)
                s = agent.summary()
                print(f"agent {config.robot_id}: {s['frames']} frames, adapter v{s['adapter_version']}, "
                      f"median {s['frame_ms_median']} ms/frame, rss {s['rss_mb']} MB{_drift_and_recording(s)}", flush=True)
    except Exception as e:
        print(f"error: agent failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    return rc
