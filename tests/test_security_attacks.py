"""The attacks of issue 12's Security section, each tried against a real secured fleet and shown
refused: real Zenoh sessions over mutual TLS on loopback, the router of conftest
``secure_fleet`` with the generated access control, a real orchestrator on a real SQLite
registry, the real agent with its trust checks.

The attacker is a legitimate identity of another role (robot ``x``), since a session without a
certificate from the fleet CA cannot even connect (first test). Every test also shows the
legitimate path working on the same keys, so a refusal is not just a broken setup.

No test waits a fixed time. Declarations are waited for (a publisher's matching status, a
liveliness reply); a refused message is shown not to arrive by ordering: the refused sender
then sends something allowed to the same receiver, or does a round trip through the router
(conftest ``router_round_trip``), before the legitimate message the test waits for.
"""
from __future__ import annotations

import hashlib
import time
import types
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import zenoh
from conditions import wait_for
from conftest import router_round_trip, wait_for_subscriber
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from safetensors.numpy import save

from adapter_registry.opening import open_store
from adapter_registry.signatures import LocalSignatureStore
from cloud_tasknet.client import TaskNetClient
from fleet.security.credentials import init_fleet, issue
from fleet.security.signatures import signer_from_settings
from fleet.services.adapter_listing import answer_versions
from fleet.services.orchestrator import Orchestrator, OrchestratorConfig
from fleet.sim.dataset import render_samples
from fleet.sim.environment import TARGET_ENVIRONMENTS
from perception_common.transport import keys, wire
from perception_common.transport.adapter_signature import sign_adapter
from perception_common.transport.router import open_router
from perception_common.transport.zenoh_config import client_config, free_loopback_port
from robot_agent.adapter_cache import AdapterCache, CachedAdapter
from robot_agent.adapter_fetch import AdapterFetchError, fetch_adapter
from robot_agent.adapter_trust import AdapterTrust, UntrustedAdapter
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig
from robot_agent.onboarding import OnboardingClient, OnboardingError


def _wait(cond, timeout_s: float = 15.0) -> bool:
    return bool(wait_for(cond, timeout_s))


class _NoTaskNet:
    def propose(self, image, k, deadline_s=None):
        raise RuntimeError("no TaskNet in this test")

    def close(self):
        pass


def _agent(fleet, session, robot, cache_dir, loads):
    """The real robot agent with its trust checks; the refiner loader records what it loads."""
    cfg = AgentConfig(robot_id=robot, router=fleet.endpoint, cache_dir=str(cache_dir), credentials=fleet.identity("robot", robot))
    return Agent(cfg, session, types.SimpleNamespace(close=lambda: None), tasknet=_NoTaskNet(),
                 refiner_loader=lambda data: loads.append(data) or object())


@pytest.fixture
def orchestrator(tmp_path, secure_fleet, secure_session, migrated_registry):
    cfg = OrchestratorConfig(router=secure_fleet.endpoint, registry_url=migrated_registry(tmp_path / "registry.db"),
                             artifact_root=str(tmp_path / "artifacts"), upload_root=str(tmp_path / "uploads"),
                             min_samples=2, status_poll_s=0.5, credentials=secure_fleet.identity("orchestrator", "main"))
    orch = Orchestrator(cfg, secure_session("orchestrator", "main")).start()
    probe = secure_session("observer", "probe")
    assert _wait(lambda: list(probe.liveliness().get(keys.ORCHESTRATOR_PRESENCE, timeout=1.0)))
    try:
        yield orch
    finally:
        orch.stop()


def _register_signed(fleet, orch, robot: str, data: bytes):
    """A version registered, signed and promoted as a worker does (fleet/services/worker.py)."""
    orch.store.ensure_robot(robot)
    ver = orch.store.register_version(robot, data, metrics={"adapted": {"map": 1.0}})
    signer = signer_from_settings("", fleet.identity("worker", "w1"), orch.signatures)
    signature = signer.sign_version(ver)
    orch.store.set_alias(robot, "champion", ver.version)  # robots run the registry's champion
    return ver, signature


