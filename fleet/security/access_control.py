"""The router's Zenoh ``access_control`` section, generated from the fleet's roles.

Default deny; each issued identity (a certificate common name "<role>.<id>",
fleet/security/credentials.py) gets exactly the messages its role uses, in the direction it
uses them. "ingress" is what the router accepts *from* that session, "egress" what it passes
*to* it (docs/security.md lists what was checked on Zenoh 1.10.2: a request needs the
querier's ingress query and egress reply (a declared querier also egress declare_queryable),
and the queryable's ingress declare_queryable, egress query and ingress reply; a subscription
needs the subscriber's ingress declare_subscriber and egress put, and the publisher's ingress
put (a declared publisher also egress declare_subscriber)).

| role | may |
|---|---|
| robot <r> | put detections, health of r; subscribe to r's champion and job status; query r's onboard, jobs, adapter fetch, ONNX and versions; liveliness token of r; see the orchestrator's presence; TaskNet client (query any responder's proposals, see responders' presence) |
| orchestrator | declare the onboard, jobs, adapter fetch, ONNX and versions queryables of all robots; put job status and alias moves (champion key); its presence token |
| worker <w> | put job status and champion announcements of any robot; w's presence token; TaskNet client |
| responder <x> | declare x's proposals queryable; x's presence token |
| observer | subscribe to job status, detections, health, champions; watch presence |
| ros <n> | a read-only ROS 2 node (rmw_zenoh): subscribe to every robot's ROS topics, watch the ROS graph, declare its own nodes and subscriptions there |
| router <x> | everything under fleet/**, both ways: another router of the mesh (`fleet router --connect`) |

On each ROS domain of ``ros_domains`` a robot whose id is a ROS 2 name (keys.ros_name_of) also
puts the data keys of the topics in its namespace /<robot>/... and declares the liveliness
tokens of its own ROS node door_agent_<robot> (docs/ros2.md).

A router link carries the traffic of that router's own clients, which already passed their own
per-role rules at that router's ingress (each router of the mesh enforces the same generated
section), so the link itself is trusted with the whole key space; a router identity is issued
only to routers (docs/deployment.md).

Robot rules are per robot, so the router's rules are regenerated (and the router restarted)
when a robot is issued: `fleet router --credentials ROOT` does this at every start. A revoked
identity (`fleet credentials revoke ROLE.ID`, ROOT/revoked.json) gets no rules, so from the
router's next start it is denied everything (its certificate still opens a TLS link).
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from fleet.security.credentials import IdentityRef, list_identities, revocations
from perception_common.transport import keys

__all__ = ["IN", "OUT", "BOTH", "ROUTER_LINK_MESSAGES", "DEFAULT_ROS_DOMAINS", "role_rules", "access_control",
           "access_control_for_root"]

IN, OUT, BOTH = ["ingress"], ["egress"], ["ingress", "egress"]
DEFAULT_ROS_DOMAINS = (0,)  # ROS_DOMAIN_ID 0, the agent's and ROS 2's default


def _rule(what: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> dict:
    return {"id": what, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": key_exprs}


def _any_robot(key_exprs: list[str]) -> list[str]:
    """``fleet/robot/<r>/x`` -> ``fleet/robot/*/x`` (others unchanged). A declaration passes a
    rule only if the rule's key expression includes the declared one, and others declare
    wildcards over all robots (the orchestrator's queryables, an observer's subscriptions)."""
    out = []
    for k in key_exprs:
        parts = k.split("/")
        if len(parts) > 3 and parts[:2] == [keys.ROOT, "robot"]:
            parts[2] = "*"
        out.append("/".join(parts))
    return sorted(set(out))


def _querier(key_exprs: list[str]) -> list[dict]:
    """Send queries on ``key_exprs`` and receive their replies. A Zenoh querier (declare_querier)
    sends nothing until the router has told it of a matching queryable: egress declare_queryable
    (which tells it only that a queryable exists)."""
    return [_rule("query", ["query"], IN, key_exprs), _rule("reply", ["reply"], OUT, key_exprs),
            _rule("see-queryables", ["declare_queryable"], OUT, _any_robot(key_exprs))]


def _queryable(key_exprs: list[str]) -> list[dict]:
    """Declare queryables on ``key_exprs``, receive their queries and answer them."""
    return [_rule("declare", ["declare_queryable"], IN, key_exprs),
            _rule("query", ["query"], OUT, key_exprs),
            _rule("reply", ["reply"], IN, key_exprs)]


def _subscriber(key_exprs: list[str]) -> list[dict]:
    return [_rule("declare", ["declare_subscriber"], IN, key_exprs), _rule("put", ["put"], OUT, key_exprs)]


def _publisher(key_exprs: list[str]) -> list[dict]:
    """Put on ``key_exprs``. A Zenoh publisher (declare_publisher) sends nothing until the
    router has told it of a matching subscriber: egress declare_subscriber (which tells it only
    that a subscriber exists)."""
    return [_rule("put", ["put"], IN, key_exprs), _rule("see-subscribers", ["declare_subscriber"], OUT, _any_robot(key_exprs))]


def _presence_token(key_exprs: list[str]) -> list[dict]:
    return [_rule("token", ["liveliness_token"], IN, key_exprs)]


def _presence_watcher(key_exprs: list[str]) -> list[dict]:
    """Liveliness subscribers (with history) and liveliness queries on ``key_exprs``."""
    return [_rule("watch", ["declare_liveliness_subscriber", "liveliness_query"], IN, key_exprs),
            _rule("tokens", ["liveliness_token", "reply"], OUT, key_exprs)]


ROUTER_LINK_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                        "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


def _router_link() -> list[dict]:
    """Another router of the mesh: every message type, both ways, on the fleet's key space
    (without it a router-to-router link opens but carries nothing: default deny)."""
    return [_rule("mesh", ROUTER_LINK_MESSAGES, BOTH, [f"{keys.ROOT}/**"])]


def _tasknet_client() -> list[dict]:
    return _querier([keys.ALL_TASKNET_PROPOSALS]) + \
        _presence_watcher([keys.TASKNET_PRESENCE_PATTERN])


def _ros_robot(robot: str, domains: tuple[int, ...]) -> list[dict]:
    """A robot's ROS 2 output: put on its own namespace's topics, its own node's tokens."""
    if keys.ros_name_of(robot) is None or not domains:
        return []
    node = keys.ros_node_name(robot)
    return [_rule("ros-put", ["put"], IN, [keys.ros_robot_topics(d, robot) for d in domains]),
            _rule("ros-see-subscribers", ["declare_subscriber"], OUT, [keys.ros_robot_topics(d, robot) for d in domains]),
            _rule("ros-token", ["liveliness_token"], IN, [t for d in domains for t in keys.ros_node_tokens(d, node)])]


def _ros_listener(robots: list[str], domains: tuple[int, ...]) -> list[dict]:
    """A read-only ROS 2 node: subscriptions to the robots' ROS topics, the ROS graph (rmw_zenoh
    watches it from the start), tokens for its own nodes and subscriptions, never publishers."""
    topics = [keys.ros_robot_topics(d, r) for d in domains for r in robots if keys.ros_name_of(r) is not None]
    graph = [keys.ros_graph(d) for d in domains]
    if not graph:
        return []
    return ((_subscriber(topics) if topics else []) + _presence_watcher(graph)
            + _presence_token([t for d in domains for t in keys.ros_listener_tokens(d)]))


def role_rules(ref: IdentityRef, robots: Sequence[str] = (), ros_domains: Sequence[int] = DEFAULT_ROS_DOMAINS) -> list[dict]:
    """The rules of one identity; ids are "<common name>#<n>-<what>", unique in the section
    (Zenoh refuses the whole section over a repeated id). ``robots``: every robot id issued
    (a ROS node may read all their topics); ``ros_domains``: the ROS_DOMAIN_IDs granted."""
    rules = _role_rules(ref, list(robots), tuple(ros_domains))
    for n, rule in enumerate(rules):
        rule["id"] = f"{ref.common_name}#{n}-{rule['id']}"
    return rules


def _role_rules(ref: IdentityRef, robots: list[str], ros_domains: tuple[int, ...]) -> list[dict]:
    r = ref.id
    if ref.role == "robot":
        return (_publisher([keys.detections(r), keys.health(r)])
                + _subscriber([keys.adapter_champion(r), keys.job_status(r)])
                + _querier([keys.onboard(r), keys.jobs(r), keys.adapter_fetch(r), keys.adapter_onnx(r), keys.adapter_versions(r)])
                + _presence_token([keys.robot_presence(r)])
                + _presence_watcher([keys.ORCHESTRATOR_PRESENCE])  # wait for it before onboarding
                + _tasknet_client()
                + _ros_robot(r, ros_domains))
    if ref.role == "orchestrator":
        return (_queryable([keys.ALL_ONBOARD, keys.ALL_JOBS, keys.ALL_ADAPTER_FETCH, keys.ALL_ADAPTER_ONNX,
                            keys.ALL_ADAPTER_VERSIONS])
                + _publisher([keys.ALL_JOB_STATUS, keys.ALL_ADAPTER_CHAMPION])  # alias moves (rollbacks)
                + _presence_token([keys.ORCHESTRATOR_PRESENCE]))
    if ref.role == "worker":
        return (_publisher([keys.ALL_JOB_STATUS, keys.ALL_ADAPTER_CHAMPION])
                + _presence_token([keys.worker_presence(r)])
                + _tasknet_client())
    if ref.role == "responder":
        return _queryable([keys.tasknet_proposals(r)]) + _presence_token([keys.tasknet_presence(r)])
    if ref.role == "observer":
        return (_subscriber([keys.ALL_JOB_STATUS, keys.ALL_DETECTIONS, keys.ALL_HEALTH, keys.ALL_ADAPTER_CHAMPION])
                + _presence_watcher([keys.ALL_PRESENCE]))
    if ref.role == "ros":
        return _ros_listener(robots, ros_domains)
    if ref.role == "router":
        return _router_link()
    return []


def access_control(identities: list[IdentityRef], ros_domains: tuple[int, ...] = DEFAULT_ROS_DOMAINS) -> dict:
    """Zenoh's ``access_control`` section for these identities (default deny)."""
    rules, subjects, policies = [], [], []
    robots = [ref.id for ref in identities if ref.role == "robot"]
    for ref in identities:
        mine = role_rules(ref, robots, ros_domains)
        if not mine:
            continue
        rules += mine
        subjects.append({"id": ref.common_name, "cert_common_names": [ref.common_name]})
        policies.append({"id": ref.common_name, "rules": [x["id"] for x in mine], "subjects": [ref.common_name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def access_control_for_root(root: str | Path, ros_domains: tuple[int, ...] = DEFAULT_ROS_DOMAINS) -> dict:
    """``access_control`` for every identity issued under the credentials ``root`` and not
    revoked."""
    revoked = revocations(root).identities
    return access_control([ref for ref in list_identities(root) if ref.common_name not in revoked], ros_domains)
