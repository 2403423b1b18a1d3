"""Frame sources for the robot agent: anything that yields ``Frame`` objects.

- ``SampleStream``: frames made by a callable ``render(index) -> Sample`` (ground truth known).
  The simulated environment stream is built this way in ``fleet/cli/agent.py`` from
  ``fleet.sim`` and passed in: robot_agent never imports fleet.
- ``FolderSource``: the images of a folder, sorted by name (optionally looping).
- ``VideoSource``: a video file or a camera index through OpenCV.
- ``RosbagSource``: the sensor_msgs Image / CompressedImage messages of a ROS 2 bag (rosbags).
- ``RosTopicSource``: a live ROS 2 Image / CompressedImage topic over rmw_zenoh's keys.

The ROS sources give each frame its capture stamp (the message header's) and frame_id, which
the agent carries into its detections (docs/ros2.md).

Images are BGR uint8 [H, W, 3]. A source is an iterator; ``close()`` releases it.
"""
from __future__ import annotations

import dataclasses
import logging
import queue as queue_mod
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perception_common.samples import Sample, SampleError, decode_image
from robot_agent import rmw_zenoh
from robot_agent.ros2_messages import (
    COMPRESSED_IMAGE,
    IMAGE,
    IMAGE_TYPES,
    RosMessageError,
    bgr_from_message,
    from_cdr,
    stamp_ns,
)

__all__ = ["IMAGE_EXTENSIONS", "Frame", "FrameSource", "SampleStream", "FolderSource", "VideoSource",
           "RosbagSource", "RosTopicSource"]

log = logging.getLogger("robot_agent.sources")

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp")


@dataclass
class Frame:
    index: int
    image: np.ndarray  # uint8 [H, W, 3] BGR
    source_id: str = ""  # file name, "video:12", "sim:<seed>"
    truth: Sample | None = None  # ground truth when the source knows it (simulation)
    stamp: float = 0.0  # capture time, s since the epoch (ROS header stamp; else when the frame was read)
    frame_id: str = ""  # the camera's ROS frame_id, when the source has one
    # the same capture time in integer ns, exact (a ROS header's stamp to the nanosecond, which
    # ``stamp`` cannot hold); 0: derived from ``stamp``
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        if not self.stamp_ns and self.stamp:
            self.stamp_ns = round(self.stamp * 1e9)
        elif self.stamp_ns and not self.stamp:
            self.stamp = self.stamp_ns / 1e9


class FrameSource:
    def __iter__(self) -> Iterator[Frame]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class SampleStream(FrameSource):
    """Frames from ``render(i) -> Sample`` for i = start, start+1, ... (``limit`` frames, or
    without end when None). ``fps`` paces them like a camera (None: as fast as consumed)."""

    def __init__(self, render: Callable[[int], Sample], limit: int | None = None, start: int = 0,
                 fps: float | None = None, name: str = "sim"):
        self.render, self.limit, self.start, self.fps, self.name = render, limit, start, fps, name

    def __iter__(self) -> Iterator[Frame]:
        i = 0
        next_t = time.monotonic()
        while self.limit is None or i < self.limit:
            if self.fps:
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                next_t += 1.0 / self.fps
            s = self.render(self.start + i)
            yield Frame(i, s.image, f"{self.name}:{self.start + i}", s, time.time())
            i += 1


class FolderSource(FrameSource):
    """The images of ``folder`` sorted by name; unreadable files are skipped with a warning
    (a robot keeps running) unless ``strict``."""

    def __init__(self, folder: str | Path, loop: bool = False, fps: float | None = None, strict: bool = False):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise SampleError(f"{self.folder}: not a folder of images")
        self.paths = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
        if not self.paths:
            raise SampleError(f"{self.folder}: no images ({', '.join(IMAGE_EXTENSIONS)})")
        self.loop, self.fps, self.strict = loop, fps, strict

    def __iter__(self) -> Iterator[Frame]:
        i = 0
        next_t = time.monotonic()
        while True:
            for p in self.paths:
                if self.fps:
                    delay = next_t - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    next_t += 1.0 / self.fps
                try:
                    image = decode_image(p.read_bytes(), str(p))
                except (OSError, SampleError) as e:
                    if self.strict:
                        raise
                    log.warning("skipping %s: %s", p, e, extra={"event": "frame_skipped"})
                    continue
                yield Frame(i, image, p.name, None, time.time())
                i += 1
            if not self.loop:
                return


class VideoSource(FrameSource):
    """A video file (path) or a camera (integer index, or a string of digits) via OpenCV."""

    def __init__(self, spec: str | int, limit: int | None = None):
        import cv2

        self.spec = int(spec) if isinstance(spec, str) and spec.isdigit() else spec
        if isinstance(self.spec, str) and not Path(self.spec).is_file():
            raise SampleError(f"{self.spec}: no such video file")
        self.cap = cv2.VideoCapture(self.spec)
        if not self.cap.isOpened():
            raise SampleError(f"cannot open video source {spec!r}")
        self.limit = limit

    def __iter__(self) -> Iterator[Frame]:
        i = 0
        while self.limit is None or i < self.limit:
            ok, image = self.cap.read()
            if not ok or image is None:
                return
            if image.ndim == 2:  # some cameras give grey frames
                image = np.repeat(image[:, :, None], 3, axis=2)
            yield Frame(i, np.ascontiguousarray(image[:, :, :3]), f"video:{i}", None, time.time())
            i += 1

    def close(self) -> None:
        self.cap.release()


