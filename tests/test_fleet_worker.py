"""The adaptation worker against a real SQLite registry: gate decisions, failures recorded,
a dead worker's job retried after its lease. The adaptation itself is replaced by a stand-in
here (unit test); test_fleet_e2e.py runs the real one."""
from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from registry_fixtures import FakeClock
from safetensors.torch import load

from adapter_registry.errors import NotFound
from adapter_registry.opening import open_store
from fleet.cli.main import main
from fleet.services.registry_access import open_registry
from fleet.services.upload_blobs import store_upload
from fleet.services.worker import Worker, WorkerConfig
from perception_common.samples import Sample, write_coco
from r2snet.adaptation import AdaptationResult

N_SAMPLES = 40  # 10 held out: enough for the gate's bootstrap to tell a clear winner
DOOR = [[2, 2, 20, 30]]


class _FakeTaskNet:
    def wait_for_responders(self, n=1, timeout_s=None):
        return [f"fake-{i}" for i in range(n)]

    def propose(self, image, k):
        return np.zeros((0, 7), np.float32), None

    def close(self):
        pass


# Stand-in detectors, keyed by a "quality" tensor in their adapter file: GOOD finds every door
# with the right class, BAD finds it with the wrong one (AP 0). The worker loads them through
# its refiner_loader, so the gate, the registration and the alias logic run for real.
GOOD, BAD = 1, 0
KIND_CODE = {"r2snet_anchored": 2, "recalibrated_tasknet": 1}


class _FakeRefiner:
    operating_threshold = 0.5
    recalibration = None  # the Refiner protocol's: none carried

    def __init__(self, quality: int, kind: str):
        self.quality, self.kind = quality, kind

    def detect(self, image, proposals):
        label = 0 if self.quality == GOOD else 1
        return np.array(DOOR, np.float32), np.array([0.9], np.float32), np.array([label])


def _state(quality: int, kind: str) -> dict:
    return {"adapter.kind": torch.tensor([KIND_CODE[kind]]), "quality": torch.tensor([quality])}


def fake_loader(data):
    state = load(bytes(data)) if isinstance(data, (bytes, bytearray)) else data
    kind = {v: k for k, v in KIND_CODE.items()}[int(state["adapter.kind"][0])]
    return _FakeRefiner(int(state["quality"][0]), kind)


def _fake_adapt(adapter_quality, recal_quality=BAD, extra=None):
    def adapt(samples, proposals_fn, cfg, progress, cancel, split=None):
        proposals_fn([s.image for s in samples])
        progress(0.5, "half way")
        if adapter_quality is None:
            raise ValueError("no doors could be learnt")
        return AdaptationResult(state_dict=_state(adapter_quality, "r2snet_anchored"),
                                metrics={"tasknet": {"map": 10.0, **(extra or {})}, "adapted": {"map": 20.0, **(extra or {})}},
                                config=cfg, seconds=0.1, recalibrated_state=_state(recal_quality, "recalibrated_tasknet"))
    return adapt


@pytest.fixture
def store(tmp_path, migrated_registry):
    s = open_registry(migrated_registry(tmp_path / "reg.db"), str(tmp_path / "art"))
    yield s
    s.close()


def _job(store, tmp_path, robot="r1"):
    rng = np.random.default_rng(0)
    samples = [Sample(rng.integers(0, 255, (40, 40, 3), dtype=np.uint8), DOOR, [0]) for _ in range(N_SAMPLES)]
    folder = tmp_path / "up" / robot
    write_coco(samples, folder)
    store.ensure_robot(robot)
    stored = store_upload(store.artifacts, folder)  # as the orchestrator does: workers read the store
    return store.jobs.enqueue(robot, {**stored.payload(), "adaptation": {"epochs": 1}}, max_attempts=2)


def _worker(store, session, quality, wid="w1", extra=None, recal=BAD):
    cfg = WorkerConfig(worker_id=wid, lease_seconds=1.0, heartbeat_s=0.2, poll_s=0.1, max_jobs=1)
    return Worker(cfg, session, store=store, tasknet=_FakeTaskNet(), adapt_fn=_fake_adapt(quality, recal, extra),
                  refiner_loader=fake_loader)


def test_gate_moves_champion_only_when_better(store, tmp_path, zenoh_session):
    _job(store, tmp_path)
    _worker(store, zenoh_session, GOOD).run(threading.Event())  # beats the (bad) recalibrated TaskNet
    v1 = store.get_alias("r1", "champion")
    assert v1.version == 1 and v1.config["kind"] == "r2snet_anchored" and v1.metrics["gate"]["promote"]
    _job(store, tmp_path)
    _worker(store, zenoh_session, GOOD).run(threading.Event())  # as good as the champion: not better
    assert store.get_alias("r1", "champion").version == 1
    [j2, j1] = store.jobs.list("r1").items
    assert j2.result["version"] == 2 and j2.result["outcome"] == "kept" and "champion v1 stays" in j2.result["reason"]
    assert j1.result["outcome"] == "champion"
    assert store.read_artifact(store.get_version("r1", 2))[:8]  # the artifact is stored either way


def test_a_losing_adapter_leaves_the_robot_on_the_recalibrated_tasknet(store, tmp_path, zenoh_session):
    _job(store, tmp_path)
    _worker(store, zenoh_session, BAD, recal=GOOD).run(threading.Event())
    v = store.get_alias("r1", "champion")
    assert v.version == 1 and v.config["kind"] == "recalibrated_tasknet"
    gate = v.metrics["gate"]
    assert gate["register"] == "recalibrated" and "no adapter beats" in gate["reason"]
    assert any("within the noise or worse" in r for r in gate["reasons"])
    assert store.alias_history("r1", "champion")[-1].reason.startswith("gate: no adapter beats")
    assert store.list_versions("r1").total == 1  # exactly one version for the job


