"""ROS 2 interop without ROS (docs/ros2.md): CDR round trips, rmw_zenoh's key expressions, type
hash and attachment, the agent's Detection2DArray on a real Zenoh router, frames from a bag
written here and from a live topic."""
from __future__ import annotations

import re
import struct
import time

import cv2
import numpy as np
import pytest
from conditions import wait_for
from rosbags.rosbag2 import Writer

from fleet.cli.agent import build_source
from perception_common.samples import SampleError
from robot_agent import rmw_zenoh
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig
from robot_agent.ros2_messages import (
    COMPRESSED_IMAGE,
    DETECTION2D_ARRAY,
    IMAGE,
    RosMessageError,
    bgr_from_message,
    boxes_from_detection_array,
    compressed_image_message,
    detections_cdr,
    from_cdr,
    image_message,
    to_cdr,
    typestore,
)
from robot_agent.sources import Frame, FrameSource, RosbagSource, RosTopicSource, _ros_frame

# Published type hash of std_msgs/msg/String (ROS 2 Jazzy), as it appears in rmw_zenoh's key
# expressions for /chatter (docs/ros2.md names the sources).
STD_STRING_RIHS01 = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
CHATTER_KEY = f"0/chatter/std_msgs::msg::dds_::String_/{STD_STRING_RIHS01}"
S = 1_000_000_000  # ns per second: ROS stamps are integer ns here
BOXES = np.array([[10, 20, 50, 120, 0.9, 1], [5.5, 5, 15, 25.25, 0.6, 0]], np.float32)


def _image(h: int = 24, w: int = 32, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


# ------------------------------------------------------------------------------- CDR
def test_detection2darray_cdr_round_trip():
    stamp = 1_765_800_000_250_000_000
    data = detections_cdr(BOXES, stamp, "front_camera")
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header
    msg = from_cdr(data, DETECTION2D_ARRAY)
    assert msg.header.frame_id == "front_camera"
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_765_800_000, 250_000_000)
    assert [d.results[0].hypothesis.class_id for d in msg.detections] == ["open", "closed"]
    assert msg.detections[0].bbox.center.position.x == pytest.approx(30.0)
    assert msg.detections[0].bbox.size_y == pytest.approx(100.0)
    np.testing.assert_allclose(boxes_from_detection_array(msg), BOXES, atol=1e-5)
    assert to_cdr(msg, DETECTION2D_ARRAY) == data
    empty = from_cdr(detections_cdr(np.zeros((0, 6), np.float32), stamp, "c"), DETECTION2D_ARRAY)
    assert empty.detections == []


@pytest.mark.parametrize("encoding", ["bgr8", "rgb8", "mono8", "bgra8"])
def test_image_cdr_round_trip(encoding):
    bgr = _image()
    msg = image_message(bgr, 12_500_000_000, "cam")
    if encoding != "bgr8":  # the same picture in another encoding (a ROS camera driver's choice)
        code = {"rgb8": cv2.COLOR_BGR2RGB, "mono8": cv2.COLOR_BGR2GRAY, "bgra8": cv2.COLOR_BGR2BGRA}[encoding]
        px = cv2.cvtColor(bgr, code)
        msg.encoding, msg.step, msg.data = encoding, px.shape[1] * (px.shape[2] if px.ndim == 3 else 1), px.reshape(-1)
        bgr = bgr if encoding != "mono8" else cv2.cvtColor(px, cv2.COLOR_GRAY2BGR)
    back = from_cdr(to_cdr(msg, IMAGE), IMAGE)
    assert (back.height, back.width, back.encoding, back.header.frame_id) == (24, 32, encoding, "cam")
    np.testing.assert_array_equal(bgr_from_message(back, IMAGE), bgr)


def test_compressed_image_round_trip():
    bgr = _image(40, 50, seed=3)
    ok, png = cv2.imencode(".png", bgr)
    msg = from_cdr(to_cdr(compressed_image_message(png.tobytes(), "png", S, "cam"), COMPRESSED_IMAGE), COMPRESSED_IMAGE)
    np.testing.assert_array_equal(bgr_from_message(msg, COMPRESSED_IMAGE), bgr)


def test_bad_image_messages_get_codes():
    msg = image_message(_image(), S, "cam")
    msg.data = msg.data[:-10]  # truncated pixels
    with pytest.raises(RosMessageError) as e:
        bgr_from_message(msg, IMAGE)
    assert e.value.code == "bad_image"
    msg = image_message(_image(), S, "cam")
    msg.encoding = "16UC1"
    with pytest.raises(RosMessageError) as e:
        bgr_from_message(msg, IMAGE)
    assert e.value.code == "bad_encoding"
    with pytest.raises(RosMessageError) as e:
        from_cdr(to_cdr(image_message(_image(), S, "cam"), IMAGE)[:40], IMAGE)
    assert e.value.code == "bad_cdr"
    junk = compressed_image_message(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40, "png", S, "cam")
    with pytest.raises(RosMessageError) as e:
        bgr_from_message(junk, COMPRESSED_IMAGE)
    assert e.value.code == "bad_image"


