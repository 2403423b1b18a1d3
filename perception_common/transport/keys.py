"""The fleet's Zenoh key space, in one place.

Keys that concern one robot carry its id (the router's access control is per robot:
fleet/security/access_control.py); none
starts with ``@`` (reserved by Zenoh for its admin space). Robot and responder ids are
restricted to ``[A-Za-z0-9_-]`` so they can never inject ``/``, ``*`` or ``$`` into a key.

| key | kind | who declares it |
|---|---|---|
| fleet/tasknet/<responder>/proposals | queryable: encoded image + k -> proposals | cloud_tasknet responder |
| fleet/presence/tasknet/<responder> | liveliness token | cloud_tasknet responder |
| fleet/presence/robot/<robot> | liveliness token | robot agent |
| fleet/presence/orchestrator | liveliness token | orchestrator |
| fleet/presence/worker/<worker> | liveliness token | adaptation worker |
| fleet/robot/<robot>/onboard | queryable: upload begin / chunk / commit | orchestrator |
| fleet/robot/<robot>/jobs | queryable: job status query | orchestrator |
| fleet/robot/<robot>/job/status | publication: job status and progress | orchestrator, workers |
| fleet/robot/<robot>/adapter/champion | publication: new champion announced, alias moved | workers (after the gate), orchestrator (every alias move, rollbacks included) |
| fleet/robot/<robot>/adapter/fetch | queryable: adapter bytes by chunk | orchestrator |
| fleet/robot/<robot>/adapter/onnx | queryable: a version's signed ONNX by chunk | orchestrator |
| fleet/robot/<robot>/adapter/versions | queryable: versions the registry lists | orchestrator |
| fleet/robot/<robot>/detections | publication: detections per frame | robot agent |
| fleet/robot/<robot>/health | publication: agent health | robot agent |

Beside them, the ROS 2 graph a robot joins (rmw_zenoh's layout, robot_agent/rmw_zenoh.py and
docs/ros2.md): the data keys ``<domain>/<robot>/...`` of the topics in the robot's namespace
``/<robot>/...``, and the liveliness tokens ``@ros2_lv/<domain>/...`` of its ROS node
``door_agent_<robot>``. Only a robot whose id is also a ROS 2 name (``ros_name_of``) has them.
"""
from __future__ import annotations

import re

__all__ = ["ROOT", "check_id", "tasknet_proposals", "tasknet_presence", "TASKNET_PRESENCE_PATTERN",
           "responder_from_presence", "robot_presence", "ROBOT_PRESENCE_PATTERN", "ORCHESTRATOR_PRESENCE",
           "worker_presence", "WORKER_PRESENCE_PATTERN", "robot_from_key", "ALL_ONBOARD", "ALL_JOBS",
           "ALL_ADAPTER_FETCH", "ALL_ADAPTER_ONNX", "ALL_ADAPTER_VERSIONS", "ALL_JOB_STATUS", "ALL_ADAPTER_CHAMPION",
           "ALL_DETECTIONS", "ALL_HEALTH", "ALL_TASKNET_PROPOSALS", "ALL_PRESENCE", "ROS_LIVELINESS_ROOT",
           "ros_name_of", "ros_node_name", "ros_robot_topics", "ros_node_tokens", "ros_graph", "ros_listener_tokens"]

ROOT = "fleet"
_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_id(value: str, what: str = "id") -> str:
    if not isinstance(value, str) or not _ID.match(value):
        raise ValueError(f"invalid {what} {value!r}: use 1-64 characters of A-Z a-z 0-9 _ -")
    return value


# TaskNet responders
def tasknet_proposals(responder: str) -> str:
    return f"{ROOT}/tasknet/{check_id(responder, 'responder id')}/proposals"


def tasknet_presence(responder: str) -> str:
    return f"{ROOT}/presence/tasknet/{check_id(responder, 'responder id')}"


TASKNET_PRESENCE_PATTERN = f"{ROOT}/presence/tasknet/*"


def responder_from_presence(key: str) -> str:
    return key.rsplit("/", 1)[-1]


# Robots
def robot_presence(robot: str) -> str:
    return f"{ROOT}/presence/robot/{check_id(robot, 'robot id')}"


ROBOT_PRESENCE_PATTERN = f"{ROOT}/presence/robot/*"
ORCHESTRATOR_PRESENCE = f"{ROOT}/presence/orchestrator"


