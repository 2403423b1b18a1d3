"""The router mesh (docs/deployment.md): several endpoints per client with failover, routers
connected to routers (`fleet router --connect`), mutual TLS + access control across the link,
and the link re-dialled after the other router comes back. Real routers on loopback."""
from __future__ import annotations

import argparse
import json
import shutil

import pytest
import zenoh
from conditions import wait_for
from conftest import router_round_trip

from fleet.cli.main import build_parser
from fleet.security.access_control import access_control_for_root
from fleet.security.credentials import identity_folder, init_fleet, issue
from fleet.services.worker import WorkerConfig
from perception_common.config import add_config_flags, config_from_args
from perception_common.transport import zenoh_config
from perception_common.transport.router import open_router
from perception_common.transport.zenoh_config import free_loopback_port, open_client
from robot_agent.cloud_rejoin import CloudRejoin


def _tcp() -> str:
    return f"tcp/127.0.0.1:{free_loopback_port()}"


def test_endpoint_lists_are_parsed_checked_and_configured():
    a, b = "tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"
    assert zenoh_config.parse_endpoints(f"{a}, {b},{a}") == [a, b]
    assert zenoh_config.parse_endpoints([a, f"{b},{a}"]) == [a, b]
    with pytest.raises(ValueError, match="explicit"):
        zenoh_config.parse_endpoints(f"{a},udp/127.0.0.1:7003")
    one = json.loads(zenoh_config.client_config_json(a))
    assert one["connect"]["endpoints"] == [a] and "retry" not in one["connect"]
    two = json.loads(zenoh_config.client_config_json(f"{a},{b}"))
    # several endpoints: each tried once per attempt, in order (no retry stuck on the first)
    assert two["connect"] == {"endpoints": [a, b], "timeout_ms": 10_000, "retry": {"period_init_ms": 0}}
    assert two["scouting"]["multicast"]["enabled"] is False and two["scouting"]["gossip"]["enabled"] is False
    r = json.loads(zenoh_config.router_config_json([a, b], connect=["tcp/127.0.0.1:7447"]))
    assert r["listen"]["endpoints"] == [a, b] and r["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert r["connect"]["retry"] == zenoh_config.ROUTER_RETRY
    assert r["scouting"]["multicast"]["enabled"] is False and r["scouting"]["gossip"]["enabled"] is False


def test_secured_endpoints_tls_and_quic(secure_fleet):
    router = secure_fleet.identity("router", "main")
    cfg = json.loads(zenoh_config.router_config_json("quic/127.0.0.1:7010", router, connect=["tls/127.0.0.1:7447"]))
    tls = cfg["transport"]["link"]["tls"]
    # a router that dials another one presents its own certificate and checks the other's name
    assert tls["connect_certificate"].endswith("cert.pem") and tls["listen_certificate"] == tls["connect_certificate"]
    assert tls["verify_name_on_connect"] is True and tls["enable_mtls"] is True
    with pytest.raises(ValueError, match="tls/"):  # credentials never go with a plain endpoint
        zenoh_config.router_config_json("tls/127.0.0.1:7010", router, connect=["tcp/127.0.0.1:7447"])
    with pytest.raises(ValueError, match="credentials"):
        zenoh_config.client_config_json("tcp/127.0.0.1:7447,quic/127.0.0.1:7448")


def test_client_fails_over_between_listed_routers():
    a, b = _tcp(), _tcp()
    rb = open_router(b)
    ra = client = None
    try:
        client = open_client([a, b], connect_timeout_ms=5000)  # a is down: b is taken
        assert [str(z) for z in client.info.routers_zid()] == [str(rb.zid())]
        ra = open_router(a)
        got = []
        sub = ra.declare_subscriber("fleet/test/failover", lambda s: got.append(s.payload.to_bytes()))
        rb.close()
        rb = None
        assert wait_for(lambda: [str(z) for z in client.info.routers_zid()] == [str(ra.zid())], 10.0)
        assert wait_for(lambda: (client.put("fleet/test/failover", b"x"), got)[1], 5.0, poll_s=0.2)
        sub.undeclare()
    finally:
        for s in (client, ra, rb):
            if s is not None:
                s.close()


def test_open_client_with_no_router_up_gives_up_within_its_timeout():
    with pytest.raises(zenoh.ZError):
        open_client([_tcp(), _tcp()], connect_timeout_ms=300)


def _proposals_reachable(robot) -> bool:
    replies = [r.ok.payload.to_bytes() for r in robot.get("fleet/tasknet/t1/proposals/r1", timeout=2.0) if r.ok]
    return replies == [b"proposals"]


def test_mesh_with_mutual_tls_and_access_control_reconnects(tmp_path):
    """A building router dials the cloud router (tls/, mutual TLS, both enforcing the generated
    access control): a robot behind the building reaches a responder behind the cloud and sees
    the orchestrator's presence; what its role denies stays denied; the cloud router restarts
    and the link comes back by itself (presence seen going and coming: the agent's catch-up)."""
    init_fleet(tmp_path)
    for role, ident in [("router", "cloud"), ("router", "b1"), ("robot", "r1"), ("robot", "r2"),
                        ("responder", "t1"), ("orchestrator", "main")]:
        issue(tmp_path, role, ident)
    acl = access_control_for_root(tmp_path)

    def ident(role, i):
        return str(identity_folder(tmp_path, role, i))

    cloud_ep, b1_ep = f"tls/127.0.0.1:{free_loopback_port()}", f"tls/127.0.0.1:{free_loopback_port()}"
    sessions = []
    try:
        cloud = open_router(cloud_ep, ident("router", "cloud"), acl)
        sessions.append(open_router(b1_ep, ident("router", "b1"), acl, connect=[cloud_ep]))
        responder = open_client(cloud_ep, 5000, ident("responder", "t1"))
        orchestrator = open_client(cloud_ep, 5000, ident("orchestrator", "main"))
        robot = open_client(b1_ep, 5000, ident("robot", "r1"))
        sessions += [responder, orchestrator, robot]

        def serve():
            queryable = responder.declare_queryable("fleet/tasknet/t1/proposals/**", lambda q: q.reply(q.key_expr, b"proposals"))
            token = orchestrator.liveliness().declare_token("fleet/presence/orchestrator")
            return queryable, token

        entities = serve()
        assert wait_for(lambda: _proposals_reachable(robot), 10.0, poll_s=0.2)
        seen = []
        watch = robot.liveliness().declare_subscriber("fleet/presence/orchestrator", lambda s: seen.append(str(s.kind)),
                                                      history=True)
        assert wait_for(lambda: seen, 5.0) and "PUT" in seen[-1]
        got = []
        spy = orchestrator.declare_subscriber("fleet/robot/r2/detections", lambda s: got.append(1))
        robot.put("fleet/robot/r2/detections", b"not mine")  # robot r1 may not speak for r2
        # the cloud router goes away and comes back on the same endpoint
        for e in (*entities, spy):
            e.undeclare()
        cloud.close()
        assert wait_for(lambda: seen and "DELETE" in seen[-1], 20.0)
        cloud = open_router(cloud_ep, ident("router", "cloud"), acl)
        entities = serve()
        assert wait_for(lambda: seen and "PUT" in seen[-1], 20.0)
        assert wait_for(lambda: _proposals_reachable(robot), 10.0, poll_s=0.2)
        assert got == []
        watch.undeclare()
        for e in entities:
            e.undeclare()
    finally:
        for s in reversed(sessions):
            s.close()
        cloud.close()


def test_router_flag_repeats_in_every_service():
    parser = argparse.ArgumentParser()
    add_config_flags(parser, WorkerConfig)
    args = parser.parse_args(["--router", "tls/10.0.0.1:7447", "--router", "tls/10.0.0.2:7447,tls/10.0.0.3:7447"])
    cfg = config_from_args(WorkerConfig, args)
    assert zenoh_config.parse_endpoints(cfg.router) == ["tls/10.0.0.1:7447", "tls/10.0.0.2:7447", "tls/10.0.0.3:7447"]

    ns = build_parser("router").parse_args(["router", "--listen", "tcp/127.0.0.1:7001", "--listen", "tcp/127.0.0.1:7002",
                                    "--connect", "tcp/127.0.0.1:7447"])
    assert ns.listen == ["tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"] and ns.connect == ["tcp/127.0.0.1:7447"]


def test_cloud_rejoin_fires_each_time_the_orchestrator_comes_into_view(open_session):
    robot, orchestrator = open_session(), open_session()
    calls = []
    watch = CloudRejoin(robot, lambda: calls.append(1))
    barrier = orchestrator.liveliness().declare_token("fleet/presence/barrier")
    try:
        # a token declared before the robot's liveliness subscriber reaches the router is not
        # replayed to it: once the router answers the robot's query, it has that subscriber
        router_round_trip(robot, "fleet/presence/barrier")
        for n in (1, 2):
            token = orchestrator.liveliness().declare_token("fleet/presence/orchestrator")
            assert wait_for(lambda n=n: len(calls) == n, 5.0)
            token.undeclare()
        assert watch.rejoins == 2
    finally:
        barrier.undeclare()
        watch.undeclare()


def test_router_lease_is_explicit_and_bounded():
    cfg = json.loads(zenoh_config.router_config_json("tcp/127.0.0.1:7001", lease_ms=3000))
    assert cfg["transport"]["link"]["tx"] == {"lease": 3000}
    assert "tx" not in json.loads(zenoh_config.router_config_json("tcp/127.0.0.1:7001"))["transport"]["link"]
    with pytest.raises(ValueError, match="lease_ms"):
        zenoh_config.router_config_json("tcp/127.0.0.1:7001", lease_ms=10)


def test_router_rules_need_only_certificates(tmp_path):
    """A building router's host gets the CA certificate and the issued certificates, never the
    CA's private key: the access control is generated from those alone."""
    init_fleet(tmp_path / "admin")
    for role, ident in [("router", "b1"), ("robot", "r1")]:
        issue(tmp_path / "admin", role, ident)
    host = tmp_path / "router-host"
    (host / "ca").mkdir(parents=True)
    shutil.copy(tmp_path / "admin" / "ca" / "ca.pem", host / "ca" / "ca.pem")
    for cert in (tmp_path / "admin" / "identities").glob("*/cert.pem"):
        (host / "identities" / cert.parent.name).mkdir(parents=True)
        shutil.copy(cert, host / "identities" / cert.parent.name / "cert.pem")
    acl = access_control_for_root(host)
    assert [s["id"] for s in acl["subjects"]] == ["robot.r1", "router.b1"]


def test_quic_endpoint_with_mutual_tls_carries_queries(secure_fleet):
    """The installed wheel has QUIC: a router on quic/ with the fleet's TLS settings, a
    responder-like queryable and a robot's query through it."""
    endpoint = f"quic/127.0.0.1:{free_loopback_port()}"
    router = open_router(endpoint, secure_fleet.identity("router", "main"), access_control_for_root(secure_fleet.root))
    sessions = []
    try:
        responder = open_client(endpoint, 5000, secure_fleet.identity("responder", "oracle-0"))
        robot = open_client(endpoint, 5000, secure_fleet.identity("robot", "r1"))
        sessions += [responder, robot]
        q = responder.declare_queryable("fleet/tasknet/oracle-0/proposals/**", lambda q: q.reply(q.key_expr, b"proposals"))
        key = "fleet/tasknet/oracle-0/proposals/r1"  # the robot's own caller key
        assert wait_for(lambda: [r.ok.payload.to_bytes() for r in robot.get(key, timeout=2.0) if r.ok] == [b"proposals"],
                        10.0, poll_s=0.2)
        q.undeclare()
    finally:
        for s in reversed(sessions):
            s.close()
        router.close()