def _ros_frame(index: int, message, typename: str, source_id: str, fallback_ns: int) -> Frame:
    ns = stamp_ns(message.header) or fallback_ns
    return Frame(index, bgr_from_message(message, typename), source_id, None, ns / 1e9, str(message.header.frame_id), ns)


class RosbagSource(FrameSource):
    """The images of a ROS 2 bag (a bag folder, or its .db3 / .mcap file): the messages of
    ``topic``, or of the bag's only Image / CompressedImage topic when ``topic`` is empty.
    Undecodable messages are skipped with a warning unless ``strict``; ``limit`` caps frames."""

    def __init__(self, path: str | Path, topic: str = "", limit: int | None = None, strict: bool = False):
        from rosbags.rosbag2 import Reader


        self.path = Path(path)
        bag = self.path.parent if self.path.is_file() else self.path
        try:
            self.reader = Reader(bag)
            self.reader.open()
        except Exception as e:  # rosbags' ReaderError and friends: not a readable bag
            raise SampleError(f"{self.path}: not a readable ROS 2 bag ({type(e).__name__}: {e})") from None
        images = [c for c in self.reader.connections if c.msgtype in IMAGE_TYPES]
        chosen = [c for c in images if c.topic == topic] if topic else images
        if not chosen or len({c.topic for c in chosen}) != 1:
            listing = ", ".join(sorted(f"{c.topic} ({c.msgtype})" for c in self.reader.connections)) or "none"
            self.reader.close()
            what = f"no image topic {topic!r}" if topic else "not exactly one image topic (name one with rosbag:PATH:TOPIC)"
            raise SampleError(f"{self.path}: {what}; topics: {listing}")
        self.connections, self.topic = chosen, chosen[0].topic
        self.limit, self.strict = limit, strict

    def __iter__(self) -> Iterator[Frame]:
        i = 0
        for conn, bag_ns, raw in self.reader.messages(connections=self.connections):
            if self.limit is not None and i >= self.limit:
                return
            try:
                msg = from_cdr(raw, conn.msgtype)
                frame = _ros_frame(i, msg, conn.msgtype, f"rosbag:{self.topic}:{bag_ns}", int(bag_ns))
            except RosMessageError as e:
                if self.strict:
                    raise
                print(f"warning: skipping a message of {self.topic} at {bag_ns}: {e}", flush=True)
                continue
            yield frame
            i += 1

    def close(self) -> None:
        self.reader.close()


class RosTopicSource(FrameSource):
    """Frames from a live ROS 2 topic published by ROS nodes over rmw_zenoh: a
    sensor_msgs/msg/CompressedImage topic when its name ends in ``/compressed`` (the
    image_transport convention), else sensor_msgs/msg/Image; any type hash. A subscriber on the
    agent's Zenoh session keeps only the newest ``queue_size`` frames (a camera: old frames
    are dropped, not queued); the iterator ends after ``limit`` frames, after ``idle_s`` without
    a frame (None: never), or when closed. The subscription's liveliness token makes it show
    in ``ros2 topic info``."""

    def __init__(self, session, topic: str, domain: int = 0, limit: int | None = None, idle_s: float | None = None,
                 queue_size: int = 2, node: str = "door_agent_camera_in", distro: str = "jazzy"):
        self.topic = rmw_zenoh.check_topic(topic)
        self.limit, self.idle_s = limit, idle_s
        self._queue: queue_mod.Queue = queue_mod.Queue(maxsize=max(1, queue_size))
        self._closed = threading.Event()
        self.dropped = 0
        self.rejected = 0
        self.typename = COMPRESSED_IMAGE if self.topic.endswith("/compressed") else IMAGE
        # any type hash: Humble's rmw_zenoh has none, and the hash does not change the CDR layout
        self.key = f"{int(domain)}/{self.topic.strip('/')}/{rmw_zenoh.dds_type_name(self.typename)}/*"
        zid = str(session.info.zid())
        node_id, entity_id = rmw_zenoh.next_entity_id(), rmw_zenoh.next_entity_id()
        self._entities = [
            session.liveliness().declare_token(rmw_zenoh.node_token(domain, zid, node_id, rmw_zenoh.valid_node_name(node))),
            session.liveliness().declare_token(rmw_zenoh.endpoint_token("MS", domain, zid, node_id, entity_id, node,
                                                                        self.topic, self.typename, distro=distro)),
            session.declare_subscriber(self.key, self._on_sample),
        ]

    def _on_sample(self, sample) -> None:
        try:
            msg = from_cdr(sample.payload.to_bytes(), self.typename)
            frame = _ros_frame(0, msg, self.typename, f"ros:{self.topic}", time.time_ns())
        except RosMessageError as e:
            self.rejected += 1
            if self.rejected == 1 or self.rejected % 100 == 0:
                print(f"warning: {self.topic}: message refused ({self.rejected} so far): {e}", flush=True)
            return
        while True:
            try:
                self._queue.put_nowait(frame)
                return
            except queue_mod.Full:
                try:
                    self._queue.get_nowait()
                    self.dropped += 1
                except queue_mod.Empty:
                    pass

    def __iter__(self) -> Iterator[Frame]:
        i = 0
        last = time.monotonic()
        while not self._closed.is_set() and (self.limit is None or i < self.limit):
            try:
                frame = self._queue.get(timeout=0.1)
            except queue_mod.Empty:
                if self.idle_s is not None and time.monotonic() - last > self.idle_s:
                    return
                continue
            last = time.monotonic()
            yield dataclasses.replace(frame, index=i)
            i += 1

    def close(self) -> None:
        self._closed.set()
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception:  # the session may be closed already
                pass
        self._entities = []

