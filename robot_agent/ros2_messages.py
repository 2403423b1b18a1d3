"""ROS 2 messages the agent speaks, in CDR, without a ROS install (rosbags' pure-Python
type system and CDR codec; docs/ros2.md).

- ``sensor_msgs/msg/Image`` and ``sensor_msgs/msg/CompressedImage`` in (frames), from the
  ROS 2 Jazzy definitions that rosbags ships;
- ``vision_msgs/msg/Detection2DArray`` out (detections). rosbags does not ship vision_msgs,
  so its definitions (vision_msgs 4.1, the ROS 2 Humble-and-later layout) are registered
  below from the text in this file; nothing is fetched.

Detections in a Detection2DArray: one ``Detection2D`` per box, ``bbox`` centre and size in
pixels of the frame, one hypothesis with ``class_id`` "closed" / "open" (perception_common's
CLASS_NAMES) and the score, ``id`` empty (the agent does not track doors across frames); the
header's stamp is the frame's capture stamp. Stamps are integer nanoseconds since the epoch
everywhere here, so a stamp read from a header is written back to the nanosecond (a float of
seconds keeps only about 0.2 us of a present-day stamp).
"""
from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

from perception_common import CLASS_NAMES
from perception_common.images import ImageLimits
from perception_common.samples import SampleError, decode_image

__all__ = ["DETECTION2D_ARRAY", "IMAGE", "COMPRESSED_IMAGE", "IMAGE_TYPES", "VISION_MSGS",
           "RosMessageError", "typestore", "to_cdr", "from_cdr", "stamp_ns", "detection_array",
           "detections_cdr", "boxes_from_detection_array", "image_message", "compressed_image_message",
           "bgr_from_message"]

DETECTION2D_ARRAY = "vision_msgs/msg/Detection2DArray"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)

# vision_msgs 4.1 (ROS 2), the fields that define the type (comments and constants left out;
# neither changes the CDR layout, and the type hash covers field names and types only).
VISION_MSGS = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "vision_msgs/ObjectHypothesis hypothesis\n"
                                                "geometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/Detection2D": "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
                                   "vision_msgs/BoundingBox2D bbox\nstring id\n",
    "vision_msgs/msg/Detection2DArray": "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n",
}

# 8-bit encodings of sensor_msgs/Image the agent takes: channels and the cv2 conversion to BGR
_ENCODINGS = {"bgr8": (3, None), "rgb8": (3, "RGB2BGR"), "mono8": (1, "GRAY2BGR"), "bgra8": (4, "BGRA2BGR"),
              "rgba8": (4, "RGBA2BGR")}


class RosMessageError(ValueError):
    """A ROS message the agent cannot use (unknown type or encoding, wrong sizes, corrupt CDR)."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code


@lru_cache(maxsize=1)
def typestore():
    """rosbags' ROS 2 Jazzy type store with vision_msgs registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict = {}
    for name, text in VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def to_cdr(message: Any, typename: str) -> bytes:
    """A rosbags message object -> CDR bytes (little endian, with the 4-byte encapsulation header)."""
    return bytes(typestore().serialize_cdr(message, typename))


def from_cdr(data: bytes, typename: str) -> Any:
    """CDR bytes -> a rosbags message object; RosMessageError("bad_cdr") if they do not parse."""
    try:
        return typestore().deserialize_cdr(bytes(data), typename)
    except Exception as e:  # rosbags raises assorted errors on truncated / garbage input
        raise RosMessageError("bad_cdr", f"{typename}: {type(e).__name__}: {e}"[:300]) from None


def _header(stamp_ns: int, frame_id: str):
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)):
        raise TypeError(f"a stamp is integer nanoseconds since the epoch, got {type(stamp_ns).__name__}")
    t = typestore().types
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id)


