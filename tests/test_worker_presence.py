"""Workers hold a presence (liveliness) token on fleet/presence/worker/<id>, as the responder,
the orchestrator and the agents do; the router's access control lets a worker declare its own
token only."""
from __future__ import annotations

from conditions import wait_for
from conftest import router_round_trip

from fleet.security.access_control import role_rules
from fleet.security.credentials import IdentityRef
from fleet.services.worker import Worker, WorkerConfig
from perception_common.transport import keys


class _Unused:
    """Registry / TaskNet stand-in: presence needs neither."""

    def close(self):
        pass


def _workers_seen(session) -> set[str]:
    return {str(r.ok.key_expr).rsplit("/", 1)[-1]
            for r in session.liveliness().get(keys.WORKER_PRESENCE_PATTERN, timeout=2.0) if r.ok is not None}


def test_worker_presence_comes_and_goes(open_session) -> None:
    observer = open_session()
    worker = Worker(WorkerConfig(worker_id="w-presence"), open_session(), store=_Unused(), tasknet=_Unused())
    assert wait_for(lambda: "w-presence" in _workers_seen(observer), 10.0)
    worker.close()
    assert wait_for(lambda: "w-presence" not in _workers_seen(observer), 10.0)


def test_access_control_allows_a_worker_its_own_token_only() -> None:
    rules = role_rules(IdentityRef("worker", "w1"))
    tokens = [r for r in rules if r["messages"] == ["liveliness_token"]]
    assert [r["key_exprs"] for r in tokens] == [[keys.worker_presence("w1")]]
    assert all(r["flows"] == ["ingress"] for r in tokens)


def test_secured_router_passes_the_workers_token_and_nobody_elses(secure_fleet, secure_session) -> None:
    observer = secure_session("observer", "probe")
    worker = Worker(WorkerConfig(worker_id="w1"),
                    secure_session("worker", "w1"), store=_Unused(), tasknet=_Unused())
    rogue, other_w1 = secure_session("robot", "x"), secure_session("worker", "w1")
    # a token both senders may watch, for their round trips through the router
    responder = secure_session("responder", "oracle-0").liveliness().declare_token(keys.tasknet_presence("oracle-0"))
    forged = [rogue.liveliness().declare_token(keys.worker_presence("w2")),
              other_w1.liveliness().declare_token(keys.worker_presence("w3"))]
    try:
        assert wait_for(lambda: "w1" in _workers_seen(observer), 10.0)
        # the router has handled both refused tokens (one link each, in order): no fixed window
        for sender in (rogue, other_w1):
            router_round_trip(sender, keys.TASKNET_PRESENCE_PATTERN)
        assert _workers_seen(observer) == {"w1"}
    finally:
        worker.close()
        for token in forged + [responder]:
            token.undeclare()
