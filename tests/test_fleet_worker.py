"""The adaptation worker against a real SQLite registry: gate decisions, failures recorded,
a dead worker's job retried after its lease. The adaptation itself is replaced by a stand-in
here (unit test); test_fleet_e2e.py runs the real one."""
from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest

from fleet.services.orchestrator import open_registry
from fleet.services.worker import Worker, WorkerConfig, gate
from perception_common.samples import Sample, write_coco


def test_gate_rules():
    m = lambda a, t: {"adapted": {"map": a}, "tasknet": {"map": t}}  # noqa: E731
    assert gate(m(40, 30), None)[0]
    ok, why = gate(m(30, 30), None)
    assert not ok and "does not beat the TaskNet" in why
    assert gate(m(40, 30), m(35, 30))[0]
    ok, why = gate(m(40, 30), m(45, 30))
    assert not ok and "champion" in why
    assert not gate(m(40, 30), None, min_gain=15)[0]
    assert not gate({"adapted": {}}, None)[0]
    assert gate({"adapted": {"map_full": 5}, "tasknet": {"map_full": 1}}, None, metric="map_full")[0]


class _FakeTaskNet:
    def propose(self, image, k):
        return np.zeros((0, 7), np.float32), None

    def close(self):
        pass


def _fake_adapt(score, extra=None):
    def adapt(samples, proposals_fn, cfg, progress, cancel):
        import torch

        proposals_fn([s.image for s in samples[:2]])
        progress(0.5, "half way")
        if score is None:
            raise ValueError("no doors could be learnt")
        return SimpleNamespace(state_dict={"w": torch.ones(3)}, config={"epochs": cfg.epochs}, seconds=0.1,
                               metrics={"tasknet": {"map": 10.0, **(extra or {})}, "adapted": {"map": float(score), **(extra or {})}})
    return adapt


@pytest.fixture
def store(tmp_path):
    s = open_registry(f"sqlite:///{tmp_path / 'reg.db'}", str(tmp_path / "art"))
    yield s
    s.close()


def _job(store, tmp_path, robot="r1"):
    rng = np.random.default_rng(0)
    samples = [Sample(rng.integers(0, 255, (40, 40, 3), dtype=np.uint8), [[2, 2, 20, 30]], [0]) for _ in range(4)]
    folder = tmp_path / "up" / robot
    write_coco(samples, folder)
    store.ensure_robot(robot)
    return store.enqueue_job(robot, {"upload": str(folder), "adaptation": {"epochs": 1}}, max_attempts=2)


def _worker(store, session, score, wid="w1", extra=None):
    cfg = WorkerConfig(worker_id=wid, lease_seconds=1.0, heartbeat_s=0.2, poll_s=0.1, max_jobs=1)
    return Worker(cfg, session, store=store, tasknet=_FakeTaskNet(), adapt_fn=_fake_adapt(score, extra))


def test_gate_moves_champion_only_when_better(store, tmp_path, zenoh_session):
    _job(store, tmp_path)
    w = _worker(store, zenoh_session, 20.0)
    w.run(threading.Event())
    assert store.get_alias("r1", "champion").version == 1
    _job(store, tmp_path)
    w = _worker(store, zenoh_session, 15.0)  # beats TaskNet (10) but not the champion (20)
    w.run(threading.Event())
    assert store.get_alias("r1", "champion").version == 1
    [j2, j1] = store.list_jobs("r1").items
    assert j2.result["version"] == 2 and j2.result["outcome"] == "kept" and "champion" in j2.result["reason"]
    assert j1.result["outcome"] == "champion"
    assert store.read_artifact(store.get_version("r1", 2))[:8]  # the artifact is stored either way


def test_undefined_metrics_are_stored_as_null(store, tmp_path, zenoh_session):
    # a held-out share without open doors has no AP for that class (NaN): the version must
    # still register (the registry takes plain JSON only) and the gate still decide on mAP
    _job(store, tmp_path)
    _worker(store, zenoh_session, 20.0, extra={"ap_open": float("nan"), "bfd": float("inf")}).run(threading.Event())
    v = store.get_alias("r1", "champion")
    assert v.version == 1 and v.metrics["adapted"]["ap_open"] is None and v.metrics["tasknet"]["bfd"] is None
    assert store.list_jobs("r1").items[0].state == "succeeded"


def test_failed_announcement_keeps_the_promotion(store, tmp_path, zenoh_session):
    # the alias moves first (the registry is the truth robots catch up from when they join):
    # a publish that fails afterwards is reported in the result, the job still succeeds once
    _job(store, tmp_path)
    w = _worker(store, zenoh_session, 20.0)

    class _BrokenPublisher:
        def put(self, payload):
            raise RuntimeError("session closing")

    real_pub = w._pub
    w._pub = lambda key: _BrokenPublisher() if key.endswith("champion") else real_pub(key)
    w.run(threading.Event())
    [job] = store.list_jobs("r1").items
    assert job.state == "succeeded" and job.attempts == 1
    assert job.result["outcome"] == "champion" and job.result["announced"] is False
    assert store.get_alias("r1", "champion").version == 1
    assert len(store.list_versions("r1").items) == 1  # no retry registered a second version


def test_failure_is_recorded(store, tmp_path, zenoh_session):
    from adapter_registry.errors import NotFound

    job = _job(store, tmp_path)
    _worker(store, zenoh_session, None).run(threading.Event())
    j = store.get_job(job.id)
    assert j.state == "failed" and "no doors could be learnt" in j.error
    with pytest.raises(NotFound):
        store.get_alias("r1", "champion")


def test_dead_workers_job_is_retried_after_its_lease(tmp_path, zenoh_session):
    from adapter_registry.sqlalchemy_store import open_store

    from registry_fixtures import FakeClock

    clock = FakeClock()  # the lease runs out on the store's clock, without waiting for it
    store = open_store(f"sqlite:///{tmp_path / 'reg.db'}", tmp_path / "art", clock=clock)
    job = _job(store, tmp_path)
    claimed = store.claim_job("dead-worker", lease_seconds=0.5)  # claims, then never heartbeats
    assert claimed.id == job.id
    assert store.claim_job("w2", lease_seconds=5) is None  # still leased
    clock.advance(0.8)
    try:
        _worker(store, zenoh_session, 30.0, wid="w2").run(threading.Event())
    finally:
        store.close()
    j = store.get_job(job.id)
    assert j.state == "succeeded" and j.attempts == 2 and j.worker_id == "w2"
    assert store.get_alias("r1", "champion").version == 1