def stamp_ns(header: Any) -> int:
    """A std_msgs/Header -> its stamp in integer nanoseconds since the epoch (exact)."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def detection_array(boxes: np.ndarray, stamp_ns: int, frame_id: str) -> Any:
    """Agent rows float32 [n, 6] ``[x0, y0, x1, y1, score, label]`` (pixels) -> a
    vision_msgs/msg/Detection2DArray message object."""
    t = typestore().types
    header = _header(stamp_ns, frame_id)
    identity = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                                           orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
    detections = []
    for x0, y0, x1, y1, score, label in np.asarray(boxes, np.float64).reshape(-1, 6):
        hypothesis = t["vision_msgs/msg/ObjectHypothesis"](class_id=CLASS_NAMES[int(label)], score=float(score))
        result = t["vision_msgs/msg/ObjectHypothesisWithPose"](
            hypothesis=hypothesis, pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=identity, covariance=np.zeros(36)))
        center = t["vision_msgs/msg/Pose2D"](position=t["vision_msgs/msg/Point2D"](x=(x0 + x1) / 2, y=(y0 + y1) / 2), theta=0.0)
        bbox = t["vision_msgs/msg/BoundingBox2D"](center=center, size_x=float(x1 - x0), size_y=float(y1 - y0))
        detections.append(t["vision_msgs/msg/Detection2D"](header=header, results=[result], bbox=bbox, id=""))
    return t[DETECTION2D_ARRAY](header=header, detections=detections)


def detections_cdr(boxes: np.ndarray, stamp_ns: int, frame_id: str) -> bytes:
    """Agent rows [n, 6] -> CDR bytes of a vision_msgs/msg/Detection2DArray."""
    return to_cdr(detection_array(boxes, stamp_ns, frame_id), DETECTION2D_ARRAY)


def boxes_from_detection_array(message: Any) -> np.ndarray:
    """A Detection2DArray -> float32 [n, 6] rows ``[x0, y0, x1, y1, score, label]`` (the
    inverse of ``detection_array``; the first hypothesis of each detection)."""
    rows = []
    for d in message.detections:
        c, h = d.bbox.center.position, d.results[0].hypothesis
        rows.append([c.x - d.bbox.size_x / 2, c.y - d.bbox.size_y / 2, c.x + d.bbox.size_x / 2, c.y + d.bbox.size_y / 2,
                     h.score, CLASS_NAMES.index(h.class_id)])
    return np.asarray(rows, np.float32).reshape(-1, 6)


def image_message(image: np.ndarray, stamp_ns: int, frame_id: str) -> Any:
    """BGR uint8 [H, W, 3] -> a sensor_msgs/msg/Image (encoding bgr8)."""
    h, w = image.shape[:2]
    return typestore().types[IMAGE](header=_header(stamp_ns, frame_id), height=h, width=w, encoding="bgr8",
                                    is_bigendian=0, step=w * 3, data=np.ascontiguousarray(image, np.uint8).reshape(-1))


def compressed_image_message(encoded: bytes, fmt: str, stamp_ns: int, frame_id: str) -> Any:
    """Encoded image bytes (e.g. PNG or JPEG) -> a sensor_msgs/msg/CompressedImage."""
    return typestore().types[COMPRESSED_IMAGE](header=_header(stamp_ns, frame_id), format=fmt,
                                               data=np.frombuffer(encoded, np.uint8))


def bgr_from_message(message: Any, typename: str, limits=None) -> np.ndarray:
    """A sensor_msgs Image or CompressedImage -> BGR uint8 [H, W, 3]; RosMessageError for an
    unsupported encoding, sizes that do not add up, too many pixels, or a corrupt image.
    ``limits``: perception_common.images.ImageLimits (default caps)."""
    import cv2


    limits = limits or ImageLimits()
    if typename == COMPRESSED_IMAGE:
        try:
            return decode_image(bytes(message.data), f"CompressedImage ({message.format or 'no format'})", limits)
        except SampleError as e:
            raise RosMessageError("bad_image", str(e)) from None
    if typename != IMAGE:
        raise RosMessageError("bad_type", f"{typename} is not an image type ({', '.join(IMAGE_TYPES)})")
    enc = str(message.encoding).lower()
    if enc not in _ENCODINGS:
        raise RosMessageError("bad_encoding", f"Image encoding {message.encoding!r} not one of {', '.join(_ENCODINGS)}")
    channels, conversion = _ENCODINGS[enc]
    h, w, step = int(message.height), int(message.width), int(message.step)
    if h < 1 or w < 1 or h * w > limits.max_pixels:
        raise RosMessageError("bad_image", f"Image of {w}x{h} pixels outside 1..{limits.max_pixels}")
    data = np.asarray(message.data, np.uint8)
    if step < w * channels or data.size < step * h:
        raise RosMessageError("bad_image", f"Image {w}x{h} {enc}: step {step} and {data.size} bytes do not hold it")
    pixels = data[: step * h].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
    bgr = pixels if conversion is None else cv2.cvtColor(pixels, getattr(cv2, "COLOR_" + conversion))
    return np.ascontiguousarray(bgr)