# ------------------------------------------------------------------- rmw_zenoh's format
def test_type_hash_matches_the_published_one():
    assert rmw_zenoh.type_hash("std_msgs/msg/String") == STD_STRING_RIHS01
    for t in (DETECTION2D_ARRAY, IMAGE, COMPRESSED_IMAGE):
        assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", rmw_zenoh.type_hash(t))
    assert rmw_zenoh.type_hash(DETECTION2D_ARRAY) != rmw_zenoh.type_hash("vision_msgs/msg/Detection2D")


def test_key_expressions_follow_rmw_zenoh():
    assert rmw_zenoh.topic_key(0, "/chatter", "std_msgs/msg/String") == CHATTER_KEY
    key = rmw_zenoh.topic_key(7, "/robot1/doors", DETECTION2D_ARRAY)
    assert key == f"7/robot1/doors/vision_msgs::msg::dds_::Detection2DArray_/{rmw_zenoh.type_hash(DETECTION2D_ARRAY)}"
    token = rmw_zenoh.endpoint_token("MP", 7, "aabbcc", 3, 4, "door_agent", "/robot1/doors", DETECTION2D_ARRAY)
    parts = token.split("/")
    assert parts[:9] == ["@ros2_lv", "7", "aabbcc", "3", "4", "MP", "%", "%", "door_agent"]
    assert parts[9:] == ["%robot1%doors", "vision_msgs::msg::dds_::Detection2DArray_",
                         rmw_zenoh.type_hash(DETECTION2D_ARRAY), "::,10:,:,:,,"]
    assert rmw_zenoh.node_token(7, "aabbcc", 3, "door_agent") == "@ros2_lv/7/aabbcc/3/3/NN/%/%/door_agent"
    for bad in ("doors", "/doors/", "/a//b", "/a b", "/a*"):
        with pytest.raises(ValueError):
            rmw_zenoh.topic_key(0, bad, DETECTION2D_ARRAY)


def test_attachment_layout():
    gid = bytes(range(16))
    data = rmw_zenoh.attachment(5, 1_765_800_000_123_456_789, gid)
    assert data == struct.pack("<qq", 5, 1_765_800_000_123_456_789) + b"\x10" + gid
    assert rmw_zenoh.parse_attachment(data) == (5, 1_765_800_000_123_456_789, gid)


# Recorded examples (test vectors). Jazzy: the demo talker's /chatter publisher token and the
# 16-byte GID that the attachments of its samples carried, captured from rmw_zenoh_cpp 0.2.x on
# domains 0 and 87. Humble: the same talker's data key and token as rmw_zenoh_cpp 0.1.x writes
# them, the type hash replaced by its placeholder (docs/ros2.md names the sources).
JAZZY_TALKER = {
    "@ros2_lv/0/6eeb7dddf6026d46786c8f11706568af/0/11/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
    f"{STD_STRING_RIHS01}/::,7:,:,:,,": "2aafd1f8dfece2288cb98d1f04ed0d66",
    "@ros2_lv/87/78cf7f7f723020cd89f943acf3eb2710/0/11/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
    f"{STD_STRING_RIHS01}/::,7:,:,:,,": "31b1bb10e2fda68e3b7018e216540748",
}
HUMBLE_CHATTER_KEY = "0/chatter/std_msgs::msg::dds_::String_/TypeHashNotSupported"
HUMBLE_TALKER_TOKEN = ("@ros2_lv/0/6eeb7dddf6026d46786c8f11706568af/0/11/MP/%/%/talker/%chatter/"
                       "std_msgs::msg::dds_::String_/TypeHashNotSupported/::,7:,:,:,,")


def test_gid_is_xxh3_128_of_the_token_as_rmw_zenoh_makes_it():
    for token, gid in JAZZY_TALKER.items():
        assert rmw_zenoh.entity_gid(token).hex() == gid


