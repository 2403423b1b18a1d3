"""The orchestrator over real Zenoh and a real SQLite registry: uploads, refusals, job status,
adapter fetch (no adaptation here: see test_fleet_e2e.py)."""
from __future__ import annotations

import hashlib
import threading

import numpy as np
import pytest
import torch
from conftest import wait_for_subscriber, wait_for_token
from safetensors.torch import save

from fleet.services.orchestrator import Orchestrator, OrchestratorConfig
from fleet.services.upload_blobs import read_upload
from perception_common.samples import Sample
from perception_common.transport import keys, wire
from robot_agent.adapter_fetch import AdapterFetchError, fetch_adapter
from robot_agent.onboarding import OnboardingClient, OnboardingError


def _samples(n=6):
    rng = np.random.default_rng(2)
    return [Sample(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), np.array([[4, 4, 30, 40]], np.float32),
                   np.array([i % 2]), f"s{i}") for i in range(n)]


@pytest.fixture
def orch(tmp_path, open_session, migrated_registry):
    cfg = OrchestratorConfig(registry_url=migrated_registry(tmp_path / "reg.db"), artifact_root=str(tmp_path / "art"),
                             upload_root=str(tmp_path / "up"), min_samples=4, max_upload_mb=2.0, status_poll_s=0.2,
                             adaptation={"epochs": 1})
    server = open_session()
    o = Orchestrator(cfg, server).start()
    client = open_session()
    wait_for_token(client, keys.ORCHESTRATOR_PRESENCE)
    yield o, client, tmp_path
    o.stop()


def test_upload_registers_robot_and_enqueues_job(orch):
    o, client, tmp = orch
    statuses = []
    ev = threading.Event()

    def on_status(s):
        statuses.append(wire.decode(s.payload.to_bytes(), wire.JobStatus))
        ev.set()

    sub = client.declare_subscriber(keys.job_status("r1"), on_status)
    wait_for_subscriber(o.session, keys.job_status("r1"))  # the orchestrator's side sees it
    res = OnboardingClient(client, "r1").upload_samples(_samples(), environment="e1_dark_corridor", chunk_size=8192)
    assert res.n_samples == 6 and res.job_id >= 1
    job = o.store.jobs.get(res.job_id)
    assert job.state == "queued" and job.payload["n_samples"] == 6 and job.payload["adaptation"] == {"epochs": 1}
    # the samples are in the artifact store (where any worker reads them), not in a folder
    assert len(read_upload(o.store.artifacts, job.payload)) == 6 and "upload" not in job.payload
    assert not any((tmp / "up" / "r1").glob("*"))
    assert o.store.get_robot("r1").environment == "e1_dark_corridor"
    assert ev.wait(5) and statuses[0].job_id == res.job_id and statuses[0].state == "queued"
    # the jobs queryable answers from the registry
    [reply] = list(client.get(keys.jobs("r1"), payload=wire.encode(wire.JobStatusQuery("r1")), timeout=5))
    jl = wire.decode(reply.ok.payload.to_bytes(), wire.JobList)
    assert [j["job_id"] for j in jl.jobs] == [res.job_id]
    sub.undeclare()


def test_bad_uploads_are_refused_and_nothing_registered(orch):
    o, client, tmp = orch
    bad = _samples()
    bad[2].boxes = np.array([[10, 10, 640, 40]], np.float32)
    with pytest.raises(OnboardingError) as e:
        OnboardingClient(client, "bad1").upload_samples(bad)
    assert e.value.code == "bad_samples" and "outside the 64x48 image" in e.value.message
    with pytest.raises(OnboardingError) as e:
        OnboardingClient(client, "bad2").upload_samples(_samples(2))
    assert e.value.code == "too_few_samples" and "at least 4" in e.value.message
    big = [Sample(np.random.default_rng(i).integers(0, 255, (400, 600, 3), dtype=np.uint8),
                  np.array([[4, 4, 30, 40]]), np.array([0])) for i in range(5)]
    with pytest.raises(OnboardingError) as e:
        OnboardingClient(client, "bad3").upload_samples(big)
    assert e.value.code == "too_large" and "exceeds the limit of 2.0 MiB" in e.value.message
    assert o.store.list_robots().total == 0
    assert o.store.jobs.list().total == 0
    assert not any((tmp / "up").glob("bad*"))


def test_adapter_fetch_chunks_and_verifies(orch):
    o, client, tmp = orch
    with pytest.raises(AdapterFetchError) as e:
        fetch_adapter(client, "nobody")
    assert e.value.code == "not_found"
    o.store.ensure_robot("r9")
    data = save({"w": torch.arange(700_000, dtype=torch.float32)})  # 2.8 MB: three 1 MiB chunks
    v = o.store.register_version("r9", data, metrics={"tasknet": {"map": 1.0}, "adapted": {"map": 2.0}})
    with pytest.raises(AdapterFetchError):
        fetch_adapter(client, "r9")  # no champion yet
    o.store.set_alias("r9", "champion", v.version)
    got = fetch_adapter(client, "r9")
    assert got.version == v.version and got.data == data and got.sha256 == hashlib.sha256(data).hexdigest()
    assert o.stats["adapter_chunks"] == 3
    assert fetch_adapter(client, "r9", ref=str(v.version)).data == data


def test_malformed_frames_get_clear_errors(orch):
    o, client, tmp = orch
    [r] = list(client.get(keys.onboard("r1"), payload=b"garbage", timeout=5))
    err = wire.decode(r.err.payload.to_bytes(), wire.UploadError)
    assert err.code == "bad_request" and "truncated frame" in err.message
    [r] = list(client.get(keys.onboard("r1"), payload=wire.encode(wire.OnboardChunk("r1", "nope", 0, b"x")), timeout=5))
    assert wire.decode(r.err.payload.to_bytes(), wire.UploadError).code == "unknown_upload"
    [r] = list(client.get(keys.onboard("r1"), payload=wire.encode(wire.OnboardCommit("r2", "x")), timeout=5))
    assert "sent on 'r1'" in wire.decode(r.err.payload.to_bytes(), wire.UploadError).message