def _adapter_bytes(tag: str, n: int = 256) -> bytes:
    """A small, valid safetensors file (the registry checks the format), distinct per ``tag``."""
    return save({"w": np.arange(n, dtype=np.float32)}, metadata={"tag": tag})


def _rogue_adapter(robot: str, version: int, data: bytes, signature: str | None = None):
    sha = hashlib.sha256(data).hexdigest()
    chunk = wire.AdapterChunk(robot, version, sha, len(data), 0, 1, 1 << 20, None, data, signature)
    ann = wire.ChampionAnnouncement(robot, version, sha, len(data), None, time.time(), signature)
    return chunk, ann


# ------------------------------------------------------------------------------ identities
def test_sessions_without_a_fleet_certificate_cannot_connect(secure_fleet, tmp_path):
    # no client certificate at all (TLS to the router, trusting its CA)
    no_cert = client_config(secure_fleet.endpoint, 750, secure_fleet.identity("robot", "x"))
    no_cert.insert_json5("transport/link/tls/enable_mtls", "false")
    no_cert.insert_json5("transport/link/tls/connect_certificate", "null")
    no_cert.insert_json5("transport/link/tls/connect_private_key", "null")
    # a certificate named like a fleet robot, from another CA
    other = tmp_path / "other"
    init_fleet(other)
    forged = client_config(secure_fleet.endpoint, 750, str(issue(other, "robot", "x")))
    # plain TCP to the TLS port
    plain = client_config(secure_fleet.endpoint.replace("tls/", "tcp/"), 750)

    def refused(cfg) -> bool:
        try:
            zenoh.open(cfg).close()
        except zenoh.ZError:
            return True
        return False

    # each attempt waits out its own 0.75 s connect timeout: the three run side by side
    with ThreadPoolExecutor(3) as pool:
        assert list(pool.map(refused, (no_cert, forged, plain))) == [True, True, True]
    # and the fleet's own certificate works
    zenoh.open(client_config(secure_fleet.endpoint, 5000, secure_fleet.identity("robot", "x"))).close()


# ------------------------------------------------------------------------------ attack 1
def test_rogue_announcement_and_fetch_queryable_install_nothing(secure_fleet, secure_session, orchestrator, tmp_path):
    """Robot x announces a champion for the victim and serves a matching 'complete' fetch
    queryable on the victim's key: the router drops both; the victim installs the legitimate
    signed v1 the worker announces afterwards, and only that."""
    rogue = secure_session("robot", "x")
    rogue_data = _adapter_bytes("rogue")
    chunk, ann = _rogue_adapter("victim", 99, rogue_data)
    served = []

    def serve(q):
        served.append(str(q.key_expr))
        q.reply(q.key_expr, wire.encode(chunk))

    rogue.declare_queryable(keys.adapter_fetch("victim"), serve, complete=True)
    rogue.declare_queryable(keys.ALL_ADAPTER_FETCH, serve, complete=True)
    rogue.declare_queryable(keys.adapter_versions("victim"), lambda q: q.reply(q.key_expr, wire.encode(
        wire.AdapterVersionList("victim", [{"version": 99, "sha256": ann.sha256}]))), complete=True)
    loads: list[bytes] = []
    agent = _agent(secure_fleet, secure_session("robot", "victim"), "victim", tmp_path / "cache", loads).start()
    worker = secure_session("worker", "w1")
    try:
        wait_for_subscriber(worker, keys.adapter_champion("victim"))  # the agent's subscription is at the router
        rogue.put(keys.adapter_champion("victim"), wire.encode(ann))
        rogue.put(keys.adapter_champion("x"), wire.encode(_rogue_adapter("x", 99, rogue_data)[1]))  # not even on its own key
        # the router has handled the rogue's queryables and announcements before the worker announces
        router_round_trip(rogue, keys.ORCHESTRATOR_PRESENCE)
        # the legitimate champion, signed by the worker and announced by it
        good = _adapter_bytes("legitimate")
        ver, sig = _register_signed(secure_fleet, orchestrator, "victim", good)
        worker.put(keys.adapter_champion("victim"), wire.encode(
            wire.ChampionAnnouncement("victim", ver.version, ver.artifact_sha256, ver.artifact_size, None, time.time(), sig)))
        assert _wait(lambda: agent.adapters.slot.version == ver.version), agent.adapters.fetch_errors
        announced = [e["version"] for e in agent.timeline.events() if e["event"] == "champion_announced"]
        # the rogue announcement never reached the robot (the worker's and, a poll later, the
        # orchestrator's announcement of the alias move may both have)
        assert announced and set(announced) == {ver.version}
        assert served == [] and loads == [good]
        # cached right after the offer (robot_agent/adapter_updater.py writes it once the swap is due)
        assert _wait(lambda: (agent.adapters.cache.load() or types.SimpleNamespace(sha256=None)).sha256 == ver.artifact_sha256)
    finally:
        agent.stop()