@pytest.mark.parametrize("distro", ["humble", "jazzy"])
def test_each_distribution_writes_its_own_keys_and_tokens(distro):
    tokens = {"humble": [HUMBLE_TALKER_TOKEN], "jazzy": list(JAZZY_TALKER)}[distro]
    keys = {"humble": HUMBLE_CHATTER_KEY, "jazzy": CHATTER_KEY}[distro]
    assert rmw_zenoh.topic_key(0, "/chatter", "std_msgs/msg/String", distro=distro) == keys
    for token in tokens:
        parts = token.split("/")
        ours = rmw_zenoh.endpoint_token("MP", int(parts[1]), parts[2], 0, 11, "talker", "/chatter",
                                        "std_msgs/msg/String", "::,7:,:,:,,", distro=distro)
        assert ours == token
    with pytest.raises(ValueError, match="ROS 2 distribution"):
        rmw_zenoh.topic_key(0, "/chatter", "std_msgs/msg/String", distro="iron")
    with pytest.raises(ValueError, match="ros_distro"):
        AgentConfig(robot_id="r1", ros_distro="foxy")


def test_stamps_are_exact_to_the_nanosecond():
    stamp_ns = 1_765_778_400_123_456_789  # a float of seconds would make it ...456717
    msg = from_cdr(detections_cdr(BOXES, stamp_ns, "cam"), DETECTION2D_ARRAY)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_765_778_400, 123_456_789)
    assert [d.id for d in msg.detections] == ["", ""]  # no tracking: vision_msgs' "empty"
    frame = _ros_frame(0, image_message(_image(), stamp_ns, "cam"), IMAGE, "ros:/cam", 1)
    assert frame.stamp_ns == stamp_ns
    with pytest.raises(TypeError, match="integer nanoseconds"):
        detections_cdr(BOXES, 1_765_778_400.123456789, "cam")


# ------------------------------------------------------------ the agent on a real router
STAMP_NS = 1_765_778_400_123_456_789  # a camera's stamp, to the nanosecond


class _StampedFrames(FrameSource):
    def __init__(self, n: int):
        self.n = n

    def __iter__(self):
        for i in range(self.n):
            ns = STAMP_NS + i * S
            yield Frame(i, _image(60, 80, seed=i), f"test:{i}", None, ns / 1e9, "front_camera", ns)


class _TaskNet:
    def propose(self, image, k):
        return np.tile(np.array([[0.5, 0.5, 0.2, 0.5, 0.9, 0.8, 0.1]], np.float32), (3, 1)), None


@pytest.mark.parametrize("distro", ["humble", "jazzy"])
def test_agent_publishes_detection2darray_with_liveliness(tmp_path, open_session, no_champion_yet, distro):
    no_champion_yet("r1")

    listener = open_session()  # subscribes as an rmw_zenoh node of that distribution does: its exact key
    got = []
    key = rmw_zenoh.topic_key(0, "/r1/doors", DETECTION2D_ARRAY, distro=distro)
    sub = listener.declare_subscriber(key, lambda s: got.append((s.payload.to_bytes(), s.attachment.to_bytes())))
    cfg = AgentConfig(robot_id="r1", cache_dir=str(tmp_path / "cache"), ros_topic="/r1/doors", tasknet_startup_wait_s=0,
                      ros_distro=distro)
    agent = Agent(cfg, open_session(), _StampedFrames(3), tasknet=_TaskNet()).start()
    try:
        tokens = wait_for(lambda: [str(r.ok.key_expr) for r in listener.liveliness().get("@ros2_lv/0/**", timeout=2.0)
                                   if r.ok is not None and "door_agent_r1" in str(r.ok.key_expr)])
        assert any(t.split("/")[5] == "NN" for t in tokens)  # the node, for `ros2 node list`
        pub = [t for t in tokens if t.split("/")[5] == "MP"]  # the publisher, for `ros2 topic list`
        assert len(pub) == 1 and pub[0].split("/")[9:12] == ["%r1%doors", "vision_msgs::msg::dds_::Detection2DArray_",
                                                             rmw_zenoh.type_hash(DETECTION2D_ARRAY, distro)]
        # the listener's subscription must have reached the agent's publisher through the router
        assert wait_for(lambda: agent.report._ros_pub.ros._pub.matching_status.matching, timeout_s=10)
        sent = [agent.process(f) for f in agent.frame_loop.source]
        assert wait_for(lambda: len(got) == 3, timeout_s=10)
    finally:
        agent.stop()
        sub.undeclare()
    for i, (payload, att) in enumerate(got):
        msg = from_cdr(payload, DETECTION2D_ARRAY)
        assert msg.header.frame_id == "front_camera"
        # the capture stamp to the nanosecond, not the publication time
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(STAMP_NS + i * S, S)
        np.testing.assert_allclose(boxes_from_detection_array(msg), sent[i].boxes, atol=1e-3)
        assert sent[i].stamp == pytest.approx((STAMP_NS + i * S) / 1e9)  # the fleet's Detections (float s)
        seq, source_ns, gid = rmw_zenoh.parse_attachment(att)
        # rmw_zenoh's source timestamp is the publication time; the GID is the one graph introspection shows
        assert seq == i + 1 and source_ns > STAMP_NS and gid == rmw_zenoh.entity_gid(pub[0])
    assert wait_for(lambda: not [r for r in listener.liveliness().get("@ros2_lv/0/**", timeout=2.0)
                                 if r.ok is not None and "door_agent_r1" in str(r.ok.key_expr)])


