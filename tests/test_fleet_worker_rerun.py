"""Exactly one version per upload: a job whose worker died after registering its version and
before completing the job is finished by the next worker from that version, without a second
adaptation or registration (real registry: SQLite, and PostgreSQL when FLEET_TEST_POSTGRES_URL
is set; the adaptation is a stand-in, test_fleet_e2e.py runs the real one). Killing real worker
processes in both windows is in tests/faults/."""
from __future__ import annotations

import threading

import pytest

from fleet.services.worker import Worker, WorkerConfig

try:
    from registry_fixtures import clock, make_artifact, make_metrics, registry_url, store
    from test_fleet_worker import GOOD, _fake_adapt, _FakeTaskNet, _job, fake_loader
except ImportError:  # tests/ imported as a package
    from tests.registry_fixtures import clock, make_artifact, make_metrics, registry_url, store  # noqa: F401
    from tests.test_fleet_worker import GOOD, _fake_adapt, _FakeTaskNet, _job, fake_loader


def _adapt(calls: list):
    inner = _fake_adapt(GOOD)

    def adapt(samples, proposals_fn, cfg, progress, cancel, split=None):
        calls.append(len(samples))
        return inner(samples, proposals_fn, cfg, progress, cancel)
    return adapt


def _run_worker(store, session, calls, wid="w2"):
    cfg = WorkerConfig(worker_id=wid, lease_seconds=30.0, heartbeat_s=0.2, poll_s=0.05, max_jobs=1)
    Worker(cfg, session, store=store, tasknet=_FakeTaskNet(), adapt_fn=_adapt(calls),
           refiner_loader=fake_loader).run(threading.Event())


def _die_after_registering(store, clock, job, promote: bool, decided: bool = True):
    """What a worker SIGKILLed between registering and completing leaves: a running job with
    an expiring lease and a version registered under the job's id, with the gate's decision
    (``decided``) in its metrics (champion moved or not)."""
    claimed = store.jobs.claim("dead-worker", lease_seconds=5)
    assert claimed.id == job.id
    metrics = {**make_metrics(10.0, 40.0), "gate": {"promote": decided, "reason": "adapter beats the recalibrated TaskNet"}}
    ver = store.register_version(job.robot_id, make_artifact(1), metrics=metrics, job_id=job.id)
    if promote:
        store.set_alias(job.robot_id, "champion", ver.version, reason="gate: dead attempt")
    clock.advance(10)  # its lease runs out: the job is claimable again
    return ver


@pytest.mark.parametrize("promoted", [False, True], ids=["before-promotion", "after-promotion"])
def test_rerun_completes_the_version_the_dead_attempt_registered(store, clock, tmp_path, zenoh_session, promoted):
    job = _job(store, tmp_path)
    ver = _die_after_registering(store, clock, job, promoted)
    calls: list = []
    _run_worker(store, zenoh_session, calls)
    j = store.jobs.get(job.id)
    assert j.state == "succeeded" and j.attempts == 2 and j.worker_id == "w2"
    assert j.result["version"] == ver.version and j.result["resumed"] is True
    assert j.result["outcome"] == "champion"
    assert calls == []  # no second adaptation
    assert store.list_versions("r1").total == 1
    assert store.get_alias("r1", "champion").version == ver.version


def test_rerun_gates_the_registered_version_against_the_champion(store, clock, tmp_path, zenoh_session):
    store.ensure_robot("r1")
    champ = store.register_version("r1", make_artifact(9), metrics=make_metrics(10.0, 60.0))
    store.set_alias("r1", "champion", champ.version)
    job = _job(store, tmp_path)
    ver = _die_after_registering(store, clock, job, promote=False, decided=False)  # the gate kept the champion
    _run_worker(store, zenoh_session, [])
    j = store.jobs.get(job.id)
    assert j.state == "succeeded" and j.result["version"] == ver.version and j.result["outcome"] == "kept"
    assert store.get_alias("r1", "champion").version == champ.version
    assert store.list_versions("r1").total == 2


def test_a_normal_run_registers_under_its_job_id(store, tmp_path, zenoh_session):
    job = _job(store, tmp_path)
    calls: list = []
    _run_worker(store, zenoh_session, calls, wid="w1")
    j = store.jobs.get(job.id)
    assert j.state == "succeeded" and len(calls) == 1 and "resumed" not in j.result
    assert store.version_for_job(job.id).version == j.result["version"] == 1