@pytest.fixture
def compromised_router(secure_fleet):
    """A router with the fleet's TLS identity but no access control: what a compromised router
    (or a misconfigured one) lets through. Only the signature stands in the way."""
    endpoint = f"tls/127.0.0.1:{free_loopback_port()}"
    router = open_router(endpoint, secure_fleet.identity("router", "main"), access_control=None)
    try:
        yield endpoint
    finally:
        router.close()


def test_compromised_router_cannot_install_a_foreign_adapter(secure_fleet, secure_session, compromised_router, tmp_path):
    """Through a router that forwards everything, a rogue serves forged fetch and listing
    queryables: unsigned, signed with another key, another robot's genuine signature, and a
    genuine fleet signature for a version the registry does not list. All refused, nothing
    cached; a forged cache is refused at restart."""
    ep = compromised_router
    rogue = secure_session("robot", "x", endpoint=ep)
    data = _adapter_bytes("foreign")
    sha = hashlib.sha256(data).hexdigest()
    fleet_signer = signer_from_settings("", secure_fleet.identity("worker", "w1"), LocalSignatureStore(tmp_path / "art"))
    offers = {
        1: None,  # unsigned
        2: sign_adapter(Ed25519PrivateKey.generate(), "victim", 2, sha),  # another key
        3: sign_adapter(fleet_signer.key, "y", 3, sha),  # robot y's genuine signature, replayed
    }
    current = {"version": 1}

    def serve_fetch(q):
        v = current["version"]
        q.reply(q.key_expr, wire.encode(_rogue_adapter("victim", v, data, offers.get(v))[0]))

    def serve_listing(q):  # the forged listing lists whatever is offered
        q.reply(q.key_expr, wire.encode(wire.AdapterVersionList("victim", [{"version": current["version"], "sha256": sha}])))

    rogue.declare_queryable(keys.adapter_fetch("victim"), serve_fetch, complete=True)
    listing = rogue.declare_queryable(keys.adapter_versions("victim"), serve_listing, complete=True)
    loads: list[bytes] = []
    agent = _agent(secure_fleet, secure_session("robot", "victim", endpoint=ep), "victim", tmp_path / "cache", loads)
    agent.config.router = ep
    agent.start()
    try:
        # the agent's subscription is at the router; the rogue's queryables were declared on the
        # same link before its announcements, so they are routed before the agent's fetch
        wait_for_subscriber(rogue, keys.adapter_champion("victim"))
        for v in (1, 2, 3):
            current["version"] = v
            n = len(agent.adapters.fetch_errors)
            rogue.put(keys.adapter_champion("victim"), wire.encode(_rogue_adapter("victim", v, data, offers[v])[1]))
            assert _wait(lambda n=n: any("signature" in e for e in agent.adapters.fetch_errors[n:])), \
                f"v{v}: no signature refusal: {agent.adapters.fetch_errors[n:]}"
        # a genuine fleet signature (a leaked worker key) for a version the registry does not list

        store = open_store(f"sqlite:///{tmp_path / 'registry.db'}", str(tmp_path / "art"))
        try:
            store.ensure_robot("victim")
            listing.undeclare()
            rogue.declare_queryable(keys.adapter_versions("victim"), lambda q: answer_versions(store, q), complete=True)
            current["version"] = 4
            offers[4] = sign_adapter(fleet_signer.key, "victim", 4, sha)
            n = len(agent.adapters.fetch_errors)
            rogue.put(keys.adapter_champion("victim"), wire.encode(_rogue_adapter("victim", 4, data, offers[4])[1]))
            # wait for this refusal itself: an earlier version's (or the start's catch-up fetch's)
            # "signature" refusal may still land after n was read
            assert _wait(lambda: any("not_listed" in e for e in agent.adapters.fetch_errors[n:])), agent.adapters.fetch_errors[n:]
        finally:
            store.close()
        assert loads == [] and agent.adapters.slot.version is None and agent.adapters.cache.load() is None
    finally:
        agent.stop()

    # at restart, a cache holding a foreign adapter (unsigned, or another robot's signature) is
    # refused. (An orchestrator stand-in answers the agents' catch-up fetch "no champion", so
    # that stopping them does not wait out an unanswered fetch's retries.)
    no_champion = secure_session("orchestrator", "main").declare_queryable(
        keys.ALL_ADAPTER_FETCH, lambda q: q.reply_err(wire.encode(wire.ErrorReply("not_found", "no champion yet"))), complete=True)
    for sig in (None, offers[3]):
        AdapterCache(tmp_path / "cache" / "victim").store(CachedAdapter(5, sha, data, {"signature": sig}))
        again = _agent(secure_fleet, secure_session("robot", "victim"), "victim", tmp_path / "cache", loads)
        again.config.router = ep
        again.start()
        again.stop()
        assert loads == [] and not any(e["event"] == "cached_adapter" for e in again.timeline.events())
    # ... and one with the fleet's signature for this robot is used
    AdapterCache(tmp_path / "cache" / "victim").store(
        CachedAdapter(5, sha, data, {"signature": sign_adapter(fleet_signer.key, "victim", 5, sha)}))
    ok = _agent(secure_fleet, secure_session("robot", "victim"), "victim", tmp_path / "cache", loads).start()
    ok.stop()
    no_champion.undeclare()
    assert loads == [data] and any(e["event"] == "cached_adapter" and e["version"] == 5 for e in ok.timeline.events())


