"""ROS 2 topics over Zenoh as rmw_zenoh lays them out, so ROS 2 nodes (RMW_IMPLEMENTATION=
rmw_zenoh_cpp, Humble or Jazzy and later) can subscribe to the agent's detections and publish it
frames, with no ROS install here. The format is described in docs/ros2.md.

    data key    <domain>/<topic without its leading slash>/<DDS type name>/<type hash>
                e.g. 0/robot1/doors/vision_msgs::msg::dds_::Detection2DArray_/RIHS01_<64 hex>
    liveliness  @ros2_lv/<domain>/<zenoh id>/<node id>/<entity id>/<NN|MP|MS>/<enclave>/
                <namespace>/<node name>[/<topic>/<DDS type name>/<type hash>/<QoS>]
                names mangled: every "/" becomes "%" (so "/" alone, the root, is "%")
    attachment  int64 sequence number, int64 source timestamp (ns), the 16-byte GID, in
                Zenoh's own serialization (little endian; the GID prefixed by its length)
    GID         XXH3-128 of the entity's liveliness key: its low 64 bits then its high 64
                bits, each little endian
    payload     the message in CDR (robot_agent/ros2_messages.py)

The type hash (RIHS01, REP-2011) is rosbags' ``Typestore.hash_rihs01``; the test checks it
against a hash that ROS 2 publishes (tests/test_ros2.py). Humble has no type hashes: its
rmw_zenoh writes ``TypeHashNotSupported`` in both the data key and the endpoint token, so the
distribution is a setting (``distro``) wherever a hash is written.
"""
from __future__ import annotations

import itertools
import re
import threading
import time
from typing import Any

__all__ = ["LIVELINESS_ROOT", "ROS_DISTROS", "HUMBLE_TYPE_HASH", "QOS_KEEP_LAST_10", "next_entity_id",
           "check_topic", "check_distro", "mangle", "dds_type_name", "type_hash", "topic_key", "node_token",
           "endpoint_token", "entity_gid", "attachment", "parse_attachment", "valid_node_name", "RosPublisher",
           "RosDetectionPublisher"]

LIVELINESS_ROOT = "@ros2_lv"
ROS_DISTROS = ("humble", "jazzy")  # jazzy: Jazzy and every later distribution (RIHS01 type hashes)
HUMBLE_TYPE_HASH = "TypeHashNotSupported"  # what Humble's rmw_zenoh writes where a type hash goes
# Default QoS of an rclpy / rclcpp publisher created with depth 10: reliable, volatile,
# keep-last 10. rmw_zenoh writes only what differs from its own defaults (keep-last 42,
# reliable, volatile, infinite deadline / lifespan / lease, automatic liveliness).
QOS_KEEP_LAST_10 = "::,10:,:,:,,"
_ENTITY_IDS = itertools.count(1)  # node and entity ids, unique within this process's session(s)


def next_entity_id() -> int:
    """A node or entity id not used before by this process (ids only need to be unique per session)."""
    return next(_ENTITY_IDS)


def check_topic(topic: str) -> str:
    """A ROS 2 topic name, fully qualified ("/a/b"): ValueError for one Zenoh or ROS would refuse."""
    if not isinstance(topic, str) or not re.fullmatch(r"(/[A-Za-z_][A-Za-z0-9_]*)+", topic or ""):
        raise ValueError(f"invalid ROS 2 topic {topic!r}: use /name[/name...] of letters, digits and _")
    return topic


def check_distro(distro: str) -> str:
    if distro not in ROS_DISTROS:
        raise ValueError(f"ROS 2 distribution {distro!r} not one of {', '.join(ROS_DISTROS)}")
    return distro


def mangle(name: str) -> str:
    """rmw_zenoh's name mangling inside liveliness keys: every "/" becomes "%"."""
    return name.replace("/", "%")


def dds_type_name(typename: str) -> str:
    """"pkg/msg/Type" -> "pkg::msg::dds_::Type_" (the DDS-style name rmw_zenoh puts in keys)."""
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def type_hash(typename: str, distro: str = "jazzy") -> str:
    """"RIHS01_<sha256 hex>" of a registered type (REP-2011), computed by rosbags; on Humble,
    which has no type hashes, the placeholder its rmw_zenoh writes."""
    from robot_agent.ros2_messages import typestore

    if check_distro(distro) == "humble":
        return HUMBLE_TYPE_HASH
    return typestore().hash_rihs01(typename)


def topic_key(domain: int, topic: str, typename: str, hash_: str | None = None, distro: str = "jazzy") -> str:
    """The data key expression of ``topic`` carrying ``typename`` (``hash_="*"``: any hash)."""
    hash_ = hash_ or type_hash(typename, distro)
    return f"{int(domain)}/{check_topic(topic).strip('/')}/{dds_type_name(typename)}/{hash_}"


