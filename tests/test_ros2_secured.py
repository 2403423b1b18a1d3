"""ROS 2 through the secured router (docs/ros2.md, "A secured fleet"): a session configured as
rmw_zenoh configures a read-only ROS node, with a `ros` identity over mutual TLS, receives every
Detection2DArray a running agent publishes, on Humble's keys and on Jazzy's, and sees the
agent's node and publisher in the ROS graph; what the generated rules refuse is shown refused.

No test waits a fixed time: declarations are waited for (a publisher's matching status, a
liveliness sample), and a refused message is shown not to arrive by ordering (the refused
sender then sends something allowed to the same receiver, which the test waits for).
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from conditions import wait_for

from perception_common.transport.zenoh_config import client_config_json
from robot_agent import rmw_zenoh
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig
from robot_agent.ros2_messages import DETECTION2D_ARRAY, detections_cdr, from_cdr
from robot_agent.sources import Frame, FrameSource

S = 1_000_000_000
STAMP_NS = 1_765_778_400_123_456_789
FRAMES = 20


class _StampedFrames(FrameSource):
    def __iter__(self):
        for i in range(FRAMES):
            ns = STAMP_NS + i * S // 10
            yield Frame(i, np.full((60, 80, 3), i, np.uint8), f"test:{i}", None, ns / 1e9, "front_camera", ns)


class _TaskNet:
    def propose(self, image, k):
        return np.tile(np.array([[0.5, 0.5, 0.2, 0.5, 0.9, 0.8, 0.1]], np.float32), (3, 1)), None

    def close(self):
        pass


class _RosNode:
    """What rmw_zenoh does for a node with one volatile subscription: watch the ROS graph
    (liveliness subscriber with history on @ros2_lv/<domain>/**), announce the node (NN) and
    its subscription (MS), subscribe to the topic's exact data key."""

    def __init__(self, session, topic: str, distro: str, name: str = "door_listener"):
        self.samples: list[tuple[bytes, bytes]] = []
        self.graph: list[str] = []
        zid = str(session.info.zid())
        self.entities = [
            session.liveliness().declare_subscriber("@ros2_lv/0/**", lambda s: self.graph.append(str(s.key_expr)),
                                                    history=True),
            session.liveliness().declare_token(rmw_zenoh.node_token(0, zid, 1, name)),
            session.liveliness().declare_token(rmw_zenoh.endpoint_token("MS", 0, zid, 1, 2, name, topic, DETECTION2D_ARRAY,
                                                                        distro=distro)),
            session.declare_subscriber(rmw_zenoh.topic_key(0, topic, DETECTION2D_ARRAY, distro=distro),
                                       lambda s: self.samples.append((s.payload.to_bytes(), s.attachment.to_bytes()))),
        ]

    def close(self):
        for e in reversed(self.entities):
            e.undeclare()


@pytest.mark.parametrize("distro", ["humble", "jazzy"])
def test_a_ros_node_gets_every_detection_through_the_secured_router(secure_fleet, secure_session, tmp_path, distro):
    node = _RosNode(secure_session("ros", "viewer"), "/r1/doors", distro)
    cfg = AgentConfig(robot_id="r1", router=secure_fleet.endpoint, cache_dir=str(tmp_path / "cache"),
                      credentials=secure_fleet.identity("robot", "r1"), ros_topic="/r1/doors", ros_distro=distro,
                      tasknet_startup_wait_s=0)
    agent = Agent(cfg, secure_session("robot", "r1"), _StampedFrames(), tasknet=_TaskNet()).start()
    try:
        publisher = agent.report._ros_pub.ros
        assert wait_for(lambda: publisher._pub.matching_status.matching, timeout_s=10)
        assert wait_for(lambda: publisher.publisher_key in node.graph, timeout_s=10)  # `ros2 topic info` sees it
        assert publisher.node_key in node.graph
        agent.run()  # the agent's own frame loop, to the source's end
        assert agent.report.frames == FRAMES
        assert wait_for(lambda: len(node.samples) == FRAMES, timeout_s=15)  # 100 % of the frames
    finally:
        agent.stop()
        node.close()
    for i, (payload, att) in enumerate(node.samples):
        msg = from_cdr(payload, DETECTION2D_ARRAY)
        assert msg.header.stamp.sec * S + msg.header.stamp.nanosec == STAMP_NS + i * S // 10  # to the nanosecond
        assert len(msg.detections) == 1  # the stand-in TaskNet's one door (after NMS)
        assert rmw_zenoh.parse_attachment(att)[::2] == (i + 1, rmw_zenoh.entity_gid(publisher.publisher_key))


def test_the_ros_rules_refuse_what_no_role_needs(secure_fleet, secure_session):
    topic = rmw_zenoh.topic_key(0, "/r1/doors", DETECTION2D_ARRAY)
    node = _RosNode(secure_session("ros", "viewer"), "/r1/doors", "jazzy")
    other = _RosNode(secure_session("ros", "viewer"), "/r2/doors", "jazzy", name="other_listener")
    observer = secure_session("observer", "probe")
    seen_by_observer: list = []
    observer_sub = observer.declare_subscriber(topic, lambda s: seen_by_observer.append(s))  # not its role: dropped
    spoof_node = secure_session("ros", "viewer")
    r2 = secure_session("robot", "r2")
    try:
        # robot r2 puts on r1's ROS topic (refused), then on its own (allowed, and received)
        own = r2.declare_publisher(rmw_zenoh.topic_key(0, "/r2/doors", DETECTION2D_ARRAY))
        assert wait_for(lambda: own.matching_status.matching, timeout_s=10)
        cdr = detections_cdr(np.zeros((0, 6), np.float32), STAMP_NS, "cam")
        att = rmw_zenoh.attachment(1, STAMP_NS, bytes(16))
        r2.put(topic, cdr, attachment=att)
        own.put(cdr, attachment=att)
        assert wait_for(lambda: len(other.samples) == 1, timeout_s=10)
        # a ros node cannot publish on a robot's topic, nor announce a publisher in the graph
        zid = str(spoof_node.info.zid())
        spoof_node.put(topic, cdr, attachment=att)
        fake = rmw_zenoh.endpoint_token("MP", 0, zid, 7, 8, "door_agent_r1", "/r1/doors", DETECTION2D_ARRAY)
        spoof_node.liveliness().declare_token(fake)
        allowed = rmw_zenoh.node_token(0, zid, 9, "late_listener")
        spoof_node.liveliness().declare_token(allowed)
        assert wait_for(lambda: allowed in node.graph, timeout_s=10)
        # and r2 cannot announce a node of r1's name
        r2_fake = rmw_zenoh.node_token(0, str(r2.info.zid()), 3, "door_agent_r1")
        r2.liveliness().declare_token(r2_fake)
        r2_own = rmw_zenoh.node_token(0, str(r2.info.zid()), 4, "door_agent_r2")
        r2.liveliness().declare_token(r2_own)
        assert wait_for(lambda: r2_own in node.graph, timeout_s=10)
        own.put(cdr, attachment=att)  # a round trip behind the refused puts
        assert wait_for(lambda: len(other.samples) == 2, timeout_s=10)
        assert node.samples == [] and seen_by_observer == []
        assert fake not in node.graph and r2_fake not in node.graph
    finally:
        observer_sub.undeclare()
        node.close()
        other.close()


def test_the_documented_rmw_zenoh_override_is_the_projects_client_config(secure_fleet):
    """docs/ros2.md's ZENOH_CONFIG_OVERRIDE for a ROS node, path by path, is what the project's
    own client config (the one the tests above use for the ros identity) holds."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "ros2.md").read_text()
    (override,) = re.findall(r"export ZENOH_CONFIG_OVERRIDE='([^']+)'", text)
    folder = secure_fleet.identity("ros", "viewer")
    ours = json.loads(client_config_json(secure_fleet.endpoint, credentials=folder))
    pairs = [pair.split("=", 1) for pair in override.split(";")]
    assert len(pairs) == 10
    for path, value in pairs:
        value = value.replace("/path/to/ros.viewer", folder).replace("tls/127.0.0.1:7447", secure_fleet.endpoint)
        node = ours
        for part in path.split("/"):
            node = node[part]
        assert node == json.loads(value), path


def test_a_secured_agent_publishes_only_in_its_own_namespace():
    with pytest.raises(ValueError, match="namespace /<robot>/"):
        AgentConfig(robot_id="r1", credentials="ids/robot.r1", ros_topic="/doors")
    with pytest.raises(ValueError, match="namespace /<robot>/"):
        AgentConfig(robot_id="r-1", credentials="ids/robot.r-1", ros_topic="/r-1/doors".replace("-", "_"))
    AgentConfig(robot_id="r1", credentials="ids/robot.r1", ros_topic="/r1/doors")
    AgentConfig(robot_id="r-1", ros_topic="/doors")  # plain TCP: no router rules to fit