# ------------------------------------------------------------------------------ attack 2
def _samples(n: int = 3):
    return render_samples(TARGET_ENVIRONMENTS[0], n, 0)


def test_upload_as_another_robot_is_refused(secure_fleet, secure_session, orchestrator):
    x = secure_session("robot", "x")
    samples = _samples()
    for client in (OnboardingClient(x, "y"), OnboardingClient(x, "y", timeout_s=2.0, retries=1)):
        with pytest.raises(OnboardingError) as e:
            client.upload_samples(samples, "hall")
        assert e.value.code == "unreachable"  # the router drops the query: no orchestrator sees it
    store = orchestrator.store
    assert store.list_robots().total == 0 and store.jobs.list().total == 0
    assert orchestrator.stats["uploads_accepted"] == 0 and orchestrator.stats["chunks"] == 0
    # on its own key, x cannot claim to be y either (the orchestrator checks the message)
    bad = OnboardingClient(x, "x")
    bad.robot_id = "y"
    with pytest.raises(OnboardingError) as e:
        bad.upload_samples(samples, "hall")
    assert e.value.code == "bad_request"
    # y itself uploads fine
    res = OnboardingClient(secure_session("robot", "y"), "y").upload_samples(samples, "hall")
    assert store.jobs.get(res.job_id).robot_id == "y" and store.list_robots().total == 1


