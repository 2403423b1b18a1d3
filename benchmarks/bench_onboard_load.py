"""Load: N robots (default 50) onboarding at once against one orchestrator and its workers,
with the orchestrator's and the onboarding client's default settings (16 upload slots; robots
refused "busy" wait its retry-after and come back). Prints the time until every upload is
accepted and until every job has ended, and checks that all robots onboarded, each with exactly
one job and exactly one version (none lost, none duplicated).

Real processes on loopback (fleet/services/supervisor.py): a router, one TaskNet responder
(trained weights when present), the orchestrator and ``--workers`` adaptation workers, one
SQLite registry. The robots are threads here, each with its own Zenoh session, released
together. The adaptation is a small fast config (``--adaptation``, default 1 epoch) so the run
takes minutes: it measures the fleet's handling of the load, not adapter quality. Bounded:
everything stops after ``--timeout-s``.

    .venv/bin/python benchmarks/bench_onboard_load.py [--robots 50] [--samples 12] [--workers 2]
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path

from _zenoh_procs import weights_spec

from adapter_registry.opening import open_store
from fleet.services.supervisor import Supervisor
from fleet.sim.dataset import render_samples
from perception_common.transport import keys
from perception_common.transport.zenoh_config import free_loopback_port, open_client
from r2snet.model import default_pretrained_path
from robot_agent.onboarding import OnboardingClient

FAST_ADAPTATION = {"epochs": 1, "flip": False, "threads": 1, "proposal_batch": 4}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=50)
    p.add_argument("--samples", type=int, default=12, help="labelled frames each robot uploads")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--adaptation", default=json.dumps(FAST_ADAPTATION), help="AdaptationConfig overrides (JSON)")
    p.add_argument("--environment", default="e1_dark_corridor")
    p.add_argument("--timeout-s", type=float, default=1500.0)
    args = p.parse_args()


    weights, described = weights_spec()
    out = Path(tempfile.mkdtemp(prefix="bench_onboard_load_"))
    router = f"tcp/127.0.0.1:{free_loopback_port()}"
    registry, artifacts = f"sqlite:///{out / 'registry.db'}", str(out / "artifacts")
    robots = [f"load{i:03d}" for i in range(args.robots)]
    t_render = time.monotonic()
    uploads = {r: render_samples(args.environment, args.samples, 50_000 + 1000 * i) for i, r in enumerate(robots)}
    print(f"rendered {args.robots} x {args.samples} samples in {time.monotonic() - t_render:.1f} s", flush=True)

    results: dict[str, object] = {}
    clients: dict[str, OnboardingClient] = {}
    sup = Supervisor(out / "logs", env={**os.environ, "R2SNET_PRETRAINED": str(default_pretrained_path().resolve())})
    deadline = time.monotonic() + args.timeout_s
    with sup:
        r = sup.start("router", ["router", "--listen", router])
        sup.wait_for_line(r, "listening", 30)
        tn = sup.start("tasknet", ["--router", router, "--weights", weights, "--responder-id", "tasknet-0",
                                   "--workers", "1", "--torch-threads", "1"], module="cloud_tasknet")
        orch = sup.start("orchestrator", ["orchestrator", "--router", router, "--registry-url", registry,
                                          "--artifact-root", artifacts, "--upload-root", str(out / "uploads"),
                                          "--adaptation", args.adaptation])
        workers = [sup.start(f"worker{w + 1}", ["worker", "--router", router, "--registry-url", registry,
                                                "--artifact-root", artifacts, "--worker-id", f"worker{w + 1}",
                                                "--torch-threads", "1"]) for w in range(args.workers)]
        for child, line in [(tn, "serving"), (orch, "orchestrator ready"), *[(w, "ready") for w in workers]]:
            sup.wait_for_line(child, line, 180)
        sessions = [open_client(router) for _ in robots]  # one per robot, as on the robots
        try:
            until = time.monotonic() + 30
            while not list(sessions[0].liveliness().get(keys.ORCHESTRATOR_PRESENCE, timeout=2)):
                if time.monotonic() > until:
                    raise RuntimeError("the orchestrator never appeared on the router")
            go = threading.Barrier(args.robots + 1)

            def onboard(robot: str, session) -> None:
                client = clients[robot] = OnboardingClient(session, robot)  # default settings
                go.wait(timeout=60)
                try:
                    results[robot] = client.upload_samples(uploads[robot], args.environment)
                except Exception as e:  # counted as not onboarded below
                    results[robot] = e

            threads = [threading.Thread(target=onboard, args=(rb, s), daemon=True) for rb, s in zip(robots, sessions)]
            for t in threads:
                t.start()
            go.wait(timeout=60)
            t0 = time.monotonic()
            for t in threads:
                t.join(max(1.0, deadline - time.monotonic()))
            t_uploads = time.monotonic() - t0
            accepted = {rb: res for rb, res in results.items() if not isinstance(res, Exception)}
            print(f"{len(accepted)}/{args.robots} uploads accepted in {t_uploads:.1f} s "
                  f"({sum(c.busy_refusals for c in clients.values())} busy refusals honoured)", flush=True)
            store = open_store(registry, artifacts)
            try:
                ended: dict = {}
                while len(ended) < len(accepted) and time.monotonic() < deadline:
                    for job in store.jobs.list(page_size=1000).items:
                        if job.state in ("succeeded", "failed", "cancelled"):
                            ended[job.id] = job
                    dead = sup.dead({"tasknet", "orchestrator", *[w.name for w in workers]})
                    if dead:
                        raise RuntimeError(f"{dead[0].name} exited:\n{dead[0].tail()}")
                    time.sleep(1.0)
                t_jobs = time.monotonic() - t0
                per_robot = {rb: (store.jobs.list(robot_id=rb).items, store.list_versions(rb).items) for rb in accepted}
            finally:
                store.close()
        finally:
            for s in sessions:
                s.close()

    failures = {rb: str(res) for rb, res in results.items() if isinstance(res, Exception)}
    lost = [rb for rb in robots if rb not in results]
    succeeded = [j for j in ended.values() if j.state == "succeeded"]
    one_each = [rb for rb, (jobs, versions) in per_robot.items()
                if len(jobs) == 1 and len(versions) == 1 and versions[0].job_id == jobs[0].id == accepted[rb].job_id
                and jobs[0].state == "succeeded"]
    duplicated = [rb for rb, (jobs, versions) in per_robot.items() if len(jobs) > 1 or len(versions) > 1]
    outcomes = {}
    for j in succeeded:
        outcomes[j.result["outcome"]] = outcomes.get(j.result["outcome"], 0) + 1
    print(f"load benchmark: {args.robots} robots onboarding at once, {args.workers} worker(s), 1 orchestrator, "
          f"1 TaskNet responder ({described}), on {os.cpu_count()} CPU(s)")
    print(f"  adaptation: FAST config {args.adaptation} (not the demo's 60 epochs), {args.samples} samples per robot")
    print(f"  all uploads accepted after {t_uploads:.1f} s; all jobs ended after {t_jobs:.1f} s "
          f"({len(ended) / max(t_jobs, 1e-9) * 60:.1f} jobs/min)")
    print(f"  onboarded: {len(accepted)}/{args.robots}; jobs succeeded: {len(succeeded)}; outcomes: {outcomes}; "
          f"busy refusals honoured: {sum(c.busy_refusals for c in clients.values())}")
    print(f"  exactly one job and one version each: {len(one_each)}/{args.robots}; duplicated: {len(duplicated)}; "
          f"lost: {len(lost)}; refused for good: {len(failures)}")
    for rb, err in list(failures.items())[:5]:
        print(f"    {rb}: {err}")
    return 0 if len(one_each) == args.robots else 1


if __name__ == "__main__":
    raise SystemExit(main())