def test_ros_topic_source_takes_frames_from_a_ros_publisher(open_session):
    camera = open_session()  # a ROS 2 camera node as rmw_zenoh would publish (any type hash)
    source = RosTopicSource(open_session(), "/cam/image_raw", limit=2, idle_s=10)
    try:
        pub = camera.declare_publisher(rmw_zenoh.topic_key(0, "/cam/image_raw", IMAGE))
        assert wait_for(lambda: pub.matching_status.matching, timeout_s=10)  # the source's subscription is in place
        for i in range(2):
            bad = image_message(_image(), S, "cam")
            bad.encoding = "32FC1"  # refused with a warning, the source goes on
            pub.put(to_cdr(bad, IMAGE))
            pub.put(to_cdr(image_message(_image(seed=i), (100 + i) * S, "cam_optical"), IMAGE),
                    attachment=rmw_zenoh.attachment(i + 1, time.time_ns(), bytes(16)))
        frames = list(source)  # limit 2 (or idle_s without a frame: then the asserts fail)
        assert [f.index for f in frames] == [0, 1]
        for i, f in enumerate(frames):
            np.testing.assert_array_equal(f.image, _image(seed=i))
            assert (f.stamp, f.frame_id) == (100.0 + i, "cam_optical")
        assert source.rejected == 2
    finally:
        source.close()


# ---------------------------------------------------------------------------- bags
def _write_bag(path, topics: dict[str, list]) -> None:
    """topics: name -> [(typename, message)], written with rosbags' writer (rosbag2, sqlite3)."""
    store = typestore()
    with Writer(path, version=9) as w:
        for topic, messages in topics.items():
            conn = w.add_connection(topic, messages[0][0], typestore=store)
            for i, (typename, msg) in enumerate(messages):
                w.write(conn, 1_000_000_000 * (i + 1), to_cdr(msg, typename))


def test_rosbag_source_reads_a_bag_written_here(tmp_path):
    images = [_image(seed=i) for i in range(3)]
    raw = [(IMAGE, image_message(img, (50 + i) * S, "cam")) for i, img in enumerate(images)]
    broken = image_message(images[0], 60 * S, "cam")
    broken.encoding = "yuv422"
    raw.insert(1, (IMAGE, broken))
    ok, png = cv2.imencode(".png", images[2])
    compressed = [(COMPRESSED_IMAGE, compressed_image_message(png.tobytes(), "png", 70 * S, "cam2"))]
    _write_bag(tmp_path / "bag", {"/cam/image_raw": raw, "/cam/image_raw/compressed": compressed})

    source = RosbagSource(tmp_path / "bag", "/cam/image_raw")
    frames = list(source)
    source.close()
    assert [f.index for f in frames] == [0, 1, 2]  # the undecodable message was skipped
    for f, img, stamp in zip(frames, images, (50.0, 51.0, 52.0)):
        np.testing.assert_array_equal(f.image, img)
        assert (f.stamp, f.frame_id) == (stamp, "cam")
    (f,) = list(RosbagSource(tmp_path / "bag", "/cam/image_raw/compressed"))
    np.testing.assert_array_equal(f.image, images[2])
    assert len(list(RosbagSource(tmp_path / "bag", "/cam/image_raw", limit=2))) == 2

    with pytest.raises(SampleError, match="not exactly one image topic"):
        RosbagSource(tmp_path / "bag")  # two image topics: the caller must name one
    with pytest.raises(SampleError, match="no image topic '/nope'"):
        RosbagSource(tmp_path / "bag", "/nope")
    (tmp_path / "notabag").mkdir()
    with pytest.raises(SampleError, match="not a readable ROS 2 bag"):
        RosbagSource(tmp_path / "notabag")


def test_cli_rosbag_source_spec(tmp_path):
    _write_bag(tmp_path / "bag", {"/cam/image": [(IMAGE, image_message(_image(), S, "cam"))]})
    for spec in (f"rosbag:{tmp_path / 'bag'}", f"rosbag:{tmp_path / 'bag'}:/cam/image"):
        source = build_source(AgentConfig(robot_id="r1", source=spec))
        assert source.topic == "/cam/image" and len(list(source)) == 1
        source.close()
    with pytest.raises(FileNotFoundError):
        build_source(AgentConfig(robot_id="r1", source=f"rosbag:{tmp_path / 'none'}"))
    with pytest.raises(ValueError, match="invalid ROS 2 topic"):
        AgentConfig(robot_id="r1", ros_topic="doors")
