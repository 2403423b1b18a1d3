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
| robot <r> | put detections, health of r; subscribe to r's champion and job status; query r's onboard, jobs, adapter fetch and versions; liveliness token of r; see the orchestrator's presence; TaskNet client (query any responder's proposals on r's own key, see responders' presence) |
| orchestrator | declare the onboard, jobs, adapter fetch and versions queryables of all robots; put job status; its presence token |
| worker <w> | put job status and champion announcements of any robot; w's presence token; TaskNet client (on w's own key) |
| responder <x> | declare x's proposals queryable; x's presence token |
| observer | subscribe to job status, detections, health, champions; watch presence |
| router <x> | everything under fleet/**, both ways: another router of the mesh (`fleet router --connect`) |

A router link carries the traffic of that router's own clients, which already passed their own
per-role rules at that router's ingress (each router of the mesh enforces the same generated
section), so the link itself is trusted with the whole key space; a router identity is issued
only to routers (docs/deployment.md).

Robot rules are per robot, so the router's rules are regenerated (and the router restarted)
when a robot is issued: `fleet router --credentials ROOT` does this at every start.
"""
from __future__ import annotations

from pathlib import Path

from fleet.security.credentials import IdentityRef, list_identities
from perception_common.transport import keys

__all__ = ["IN", "OUT", "BOTH", "ROUTER_LINK_MESSAGES", "role_rules", "access_control",
           "access_control_for_root"]

IN, OUT, BOTH = ["ingress"], ["egress"], ["ingress", "egress"]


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


def _tasknet_client(caller: str) -> list[dict]:
    """Query any responder, but only on the caller's own key under it (the responder shares its
    work out per caller by that key, so one identity cannot pose as another); see the
    responders' queryables (declared on ``.../proposals/**``) and their presence."""
    own = [f"{keys.ROOT}/tasknet/*/proposals/{keys.check_id(caller, 'caller id')}"]
    return [_rule("query", ["query"], IN, own), _rule("reply", ["reply"], OUT, own),
            _rule("see-queryables", ["declare_queryable"], OUT, [keys.ALL_TASKNET_QUERYABLES])] + \
        _presence_watcher([keys.TASKNET_PRESENCE_PATTERN])


def role_rules(ref: IdentityRef) -> list[dict]:
    """The rules of one identity; ids are "<common name>#<n>-<what>", unique in the section
    (Zenoh refuses the whole section over a repeated id)."""
    rules = _role_rules(ref)
    for n, rule in enumerate(rules):
        rule["id"] = f"{ref.common_name}#{n}-{rule['id']}"
    return rules


def _role_rules(ref: IdentityRef) -> list[dict]:
    r = ref.id
    if ref.role == "robot":
        return (_publisher([keys.detections(r), keys.health(r)])
                + _subscriber([keys.adapter_champion(r), keys.job_status(r)])
                + _querier([keys.onboard(r), keys.jobs(r), keys.adapter_fetch(r), keys.adapter_versions(r)])
                + _presence_token([keys.robot_presence(r)])
                + _presence_watcher([keys.ORCHESTRATOR_PRESENCE])  # wait for it before onboarding
                + _tasknet_client(r))
    if ref.role == "orchestrator":
        return (_queryable([keys.ALL_ONBOARD, keys.ALL_JOBS, keys.ALL_ADAPTER_FETCH, keys.ALL_ADAPTER_VERSIONS])
                + _publisher([keys.ALL_JOB_STATUS])
                + _presence_token([keys.ORCHESTRATOR_PRESENCE]))
    if ref.role == "worker":
        return (_publisher([keys.ALL_JOB_STATUS, keys.ALL_ADAPTER_CHAMPION])
                + _presence_token([keys.worker_presence(r)])
                + _tasknet_client(r))
    if ref.role == "responder":
        return _queryable([keys.tasknet_proposals_queryable(r)]) + _presence_token([keys.tasknet_presence(r)])
    if ref.role == "observer":
        return (_subscriber([keys.ALL_JOB_STATUS, keys.ALL_DETECTIONS, keys.ALL_HEALTH, keys.ALL_ADAPTER_CHAMPION])
                + _presence_watcher([keys.ALL_PRESENCE]))
    if ref.role == "router":
        return _router_link()
    return []


def access_control(identities: list[IdentityRef]) -> dict:
    """Zenoh's ``access_control`` section for these identities (default deny)."""
    rules, subjects, policies = [], [], []
    for ref in identities:
        mine = role_rules(ref)
        if not mine:
            continue
        rules += mine
        subjects.append({"id": ref.common_name, "cert_common_names": [ref.common_name]})
        policies.append({"id": ref.common_name, "rules": [x["id"] for x in mine], "subjects": [ref.common_name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def access_control_for_root(root: str | Path) -> dict:
    """``access_control`` for every identity issued under the credentials ``root``."""
    return access_control(list_identities(root))