# ------------------------------------------------------------------------------ attack 3
def test_fetching_another_robots_adapter_is_refused(secure_fleet, secure_session, orchestrator):
    data = _adapter_bytes("y", 100_000)
    ver, _sig = _register_signed(secure_fleet, orchestrator, "y", data)
    orchestrator.store.set_alias("y", "champion", ver.version)
    x = secure_session("robot", "x")
    with pytest.raises(AdapterFetchError) as e:
        fetch_adapter(x, "y", timeout_s=2.0, retries=1)
    assert e.value.code == "unreachable"
    with pytest.raises(UntrustedAdapter):  # not even y's version list
        AdapterTrust(None, "y", timeout_s=2.0).listed_versions(x)
    # wildcard queries are dropped too
    assert list(x.get("fleet/robot/*/adapter/fetch", payload=wire.encode(wire.AdapterFetchRequest("y")), timeout=2.0)) == []
    assert orchestrator.stats["adapter_chunks"] == 0
    got = fetch_adapter(secure_session("robot", "y"), "y")
    assert got.data == data and got.meta["signature"] == _sig


# ------------------------------------------------------------------------------ attack 4
def test_hijacking_another_robots_upload_is_refused(secure_fleet, secure_session, orchestrator):
    x = secure_session("robot", "x")
    answered = []

    def fake_accept(q):
        answered.append(str(q.key_expr))
        q.reply(q.key_expr, wire.encode(wire.OnboardAccepted("w", "fake", 4242, 999)))

    for key in (keys.onboard("w"), keys.ALL_ONBOARD, "fleet/robot/w/**"):
        x.declare_queryable(key, fake_accept, complete=True)
    router_round_trip(x, keys.ORCHESTRATOR_PRESENCE)  # the router has handled (refused) x's queryables
    res = OnboardingClient(secure_session("robot", "w"), "w").upload_samples(_samples(), "hall")
    assert answered == []
    assert res.job_id != 4242 and orchestrator.store.jobs.get(res.job_id).robot_id == "w"
    assert orchestrator.stats["uploads_accepted"] == 1


# ------------------------------------------------------------------------------ attack 5
def test_only_responders_serve_proposals(secure_fleet, secure_session):
    """A robot cannot declare a proposals queryable or a TaskNet presence token; a responder
    only its own. A robot queries a responder only on its own caller key (the responder's fair
    share is per caller): not as another robot, not anonymously."""
    asked = []
    x = secure_session("robot", "x")
    x.declare_queryable(keys.tasknet_proposals_queryable("evil"), lambda q: asked.append(1) or q.reply(q.key_expr, b"nan"), complete=True)
    x.declare_queryable(keys.ALL_TASKNET_QUERYABLES, lambda q: asked.append(1) or q.reply(q.key_expr, b"nan"), complete=True)
    tokens = [x.liveliness().declare_token(keys.tasknet_presence("evil"))]
    resp = secure_session("responder", "oracle-0")
    resp.declare_queryable(keys.tasknet_proposals_queryable("impostor"), lambda q: asked.append(2), complete=True)
    tokens.append(resp.liveliness().declare_token(keys.tasknet_presence("impostor")))
    callers = []
    resp.declare_queryable(keys.tasknet_proposals_queryable("oracle-0"),
                           lambda q: callers.append(keys.tasknet_caller(str(q.key_expr))) or q.reply(q.key_expr, b"real"), complete=True)
    tokens.append(resp.liveliness().declare_token(keys.tasknet_presence("oracle-0")))
    y = secure_session("robot", "y")
    router_round_trip(x, keys.TASKNET_PRESENCE_PATTERN)  # the router has handled x's declarations

    def responders_once_oracle_seen() -> set[str] | None:
        seen = {keys.responder_from_presence(str(r.ok.key_expr)) for r in y.liveliness().get(keys.TASKNET_PRESENCE_PATTERN, timeout=2.0)}
        return seen if "oracle-0" in seen else None

    # once oracle-0's token is seen, the router has also handled what the responder declared before it
    assert wait_for(responders_once_oracle_seen, 10.0) == {"oracle-0"}
    for rid in ("evil", "impostor"):
        assert list(y.get(keys.tasknet_proposals(rid, "y"), payload=b"img", timeout=2.0)) == []
    assert [r.ok.payload.to_bytes() for r in y.get(keys.tasknet_proposals("oracle-0", "y"), payload=b"img", timeout=2.0)] == [b"real"]
    for posing in (keys.tasknet_proposals("oracle-0", "x"), keys.tasknet_proposals("oracle-0"), keys.ALL_TASKNET_QUERYABLES):
        assert list(y.get(posing, payload=b"img", timeout=2.0)) == [], posing
    assert asked == [] and callers == ["y"]
    client = TaskNetClient(y, timeout_s=2.0, client_id="y")
    try:
        assert _wait(lambda: client.responders() == ["oracle-0"], 5.0), client.responders()
    finally:
        client.close()