def node_token(domain: int, zid: str, node_id: int, node: str, namespace: str = "/", enclave: str = "/") -> str:
    """The liveliness key that announces a node (entity "NN")."""
    return "/".join([LIVELINESS_ROOT, str(int(domain)), zid, str(node_id), str(node_id), "NN",
                     mangle(enclave), mangle(namespace), mangle(node)])


def endpoint_token(kind: str, domain: int, zid: str, node_id: int, entity_id: int, node: str, topic: str, typename: str,
                   qos: str = QOS_KEEP_LAST_10, namespace: str = "/", enclave: str = "/", distro: str = "jazzy") -> str:
    """The liveliness key of a publisher ("MP") or subscription ("MS") of ``topic``."""
    if kind not in ("MP", "MS"):
        raise ValueError(f"endpoint kind must be MP or MS, got {kind!r}")
    return "/".join([LIVELINESS_ROOT, str(int(domain)), zid, str(node_id), str(entity_id), kind, mangle(enclave),
                     mangle(namespace), mangle(node), mangle(check_topic(topic)), dds_type_name(typename),
                     type_hash(typename, distro), qos])


def entity_gid(token: str) -> bytes:
    """The 16-byte GID rmw_zenoh gives the entity whose liveliness key is ``token`` (the same
    on Humble and Jazzy): XXH3-128 of the key's bytes, low 64 bits first, each half little
    endian, i.e. the canonical (big-endian) digest reversed."""
    import xxhash

    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(16, "little")


def attachment(sequence: int, source_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's per-sample attachment, in Zenoh's serialization (zenoh.ext)."""
    from zenoh.ext import Int64, z_serialize

    if len(gid) != 16:
        raise ValueError("a GID is 16 bytes")
    return z_serialize((Int64(sequence), Int64(source_ns), bytes(gid))).to_bytes()


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """The inverse of ``attachment`` -> (sequence, source timestamp ns, gid)."""
    from zenoh import ZBytes
    from zenoh.ext import Int64, z_deserialize

    seq, ts, gid = z_deserialize(tuple[Int64, Int64, bytes], ZBytes(bytes(data)))
    return int(seq), int(ts), bytes(gid)


def valid_node_name(name: str) -> str:
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]{0,254}", name or ""):
        raise ValueError(f"invalid ROS 2 node name {name!r}: letters, digits and _, not starting with a digit")
    return name


class RosPublisher:
    """One ROS 2 publisher of ``typename`` on ``topic`` as node ``node``, on an open Zenoh
    session: declares the node's and the publisher's liveliness tokens (so ``ros2 topic
    list`` and ``ros2 node list`` show them) and publishes CDR payloads with the attachment."""

    def __init__(self, session: Any, topic: str, typename: str, node: str, domain: int = 0,
                 qos: str = QOS_KEEP_LAST_10, distro: str = "jazzy"):
        import zenoh

        self.session, self.topic, self.typename = session, check_topic(topic), typename
        zid = str(session.info.zid())
        node_id, entity_id = next_entity_id(), next_entity_id()
        self.key = topic_key(domain, topic, typename, distro=distro)
        self.node_key = node_token(domain, zid, node_id, valid_node_name(node))
        self.publisher_key = endpoint_token("MP", domain, zid, node_id, entity_id, node, topic, typename, qos,
                                            distro=distro)
        # the GID graph introspection (ros2 topic info -v) shows for this publisher
        self.gid = entity_gid(self.publisher_key)
        self._seq = 0
        self._lock = threading.Lock()
        self._tokens = [session.liveliness().declare_token(self.node_key),
                        session.liveliness().declare_token(self.publisher_key)]
        # DROP, like the agent's own detections publisher: a slow subscriber must not stall frames
        self._pub = session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.DROP)

    def publish(self, cdr: bytes) -> None:
        with self._lock:
            self._seq += 1
            seq = self._seq
        # the source timestamp is the publication time, as rmw_zenoh's publishers write it
        self._pub.put(cdr, attachment=attachment(seq, time.time_ns(), self.gid))

    def close(self) -> None:
        for entity in (self._pub, *reversed(self._tokens)):
            try:
                entity.undeclare()
            except Exception:  # a closed session has undeclared them already
                pass
        self._tokens = []


class RosDetectionPublisher:
    """The agent's detections as vision_msgs/msg/Detection2DArray on a ROS 2 topic."""

    def __init__(self, session: Any, topic: str, node: str, domain: int = 0, distro: str = "jazzy"):
        from robot_agent.ros2_messages import DETECTION2D_ARRAY

        self.ros = RosPublisher(session, topic, DETECTION2D_ARRAY, node, domain, distro=distro)

    def publish(self, boxes, stamp_ns: int, frame_id: str) -> None:
        """``boxes`` float32 [n, 6] agent rows; ``stamp_ns``: the frame's capture time (integer
        ns since the epoch, carried exactly into header.stamp)."""
        from robot_agent.ros2_messages import detections_cdr

        self.ros.publish(detections_cdr(boxes, stamp_ns, frame_id))

    def close(self) -> None:
        self.ros.close()
