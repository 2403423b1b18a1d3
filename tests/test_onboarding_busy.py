"""A ``busy`` refusal carries a retry-after that the onboarding client honours: with every
upload slot of a real orchestrator taken, robots wait and retry and all onboard once slots free
up, each with one job; a client whose wait budget runs out gives up with a clear ``busy``."""
from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from conditions import wait_for
from conftest import wait_for_token

from fleet.services.orchestrator import Orchestrator, OrchestratorConfig
from perception_common.samples import Sample
from perception_common.transport import keys, wire
from robot_agent.onboarding import OnboardingClient, OnboardingError, samples_bundle


def _samples(n=4, seed=0):
    rng = np.random.default_rng(seed)
    return [Sample(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), np.array([[4, 4, 30, 40]], np.float32),
                   np.array([i % 2]), f"s{i}") for i in range(n)]


@pytest.fixture
def orch(tmp_path, open_session, migrated_registry):
    cfg = OrchestratorConfig(registry_url=migrated_registry(tmp_path / "reg.db"), artifact_root=str(tmp_path / "art"),
                             upload_root=str(tmp_path / "up"), min_samples=4, max_open_uploads=2,
                             busy_retry_after_s=0.2, status_poll_s=0.5)
    o = Orchestrator(cfg, open_session()).start()
    client = open_session()
    wait_for_token(client, keys.ORCHESTRATOR_PRESENCE)
    yield o, client
    o.stop()


def _hold_slots(client, n: int) -> list[tuple[str, str]]:
    """Begin ``n`` uploads and leave them open: every slot is taken."""
    held = []
    manifest, _ = samples_bundle(_samples(), chunk_size=8192)
    for i in range(n):
        robot = f"holder{i}"
        [r] = list(client.get(keys.onboard(robot), timeout=5,
                              payload=wire.encode(wire.OnboardBegin(robot, json.loads(manifest.to_json())))))
        held.append((robot, wire.decode(r.ok.payload.to_bytes(), wire.UploadAck).upload_id))
    return held


def _release(client, held) -> None:
    for robot, uid in held:
        list(client.get(keys.onboard(robot), payload=wire.encode(wire.OnboardAbort(robot, uid)), timeout=5))


def test_busy_refusal_carries_retry_after(orch):
    o, client = orch
    held = _hold_slots(client, 2)
    manifest, _ = samples_bundle(_samples(), chunk_size=8192)
    [r] = list(client.get(keys.onboard("r9"), timeout=5,
                          payload=wire.encode(wire.OnboardBegin("r9", json.loads(manifest.to_json())))))
    err = wire.decode(r.err.payload.to_bytes(), wire.UploadError)
    assert err.code == "busy" and err.retry_after_s == 0.2
    _release(client, held)


def test_refused_robots_wait_and_all_onboard_once_slots_free(orch):
    o, client = orch
    held = _hold_slots(client, 2)
    clients = [OnboardingClient(client, f"r{i}", busy_wait_s=60) for i in range(3)]
    results: dict = {}

    def onboard(c: OnboardingClient, seed: int) -> None:
        try:
            results[c.robot_id] = c.upload_samples(_samples(seed=seed), chunk_size=8192)
        except Exception as e:  # reported by the assertion below
            results[c.robot_id] = e

    threads = [threading.Thread(target=onboard, args=(c, i)) for i, c in enumerate(clients)]
    for t in threads:
        t.start()
    # each was refused and is waiting, not failed
    assert wait_for(lambda: all(c.busy_refusals >= 1 for c in clients), 30.0), [c.busy_refusals for c in clients]
    assert results == {}
    _release(client, held)
    for t in threads:
        t.join(timeout=60)
    assert sorted(results) == ["r0", "r1", "r2"]
    assert all(not isinstance(r, Exception) for r in results.values()), results
    for rid, res in results.items():
        [job] = o.store.jobs.list(robot_id=rid).items
        assert job.id == res.job_id  # exactly one job each


def test_client_gives_up_when_its_wait_budget_runs_out(orch):
    o, client = orch
    held = _hold_slots(client, 2)
    c = OnboardingClient(client, "r1", busy_wait_s=0.5)
    with pytest.raises(OnboardingError) as e:
        c.upload_samples(_samples(), chunk_size=8192)
    assert e.value.code == "busy" and "gave up" in e.value.message and c.busy_refusals >= 1
    assert all(j.robot_id != "r1" for j in o.store.jobs.list().items)  # nothing queued for it
    _release(client, held)


def test_retry_after_on_the_wire():
    for cls in (wire.UploadError, wire.ErrorReply):
        msg = wire.decode(wire.encode(cls("busy", "full", None, 1.5)))
        assert msg.retry_after_s == 1.5
        assert wire.decode(wire.encode(cls("busy", "full"))).retry_after_s is None
        for bad in (-1.0, 1e6):
            with pytest.raises(wire.WireError, match="retry_after_s"):
                wire.encode(cls("busy", "full", None, bad))
