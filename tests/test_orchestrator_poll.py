"""Bounded state in the orchestrator's job-status poll (issue #21: it read only the 200 newest
jobs, and its ``_seen`` never shrank): it reads every queued and running job page by page, and
remembers only those. Publishing is recorded instead of sent (no Zenoh here)."""
from __future__ import annotations

from fleet.services.orchestrator import JOB_POLL_PAGE, Orchestrator, OrchestratorConfig


def _orchestrator(tmp_path, migrated_registry) -> tuple[Orchestrator, list]:
    cfg = OrchestratorConfig(registry_url=migrated_registry(tmp_path / "reg.db"), artifact_root=str(tmp_path / "art"),
                             upload_root=str(tmp_path / "up"))
    o = Orchestrator(cfg, session=None)
    published: list = []
    o.publish_status = published.append  # type: ignore[method-assign]
    return o, published


def test_the_poll_sees_every_job_and_forgets_finished_ones(tmp_path, migrated_registry):
    o, published = _orchestrator(tmp_path, migrated_registry)
    try:
        o.store.ensure_robot("r1")
        n = JOB_POLL_PAGE + 50
        jobs = [o.store.jobs.enqueue("r1", {"n": i}) for i in range(n)]
        o.poll_jobs_once()
        assert len(published) == n and len(o._seen) == n  # the oldest 50 too, not only the newest page
        published.clear()
        oldest = o.store.jobs.claim("w1", 60.0)
        assert oldest.id == jobs[0].id  # beyond the newest page
        o.store.jobs.heartbeat(oldest.id, "w1", 0.5, "half way", lease_seconds=60.0)
        o.poll_jobs_once()
        assert [(m.job_id, m.state, m.progress) for m in published] == [(oldest.id, "running", 0.5)]
        published.clear()
        o.store.jobs.complete(oldest.id, "w1", {"version": 1, "outcome": "champion"})
        for j in jobs[1:101]:
            o.store.jobs.cancel(j.id, "test")
        o.poll_jobs_once()
        assert sorted(m.job_id for m in published) == sorted([oldest.id] + [j.id for j in jobs[1:101]])
        assert {m.state for m in published} == {"succeeded", "cancelled"}
        assert len(o._seen) == n - 101 and oldest.id not in o._seen  # only what is still queued or running
        published.clear()
        o.poll_jobs_once()
        assert published == []  # nothing changed: nothing published again
    finally:
        o.stop()