def test_only_workers_and_the_orchestrator_announce_champions(secure_fleet, secure_session):
    """Each role announces a champion for robot y from its own session (a session's own
    subscribers get its puts locally); only the worker's (a promotion) and the orchestrator's
    (an alias move such as a rollback, fleet/services/alias_announcer.py) reach the observer. Before the worker
    announces, each refused sender shows that the router has handled its announcement: robots
    and the orchestrator with an allowed put to the same observer, the responder by answering a
    query, the observer with a liveliness round trip."""
    got, controls = [], []
    obs = secure_session("observer", "probe")
    obs.declare_subscriber(keys.ALL_ADAPTER_CHAMPION, lambda s: got.append(wire.decode(s.payload.to_bytes(), wire.ChampionAnnouncement).version))
    for key in (keys.ALL_DETECTIONS, keys.ALL_JOB_STATUS):
        obs.declare_subscriber(key, lambda s: controls.append(str(s.key_expr)))
    resp = secure_session("responder", "oracle-0")
    resp.declare_queryable(keys.tasknet_proposals_queryable("oracle-0"), lambda q: q.reply(q.key_expr, b"ok"), complete=True)
    token = resp.liveliness().declare_token(keys.tasknet_presence("oracle-0"))
    worker = secure_session("worker", "w1")
    router_round_trip(obs, keys.ALL_PRESENCE)  # the observer's subscriptions are at the router

    def announce(s, version: int) -> None:
        s.put(keys.adapter_champion("y"), wire.encode(wire.ChampionAnnouncement("y", version, "0" * 64, 1)))

    def put_control(s, key: str, payload: bytes) -> None:
        wait_for_subscriber(s, key)
        s.put(key, payload)
        assert _wait(lambda: key in controls), f"control on {key} never reached the observer"
        controls.remove(key)

    try:
        for ident, version in (("x", 1), ("y", 2)):
            s = secure_session("robot", ident)
            announce(s, version)
            put_control(s, keys.detections(ident), b"frame")
        s = secure_session("orchestrator", "main")
        announce(s, 3)
        put_control(s, keys.job_status("y"), wire.encode(wire.JobStatus("y", 1, "queued")))
        announce(resp, 4)
        assert _wait(lambda: [r for r in worker.get(keys.tasknet_proposals("oracle-0", "w1"), payload=b"img", timeout=2.0) if r.ok])
        s = secure_session("observer", "probe")
        announce(s, 5)
        router_round_trip(s, keys.ALL_PRESENCE)
        wait_for_subscriber(worker, keys.adapter_champion("y"))
        announce(worker, 6)
        assert _wait(lambda: 6 in got and 3 in got)
        assert sorted(got) == [3, 6]
    finally:
        token.undeclare()