def test_registry_show_tells_why(store, tmp_path, zenoh_session, capsys):
    _job(store, tmp_path)
    _worker(store, zenoh_session, BAD, recal=GOOD).run(threading.Event())
    capsys.readouterr()
    assert main(["registry", "show", "r1", "--db", f"sqlite:///{tmp_path / 'reg.db'}", "--artifacts", str(tmp_path / "art")]) == 0
    out = capsys.readouterr().out
    assert "r1/1 (recalibrated_tasknet)" in out and "why" in out and "no adapter beats the recalibrated TaskNet" in out
    assert main(["registry", "show", "r1/1", "--db", f"sqlite:///{tmp_path / 'reg.db'}", "--artifacts", str(tmp_path / "art")]) == 0
    out = capsys.readouterr().out
    assert "recalibrated_tasknet" in out and "within the noise or worse" in out
    # the operating-curve figures the gate recorded: the fallback finds every door, the adapter none
    assert "recalibrated TaskNet: TP@BFD 100.0 [100.0, 100.0], door AP 100.0" in out
    assert "adapter: TP@BFD 0.0 [0.0, 0.0], door AP 100.0, full-curve mAP 0.0" in out
    assert "adapter - fallback: TP@BFD -100.0 [-100.0, -100.0]" in out


def test_the_gate_records_the_operating_curve_figures(store, tmp_path, zenoh_session):
    _job(store, tmp_path)
    _worker(store, zenoh_session, GOOD).run(threading.Event())
    figures = store.get_alias("r1", "champion").metrics["gate"]["figures"]
    adapter, fallback = figures["adapter"], figures["fallback"]
    assert adapter["tp_at_bfd"] == 100.0 and adapter["tp_at_bfd_lo"] == 100.0 and fallback["tp_at_bfd"] == 0.0
    assert adapter["door_ap"] == fallback["door_ap"] == 100.0  # the bad one finds the doors, with the wrong class
    assert adapter["map_full"] == 100.0 and fallback["class_accuracy"] == 0.0
    assert set(adapter["tp_at_budget"]) == {"0.5", "1.0", "2.0", "4.0", "8.0"}
    assert figures["adapter_vs_fallback"]["tp_at_bfd"] == {"diff": 100.0, "lo": 100.0, "hi": 100.0}
    # the stand-in recalibrated TaskNet carries no settings to re-decode: the single label it is
    assert figures["fallback_choice"]["name"] == "recalibrated" and figures["fallback_name"] == "recalibrated TaskNet"


def test_undefined_metrics_are_stored_as_null(store, tmp_path, zenoh_session):
    # a held-out share without open doors has no AP for that class (NaN): the version must
    # still register (the registry takes plain JSON only) and the gate still decide on mAP
    _job(store, tmp_path)
    _worker(store, zenoh_session, GOOD, extra={"ap_open": float("nan"), "bfd": float("inf")}).run(threading.Event())
    v = store.get_alias("r1", "champion")
    assert v.version == 1 and v.metrics["adapted"]["ap_open"] is None and v.metrics["tasknet"]["bfd"] is None
    assert store.jobs.list("r1").items[0].state == "succeeded"


def test_failed_announcement_keeps_the_promotion(store, tmp_path, zenoh_session):
    # the alias moves first (the registry is the truth robots catch up from when they join):
    # a publish that fails afterwards is reported in the result, the job still succeeds once
    _job(store, tmp_path)
    w = _worker(store, zenoh_session, GOOD)

    class _BrokenPublisher:
        def put(self, payload):
            raise RuntimeError("session closing")

    real_pub = w._pub
    w._pub = lambda key: _BrokenPublisher() if key.endswith("champion") else real_pub(key)
    w.run(threading.Event())
    [job] = store.jobs.list("r1").items
    assert job.state == "succeeded" and job.attempts == 1
    assert job.result["outcome"] == "champion" and job.result["announced"] is False
    assert store.get_alias("r1", "champion").version == 1
    assert len(store.list_versions("r1").items) == 1  # no retry registered a second version


def test_failure_is_recorded(store, tmp_path, zenoh_session):
    job = _job(store, tmp_path)
    _worker(store, zenoh_session, None).run(threading.Event())
    j = store.jobs.get(job.id)
    assert j.state == "failed" and "no doors could be learnt" in j.error
    with pytest.raises(NotFound):
        store.get_alias("r1", "champion")


def test_dead_workers_job_is_retried_after_its_lease(tmp_path, zenoh_session):
    clock = FakeClock()  # the lease runs out on the store's clock, without waiting for it
    store = open_store(f"sqlite:///{tmp_path / 'reg.db'}", tmp_path / "art", clock=clock)
    job = _job(store, tmp_path)
    claimed = store.jobs.claim("dead-worker", lease_seconds=0.5)  # claims, then never heartbeats
    assert claimed.id == job.id
    assert store.jobs.claim("w2", lease_seconds=5) is None  # still leased
    clock.advance(0.8)
    try:
        _worker(store, zenoh_session, GOOD, wid="w2").run(threading.Event())
    finally:
        store.close()
    j = store.jobs.get(job.id)
    assert j.state == "succeeded" and j.attempts == 2 and j.worker_id == "w2"
    assert store.get_alias("r1", "champion").version == 1