# Adaptation workers
def worker_presence(worker: str) -> str:
    return f"{ROOT}/presence/worker/{check_id(worker, 'worker id')}"


WORKER_PRESENCE_PATTERN = f"{ROOT}/presence/worker/*"


def _robot(robot: str, suffix: str) -> str:
    return f"{ROOT}/robot/{check_id(robot, 'robot id')}/{suffix}"


def _robot_key(suffix: str):
    """-> ``key(robot) = fleet/robot/<robot>/<suffix>``."""
    def key(robot: str) -> str:
        return _robot(robot, suffix)

    key.__doc__ = f"{ROOT}/robot/<robot>/{suffix}"
    return key


onboard = _robot_key("onboard")
jobs = _robot_key("jobs")
job_status = _robot_key("job/status")
adapter_champion = _robot_key("adapter/champion")
adapter_fetch = _robot_key("adapter/fetch")
adapter_onnx = _robot_key("adapter/onnx")
adapter_versions = _robot_key("adapter/versions")
detections = _robot_key("detections")
health = _robot_key("health")


def robot_from_key(key: str) -> str:
    """The robot id of any ``fleet/robot/<robot>/...`` or presence key."""
    parts = key.split("/")
    if len(parts) >= 3 and parts[0] == ROOT and parts[1] == "robot":
        return check_id(parts[2], "robot id")
    if len(parts) == 4 and parts[:3] == [ROOT, "presence", "robot"]:
        return check_id(parts[3], "robot id")
    raise ValueError(f"not a robot key: {key!r}")


# Wildcards the orchestrator declares once for all robots.
ALL_ONBOARD = f"{ROOT}/robot/*/onboard"
ALL_JOBS = f"{ROOT}/robot/*/jobs"
ALL_ADAPTER_FETCH = f"{ROOT}/robot/*/adapter/fetch"
ALL_ADAPTER_ONNX = f"{ROOT}/robot/*/adapter/onnx"
ALL_ADAPTER_VERSIONS = f"{ROOT}/robot/*/adapter/versions"
# ... and the wildcards the access-control rules name for whole roles.
ALL_JOB_STATUS = f"{ROOT}/robot/*/job/status"
ALL_ADAPTER_CHAMPION = f"{ROOT}/robot/*/adapter/champion"
ALL_DETECTIONS = f"{ROOT}/robot/*/detections"
ALL_HEALTH = f"{ROOT}/robot/*/health"
ALL_TASKNET_PROPOSALS = f"{ROOT}/tasknet/*/proposals"
ALL_PRESENCE = f"{ROOT}/presence/**"


# ROS 2 (rmw_zenoh's keys; what the access control grants a robot and the ros role)
ROS_LIVELINESS_ROOT = "@ros2_lv"
_ROS_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def ros_name_of(robot: str) -> str | None:
    """The robot id as a ROS 2 name (its namespace ``/<robot>``), or None when the id is not
    one (a "-", a leading digit): such a robot gets no ROS keys in a secured fleet, since
    mapping its id to a ROS name could make two robots' names collide."""
    return robot if _ROS_NAME.match(check_id(robot, "robot id")) else None


def ros_node_name(robot: str) -> str:
    """The agent's ROS 2 node name."""
    return f"door_agent_{check_id(robot, 'robot id').replace('-', '_')}"


def ros_robot_topics(domain: int, robot: str) -> str:
    """The data keys of every topic in the robot's namespace /<robot>/... on ``domain``."""
    return f"{int(domain)}/{check_id(robot, 'robot id')}/**"


def ros_node_tokens(domain: int, node: str) -> list[str]:
    """The liveliness tokens of node ``node`` on ``domain``: the node's own and its endpoints'."""
    return [f"{ROS_LIVELINESS_ROOT}/{int(domain)}/*/*/*/*/*/*/{node}", f"{ROS_LIVELINESS_ROOT}/{int(domain)}/*/*/*/*/*/*/{node}/**"]


def ros_graph(domain: int) -> str:
    """Every liveliness token of the ROS 2 graph on ``domain`` (what an rmw_zenoh session watches)."""
    return f"{ROS_LIVELINESS_ROOT}/{int(domain)}/**"


def ros_listener_tokens(domain: int) -> list[str]:
    """The tokens of nodes (NN) and subscriptions (MS) of any node: a read-only ROS 2 node's."""
    return [f"{ROS_LIVELINESS_ROOT}/{int(domain)}/*/*/*/{kind}/**" for kind in ("NN", "MS")]