def test_router_process_enforces_the_rules_generated_from_the_credentials(secure_fleet, supervisor):
    """`fleet router --credentials ROOT` (a real router process): the rules come from the
    identities under ROOT."""
    endpoint = f"tls/127.0.0.1:{free_loopback_port()}"
    router = supervisor.start("router", ["router", "--listen", endpoint, "--credentials", str(secure_fleet.root)])
    supervisor.wait_for_line(router, "listening", 20)
    open_ = lambda role, ident: zenoh.open(client_config(endpoint, 5000, secure_fleet.identity(role, ident)))  # noqa: E731
    sessions = [open_("observer", "probe"), open_("robot", "x")]
    try:
        got = []
        sessions[0].declare_subscriber(keys.ALL_DETECTIONS, lambda s: got.append(str(s.key_expr)))
        wait_for_subscriber(sessions[1], keys.detections("x"))
        sessions[1].put(keys.detections("y"), b"forged")
        sessions[1].put(keys.detections("x"), b"own")  # same link, after the forged one
        assert _wait(lambda: got)
        assert got == [keys.detections("x")]
    finally:
        for s in reversed(sessions):
            s.close()


def test_a_robot_sees_nothing_of_another_robot(secure_fleet, secure_session, orchestrator):
    """Job status, champions and detections of robot y, and its job list: y and the observer
    get them, x gets nothing (and does get its own champion and job status, sent after y's)."""
    x, y, obs = secure_session("robot", "x"), secure_session("robot", "y"), secure_session("observer", "probe")
    seen = {"x": [], "y": [], "obs": [], "x_own": []}
    for who, s in (("x", x), ("y", y), ("obs", obs)):
        for key in (keys.job_status("y"), keys.adapter_champion("y")):
            s.declare_subscriber(key, lambda smp, who=who: seen[who].append(str(smp.key_expr)))
    for who, s in (("x", x), ("obs", obs)):
        s.declare_subscriber(keys.detections("y"), lambda smp, who=who: seen[who].append(str(smp.key_expr)))
    for key in (keys.job_status("x"), keys.adapter_champion("x")):
        x.declare_subscriber(key, lambda smp: seen["x_own"].append(str(smp.key_expr)))
    orchestrator.store.ensure_robot("y")
    worker = secure_session("worker", "w1")
    # every subscription (x's refused ones included) is handled by the router before anything is sent
    router_round_trip(x, keys.ORCHESTRATOR_PRESENCE)
    router_round_trip(y, keys.ORCHESTRATOR_PRESENCE)
    router_round_trip(obs, keys.ALL_PRESENCE)
    wait_for_subscriber(y, keys.detections("y"))
    y.put(keys.detections("y"), b"frame")
    router_round_trip(y, keys.ORCHESTRATOR_PRESENCE)  # routed before the worker's announcements below
    for key in (keys.adapter_champion("y"), keys.adapter_champion("x")):
        wait_for_subscriber(worker, key)
    for key in (keys.job_status("y"), keys.job_status("x")):
        wait_for_subscriber(orchestrator.session, key)
    # y's first, then x's own on the same links: had y's been routed to x, x would have it first
    worker.put(keys.adapter_champion("y"), wire.encode(wire.ChampionAnnouncement("y", 1, "0" * 64, 1)))
    worker.put(keys.adapter_champion("x"), wire.encode(wire.ChampionAnnouncement("x", 1, "0" * 64, 1)))
    orchestrator.publish_status(wire.JobStatus("y", 1, "queued"))
    orchestrator.publish_status(wire.JobStatus("x", 2, "queued"))
    assert _wait(lambda: len(seen["obs"]) == 3 and len(seen["y"]) == 2 and len(seen["x_own"]) == 2), seen
    assert seen["x"] == []
    query = wire.encode(wire.JobStatusQuery("y"))
    assert list(x.get(keys.jobs("y"), payload=query, timeout=2.0)) == []
    assert wire.decode(list(y.get(keys.jobs("y"), payload=query, timeout=5.0))[0].ok.payload.to_bytes(), wire.JobList).robot_id == "y"
